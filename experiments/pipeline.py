"""End to end (paper Fig. 1 and Problem 1) on the driver testbed: learn the driver POMDP with
the library's pipeline (`inference.pipeline`), plan on it, check every claim on the truth.

    python -m experiments.pipeline [--scale tiny|default|paper] [--seed 0] [--labels FILE]
                                   [--block-frames B]
    python -m experiments.pipeline --data FILE [--labels FILE] [--rewards FILE]
                                   [--calibration FILE] [--epoch-frames F] [--block-frames B]
                                   [--scale ...] [--seed S] [--out-dir DIR]

Testbed run (`run_pipeline`, the stages of `inference.pipeline.STAGES`, drawn as the
`framework` figure): demonstrations from the testbed, standardised; the BP-HMM fit of block
averages and its persistent states (`inference.pipeline.fit_states`); labels by the
Hungarian match to the true behaviours (standing in for the paper's human supervisor; written
to `figures/pipeline_labels.json`, which a user can edit and pass back with `--labels`); the
ML rule's confusion matrix through the labels; one session of a new driver: a scripted,
annotated calibration (`adapt_epochs` adapt the decoder to the driver, then at least
`calibration_per_stratum` epochs of each behaviour held and entered by a switch bound its
confusions) and the log, each epoch decoded from its own frames, and counted; the PAC report;
planning on the learned model; the planned policy evaluated on the true model (V^f against
V^g), the sound certificate (`inference.certificate`: the declared structure, human factor
pooled over lanes, the rest known) beside the unstructured one (joint counts), the naive one
and the plan on the structure's estimate, and `truth_checks`, each claim and each set checked
against the testbed's truth.
Outputs: `segmentation`, `mcmc_diagnostics` and `pipeline` (PNG + JSON each).

With `--data FILE` (`run_data`) the library's `inference.pipeline.learn_pomdp` runs on a
user's recordings (`models.recordings` CSV / NPZ with `lane`, `front` and `action` columns)
and this script writes its outputs to `--out-dir`: `pipeline_data.json` (the report, with a
`skipped` list of the stages that need a truth), `pipeline_data.pomdp` (the learned POMDP in
Cassandra's format), `pipeline_labels.json` (without `--labels`) and `segmentation_data.png`.
Rewards come from `--rewards` (`inference.pipeline.parse_rewards` says the format), or, when
every label is a testbed behaviour, from the testbed's reward table; `--calibration FILE` (a
labelled recording) gives the sound certificate.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from experiments.common import (
    FIGURES,
    parse_args,
    save_figure,
    save_outputs,
    use_agg_backend,
    write_json,
    write_text,
)
from experiments.pipeline_plots import (
    DIAGNOSTIC_STATS,
    mcmc_diagnostics,
    plot_report,
    plot_segmentation,
)
from inference.pipeline import (
    DELTA,
    EPOCH_RULE,
    PLAN_SEARCH,
    MissingRewardsError,
    certify_stage,
    fit_convergence,
    fit_states,
    label_confusion,
    learn_pomdp,
    left_out_states,
    load_labels,
    ml_confusion,
    naive_certificate,
    observation_stage,
    pac_stage,
    product_E_set,
    report_stage,
    scale_settings,
    select_sequence_effects,
    session_stage,
)
from inference.pipeline.testbed import (
    RUN_KEYS,
    hungarian_labels,
    measured_confusion,
    truth_in_set,
)

OUTPUTS = ("segmentation", "mcmc_diagnostics", "pipeline")


def run_pipeline(*, scale: str = "default", seed: int = 0, labels_path: Path | None = None,
                 out_dir: Path = FIGURES, block_frames: int | None = None) -> tuple[dict, dict]:
    """Run every stage; return (report, extras), extras holding what the figures need.

    block_frames: frames per block averaged before the fit (None: the scale's setting)."""
    import jax

    from inference import certificate, planning
    from inference.planning import robust
    from inference.segmentation import normalised_hamming
    from models import driving
    from models.pomdp import POMDP, product_observation
    from models.recordings import standardise

    s = scale_settings(scale, block_frames)
    config = driving.TestbedConfig()
    keys = dict(zip(RUN_KEYS, jax.random.split(jax.random.PRNGKey(seed), len(RUN_KEYS))))
    t0 = [time.perf_counter()]

    demos = driving.demonstrations(keys["demo"], config, s["num_sequences"], s["num_frames"])
    y, standardiser = standardise(demos.y, demos.mask)
    y = np.where(demos.mask[..., None], y, 0.0)
    report_stage("demonstrations generated", t0)

    # The offsets' concentration from the data (its own key: the fit's draws do not change).
    s, selection = select_sequence_effects(jax.random.fold_in(keys["fit"], 1), y, demos.mask, s)
    report_stage(f"sequence_effects = {s['sequence_effects']} ({selection['method']})", t0)
    fit, bp_config, segmentation, num_ids, dwell, persistent = fit_states(
        keys["fit"], y, demos.mask, s, config.epoch_frames)
    convergence, persistent_diag = fit_convergence(fit, s, config.epoch_frames)
    K_all, K = int(fit.num_states), len(persistent)
    hamming = normalised_hamming(demos.behaviour, segmentation, demos.mask)
    report_stage(f"BP-HMM: {K_all} states ({K} persistent), Hamming {hamming:.4f}", t0)

    nb = len(driving.BEHAVIOURS)
    if labels_path is not None:
        labels = load_labels(labels_path, persistent, driving.BEHAVIOURS)
        label_source = str(labels_path)
    else:
        labels = hungarian_labels(segmentation, persistent, num_ids, demos.behaviour,
                                  demos.mask, nb)
        label_source = "hungarian"
        write_json(Path(out_dir) / "pipeline_labels.json", {
            "comment": "BP-HMM state (segmentation id) -> behaviour, for the persistent "
                       "states; edit and rerun with --labels this_file",
            "labels": {str(int(k)): driving.BEHAVIOURS[int(b)]
                       for k, b in zip(persistent, labels)},
            "transient_states": [int(k) for k in left_out_states(dwell, persistent)]})
    one_to_one = K == nb and len(set(labels.tolist())) == nb
    index_of = np.full(num_ids, -1)
    index_of[persistent] = np.arange(K)

    params, E_D, E_D_lo, E_D_hi = observation_stage(keys["obs"], fit, bp_config, y, demos.mask,
                                                    segmentation, persistent, s["mc_samples"],
                                                    block_frames=s["block_frames"])
    share = np.array([np.mean(segmentation[demos.mask] == k) for k in persistent])
    # The POMDP lives on the designer's behaviours: a decode is read through the labels.
    E_P = label_confusion(E_D, labels, share, nb)  # the paper's E: the learned Gaussians
    C = measured_confusion(keys["truth"], params, standardiser, nb, s["truth_samples"], config)
    C_pop = C @ np.eye(nb)[labels]  # P(decoded label | true behaviour) for a new driver
    report_stage("observation function", t0)

    # One session: a scripted, annotated calibration of the log's driver, then the log.
    log = driving.interaction_log(keys["log"], config, s["num_epochs"])
    calib_session = driving.calibration_session(
        jax.random.fold_in(keys["calib"], 1), log.offsets, s["calibration_per_stratum"], config,
        lead_in=s["adapt_epochs"])
    nl, ne, na = config.num_lanes, 2, len(driving.ACTIONS)
    budget = certificate.split_budget(1.0 - DELTA)
    # Declared structure: the lane and front-vehicle dynamics are the designer's
    # (models.driving.environment_factor), and what the driver does next does not depend on
    # the lane (x = lane * 2 + front pooled by front).
    known, pool = driving.environment_factor(config), np.arange(nl * ne) % ne
    session = session_stage(log, calib_session, standardiser, params, labels, nb, nl, ne, na,
                            budget, adapt_epochs=s["adapt_epochs"], known=known, pool=pool)
    decoded, decodable = session["decoded"], session["decodable"]
    states, p_bar, p_label = session["states"], session["p_bar"], session["p_label"]
    counts, T_set, contamination = session["counts"], session["T_set"], session["contamination"]
    # The same log without the declared structure: joint counts, per-row slack.
    _, T_set_joint, _ = certificate.log_transition_confidence_set(
        states, log.actions, decodable, nb, nl * ne, na, session["bounds"],
        delta_transitions=budget["transitions"], delta_contamination=budget["contamination"])
    E_set_D = session["E_set"]
    # The robot observes this driver through the decoder adapted to it: the planning model's E
    # is that decoder's Monte Carlo confusion (the paper's method), and the true E is that
    # decoder on the driver's settled frames.
    adapted = session["params"]
    E_A, E_A_lo, E_A_hi = ml_confusion(jax.random.fold_in(keys["obs"], 1), adapted,
                                       s["mc_samples"])
    E_L, E_L_lo, E_L_hi = (label_confusion(M, labels, share, nb) for M in (E_A, E_A_lo, E_A_hi))
    C_L = measured_confusion(jax.random.fold_in(keys["truth"], 1), adapted, standardiser, nb,
                             s["truth_samples"], config, offsets=log.offsets) @ np.eye(nb)[labels]
    decode_accuracy = float(np.mean(decoded[decodable] == log.behaviour[decodable]))
    report_stage("transitions counted", t0)

    truth = driving.decision_model(config)
    H, Rmax = s["horizon"], float(np.max(np.abs(truth.R)))
    estimate, certified, problem1, box, T_hat = pac_stage(counts, H, Rmax)
    report_stage("PAC report", t0)

    # Learned model on S_D = the behaviours: counted T, the ML rule's E read through the
    # labels, the designer's rewards and start distribution.
    learned = POMDP(T=T_hat, E=product_observation(E_L, nl, ne), R=truth.R, b0=truth.b0)
    plan = planning.optimal_policy(learned, H, "point_based", key=keys["plan"],
                                   num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    # The policy deployed: the planner's graph with the branches it never reached sent to the
    # best guaranteed continuation in the sound sets (the same value on the learned model).
    E_set = product_E_set(E_set_D, nl, ne)
    graph = robust.complete_branches(robust.policy_graph_from_alpha_policy(plan.policy),
                                     T_set.lower, T_set.upper, E_set.lower, E_set.upper,
                                     truth.R, truth.b0, model=(learned.T, learned.E))
    report_stage(f"planned: value {plan.value:.3f} (upper {plan.upper:.3f}) on the learned "
                 f"model", t0)

    # True model: testbed T, R, b0; observations = the learned decoder on true frames.
    true_eval = driving.decision_pomdp(C_L, config)
    v_f = robust.policy_graph_value(graph, true_eval.T, true_eval.E, truth.R, truth.b0)
    plan_true = planning.optimal_policy(true_eval, H, "point_based", key=keys["plan_true"],
                                        num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    v_g_lower, v_g_upper = float(plan_true.value), float(plan_true.upper)
    sound = certify_stage(graph, T_set, E_set_D, truth.R, truth.b0, H, nl, ne, budget,
                          plan.upper - plan.value, T_hat)
    unstructured = certify_stage(graph, T_set_joint, E_set_D, truth.R, truth.b0, H, nl, ne,
                                 budget, plan.upper - plan.value, T_hat)
    naive = naive_certificate(graph, box, E_L_lo, E_L_hi, truth.R, truth.b0, H, nl, ne)
    report_stage("evaluated on the true model", t0)

    # Item 4: plan on the declared structure's estimate (the human factor counted, pooled over
    # lanes; the rest known) and certify that policy in the same set.
    T_hat_f = certificate.factored_estimate(counts, known, nb, pool=pool)
    plan_f = planning.optimal_policy(POMDP(T=T_hat_f, E=learned.E, R=truth.R, b0=truth.b0), H,
                                     "point_based", key=keys["plan"],
                                     num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    graph_f = robust.complete_branches(robust.policy_graph_from_alpha_policy(plan_f.policy),
                                       T_set.lower, T_set.upper, E_set.lower, E_set.upper,
                                       truth.R, truth.b0, model=(T_hat_f, learned.E))
    v_f_f = robust.policy_graph_value(graph_f, true_eval.T, true_eval.E, truth.R, truth.b0)
    factored = {
        "description": "planned on the declared structure's estimate: human factor "
                       "H(d' | d, front, a) counted (pooled over lanes), lane and "
                       "front-vehicle dynamics known (models.driving.environment_factor)",
        "V_f_learned_model": float(plan_f.value), "V_learned_model_upper": float(plan_f.upper),
        "V_f_true": v_f_f,
        "certificate": certify_stage(graph_f, T_set, E_set_D, truth.R, truth.b0, H, nl, ne,
                                     budget, plan_f.upper - plan_f.value, T_hat_f),
    }
    support = truth.T > 0
    report_stage("factored transition estimate", t0)

    report = {
        "scale": scale, "seed": seed, "horizon": H, "delta": DELTA, "reward_max": Rmax,
        "block_frames": s["block_frames"], "sequence_effects": s["sequence_effects"],
        "sequence_effects_selection": selection,
        "truncation_saturated": convergence["truncation"]["saturated"],
        "num_resplits": s.get("num_resplits", 0),
        "true_num_states": nb, "learned_num_states": K, "bphmm_num_states": K_all,
        "transient_states": {str(int(k)): {
            "mean_dwell_frames": float(dwell[k]),
            "frame_share": float(np.mean(segmentation[demos.mask] == k))}
                             for k in left_out_states(dwell, persistent)},
        "hamming": hamming,
        # Frames whose learned state's label is not the true behaviour (transient states carry
        # no label and count as wrong): what the POMDP, which lives on labels, sees.
        "hamming_after_labels": float(np.mean(
            np.where(index_of[segmentation] >= 0, labels[np.maximum(index_of[segmentation], 0)],
                     -1)[demos.mask] != demos.behaviour[demos.mask])),
        "num_states_posterior": {str(k): float(v) for k, v in fit.num_states_posterior.items()},
        "labels": [driving.BEHAVIOURS[int(b)] for b in labels], "label_source": label_source,
        "one_to_one_labels": bool(one_to_one),
        "behaviours_without_state": [driving.BEHAVIOURS[b] for b in range(nb)
                                     if b not in set(labels.tolist())],
        "epoch_decode_accuracy": decode_accuracy,
        "num_epochs": s["num_epochs"],
        "calibration_epochs_per_stratum": {"held": session["calibration_epochs_per_stratum"][0],
                                           "switch": session["calibration_epochs_per_stratum"][1]},
        "unvisited_pairs": int(estimate.unvisited.sum()),
        "unvisited_rows_planned_as": "uniform", "confidence_set": box.method + " + Bonferroni",
        "num_pairs": int(estimate.unvisited.size),
        "min_visits": int(estimate.visits.min()),
        "median_visits": float(np.median(estimate.visits)),
        "observation": {
            "mc_samples_per_state": s["mc_samples"], "E_learned": E_L,
            "E_learned_new_driver": E_P,
            "E_learned_is": "the ML rule with the learned Gaussians adapted to the session's "
                            "driver (Monte Carlo); E_learned_new_driver: the learned Gaussians",
            "E_learned_states": E_D, "E_measured_on_truth": C_L,
            "E_calibration_lower": E_set_D.lower, "E_calibration_upper": E_set_D.upper,
            "E_new_driver_on_truth": C_pop,
            "E_observed_frames": "the last observed frame of each epoch, ML rule",
            "calibration_frames_per_behaviour": E_set_D.counts.sum(axis=1),
        },
        "certified_epsilon_paper_theorem2": certified.epsilon["paper"],
        "certified_epsilon": dict(certified.epsilon),
        "samples_missing_for_epsilon_1": dict(problem1.total_missing),
        "V_f_learned_model": float(plan.value), "V_learned_model_upper": float(plan.upper),
        "V_f_true": v_f, "V_g_true_lower": v_g_lower, "V_g_true_upper": v_g_upper,
        "loss_lower": max(0.0, v_g_lower - v_f), "loss_upper": max(0.0, v_g_upper - v_f),
        "epoch_rule": EPOCH_RULE,
        "certificate": {**sound, "decoder_error_upper": p_bar,
                        "decoder_error_upper_per_behaviour": p_label,
                        "decoder_errors_in_calibration": session["calibration_errors"],
                        "decoder_adapted_on_epochs": session["adapted_epochs"],
                        "decoder_pair_upper": session["bounds"].pair_upper,
                        "structure": "human factor pooled over lanes; lane and front-vehicle "
                                     "dynamics known",
                        "contamination_max": int(contamination.count.max(initial=0)),
                        "contamination_visit_slack": contamination.visit,
                        "contamination_count_slack": contamination.count},
        "certificate_unstructured": unstructured,
        "naive_certificate": naive,
        "factored": factored,
    }
    # The testbed knows the truth: check the certificate's claims and premises against it.
    T_true = truth.T
    visited = ~estimate.unvisited
    checks = {
        "V_f_inside_certificate": bool(sound["value_lower"] - 1e-6 <= v_f
                                       <= sound["value_upper"] + 1e-6),
        "loss_within_certificate": bool(report["loss_upper"] <= sound["loss_bound"] + 1e-6),
        "T_inside_set": bool(np.all((T_set.lower - 1e-12 <= T_true)
                                    & (T_true <= T_set.upper + 1e-12))),
        "E_inside_set": truth_in_set(C_L, s["truth_samples"], E_set_D.lower, E_set_D.upper),
        "V_f_inside_naive": bool(naive["value_lower"] - 1e-6 <= v_f
                                 <= naive["value_upper"] + 1e-6),
        "loss_within_naive": bool(report["loss_upper"] <= naive["loss_bound"] + 1e-6),
        "T_inside_naive_set": bool(np.all((box.lower - 1e-12 <= T_true)
                                          & (T_true <= box.upper + 1e-12))),
        "E_inside_naive_set": truth_in_set(C_L, s["truth_samples"], E_L_lo, E_L_hi),
        # Decoding errors put counts into transitions the true model forbids.
        "counted_impossible_transitions": int(counts[T_true == 0].sum()),
        "max_abs_T_error": float(np.append(np.abs(estimate.T_hat - T_true)[visited], 0.0).max()),
        "max_abs_E_difference": float(np.max(np.abs(E_L - C_L))),
        # The declared structure against the joint counts, side by side.
        "mean_T_set_width_on_support": float(np.mean((T_set.upper - T_set.lower)[support])),
        "unstructured_mean_T_set_width_on_support": float(np.mean(
            (T_set_joint.upper - T_set_joint.lower)[support])),
        "unstructured_T_inside_set": bool(np.all((T_set_joint.lower - 1e-12 <= T_true)
                                                 & (T_true <= T_set_joint.upper + 1e-12))),
        "V_f_inside_unstructured": bool(unstructured["value_lower"] - 1e-6 <= v_f
                                        <= unstructured["value_upper"] + 1e-6),
        "factored_max_abs_T_error": float(np.max(np.abs(T_hat_f - T_true))),
        "factored_V_f_inside_certificate": bool(
            factored["certificate"]["value_lower"] - 1e-6 <= v_f_f
            <= factored["certificate"]["value_upper"] + 1e-6),
    }
    report["truth_checks"] = checks
    full_labels = np.full(num_ids, -1)
    full_labels[persistent] = labels
    extras = {"demos": demos, "segmentation": segmentation, "fit": fit, "labels": full_labels,
              "counts": counts, "visits": estimate.visits, "convergence": convergence,
              "persistent_diagnostics": persistent_diag}
    return report, extras


def print_table(report) -> None:
    cert, naive = report["certificate"], report["naive_certificate"]
    fact = report["factored"]["certificate"]
    checks = report.get("truth_checks", {})
    rows = [
        ("states learned / true", f"{report['learned_num_states']} / {report['true_num_states']}"),
        ("Hamming distance", f"{report['hamming']:.4f}"),
        ("epoch decoding accuracy", f"{report['epoch_decode_accuracy']:.4f}"),
        ("decoder error bound (calibration)", f"{cert['decoder_error_upper']:.4f}"),
        ("min diagonal of E learned",
         f"{np.min(np.diag(np.asarray(report['observation']['E_learned']))):.4f}"),
        ("max |T_hat - T| (visited)", f"{checks.get('max_abs_T_error', float('nan')):.4f}"),
        ("T inside the certificate's set", str(checks.get("T_inside_set"))),
        ("V^f on true model", f"{report['V_f_true']:.4f}"),
        ("V^g on true model (bounds)", f"[{report['V_g_true_lower']:.4f}, "
                                       f"{report['V_g_true_upper']:.4f}]"),
        ("loss (upper)", f"{report['loss_upper']:.4f}"),
        (f"certificate at {cert['confidence']:.2f} [V_lower, V_upper]",
         f"[{cert['value_lower']:.4f}, {cert['value_upper']:.4f}]"),
        ("certified loss bound", f"{cert['loss_bound']:.4f}"),
        ("naive [V_lower, V_upper]", f"[{naive['value_lower']:.4f}, "
                                     f"{naive['value_upper']:.4f}]"),
        ("unstructured (joint counts) certificate",
         f"[{report['certificate_unstructured']['value_lower']:.4f}, "
         f"{report['certificate_unstructured']['value_upper']:.4f}]"),
        ("plan on the structure: certificate",
         f"[{fact['value_lower']:.4f}, {fact['value_upper']:.4f}], loss bound "
         f"{fact['loss_bound']:.4f}"),
        ("mean T-set width, structured / joint",
         f"{checks.get('mean_T_set_width_on_support', float('nan')):.4f} / "
         f"{checks.get('unstructured_mean_T_set_width_on_support', float('nan')):.4f}"),
        ("certified eps, Theorem 2 (paper)", f"{report['certified_epsilon_paper_theorem2']:.4g}"),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"  {name.ljust(width)}  {value}")


def run(*, scale: str = "default", seed: int = 0, out_dir: Path = FIGURES,
        labels_path: Path | None = None, block_frames: int | None = None) -> dict:
    use_agg_backend()
    from inference.segmentation import normalised_hamming
    from models.driving import BEHAVIOURS

    report, extras = run_pipeline(scale=scale, seed=seed, labels_path=labels_path,
                                  out_dir=out_dir, block_frames=block_frames)
    demos, seg, fit = extras["demos"], extras["segmentation"], extras["fit"]
    per_seq = [normalised_hamming(demos.behaviour[i], seg[i], demos.mask[i])
               for i in range(seg.shape[0])]
    save_outputs(out_dir, "segmentation", {
        "num_states": report["learned_num_states"], "true_num_states": report["true_num_states"],
        "bphmm_num_states": report["bphmm_num_states"],
        "transient_states": report["transient_states"],
        "hamming": report["hamming"], "hamming_per_sequence": per_seq,
        "num_states_posterior": report["num_states_posterior"], "labels": report["labels"],
    }, plot_segmentation(demos, seg, extras["labels"], BEHAVIOURS))
    fig, diag = mcmc_diagnostics(fit, extras["persistent_diagnostics"])
    save_outputs(out_dir, "mcmc_diagnostics", {
        "num_chains": int(fit.idata.posterior.sizes["chain"]),
        "num_draws": int(fit.idata.posterior.sizes["draw"]),
        "statistics": list(DIAGNOSTIC_STATS),
        "rhat": {k: diag["rhat"][k] for k in DIAGNOSTIC_STATS},
        "ess_bulk": {k: diag["ess_bulk"][k] for k in DIAGNOSTIC_STATS},
        "acceptance": diag["acceptance"],
        # The point segmentation's chain, and why: each chain's mean collapsed log posterior.
        "point_from": fit.point_from, "point_chain": fit.point_chain,
        "chain_log_posterior_mean": fit.chain_log_posterior().mean(1).round(1).tolist(),
        # What the POMDP uses: the persistent states over every chain's draws
        # (inference.diagnostics); the statistics above count the transient states too.
        **extras["convergence"],
    }, fig)
    save_outputs(out_dir, "pipeline", report, plot_report(report))
    print_table(report)
    return report


# --------------------------------------------------------------------------- the user's data

DATA_OUTPUTS = ("pipeline_data.json", "pipeline_data.pomdp", "pipeline_labels.json",
                "segmentation_data.png")


def print_data_table(report) -> None:
    """The short summary of a run on recordings."""
    pomdp, naive, cert = report["pomdp"], report["naive_certificate"], report["certificate"]
    sound = [] if cert is None else [
        (f"certificate at {cert['confidence']:.2f} [V_lower, V_upper]",
         f"[{cert['value_lower']:.4f}, {cert['value_upper']:.4f}]"),
        ("certified loss bound", f"{cert['loss_bound']:.4f}"),
        ("decoder error bound (calibration)", f"{cert['decoder_error_upper']:.4f}")]
    rows = [
        ("states learned (persistent / all)",
         f"{report['learned_num_states']} / {report['bphmm_num_states']}"),
        ("POMDP |S|, |A|, |O|", f"{pomdp['num_states']}, {pomdp['num_actions']}, "
                                f"{pomdp['num_obs']}"),
        ("epochs decoded / transitions", f"{report['decoded_epochs']} / "
                                         f"{report['num_transitions']}"),
        ("unvisited (s, a) pairs", f"{report['unvisited_pairs']} / {report['num_pairs']}"),
        ("value on the learned model", f"{report['V_f_learned_model']:.4f} "
                                       f"(upper {report['V_learned_model_upper']:.4f})"),
        ("naive [V_lower, V_upper]", f"[{naive['value_lower']:.4f}, "
                                     f"{naive['value_upper']:.4f}]"),
        ("certified eps, Theorem 2 (paper)", f"{report['certified_epsilon_paper_theorem2']:.4g}"),
        *sound,
        ("skipped", ", ".join(e["stage"] for e in report["skipped"])),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"  {name.ljust(width)}  {value}")


def run_data(data_path: Path, *, scale: str = "default", seed: int = 0, out_dir: Path = FIGURES,
             labels_path: Path | None = None, rewards_path: Path | None = None,
             epoch_frames: int | None = None, calibration_path: Path | None = None,
             block_frames: int | None = None) -> dict:
    """`inference.pipeline.learn_pomdp` on a recording, its outputs written to `out_dir`
    (`DATA_OUTPUTS`), then the table; return the report."""
    from models.pomdp import to_cassandra

    use_agg_backend()
    out_dir = Path(out_dir)
    try:
        report, pomdp, extras = learn_pomdp(
            data_path, rewards_path, scale=scale, seed=seed, labels=labels_path,
            calibration=calibration_path, epoch_frames=epoch_frames, block_frames=block_frames)
    except MissingRewardsError as error:  # the learned states' names, for the rewards file
        write_json(out_dir / "pipeline_labels.json", error.labels_file)
        raise
    if labels_path is None:
        write_json(out_dir / "pipeline_labels.json", extras["labels_file"])
    pomdp_path = write_text(out_dir / "pipeline_data.pomdp", to_cassandra(pomdp))
    report["pomdp"]["file"] = pomdp_path.name
    write_json(out_dir / "pipeline_data.json", report)
    save_figure(plot_segmentation(extras["rec"], extras["segmentation"], extras["labels"],
                                  extras["behaviours"], truth=False),
                out_dir / "segmentation_data.png")
    print_data_table(report)
    return report


def main(argv=None):
    def data_options(parser):
        parser.add_argument("--labels", type=Path, default=None,
                            help="JSON mapping learned state -> behaviour "
                                 "(see pipeline_labels.json)")
        parser.add_argument("--data", type=Path, default=None,
                            help="run on these recordings (.csv / .npz, models.recordings "
                                 "format, with lane, front and action columns) instead of "
                                 "the testbed; stages that need the truth are skipped")
        parser.add_argument("--rewards", type=Path, default=None,
                            help='with --data: JSON {"behaviours": {name: {"clear": [r per '
                                 'action], "front": [r per action]}}}')
        parser.add_argument("--calibration", type=Path, default=None,
                            help="with --data: a labelled recording (label column: behaviour "
                                 "index in the labels file's order) for the sound certificate")
        parser.add_argument("--epoch-frames", type=int, default=None,
                            help="with --data: frames per decision epoch (default: the "
                                 "testbed's epoch_frames)")
        parser.add_argument("--block-frames", type=int, default=None,
                            help="average blocks of this many frames before the BP-HMM fit "
                                 "(default: the scale's block_frames; 1 fits the frames)")

    args = parse_args(__doc__.splitlines()[0], argv, data_options)
    if args.data is None:
        for name in ("rewards", "epoch_frames", "calibration"):
            if getattr(args, name) is not None:
                raise SystemExit(f"--{name.replace('_', '-')} needs --data")
        run(scale=args.scale, seed=args.seed, out_dir=args.out_dir, labels_path=args.labels,
            block_frames=args.block_frames)
    else:
        run_data(args.data, scale=args.scale, seed=args.seed, out_dir=args.out_dir,
                 labels_path=args.labels, rewards_path=args.rewards,
                 epoch_frames=args.epoch_frames, calibration_path=args.calibration,
                 block_frames=args.block_frames)


if __name__ == "__main__":
    main()
