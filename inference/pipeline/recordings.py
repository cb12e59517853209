"""The pipeline on a user's recordings (`learn_pomdp`): no truth, no file writes.

The stages, in order: standardise; fit the BP-HMM to block averages and keep its persistent
states (`inference.pipeline.states`); label them (a mapping from the user, or one behaviour
per state); the ML rule's confusion matrix E through the labels
(`inference.pipeline.decoders`); cut each recording into decision epochs, decode and count
them per action (`inference.pipeline.session`); the PAC report; plan on the learned POMDP
(behaviours x lanes x front vehicle); the naive certificate and, given a labelled calibration
recording, the sound one (`inference.pipeline.certify`).
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from inference.pipeline.certify import certify_stage, naive_certificate, pac_stage, product_E_set
from inference.pipeline.decoders import label_confusion, observation_stage, to_labels
from inference.pipeline.session import DATA_COLUMNS, data_calibration, epochs_of
from inference.pipeline.settings import DELTA, EPOCH_RULE, PLAN_SEARCH, report_stage, scale_settings
from inference.pipeline.states import (
    fit_convergence,
    fit_states,
    left_out_states,
    parse_labels,
    select_sequence_effects,
)

SKIPPED_TRUTH_STAGES = (
    {"stage": "hamming", "reason": "Hamming distance to the true behaviours needs the true "
                                   "segmentation; recordings have none"},
    {"stage": "epoch_decode_accuracy", "reason": "needs the true behaviour of each epoch"},
    {"stage": "measured_confusion", "reason": "E measured on true frames needs the true "
                                              "behaviours' frame distributions"},
    {"stage": "V_f_true", "reason": "V^f of the planned policy on the true model needs the "
                                    "true T, E and R"},
    {"stage": "V_g_true", "reason": "V^g (the optimum on the true model) needs the true model"},
    {"stage": "true_T_E_comparison", "reason": "max |T_hat - T|, coverage of the true T by the "
                                               "confidence set and |E_learned - E_true| need "
                                               "the true T and E"},
)


def parse_rewards(table: Any, behaviours, num_actions: int, *, source: str = "rewards") -> dict:
    """Check a rewards table: `{"behaviours": {name: {"clear": [r per action], "front": [...]}}}`.

    "clear" is the reward of each action when no vehicle is in front (front = 0), "front" when
    one is (front = 1). Every name of `behaviours` must be given, with `num_actions` finite
    numbers per list, unless the table has a ``"default"`` entry (same form) for the names it
    does not list. Returns {name: float64 array [2, num_actions]} (row = front). `source`
    names the table in errors (a file's path).
    """
    if not isinstance(table, dict) or not isinstance(table.get("behaviours"), dict):
        raise ValueError(f"{source}: expected an object with a 'behaviours' object, e.g. "
                         f'{{"behaviours": {{"name": {{"clear": [...], "front": [...]}}}}}}')
    rewards = {}
    for name in behaviours:
        entry = table["behaviours"].get(name, table.get("default"))
        if not isinstance(entry, dict):
            raise ValueError(f"{source}: no rewards for behaviour {name!r} (and no 'default')")
        rows = []
        for key in ("clear", "front"):
            row = np.asarray(entry.get(key, []), dtype=np.float64)
            if row.shape != (num_actions,) or not np.all(np.isfinite(row)):
                raise ValueError(f"{source}: behaviours.{name}.{key} must be {num_actions} "
                                 f"finite numbers (one per action), got {entry.get(key)!r}")
            rows.append(row)
        rewards[name] = np.stack(rows)
    return rewards


def load_rewards(path: Path, behaviours, num_actions: int) -> dict:
    """Read a rewards file (JSON, the format of :func:`parse_rewards`)."""
    return parse_rewards(json.loads(Path(path).read_text()), behaviours, num_actions,
                         source=str(path))


def testbed_rewards(behaviours, num_actions: int) -> dict:
    """The testbed's reward table for testbed behaviour names, as `load_rewards` returns it."""
    from models import driving

    if num_actions != len(driving.ACTIONS):
        raise ValueError(f"the testbed's reward table has {len(driving.ACTIONS)} actions "
                         f"{driving.ACTIONS}, the data {num_actions}; pass --rewards")
    table = np.asarray(driving.TestbedConfig().reward_table, dtype=np.float64)
    return {name: table[driving.reward_category(driving.BEHAVIOURS.index(name), np.arange(2))]
            for name in behaviours}


class MissingRewardsError(ValueError):
    """The behaviours are not the testbed's and no rewards were given. ``labels_file`` holds
    the learned states' mapping (as :func:`learn_pomdp` returns it in ``extras``), so a caller
    can show the user the names to give rewards for."""

    def __init__(self, message: str, labels_file: dict):
        super().__init__(message)
        self.labels_file = labels_file


class LearnedPOMDP(NamedTuple):
    """What :func:`learn_pomdp` returns: the report (JSON-ready), the learned POMDP and the
    arrays a caller may plot or save (`extras`)."""

    report: dict
    pomdp: Any
    extras: dict


def _recordings(data, min_length: int, what: str):
    """(Recordings, name for messages) from a path or an in-memory `Recordings`."""
    from models.recordings import Recordings, check_recordings, load_recordings

    if isinstance(data, Recordings):
        return check_recordings(data, nan_policy="mask", min_length=min_length,
                                name=f"in-memory {what}"), f"in-memory {what}"
    return load_recordings(data, nan_policy="mask", min_length=min_length), str(data)


def _labels_mapping(labels, persistent):
    """(behaviours, label index of each persistent state, source) from a labels file's path or
    its content (``{"labels": {state: name}, "behaviours": [...]}``)."""
    if isinstance(labels, dict):
        content, source = labels, "given labels"
    else:
        content, source = json.loads(Path(labels).read_text()), str(labels)
    # The designer's behaviour set and order (calibration labels index it): an explicit
    # "behaviours" list, else the labels' names in order of appearance.
    behaviours = list(content.get("behaviours") or dict.fromkeys(content["labels"].values()))
    if len(set(behaviours)) != len(behaviours):
        raise ValueError(f"{source}: 'behaviours' lists a name twice: {behaviours}")
    return behaviours, parse_labels(content, persistent, behaviours, source=source), source


def learn_pomdp(recordings, rewards=None, *, scale: str = "default", seed: int = 0,
                labels=None, calibration=None, epoch_frames: int | None = None,
                block_frames: int | None = None) -> LearnedPOMDP:
    """Learn a POMDP of the human from recordings, plan on it and certify the plan.

    recordings: a `.csv` / `.npz` path (`models.recordings` format) or a
      `models.recordings.Recordings`, with `lane`, `front` and `action` columns; missing
      values are masked (`nan_policy="mask"`).
    rewards: None (only when every behaviour is a testbed behaviour: the testbed's table), a
      JSON path or its content, ``{"behaviours": {name: {"clear": [r per action], "front":
      [r per action]}}}`` (:func:`parse_rewards`).
    scale: a preset of `inference.pipeline.SCALE_SETTINGS`; seed: all random draws.
    labels: None (each persistent state k is its own behaviour ``state<k>``) or a labels file
      (path or content: ``{"labels": {"<state id>": name}, "behaviours": [names]}``; the
      mapping ``extras["labels_file"]`` of an earlier run, edited).
    calibration: a labelled recording (path or `Recordings` with a `label` column, behaviour
      indices in the labels' order) for the sound certificate; without it only the naive one.
    epoch_frames: frames per decision epoch (default: the testbed's); block_frames: frames per
      block averaged before the fit (default: the scale's).

    The stages that need a truth are listed in ``report["skipped"]``. Raises
    :class:`MissingRewardsError` when rewards are needed and not given.
    """
    import jax

    from inference import certificate, pac, planning
    from inference.gibbs import TruncationWarning
    from inference.observation import MISSING
    from inference.planning import robust
    from inference.segmentation import decode_epochs
    from models import driving
    from models.pomdp import POMDP, product_observation
    from models.recordings import standardise

    s = scale_settings(scale, block_frames)
    F = driving.TestbedConfig().epoch_frames if epoch_frames is None else int(epoch_frames)
    if F < 1:
        raise ValueError(f"epoch_frames must be >= 1, got {F}")
    # A VAR(r) needs r + 1 blocks: r full blocks and at least one frame of the next.
    lags = s["ar_order"] if s["emission"] == "ar" else 0
    rec, data_name = _recordings(recordings, lags * s["block_frames"] + 1, "recordings")
    missing = [name for name in DATA_COLUMNS if getattr(rec, name) is None]
    if missing:
        raise ValueError(f"{data_name}: the pipeline needs the columns {list(DATA_COLUMNS)}; "
                         f"missing: {missing}")
    keys = dict(zip(("fit", "obs", "plan"), jax.random.split(jax.random.PRNGKey(seed), 3)))
    t0 = [time.perf_counter()]

    y, standardiser = standardise(rec.y, rec.mask)
    y = np.where(rec.mask[..., None], y, 0.0)
    inside = np.arange(y.shape[1])[None, :] < rec.lengths[:, None]
    nl = int(rec.lane[inside].max()) + 1
    na = int(rec.action[inside].max()) + 1
    ne = 2
    report_stage(f"{rec.y.shape[0]} recordings loaded ({int(rec.mask.sum())} observed "
                 f"frames, {nl} lanes, {na} actions)", t0)

    s, selection = select_sequence_effects(jax.random.fold_in(keys["fit"], 1), y, rec.mask, s)
    report_stage(f"sequence_effects = {s['sequence_effects']} ({selection['method']})", t0)
    # A saturated truncation is not a fit of the model asked for: refit once with twice the
    # features (fit_bphmm warns if that saturates too).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncationWarning)
        states = fit_states(keys["fit"], y, rec.mask, s, F)
    refit = None
    if states[0].truncation_saturated:
        refit = {"saturated_at": s["num_features"], "refit_with": 2 * s["num_features"]}
        report_stage(f"truncation saturated at num_features = {s['num_features']}: refitting "
                     f"with {2 * s['num_features']}", t0)
        s = {**s, "num_features": 2 * s["num_features"]}
        states = fit_states(keys["fit"], y, rec.mask, s, F)
    fit, bp_config, segmentation, num_ids, dwell, persistent = states
    convergence, _ = fit_convergence(fit, s, F)
    convergence["truncation"]["refit"] = refit
    K_all, K = int(fit.num_states), len(persistent)
    transient = left_out_states(dwell, persistent)
    report_stage(f"BP-HMM: {K_all} states ({K} persistent)", t0)

    if labels is not None:
        behaviours, labels, label_source = _labels_mapping(labels, persistent)
    else:
        behaviours = [f"state{int(k)}" for k in persistent]  # one behaviour per state
        labels = np.arange(K)
        label_source = "one behaviour per persistent state"
    labels_file = {
        "comment": "BP-HMM state (segmentation id) -> behaviour, for the persistent "
                   "states; edit and rerun with --labels this_file",
        "labels": {str(int(k)): behaviours[int(b)] for k, b in zip(persistent, labels)},
        "transient_states": [int(k) for k in transient]}
    used = [behaviours[int(b)] for b in labels]
    if isinstance(rewards, dict):
        rewards, reward_source = parse_rewards(rewards, behaviours, na), "given rewards"
    elif rewards is not None:
        rewards, reward_source = load_rewards(rewards, behaviours, na), str(rewards)
    elif all(name in driving.BEHAVIOURS for name in behaviours):
        rewards = testbed_rewards(behaviours, na)
        reward_source = "testbed reward table (models.driving.reward_category)"
    else:
        raise MissingRewardsError(
            f"behaviours {sorted(set(behaviours) - set(driving.BEHAVIOURS))} are not the "
            f"testbed's {driving.BEHAVIOURS}: pass rewards (--rewards FILE on the command line) "
            f'({{"behaviours": {{"<name>": {{"clear": [r per action], '
            f'"front": [r per action]}}}}}})', labels_file)

    params, E_D, E_D_lo, E_D_hi = observation_stage(keys["obs"], fit, bp_config, y, rec.mask,
                                                    segmentation, persistent, s["mc_samples"],
                                                    block_frames=s["block_frames"])
    nb = len(behaviours)
    share = np.array([np.mean(segmentation[rec.mask] == k) for k in persistent])
    E_L, E_L_lo, E_L_hi = (label_confusion(M, labels, share, nb) for M in (E_D, E_D_lo, E_D_hi))
    report_stage("observation function", t0)

    frames, emask, lane, front, action, valid = epochs_of(rec, F, y)
    N, E = valid.shape
    decoded = to_labels(np.stack([decode_epochs(frames[i], emask[i], params, rule=EPOCH_RULE)
                                  for i in range(N)]), labels)
    decodable = valid & (decoded != MISSING)  # epochs with no observed frame are not counted
    if not decodable.any():
        raise ValueError(f"{data_name}: no epoch of {F} frames has an observed frame")
    S = nb * nl * ne
    states = pac.product_index(np.maximum(decoded, 0), lane, front, nl, ne)
    budget = certificate.split_budget(1.0 - DELTA)
    if calibration is not None:
        calibration = data_calibration(calibration, standardiser, params, labels, nb, F,
                                       s["ar_order"] + 1, budget["observations"])
        bounds = certificate.confusion_bounds(*calibration["epochs"], nb, budget["decoder"],
                                              stratum=calibration["strata"], num_strata=2)
        p_bar, p_label = float(bounds.error_upper.max()), bounds.error_upper
        counts, T_set, contamination = certificate.log_transition_confidence_set(
            states, action, decodable, nb, nl * ne, na, bounds,
            delta_transitions=budget["transitions"],
            delta_contamination=budget["contamination"])
    else:
        counts = np.asarray(pac.count_transitions(states, action, S, na, decodable))
    report_stage(f"transitions counted ({int(counts.sum())} from {int(decodable.sum())} "
                 f"epochs)", t0)

    d_l, lane_l, env_l = pac.split_index(np.arange(S), nl, ne)
    R_l = np.stack([rewards[behaviours[d]][f] for d, f in zip(d_l, env_l)])  # [S, A]
    H, Rmax = s["horizon"], float(max(np.max(np.abs(R_l)), 1e-12))
    estimate, certified, problem1, box, T_hat = pac_stage(counts, H, Rmax)
    report_stage("PAC report", t0)

    # Start distribution: the decoded state of each sequence's first decodable epoch.
    first = np.argmax(decodable, axis=1)
    starts = states[np.arange(N), first][decodable.any(axis=1)]
    b0_l = np.bincount(starts, minlength=S).astype(np.float64)
    b0_l /= b0_l.sum()
    E_full = product_observation(E_L, nl, ne)
    state_names = tuple(f"{behaviours[d]}_lane{lane_}_{'front' if f else 'clear'}"
                        for d, lane_, f in zip(d_l, lane_l, env_l))
    learned = POMDP(T=T_hat, E=E_full, R=R_l, b0=b0_l, state_names=state_names,
                    action_names=tuple(f"a{a}" for a in range(na)),
                    obs_names=tuple(f"o_{name}" for name in state_names))
    plan = planning.optimal_policy(learned, H, "point_based", key=keys["plan"],
                                   num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    graph = robust.policy_graph_from_alpha_policy(plan.policy)
    if calibration is not None:  # the deployed policy: unreached branches completed
        E_set_P = product_E_set(calibration["E_set"], nl, ne)
        graph = robust.complete_branches(graph, T_set.lower, T_set.upper, E_set_P.lower,
                                         E_set_P.upper, R_l, b0_l, model=(learned.T, learned.E))
    naive = naive_certificate(graph, box, E_L_lo, E_L_hi, R_l, b0_l, H, nl, ne)
    skipped = [dict(entry) for entry in SKIPPED_TRUTH_STAGES]
    if calibration is None:
        sound = None
        skipped.append({"stage": "certificate", "reason": "the sound certificate bounds the "
                        "decoder's errors from labelled calibration frames: pass a "
                        "calibration recording (with a label column); the naive "
                        "certificate treats decoded states as true and is no guarantee"})
    else:
        sound = certify_stage(graph, T_set, calibration["E_set"], R_l, b0_l, H, nl, ne,
                              budget, plan.upper - plan.value, T_hat)
        # No structure is declared for a user's data: joint counts, A5 does not apply.
        sound["assumptions"] = [a for a in sound["assumptions"] if not a.startswith("A5")]
        sound.update(decoder_error_upper=p_bar, decoder_error_upper_per_behaviour=p_label,
                     contamination_max=int(contamination.count.max(initial=0)),
                     calibration=calibration["summary"])
    report_stage(f"planned: value {plan.value:.3f} (upper {plan.upper:.3f}); certificate", t0)

    report = {
        "data": data_name, "scale": scale, "seed": seed, "horizon": H, "delta": DELTA,
        "reward_max": Rmax, "reward_source": reward_source, "block_frames": s["block_frames"],
        "sequence_effects": s["sequence_effects"], "sequence_effects_selection": selection,
        "mcmc": convergence, "truncation_saturated": convergence["truncation"]["saturated"],
        "num_sequences": int(N),
        "observed_frames": int(rec.mask.sum()),
        "epoch_frames": F, "num_lanes": nl, "num_lanes_source": "max lane in the data + 1",
        "num_actions": na, "num_actions_source": "max action in the data + 1",
        "learned_num_states": K, "bphmm_num_states": K_all,
        "transient_states": {str(int(k)): {
            "mean_dwell_frames": float(dwell[k]),
            "frame_share": float(np.mean(segmentation[rec.mask] == k))} for k in transient},
        "num_states_posterior": {str(k): float(v) for k, v in fit.num_states_posterior.items()},
        "persistent_states": [int(k) for k in persistent],
        "behaviours": list(behaviours), "labels": used, "label_source": label_source,
        "pomdp": {"num_states": S, "num_actions": na, "num_obs": int(E_full.shape[-1]),
                  "state_space": "behaviours x lanes x front vehicle",
                  "start": "first decodable epoch of each sequence"},
        "num_epochs": int(valid.sum()), "decoded_epochs": int(decodable.sum()),
        "num_transitions": int(counts.sum()),
        "unvisited_pairs": int(estimate.unvisited.sum()), "num_pairs": int(estimate.unvisited.size),
        "unvisited_rows_planned_as": "uniform", "confidence_set": box.method + " + Bonferroni",
        "min_visits": int(estimate.visits.min()),
        "median_visits": float(np.median(estimate.visits)),
        "observation": {"mc_samples_per_state": s["mc_samples"], "E_learned": E_L,
                        "E_learned_states": E_D},
        "certified_epsilon_paper_theorem2": certified.epsilon["paper"],
        "certified_epsilon": dict(certified.epsilon),
        "samples_missing_for_epsilon_1": dict(problem1.total_missing),
        "V_f_learned_model": float(plan.value), "V_learned_model_upper": float(plan.upper),
        "certificate": sound, "naive_certificate": naive,
        "skipped": skipped,
    }
    full_labels = np.full(num_ids, -1)
    full_labels[persistent] = labels
    extras = {"rec": rec, "segmentation": segmentation, "labels": full_labels,
              "behaviours": behaviours, "counts": counts, "fit": fit, "labels_file": labels_file}
    return LearnedPOMDP(report, learned, extras)
