"""Block averaging before the BP-(AR-)HMM fit on the driver testbed (issue 10).

The published BP-AR-HMM motion-capture experiments (Fox et al. 2009, 2014; Hughes et al. 2012)
average 120 Hz markers over blocks of 12 frames (10 Hz) before fitting. This script measures
what that does on the testbed (``--testbed``: ``harder``, issue 10's harder settings, the clean
profile with ``wobble_tau_s=0.5, travel_s=0.1``; ``default`` or ``--easy``, the realistic
default profile; without either ``TestbedConfig(wobble_tau_s=0.5, travel_s=0.1)``, which was
the harder settings until the realistic profile became the default and is now the realistic
profile with short travel), 4 x 14000 frames, exactly as
``inference.pipeline.fit_states`` fits: demonstrations and fit keys split from
``PRNGKey(seed)`` as the pipeline does, standardised, masked frames zeroed,
``models.recordings.block_average``, ``fit_bphmm`` (sequential chains, over-dispersed starts),
the point segmentation expanded back to frames (``models.recordings.expand_blocks``).

For every block x model x seed (one spawned process each, run one after the other, sharing a
persistent compilation cache): the number of states of the point segmentation, the number
with >= 1% of the frames, the persistent ones (mean run >= one decision epoch, 60 frames),
the frame Hamming distance to the true behaviour (``inference.segmentation.
normalised_hamming``), wall time of ``fit_bphmm`` (compile included), R-hat over the chains of
``num_active_states`` and ``obs_log_lik`` (``arviz.rhat`` on the per-draw arrays that
``fit.idata.sample_stats`` holds, without computing the rest of ``idata``) and of the number of
persistent states per draw, per chain the last draw's Hamming to the truth and states used,
the counts of each number of states over its draws and the collapsed log posterior of its last
draw, and, per learned state with >= 0.5% of the frames, its share, mean dwell (frames) and
the behaviours it covers (to say which merge or split).

Usage: python benchmarks/bphmm_blocks.py [--blocks 1,6,12] [--models ar1,ar2,gaussian]
       [--seeds 0] [--warmup 200] [--samples 100] [--chains 4] [--features 20]
       [--coef-prior data|zero] [--cov-from auto|data|first_differences|fixed]
       [--frames 14000] [--easy | --testbed harder|default|realistic_travel01]
       [--json PATH] [--table PATH ...]
``--table`` only prints the table of earlier JSON files (``--table benchmarks/bphmm_blocks.json``
prints every row measured so far). Run from the repository root with
``PYTHONPATH=. python benchmarks/bphmm_blocks.py ...`` so the spawned fits import this checkout.

The measurements made with it are in docs/measurements/bphmm_blocks.md (rows in
benchmarks/bphmm_blocks.json).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np

MODELS = {"gaussian": ("gaussian", 1), "ar1": ("ar", 1), "ar2": ("ar", 2), "ar3": ("ar", 3)}


def rhat_of(draws) -> float:
    """arviz R-hat of draws [C, M]; arviz gives NaN (or inf) for a statistic constant within
    every chain: then 1 when all chains hold the same value, inf when they differ (each chain
    stuck on its own value)."""
    import arviz as az

    draws = np.asarray(draws, np.float64)
    if draws.std(axis=1).max() > 0:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return float(az.rhat(az.convert_to_dataset({"x": draws}))["x"])
    return 1.0 if np.ptp(draws) == 0 else float("inf")


def persistent_per_draw(states, block, num_frames, mask, epoch_frames) -> np.ndarray:
    """[C, M] number of states whose mean run over the observed frames is >= epoch_frames, in
    every draw of states [C, M, N, B] (expanded to frames first, as fit_states does)."""
    from inference.segmentation import mean_dwell
    from models.recordings import expand_blocks

    C, M = states.shape[:2]
    out = np.zeros((C, M), np.int64)
    for c in range(C):
        for m in range(M):
            z = expand_blocks(np.asarray(states[c, m], np.int64), block, num_frames)
            out[c, m] = int(np.sum(mean_dwell(z, mask, int(z.max()) + 1) >= epoch_frames))
    return out


def last_draw_collapsed(fit, config, y, mask) -> list:
    """log p(y, F, z | hyperparameters) of each chain's last draw, every continuous variable
    integrated out (:func:`inference.collapsed.collapsed_log_posterior`), at that draw's
    hyperparameters and at the config's values: [C] pairs (own, fixed)."""
    import jax.numpy as jnp

    from inference import sweep as sw

    fam = sw.EmissionFamily(config)
    data = sw.make_data(fam, jnp.asarray(y), jnp.asarray(mask))
    fixed = {"transition_concentration": config.transition_concentration,
             "stickiness": config.stickiness, "ibp_mass": config.ibp_mass}
    prior = fam.prior(data, config.num_features)
    out = []
    for c in range(fit.samples["states"].shape[0]):
        f = jnp.asarray(np.asarray(fit.samples["features"])[c, -1].astype(bool))
        z = jnp.asarray(np.asarray(fit.samples["states"])[c, -1].astype(np.int32))
        fam_c = fam
        if "sequence_effects" in fit.samples:  # offsets integrated out at the draw's c
            fam_c = fam.with_concentration(float(fit.samples["sequence_effects"][c, -1]))
        own = {k: float(np.asarray(fit.samples[k])[c, -1]) if k in fit.samples else v
               for k, v in fixed.items()}
        out.append([round(float(sum(sw.collapsed_log_posterior(
            f, z, data, fam_c, prior, h["transition_concentration"], h["stickiness"],
            h["ibp_mass"]))), 1) for h in (own, fixed)])
    return out


