"""Coverage of the certificate: does it hold at the confidence it states? (issue 11, item 3)

Everything after segmentation is repeated on fresh data: a new driver, its scripted
calibration (`adapt_epochs` adapt the counting decoder to the driver, then at least
`calibration_per_stratum` epochs of each behaviour held and entered by a switch bound the
decoder's confusions, and their last frames give the observation set), its interaction log,
decoding, counting, the sound certificate (`inference.certificate`, with the pipeline's
declared structure: the human factor pooled over lanes, the rest known), planning on the
learned model, and the naive certificate that takes decoded states as true states as a
negative control. The emission model is fixed so that a repetition is cheap: one Gaussian per
behaviour fitted to labelled frames of the testbed (an oracle segmentation), decoded with the
paper's ML rule.

For each repetition the truth is known: the testbed's T, R, b0 and that driver's E (the decoder
on the driver's settled frames), so the E premise (A3) can fail; V^f of the planned policy on
that true model and its loss against that model's optimum (point-based upper bound, so the
loss is overstated, never understated). Reported per data size: the fraction of repetitions
whose interval contains V^f and whose loss bound is at least the loss (with exact 95%
intervals for these fractions), for both certificates, their mean and median widths and loss
bounds, each set's coverage of the truth, and the lag-1 autocorrelation of the log's decode
errors (A2 assumes none).

    python -m experiments.certificate_coverage [--scale tiny|default|paper] [--seed S]
"""

from __future__ import annotations

import time

import numpy as np

from experiments.common import FIGURES, check_scale, parse_args, save_outputs, use_agg_backend

OUTPUTS = ("certificate_coverage",)

SCALES = {
    # logged epochs per size, repetitions, horizon, the driver's calibration (adapting epochs,
    # epochs per behaviour and stratum), the largest log rendered as frames (longer ones are
    # decoded by simulation from a measured epoch confusion, with that many epochs per
    # stratum), frames per behaviour for the fixed model, Monte Carlo draws
    "tiny": dict(sizes=(400, 1200), reps=3, horizon=3,
                 adapt_epochs=100, calibration_per_stratum=50, render_up_to=400,
                 simulation_per_stratum=200, model_frames=3000,
                 truth_samples=20_000, mc_samples=20_000, num_beliefs=16),
    "default": dict(sizes=(4000, 40_000, 640_000), reps=200, horizon=4,
                    adapt_epochs=1000, calibration_per_stratum=500,
                    render_up_to=40_000, simulation_per_stratum=2000, model_frames=20_000,
                    truth_samples=200_000, mc_samples=10**6, num_beliefs=32),
    "paper": dict(sizes=(2000, 10_000, 40_000), reps=1000, horizon=8,
                  adapt_epochs=5000, calibration_per_stratum=2000, render_up_to=40_000,
                  simulation_per_stratum=5000, model_frames=50_000,
                  truth_samples=10**6, mc_samples=10**6, num_beliefs=64),
}


def fixed_model(key, config, frames_per_behaviour: int):
    """(standardiser, Gaussian per behaviour) from labelled frames of every behaviour."""
    import jax

    from models.driving import BEHAVIOURS, sample_frames
    from models.emissions import GaussianParams
    from models.recordings import standardise

    frames = [sample_frames(k, b, frames_per_behaviour, config)
              for b, k in enumerate(jax.random.split(key, len(BEHAVIOURS)))]
    z, standardiser = standardise(np.concatenate(frames))
    z = z.reshape(len(BEHAVIOURS), frames_per_behaviour, -1)
    cov = np.stack([np.cov(zb.T) for zb in z])
    return standardiser, GaussianParams(z.mean(axis=1), cov)


def coverage_interval(hits: int, total: int) -> list:
    """Exact (Clopper-Pearson) 95% interval of a coverage fraction."""
    from inference.certificate import clopper_pearson

    lo, hi = clopper_pearson(hits, total, 0.05)
    return [float(lo), float(hi)]


