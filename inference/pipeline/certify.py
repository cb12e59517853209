"""The PAC report and the certificates of a planned policy: the sound one
(`inference.certificate.certify`) and the naive negative control."""

from __future__ import annotations

import numpy as np

from inference.pipeline.settings import CERTIFICATE_ASSUMPTIONS, DELTA


def pac_stage(counts, horizon: int, reward_max: float):
    """PAC report and planning model from transition counts `[A, S, S]`.

    Returns (estimate, certified epsilon, samples missing for epsilon = 1, the joint confidence
    set, T_hat for planning). The confidence set holds for every entry of every visited row at
    once (exact binomial intervals + Bonferroni); unvisited rows are the whole simplex. Planning
    needs a full model: unvisited rows are planned with a uniform row.
    """
    from inference import pac

    estimate = pac.estimate_transitions(counts)
    certified = pac.certified_epsilon(counts, horizon, reward_max, DELTA)
    problem1 = pac.plan_samples(counts, horizon, reward_max, DELTA, epsilon=1.0)
    box = pac.transition_confidence_set(counts, DELTA)
    S = counts.shape[-1]
    T_hat = np.where(estimate.unvisited[..., None], 1.0 / S, estimate.T_hat)
    return estimate, certified, problem1, box, T_hat


def product_E_set(E_set_D, num_lanes: int, num_env: int):
    """The observation set on the product states (lane and front vehicle observed exactly)."""
    from inference import certificate
    from models.pomdp import product_observation

    return certificate.ObservationConfidenceSet(
        product_observation(E_set_D.lower, num_lanes, num_env),
        product_observation(E_set_D.upper, num_lanes, num_env), E_set_D.counts, E_set_D.delta)


def certify_stage(graph, T_set, E_set_D, R, b0, horizon: int, num_lanes: int, num_env: int,
                  budget: dict, planner_gap: float, T_hat) -> dict:
    """The sound certificate (`inference.certificate.certify`) as a report dict."""
    from inference import certificate

    E_set = product_E_set(E_set_D, num_lanes, num_env)
    cert = certificate.certify(graph, T_set, E_set, R, b0, horizon, budget=budget,
                               planner_gap=max(0.0, float(planner_gap)), T_hat=T_hat)
    return {**cert._asdict(), "transition_set": T_set.method,
            "observation_set": "Clopper-Pearson on calibration frames + Bonferroni",
            "assumptions": CERTIFICATE_ASSUMPTIONS}


def naive_certificate(graph, box, E_lo, E_hi, R, b0, horizon: int, num_lanes: int,
                      num_env: int) -> dict:
    """Negative control: decoded states taken as true (fixed-n Clopper-Pearson + Bonferroni on
    the decoded counts), E's set from the learned model's Monte Carlo intervals."""
    from inference.planning import robust
    from models.pomdp import product_observation

    E_lo, E_hi = (product_observation(E, num_lanes, num_env) for E in (E_lo, E_hi))
    args = (box.lower, box.upper, E_lo, E_hi, R, b0)
    lo = robust.robust_policy_value(graph, *args)
    hi = robust.robust_policy_value(graph, *args, maximise=True)
    opt = robust.optimistic_value_bound(box.lower, box.upper, R, b0, horizon)
    return {"value_lower": lo, "value_upper": hi, "optimal_upper": opt, "loss_bound": opt - lo,
            "description": "decoded states taken as true states; E from the learned model"}