def one_run(spec: dict) -> dict:
    """One fit, in this process; returns the row (JSON-able)."""
    import jax

    from inference.gibbs import fit_bphmm
    from inference.segmentation import mean_dwell, normalised_hamming, overlap
    from models import driving
    from models.bphmm import BPHMMConfig
    from models.recordings import block_average, expand_blocks, standardise

    if spec.get("jax_cache"):
        jax.config.update("jax_compilation_cache_dir", spec["jax_cache"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    testbed = testbed_config(spec)
    # The pipeline's keys (experiments/pipeline.py, run_pipeline).
    k_demo, k_fit = jax.random.split(jax.random.PRNGKey(spec["seed"]), 7)[:2]
    demos = driving.demonstrations(k_demo, testbed, spec["sequences"], spec["frames"])
    y, _ = standardise(demos.y, demos.mask)
    y = np.where(demos.mask[..., None], y, 0.0)
    block = spec["block"]
    yb, mb = block_average(y, demos.mask, block)
    yb = np.where(mb[..., None], yb, 0.0).astype(y.dtype)
    emission, order = MODELS[spec["model"]]
    config = BPHMMConfig(num_features=spec["features"], emission=emission, ar_order=order,
                         ar_bias=emission == "ar", prior_coef_from=spec["coef_prior"],
                         prior_cov_from=spec["cov_from"], **spec.get("extra", {}))
    t0 = time.perf_counter()
    fit = fit_bphmm(k_fit, yb, mb, config, spec["warmup"], spec["samples"],
                    num_chains=spec["chains"], progress_bar=False)
    wall = time.perf_counter() - t0

    T, F, mask, truth = spec["frames"], testbed.epoch_frames, demos.mask, demos.behaviour
    seg = expand_blocks(np.asarray(fit.segmentation), block, T)
    K = int(seg.max()) + 1
    share = np.bincount(seg[mask], minlength=K) / mask.sum()
    dwell = mean_dwell(seg, mask, K)
    nb = len(driving.BEHAVIOURS)
    conf = overlap(seg[mask], truth[mask], K, nb)  # [K, behaviours] frames
    states = []
    for k in np.argsort(-share):
        if share[k] < 0.005:
            continue
        cover = {driving.BEHAVIOURS[b]: round(float(conf[k, b] / conf[k].sum()), 3)
                 for b in np.argsort(-conf[k]) if conf[k, b] / conf[k].sum() >= 0.05}
        states.append({"state": int(k), "share": round(float(share[k]), 4),
                       "mean_dwell_frames": round(float(dwell[k]), 1), "covers": cover})
    # Which state holds most of each behaviour's frames, and how much of it.
    behaviours = {}
    for b, name in enumerate(driving.BEHAVIOURS):
        k = int(np.argmax(conf[:, b]))
        behaviours[name] = {"main_state": k,
                            "fraction_in_main_state": round(float(conf[k, b] / conf[:, b].sum()),
                                                            3)}
    z = fit.samples["states"]  # [C, M, N, B]
    collapsed = last_draw_collapsed(fit, config, yb, mb)
    chains = []
    for c in range(z.shape[0]):
        last = expand_blocks(np.asarray(z[c, -1]), block, T)
        chains.append({"hamming_last": round(normalised_hamming(truth, last, mask), 4),
                       "states_last": int(np.unique(last[mask]).size),
                       "mean_active_states": round(float(
                           fit.stats["num_active_states"][c].mean()), 2),
                       "mean_obs_log_lik": round(float(fit.stats["obs_log_lik"][c].mean()), 1),
                       "mean_log_joint": round(float(fit.stats["log_joint"][c].mean()), 1),
                       "last_collapsed_log_posterior": collapsed[c],
                       **({"mean_sequence_effects": round(float(np.mean(
                           fit.samples["sequence_effects"][c])), 4)}
                          if "sequence_effects" in fit.samples else {}),
                       "active_states_counts": {int(v): int(n) for v, n in zip(*np.unique(
                           fit.stats["num_active_states"][c], return_counts=True))}})
    row = {k: v for k, v in spec.items() if k != "jax_cache"}
    row.update({
        "blocks_per_sequence": int(yb.shape[1]),
        "states": int(fit.num_states), "states_1pct": int(np.sum(share >= 0.01)),
        "persistent": int(np.sum(dwell >= F)),
        "hamming": round(normalised_hamming(truth, seg, mask), 4), "wall_s": round(wall, 1),
        "state_table": states, "behaviours": behaviours, "chain_results": chains,
        "num_states_posterior": fit.num_states_posterior,
    })
    if spec["chains"] > 1:
        persistent = persistent_per_draw(z, block, T, mask, F)
        row["rhat"] = {"num_active_states": rhat_of(fit.stats["num_active_states"]),
                       "obs_log_lik": rhat_of(fit.stats["obs_log_lik"]),
                       "num_persistent_states": rhat_of(persistent)}
        # The point segmentation's chain (BPHMMResult.point_from) and the chains' ranking.
        row["point_from"], row["point_chain"] = fit.point_from, fit.point_chain
        row["chain_log_posterior_mean"] = fit.chain_log_posterior().mean(1).round(1).tolist()
        for c, res in enumerate(chains):
            res["persistent_counts"] = {int(v): int(n) for v, n in
                                        zip(*np.unique(persistent[c], return_counts=True))}
    return row


def fmt_row(r: dict) -> str:
    rhat = r.get("rhat", {})
    rk, rl, rp = (rhat.get(n, float("nan")) for n in ("num_active_states", "obs_log_lik",
                                                     "num_persistent_states"))
    rk, rl, rp = (f"{v:7.3f}" if not v >= 99 else "    >99" for v in (rk, rl, rp))
    sweeps = f"{r['warmup']}+{r['samples']}x{r['chains']}"
    options = ",".join([r["coef_prior"] if r["model"] != "gaussian" else "",
                        "" if r["cov_from"] == "auto" else f"cov={r['cov_from']}",
                        "default-testbed" if r["easy"] else
                        (f"testbed={r['testbed']}" if r.get("testbed") else "")]
                       + [f"{k}={v}" for k, v in r.get("extra", {}).items()]).strip(",")
    options = ",".join(o for o in options.split(",") if o) or "-"
    return (f"{r['block']:>5} {r['model']:>8} {options:>18} {r['seed']:>4} {sweeps:>12} "
            f"{r['states']:>6} {r['states_1pct']:>6} {r['persistent']:>6} {r['hamming']:>8.4f} "
            f"{rk} {rl} {rp} {r['wall_s']:>7.0f}  "
            + " ".join(f"{c['hamming_last']:.3f}" for c in r["chain_results"]))


HEADER = (f"{'block':>5} {'model':>8} {'options':>18} {'seed':>4} {'sweeps':>12} {'states':>6} "
          f"{'>=1%':>6} {'>=60f':>6} {'Hamming':>8} {'Rhat_K':>7} {'Rhat_ll':>7} {'Rhat_P':>7} "
          f"{'wall_s':>7}  last-draw Hamming per chain")


def testbed_config(spec):
    """The run's TestbedConfig: "default" (``--easy``), "harder" (issue 10's original harder
    settings: the clean profile with ``wobble_tau_s=0.5, travel_s=0.1``) or "realistic_travel01"
    (the realistic default with ``travel_s=0.1``; what ``TestbedConfig(wobble_tau_s=0.5,
    travel_s=0.1)`` means since the realistic profile became the default)."""
    from models import driving

    name = spec.get("testbed") or ("default" if spec["easy"] else "realistic_travel01")
    if name == "default":
        return driving.TestbedConfig()
    if name == "harder":
        return driving.TestbedConfig.profile("clean", wobble_tau_s=0.5, travel_s=0.1)
    if name == "realistic_travel01":
        return driving.TestbedConfig(wobble_tau_s=0.5, travel_s=0.1)
    raise ValueError(f"testbed must be default, harder or realistic_travel01, got {name!r}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", default="1,6,12")
    parser.add_argument("--models", default="ar1,ar2,gaussian")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--features", type=int, default=20)
    parser.add_argument("--sequences", type=int, default=4)
    parser.add_argument("--frames", type=int, default=14000)
    parser.add_argument("--coef-prior", choices=("data", "zero"), default="data")
    parser.add_argument("--cov-from", default="auto",
                        choices=("auto", "data", "first_differences", "fixed"))
    parser.add_argument("--extra", default="{}",
                        help="JSON of further BPHMMConfig fields, e.g. '{\"stickiness\": 50}'")
    parser.add_argument("--easy", action="store_true",
                        help="the default TestbedConfig() (the realistic profile since issue 11)")
    parser.add_argument("--testbed", default=None,
                        choices=("default", "harder", "realistic_travel01"),
                        help="default: TestbedConfig() (same as --easy); harder: the clean "
                             "profile with wobble_tau_s 0.5, travel_s 0.1 (issue 10's original "
                             "harder settings); without either: realistic_travel01")
    parser.add_argument("--json", type=Path, default=None, help="append rows to this file")
    parser.add_argument("--jax-cache", default="/tmp/bphmm_blocks_jax_cache")
    parser.add_argument("--table", type=Path, nargs="*", default=None)
    args = parser.parse_args(argv)
    if args.easy and args.testbed not in (None, "default"):
        parser.error(f"--easy is --testbed default, not --testbed {args.testbed}")

    if args.table is not None:
        print(HEADER)
        for path in args.table:
            for r in json.loads(path.read_text())["rows"]:
                print(fmt_row(r))
        return

    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    spawn = multiprocessing.get_context("spawn")
    rows = []
    if args.json is not None and args.json.exists():
        rows = json.loads(args.json.read_text())["rows"]
    os.makedirs(args.jax_cache, exist_ok=True)
    print(HEADER, flush=True)
    for seed in (int(s) for s in args.seeds.split(",")):
        for block in (int(b) for b in args.blocks.split(",")):
            for model in args.models.split(","):
                spec = {"block": block, "model": model, "seed": seed, "warmup": args.warmup,
                        "samples": args.samples, "chains": args.chains,
                        "features": args.features, "sequences": args.sequences,
                        "frames": args.frames, "coef_prior": args.coef_prior,
                        "cov_from": args.cov_from, "extra": json.loads(args.extra),
                        "easy": args.easy or args.testbed == "default",
                        "testbed": args.testbed, "jax_cache": args.jax_cache}
                # A fresh process per fit: XLA keeps every executable it loaded mapped.
                with ProcessPoolExecutor(max_workers=1, mp_context=spawn) as pool:
                    r = pool.submit(one_run, spec).result()
                rows.append(r)
                print(fmt_row(r), flush=True)
                for s in r["state_table"]:
                    print(f"        state {s['state']:>2}: {100 * s['share']:5.1f}% of frames, "
                          f"mean run {s['mean_dwell_frames']:7.1f} frames, covers "
                          f"{s['covers']}", flush=True)
                if args.json is not None:
                    args.json.parent.mkdir(parents=True, exist_ok=True)
                    tmp = args.json.with_suffix(".tmp")
                    tmp.write_text(json.dumps({"rows": rows}, indent=1, default=float))
                    os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