def one_repetition(key, s, num_epochs, config, standardiser, params, dynamics):
    """One fresh session of a fresh driver -> both certificates and the truth they should
    contain. dynamics: the true (T, R, b0). The robot observes through the decoder adapted to
    the driver, as in the pipeline: the planning model's E is its Monte Carlo confusion, the
    true E that decoder on the driver's settled frames, and the optimum is that model's."""
    import jax

    from inference import certificate, planning
    from inference.pipeline import (
        DELTA,
        PLAN_SEARCH,
        certify_stage,
        ml_confusion,
        naive_certificate,
        pac_stage,
        product_E_set,
        session_stage,
    )
    from inference.pipeline.testbed import measured_confusion, truth_in_set
    from inference.planning import robust
    from models import driving
    from models.pomdp import POMDP, product_observation

    k_log, k_cal, k_plan, k_truth = jax.random.split(key, 4)
    nb, nl, ne, na = len(driving.BEHAVIOURS), config.num_lanes, 2, len(driving.ACTIONS)
    labels = np.arange(nb)
    T, R, b0 = dynamics
    simulate = num_epochs > s["render_up_to"]
    log = driving.interaction_log(k_log, config, num_epochs, with_frames=not simulate)
    calib_session = driving.calibration_session(k_cal, log.offsets,
                                                s["calibration_per_stratum"], config,
                                                lead_in=s["adapt_epochs"])
    budget = certificate.split_budget(1.0 - DELTA)
    decode = None
    if simulate:  # decodes drawn from this driver's measured epoch confusion, per stratum
        def decode(adapted):
            confusion = epoch_confusion(jax.random.fold_in(k_cal, 2), log.offsets, standardiser,
                                        adapted, s["simulation_per_stratum"], config)
            return simulated_decodes(np.random.default_rng(np.asarray(k_log)), log.behaviour,
                                     confusion)
    session = session_stage(log, calib_session, standardiser, params, labels, nb, nl, ne, na,
                            budget, adapt_epochs=s["adapt_epochs"],
                            known=driving.environment_factor(config),
                            pool=np.arange(nl * ne) % ne, decode=decode)
    counts, T_set, p_bar = session["counts"], session["T_set"], session["p_bar"]
    decoded, decodable, E_set = session["decoded"], session["decodable"], session["E_set"]
    adapted = session["params"]
    E_L, E_L_lo, E_L_hi = ml_confusion(jax.random.fold_in(k_truth, 1), adapted, s["mc_samples"])
    n = s["truth_samples"]
    C = measured_confusion(k_truth, adapted, standardiser, nb, n, config, offsets=log.offsets)
    true_model = POMDP(T=T, E=product_observation(C, nl, ne), R=R, b0=b0)
    H = s["horizon"]
    _, _, _, box, T_hat = pac_stage(counts, H, 1.0)
    learned = POMDP(T=T_hat, E=product_observation(E_L, nl, ne), R=R, b0=b0)
    plan = planning.optimal_policy(learned, H, "point_based", key=k_plan,
                                   num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    E_set_P = product_E_set(E_set, nl, ne)
    graph = robust.complete_branches(robust.policy_graph_from_alpha_policy(plan.policy),
                                     T_set.lower, T_set.upper, E_set_P.lower, E_set_P.upper, R,
                                     b0, model=(learned.T, learned.E))
    v_f = robust.policy_graph_value(graph, true_model.T, true_model.E, R, b0)
    optimum = planning.optimal_policy(true_model, H, "point_based", key=k_plan,
                                      num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    sound = certify_stage(graph, T_set, E_set, R, b0, H, nl, ne, budget,
                          plan.upper - plan.value, T_hat)
    naive = naive_certificate(graph, box, E_L_lo, E_L_hi, R, b0, H, nl, ne)
    loss = max(0.0, float(optimum.upper) - v_f)
    wrong = (decoded != log.behaviour)[decodable].astype(np.float64)
    simulated_errors = None
    if not simulate and num_epochs == min(s["sizes"]):  # does the simulation decode alike?
        confusion = epoch_confusion(jax.random.fold_in(k_cal, 2), log.offsets, standardiser,
                                    session["params"], s["simulation_per_stratum"], config)
        simulated = simulated_decodes(np.random.default_rng(np.asarray(k_log)), log.behaviour,
                                      confusion)
        simulated_errors = int(np.sum(simulated[decodable] != log.behaviour[decodable]))
    row = {"V_f": v_f, "loss_upper": loss, "decoder_error_upper": p_bar,
           "epoch_errors": int(wrong.sum()), "decodes_simulated": bool(simulate),
           "simulated_epoch_errors": simulated_errors,
           # A2's independence, measured: lag-1 autocorrelation of the log's decode errors.
           "error_autocorrelation": float(np.corrcoef(wrong[:-1], wrong[1:])[0, 1])
           if wrong.std() > 0 else 0.0}
    inside = {"sound": (_inside(T, T_set.lower, T_set.upper),
                        truth_in_set(C, n, E_set.lower, E_set.upper)),
              "naive": (_inside(T, box.lower, box.upper), truth_in_set(C, n, E_L_lo, E_L_hi))}
    for name, cert in (("sound", sound), ("naive", naive)):
        row[name] = {"T_inside_set": inside[name][0], "E_inside_set": inside[name][1],
                     "value_lower": cert["value_lower"], "value_upper": cert["value_upper"],
                     "loss_bound": cert["loss_bound"],
                     "contains_V_f": bool(cert["value_lower"] - 1e-6 <= v_f
                                          <= cert["value_upper"] + 1e-6),
                     "bounds_loss": bool(loss <= cert["loss_bound"] + 1e-6)}
    return row


def epoch_confusion(key, offsets, standardiser, params, per_stratum: int, config):
    """P(decoded j | behaviour d, stratum z) `[2, K, K]` of the counting decoder (`params`,
    rule `EPOCH_RULE`) for the driver with `offsets`, from a rendered scripted session with
    >= `per_stratum` epochs per (behaviour, held / switch); epochs without frames left out."""
    from inference.pipeline import EPOCH_RULE
    from inference.segmentation import decode_epochs
    from models import driving

    run = driving.calibration_session(key, offsets, per_stratum, config)
    decoded = decode_epochs(standardiser.transform(run.frames), run.mask, params,
                            rule=EPOCH_RULE)
    ok = decoded >= 0
    K = len(driving.BEHAVIOURS)
    counts = np.zeros((2, K, K))
    np.add.at(counts, (run.switch[ok].astype(int), run.behaviour[ok], decoded[ok]), 1)
    return counts / counts.sum(axis=-1, keepdims=True)


def simulated_decodes(rng, behaviour, confusion):
    """Each epoch's decode drawn independently from its (stratum, behaviour) row of
    `confusion` `[2, K, K]`, stratum 1 where the behaviour changed from the previous epoch."""
    behaviour = np.asarray(behaviour)
    switch = np.r_[0, (behaviour[1:] != behaviour[:-1]).astype(int)]
    cdf = np.cumsum(confusion[switch, behaviour], axis=-1)
    u = rng.random(behaviour.shape)[:, None]
    return np.minimum((u > cdf).sum(axis=-1), confusion.shape[-1] - 1).astype(np.int32)


def _inside(x, lower, upper) -> bool:
    return bool(np.all((lower - 1e-12 <= x) & (x <= upper + 1e-12)))


def summarise(rows: list, level: float) -> dict:
    out = {"repetitions": len(rows),
           "decode_errors_per_log": float(np.mean([r["epoch_errors"] for r in rows])),
           "error_autocorrelation": float(np.mean([r["error_autocorrelation"] for r in rows])),
           "decodes_simulated": bool(rows[0]["decodes_simulated"])}
    simulated = [r["simulated_epoch_errors"] for r in rows
                 if r["simulated_epoch_errors"] is not None]
    if simulated:  # the same logs, decoded from frames and by the simulation
        out["simulation_check"] = {"decoded_errors": out["decode_errors_per_log"],
                                   "simulated_errors": float(np.mean(simulated))}
    for name in ("sound", "naive"):
        hits = [r[name]["contains_V_f"] and r[name]["bounds_loss"] for r in rows]
        out[name] = {
            "coverage": float(np.mean(hits)), "coverage_interval": coverage_interval(
                int(np.sum(hits)), len(rows)),
            "contains_V_f": float(np.mean([r[name]["contains_V_f"] for r in rows])),
            "bounds_loss": float(np.mean([r[name]["bounds_loss"] for r in rows])),
            "T_inside_set": float(np.mean([r[name]["T_inside_set"] for r in rows])),
            "E_inside_set": float(np.mean([r[name]["E_inside_set"] for r in rows])),
            "mean_width": float(np.mean([r[name]["value_upper"] - r[name]["value_lower"]
                                         for r in rows])),
            "median_width": float(np.median([r[name]["value_upper"] - r[name]["value_lower"]
                                             for r in rows])),
            "mean_loss_bound": float(np.mean([r[name]["loss_bound"] for r in rows])),
            "median_loss_bound": float(np.median([r[name]["loss_bound"] for r in rows])),
            "at_or_above_level": bool(np.mean(hits) >= level),
        }
    return out


CHUNK = 10  # repetitions per task handed to a worker


def _run_chunk(task) -> list:
    keys, size, s, config, *model = task
    return [one_repetition(k, s, size, config, *model) for k in keys]


def _map(function, tasks, workers: int):
    """`map` in order, over `workers` spawned processes when > 1 (each repetition has its own
    key, so the numbers do not depend on the number of workers)."""
    if workers <= 1:
        yield from map(function, tasks)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield from pool.map(function, tasks)


def run(*, scale: str = "default", seed: int = 0, out_dir=FIGURES,
        workers: int | None = None) -> dict:
    """The study at `scale`; `workers` processes (default: the CPU count, 1 at scale tiny)."""
    import os

    import jax
    from tqdm import tqdm

    from inference.pipeline import DELTA
    from inference.pipeline.testbed import measured_confusion
    from models import driving

    s = SCALES[check_scale(scale)]
    if workers is None:
        workers = 1 if scale == "tiny" else max(1, os.cpu_count() or 1)
    config = driving.TestbedConfig()
    k_model, k_truth, _, _, k_reps = jax.random.split(jax.random.PRNGKey(seed), 5)
    t0 = time.perf_counter()
    standardiser, params = fixed_model(k_model, config, s["model_frames"])
    nb = len(driving.BEHAVIOURS)
    C = measured_confusion(k_truth, params, standardiser, nb, s["truth_samples"], config)
    dm = driving.decision_model(config)
    results = {}
    keys = np.asarray(jax.random.split(k_reps, len(s["sizes"]) * s["reps"])).reshape(
        len(s["sizes"]), s["reps"], -1)
    shared = (s, config, standardiser, params, (dm.T, dm.R, dm.b0))
    for size, size_keys in zip(s["sizes"], keys):
        chunks = np.array_split(np.arange(s["reps"]), max(1, -(-s["reps"] // CHUNK)))
        tasks = [(size_keys[c], size, *shared) for c in chunks]
        rows = []
        with tqdm(total=s["reps"], desc=f"coverage, {size} epochs", leave=False) as bar:
            for chunk_rows in _map(_run_chunk, tasks, workers):
                rows += chunk_rows
                bar.update(len(chunk_rows))
        results[str(size)] = {"summary": summarise(rows, DELTA), "repetitions": rows}
    data = {
        "scale": scale, "seed": seed, "stated_confidence": DELTA, "horizon": s["horizon"],
        "sizes": list(s["sizes"]), "settings": dict(s),
        "E_new_driver_unadapted": C,
        "results": results, "seconds": time.perf_counter() - t0, "workers": workers,
    }
    return save_outputs(out_dir, "certificate_coverage", data, plot(data))


def plot(data):
    use_agg_backend()
    import matplotlib.pyplot as plt

    sizes = data["sizes"]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.2))
    x = np.arange(len(sizes))
    for offset, name, color in ((-0.15, "sound", "C1"), (0.15, "naive", "C7")):
        summ = [data["results"][str(n)]["summary"][name] for n in sizes]
        cov = np.array([v["coverage"] for v in summ])
        ci = np.array([v["coverage_interval"] for v in summ])
        ax0.errorbar(x + offset, cov, yerr=[cov - ci[:, 0], ci[:, 1] - cov], fmt="o",
                     color=color, capsize=5,
                     label=f"{name} certificate" if name == "sound" else
                     "naive (decoded states as true)")
        ax1.plot(x + offset, [v["mean_width"] for v in summ], "o", color=color,
                 label=f"{name}: width of [V_lower, V_upper]")
        ax1.plot(x + offset, [v["mean_loss_bound"] for v in summ], "s", color=color,
                 mfc="none", label=f"{name}: loss bound")
    level = data["stated_confidence"]
    ax0.axhline(level, color="k", ls="--", lw=1, label=f"stated confidence {level}")
    ax0.set_xticks(x, [f"{n} epochs" for n in sizes])
    ax0.set_ylim(-0.02, 1.02)
    ax0.set_ylabel("fraction of repetitions covered\n(V^f inside and loss bounded)")
    reps = data["results"][str(sizes[0])]["summary"]["repetitions"]
    ax0.set_title(f"Coverage over {reps} repetitions (exact 95% intervals)", fontsize=9)
    ax0.legend(fontsize=7, loc="lower left")
    ax1.set_xticks(x, [f"{n} epochs" for n in sizes])
    ax1.set_yscale("log")
    ax1.set_title(f"Widths (H = {data['horizon']})", fontsize=9)
    ax1.legend(fontsize=7)
    fig.tight_layout()
    return fig


def main(argv=None):
    args = parse_args(__doc__.splitlines()[0], argv)
    out = run(scale=args.scale, seed=args.seed, out_dir=args.out_dir)
    for size in out["sizes"]:
        summ = out["results"][str(size)]["summary"]
        print(f"  {size:6d} epochs: " + "; ".join(
            f"{name} coverage {summ[name]['coverage']:.3f} "
            f"[{summ[name]['coverage_interval'][0]:.3f}, {summ[name]['coverage_interval'][1]:.3f}]"
            f", width {summ[name]['mean_width']:.3f}" for name in ("sound", "naive")))


if __name__ == "__main__":
    main()
