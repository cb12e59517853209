"""Coverage of the certificate: does it hold at the confidence it states? (issue 11, item 3)

Everything after segmentation is repeated on fresh data: an interaction session with a new
driver (its first `calibration_epochs` epochs annotated: the first half adapt the counting
decoder to the driver, the second half bound its error rate, as in the pipeline's
`session_stage`; the rest is the log), labelled calibration frames, decoding,
counting, the sound certificate (`inference.certificate`), planning on the learned model, and
the naive certificate that takes decoded states as true states as a negative control. The
emission model is fixed so that a repetition is cheap: one Gaussian per behaviour fitted to
labelled frames of the testbed (an oracle segmentation), decoded with the paper's ML rule.

For each repetition the truth is known: V^f of the planned policy on the true model (testbed T,
R, b0 and the decoder's confusion on true frames) and its loss against the true model's optimum
(point-based upper bound, so the loss is overstated, never understated). Reported per data size:
the fraction of repetitions whose interval contains V^f and whose loss bound is at least the
loss (with exact 95% intervals for these fractions), for both certificates, and their widths.

    python -m experiments.certificate_coverage [--scale tiny|default|paper] [--seed S]
"""

from __future__ import annotations

import time

import numpy as np

from experiments.common import FIGURES, check_scale, parse_args, save_outputs, use_agg_backend

OUTPUTS = ("certificate_coverage",)

SCALES = {
    # logged epochs per size, repetitions, horizon, calibration (frames per behaviour,
    # annotated epochs), frames per behaviour for the fixed model, Monte Carlo draws
    "tiny": dict(sizes=(400, 1200), reps=6, horizon=3, calibration_frames=500,
                 calibration_epochs=200, model_frames=3000, truth_samples=20_000,
                 mc_samples=20_000, num_beliefs=16),
    "default": dict(sizes=(1000, 4000), reps=200, horizon=4, calibration_frames=5000,
                    calibration_epochs=1000, model_frames=20_000, truth_samples=200_000,
                    mc_samples=10**6, num_beliefs=32),
    "paper": dict(sizes=(2000, 10_000, 40_000), reps=1000, horizon=8, calibration_frames=20_000,
                  calibration_epochs=5000, model_frames=50_000, truth_samples=10**6,
                  mc_samples=10**6, num_beliefs=64),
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


def one_repetition(key, s, num_epochs, config, standardiser, params, E_L, E_L_lo, E_L_hi,
                   true_model, v_star_upper):
    """One fresh session -> both certificates and the truth they should contain."""
    import jax

    from inference import certificate, planning
    from inference.pipeline import (
        DELTA,
        PLAN_SEARCH,
        certify_stage,
        naive_certificate,
        pac_stage,
        session_stage,
    )
    from inference.pipeline.testbed import calibration_stage, truth_in_set
    from inference.planning import robust
    from models import driving
    from models.pomdp import POMDP, product_observation

    k_log, k_cal, k_plan = jax.random.split(key, 3)
    nb, nl, ne, na = len(driving.BEHAVIOURS), config.num_lanes, 2, len(driving.ACTIONS)
    labels = np.arange(nb)
    m = s["calibration_epochs"]
    log = driving.interaction_log(k_log, config, m + num_epochs)
    budget = certificate.split_budget(1.0 - DELTA)
    session = session_stage(log, standardiser, params, labels, nb, m, nl, ne, na, budget)
    counts, T_set, p_bar = session["counts"], session["T_set"], session["p_bar"]
    decoded, decodable = session["decoded"], session["decodable"]
    E_set = certificate.observation_confidence_set(
        *calibration_stage(k_cal, params, standardiser, labels, s["calibration_frames"], config),
        nb, nb, budget["observations"])
    H = s["horizon"]
    _, _, _, box, T_hat = pac_stage(counts, H, 1.0)
    R, b0 = true_model.R, true_model.b0
    learned = POMDP(T=T_hat, E=product_observation(E_L, nl, ne), R=R, b0=b0)
    plan = planning.optimal_policy(learned, H, "point_based", key=k_plan,
                                   num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    graph = robust.policy_graph_from_alpha_policy(plan.policy)
    v_f = robust.policy_graph_value(graph, true_model.T, true_model.E, R, b0)
    sound = certify_stage(graph, T_set, E_set, R, b0, H, nl, ne, budget,
                          plan.upper - plan.value, T_hat)
    naive = naive_certificate(graph, box, E_L_lo, E_L_hi, R, b0, H, nl, ne)
    loss = max(0.0, v_star_upper - v_f)
    row = {"V_f": v_f, "loss_upper": loss, "decoder_error_upper": p_bar,
           "epoch_errors": int(np.sum(decoded[m:][decodable[m:]]
                                      != log.behaviour[m:][decodable[m:]]))}
    T, C = true_model.T, np.asarray(true_model.E)[::nl * ne, ::nl * ne]  # behaviour block
    n = s["truth_samples"]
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


def _inside(x, lower, upper) -> bool:
    return bool(np.all((lower - 1e-12 <= x) & (x <= upper + 1e-12)))


def summarise(rows: list, level: float) -> dict:
    out = {"repetitions": len(rows), "decoder_error_rate": float(np.mean(
        [r["epoch_errors"] for r in rows]))}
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
            "mean_loss_bound": float(np.mean([r[name]["loss_bound"] for r in rows])),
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

    from inference import planning
    from inference.observation import observation_matrix
    from inference.pipeline import DELTA, PLAN_SEARCH, label_confusion
    from inference.pipeline.testbed import measured_confusion
    from models import driving

    s = SCALES[check_scale(scale)]
    if workers is None:
        workers = 1 if scale == "tiny" else max(1, os.cpu_count() or 1)
    config = driving.TestbedConfig()
    k_model, k_truth, k_obs, k_opt, k_reps = jax.random.split(jax.random.PRNGKey(seed), 5)
    t0 = time.perf_counter()
    standardiser, params = fixed_model(k_model, config, s["model_frames"])
    nb = len(driving.BEHAVIOURS)
    labels = np.arange(nb)
    C = measured_confusion(k_truth, params, standardiser, nb, s["truth_samples"], config)
    obs = observation_matrix(k_obs, params.mean, params.cov, s["mc_samples"],
                             simultaneous="matrix")
    weights = np.ones(nb)
    E_L, E_L_lo, E_L_hi = (label_confusion(np.asarray(M, np.float64), labels, weights, nb)
                           for M in (obs.probs, obs.simultaneous_lower, obs.simultaneous_upper))
    true_model = driving.decision_pomdp(C, config)
    optimum = planning.optimal_policy(true_model, s["horizon"], "point_based", key=k_opt,
                                      num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    results = {}
    keys = np.asarray(jax.random.split(k_reps, len(s["sizes"]) * s["reps"])).reshape(
        len(s["sizes"]), s["reps"], -1)
    shared = (s, config, standardiser, params, E_L, E_L_lo, E_L_hi, true_model,
              float(optimum.upper))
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
        "E_true": C, "E_learned": E_L,
        "V_star_true_bounds": [float(optimum.value), float(optimum.upper)],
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
