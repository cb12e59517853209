"""BP-HMM / BP-AR-HMM sampler benchmarks: sweep speed at the paper's scale, and mixing.

``--mode speed``: the Gibbs sweep at the paper's scale (4 x 14000 x 9, L = 20). Prints, for
each emission family:
  * seconds per full sweep (feature updates, re-seeding moves, FFBS, conjugate updates,
    hyperparameters, log joint), compile time excluded, median of several sweeps;
  * sweeps and wall time (compile excluded) until the normalised Hamming distance of the
    current state sequence to the truth drops below 0.05 on generated data with six states.

  Baseline: pyhsmm's weak-limit sticky HDP-HMM Gibbs sweep (compiled C++, no feature moves),
  measured on the same kind of data and machine (2-core CPU): 0.13 s/sweep (Gaussian) and
  0.26-0.38 s/sweep (AR(1)). pyhsmm is not installed here, so these are the issue's reference
  numbers; the ratio is ours / theirs (target <= 2). The lower bound on the same hardware, one
  scaled forward pass batched over the 4 sequences (``inference.hmm.forward_filter``), is
  measured in this run and printed as well.

``--mode mixing``: two versions of the sampler, measured in the same run through the
``BPHMMConfig.moves`` ablation switch (FFBS and the conjugate draws of the transition weights,
emissions, feature weights and IBP mass always run):
  * ``baseline``: ``moves=("features",)``, what the old sampler effectively had: exact Gibbs
    flips of the feature indicators only, with no working birth/death move of unique features,
    no split-merge and no collapsed (transition-weights-integrated-out) stickiness /
    concentration updates (they stay at their config values);
  * ``full``: all four moves ``("features", "births", "split_merge", "hyper")``.
  Data: ``benchmarks.bphmm_data.generate`` (3 x 1500 x 4 by default, 5-8 behaviours, some
  shared by every sequence and some unique to one, segments of 30-150 frames, closest pair
  of behaviours 2-3 noise sd apart; Gaussian, and VAR(1) with a bias per behaviour fitted with
  ``ar_bias=True``). For each emission x seed x version:
  * ``fit_bphmm`` with 4 chains (sequential), ``--warmup`` + ``--samples`` sweeps per chain:
    the number of states with >= 1% of the frames in ``.segmentation`` against the same count
    for the truth, the Hamming distance of ``.segmentation`` to the truth, and R-hat over the
    chains of ``num_active_states`` and ``obs_log_lik`` (``.diagnostics``; a statistic that is
    constant within every chain gets R-hat 1 if all chains agree on it, else inf);
  * time to Hamming <= 0.05: one more chain (``BPHMMGibbs`` jitted directly, as the speed
    mode does), the Hamming distance of its states to the truth after every sweep, up to
    ``--trace-sweeps`` sweeps; sweeps and seconds (sweep wall time only: compile and the
    Hamming checks excluded) until the first sweep at <= 0.05.
  One table, a row per emission x version over the seeds, with pass/fail against the targets
  (states >= 1% equal to the truth's and Hamming <= 0.05 in every seed; R-hat <= 1.1 in every
  seed) and the ratio full / baseline of the time to Hamming <= 0.05. Compiled programs are
  shared across seeds through JAX's persistent compilation cache (a temporary directory unless
  ``--jax-cache`` names one), so only the first seed of each configuration pays for compiling;
  each run has a process of its own (see :func:`mixing`).

``--mode scale``: seconds per sweep and peak memory as the data grow, each size in a process of
its own (so the peak resident memory, `ru_maxrss`, is that size's): the paper's 4 x 14000
frames, N = 128 sequences x 2000 frames and 4 x 100000 frames (4 x 10^5), D = 9, L = 20, six
behaviours. Also prints the size of the sampler's likelihood cache, ``[T, N, L]`` floats, and
seconds per sweep per 10^5 frames, which is flat when time is linear in N x T.

Each mode also writes its rows of the README's table to ``benchmarks/results/bench_bphmm_<mode>
.json`` (``benchmarks/readme_table.py``); ``--quick`` shrinks every mode to small data and a
few sweeps, a smoke test of a few minutes, nearly all of it compiling the sweeps (its results
are marked as such and the table refuses them).

Usage: python -m benchmarks.bench_bphmm [--mode speed|mixing|scale|all] [--quick]
  speed:  [--frames 14000] [--sweeps 5] [--max-sweeps 200] [--check-every 5]
  mixing: [--mix-frames 1500] [--warmup 100] [--samples 100] [--chains 4] [--seeds 3]
          [--trace-sweeps N] [--features 20] [--json PATH] [--jax-cache DIR]
  scale:  [--scale-sizes 4x14000,128x2000,4x100000]
  both:   [--emission gaussian|ar|both] [--results-dir DIR]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from benchmarks.bphmm_data import generate
from inference import compile_cache as compiled
from inference import hmm
from inference.gibbs import BPHMMGibbs, fit_bphmm
from inference.segmentation import normalised_hamming
from models.bphmm import BPHMMConfig

REFERENCE = {"gaussian": (0.13, 0.13), "ar": (0.26, 0.38)}
TARGET_SWEEP_S = 0.13  # issue 13: a full sweep (every move on) within pyhsmm's Gaussian time
EMISSION_NAMES = {"gaussian": "Gaussian", "ar": "AR(1)"}


def six_state_data(emission, num_seq=4, num_frames=14000, dim=9, seg_mean=300, seed=0):
    """Six shared behaviours (each sequence uses 4-6 of them), segments ~ seg_mean frames."""
    rng = np.random.default_rng(seed)
    means = rng.normal(0.0, 1.0, (6, dim)) * 2.0
    coefs = np.array([0.2, -0.3, 0.5, 0.0, -0.5, 0.3])
    usage = [np.arange(6), np.array([0, 1, 2, 3]), np.array([0, 2, 4, 5]), np.array([1, 3, 4, 5])]
    usage = [usage[i % len(usage)] for i in range(num_seq)]
    z = np.zeros((num_seq, num_frames), int)
    y = np.zeros((num_seq, num_frames, dim))
    for i in range(num_seq):
        t = 0
        while t < num_frames:
            length = int(rng.integers(seg_mean // 2, 3 * seg_mean // 2))
            z[i, t:t + length] = rng.choice(usage[i])
            t += length
        if emission == "gaussian":
            y[i] = means[z[i]] + 0.5 * rng.standard_normal((num_frames, dim))
        else:
            prev = means[z[i, 0]]
            noise = 0.5 * rng.standard_normal((num_frames, dim))
            for t in range(num_frames):
                a = coefs[z[i, t]]
                prev = a * prev + (1 - a) * means[z[i, t]] + noise[t]
                y[i, t] = prev
    y = (y - y.mean((0, 1))) / y.std((0, 1))
    return jnp.asarray(y, jnp.float32), jnp.ones((num_seq, num_frames), bool), z


def compiled_kernel(config, y, mask, key):
    """BPHMMGibbs(config) with jitted init and sweep: (initial state, compiled sweep
    ``sweep(state, y, mask)``, seconds of init (compile included), seconds compiling the
    sweep)."""
    kernel = BPHMMGibbs(config)
    t0 = time.perf_counter()
    init = jax.jit(lambda key, y, m: kernel.init(key, 0, None, (y, m), {}),
                   compiler_options=compiled.compiler_options(y))
    state = jax.block_until_ready(init(key, y, mask))
    t_init = time.perf_counter() - t0
    sweep = jax.jit(lambda s, y, m: kernel.sample(s, (y, m), {}),
                    compiler_options=compiled.compiler_options(y))
    t0 = time.perf_counter()
    sweep = sweep.lower(state, y, mask).compile()
    t_compile = time.perf_counter() - t0
    return state, sweep, t_init, t_compile


def bench(emission, num_frames, num_sweeps, max_sweeps, check_every):
    y, mask, z_true = six_state_data(emission, num_frames=num_frames)
    config = BPHMMConfig(num_features=20, emission=emission, ar_bias=emission == "ar")
    state, sweep, t_init, t_compile = compiled_kernel(config, y, mask, jax.random.PRNGKey(0))

    # Sweeps until Hamming < 0.05 (wall time excludes compile and the Hamming checks).
    wall, reached, ham = 0.0, None, 1.0
    times = []
    for n in range(1, max_sweeps + 1):
        t0 = time.perf_counter()
        state = jax.block_until_ready(sweep(state, y, mask))
        times.append(time.perf_counter() - t0)
        wall += times[-1]
        if n % check_every == 0 or n == max_sweeps:
            ham = normalised_hamming(z_true, np.asarray(state.z["states"]))
            if ham < 0.05 and reached is None:
                reached = (n, wall, int(state.num_active_states))
                if n >= num_sweeps:
                    break
    per_sweep = float(np.median(times[:max(num_sweeps, 1)] if len(times) >= num_sweeps
                                else times))

    # One batched forward pass on the same data (lower bound per pass).
    ll = jnp.zeros((4, num_frames, 20))
    fwd = jax.jit(lambda a, b, c, m: hmm.forward_filter(a, b, c, m)[0])
    args = (jnp.log(jnp.full(20, 1 / 20)), jnp.log(jnp.full((20, 20), 1 / 20)), ll, mask)
    jax.block_until_ready(fwd(*args))
    t0 = time.perf_counter()
    for _ in range(5):
        jax.block_until_ready(fwd(*args))
    t_pass = (time.perf_counter() - t0) / 5

    lo, hi = REFERENCE[emission]
    print(f"[{emission}] N=4 T={num_frames} D=9 L=20 on {jax.devices()[0].platform}")
    print(f"  init {t_init:.1f} s, compile {t_compile:.1f} s")
    print(f"  seconds per sweep (median of {min(len(times), max(num_sweeps, 1))}): "
          f"{per_sweep:.3f} s  (reference pyhsmm {lo}-{hi} s: ratio "
          f"{per_sweep / hi:.2f}-{per_sweep / lo:.2f})")
    print(f"  one batched forward pass (hmm.forward_filter, K=20): {t_pass * 1e3:.1f} ms "
          f"-> sweep = {per_sweep / t_pass:.0f} passes")
    if reached is None:
        print(f"  Hamming < 0.05 not reached in {max_sweeps} sweeps (last {ham:.3f})")
    else:
        print(f"  Hamming < 0.05 after {reached[0]} sweeps, {reached[1]:.1f} s "
              f"({reached[2]} states active)")
    return {"emission": emission, "frames": num_frames, "seconds_per_sweep": per_sweep,
            "sweeps_timed": min(len(times), max(num_sweeps, 1)), "sweep_seconds": times,
            "init_seconds": t_init, "compile_seconds": t_compile, "forward_pass_seconds": t_pass,
            "max_sweeps": max_sweeps, "last_hamming": float(ham),
            "reached": None if reached is None else
            {"sweeps": reached[0], "seconds": reached[1], "active_states": reached[2]},
            "moves": list(config.moves)}


def speed_rows(runs):
    """README rows of the speed mode: seconds per sweep against pyhsmm, sweeps to Hamming."""
    frames = runs[0]["frames"]
    ours = [common.measure(EMISSION_NAMES[r["emission"]], r["seconds_per_sweep"], "s")
            for r in runs]
    base = []
    for r in runs:
        lo, hi = REFERENCE[r["emission"]]
        base.append(common.baseline(
            f"pyhsmm {EMISSION_NAMES[r['emission']]}", lo, "s", r["seconds_per_sweep"],
            high=hi if hi != lo else None, quoted=True))
    first = runs[0]
    base.append(common.baseline("one batched forward pass (`hmm.forward_filter`, K = 20)",
                                1e3 * first["forward_pass_seconds"], "ms",
                                1e3 * first["seconds_per_sweep"]))
    sweeps = min(r["sweeps_timed"] for r in runs)
    rows = [common.row(
        f"BP-HMM full sweep, every move on, 4 x {frames} x 9, L = 20, median of {sweeps} sweeps "
        "(`benchmarks/bench_bphmm.py --mode speed`)", ours, base,
        target=f"<= {TARGET_SWEEP_S} s, Gaussian and AR(1) (pyhsmm's Gaussian figure)",
        met=all(r["seconds_per_sweep"] <= TARGET_SWEEP_S for r in runs))]
    hits = []
    for r in runs:
        name = EMISSION_NAMES[r["emission"]]
        if r["reached"] is None:
            hits.append(common.measure(name, r["max_sweeps"], f"sweeps: not reached (last "
                                       f"{r['last_hamming']:.3f})", text=f">{r['max_sweeps']}"))
        else:
            hits.append(common.measure(name, r["reached"]["sweeps"],
                                       f"sweeps ({r['reached']['seconds']:.1f} s)"))
    rows.append(common.row(f"sweeps to Hamming < 0.05 on generated six-state data, 4 x {frames}"
                           " x 9 (same chains)", hits))
    return rows


VERSIONS = {"baseline": ("features",),
            "full": ("features", "births", "split_merge", "hyper")}
TARGET_HAMMING = 0.05
TARGET_RHAT = 1.1
MIN_SHARE = 0.01  # a state counts if it holds >= 1% of the observed frames


def states_over(z, mask, share=MIN_SHARE):
    """Number of labels of z holding >= share of the observed frames."""
    counts = np.unique(np.asarray(z)[np.asarray(mask, bool)], return_counts=True)[1]
    return int(np.sum(counts >= share * counts.sum()))


def chain_rhat(result, name):
    """R-hat of a label-invariant statistic from ``result.diagnostics``; arviz gives NaN for a
    statistic constant within every chain: 1.0 if all chains hold the same value, else inf."""
    value = result.diagnostics["rhat"][name]
    if np.isfinite(value):
        return float(value)
    draws = np.asarray(result.stats[name])
    return 1.0 if np.all(draws == draws.flat[0]) else float("inf")


def time_to_hamming(config, y, mask, z_true, key, max_sweeps, target=TARGET_HAMMING):
    """One chain, Hamming distance of its states to the truth after every sweep: (sweeps,
    seconds) at the first sweep with distance <= target (None, None if not within max_sweeps),
    the sweep seconds spent in all, the sweeps run, the last distance, the median seconds per
    sweep, and the compile seconds. Seconds count the sweeps only (compile and the Hamming
    checks excluded); a start already at <= target gives 0 sweeps."""
    state, sweep, t_init, t_compile = compiled_kernel(config, y, mask, key)
    z_true, mask_np = np.asarray(z_true), np.asarray(mask)
    ham = normalised_hamming(z_true, np.asarray(state.z["states"]), mask_np)
    reached = (0, 0.0) if ham <= target else (None, None)
    wall, times = 0.0, []
    while reached[0] is None and len(times) < max_sweeps:
        t0 = time.perf_counter()
        state = jax.block_until_ready(sweep(state, y, mask))
        times.append(time.perf_counter() - t0)
        wall += times[-1]
        ham = normalised_hamming(z_true, np.asarray(state.z["states"]), mask_np)
        if ham <= target:
            reached = (len(times), wall)
    return {"sweeps": reached[0], "seconds": reached[1], "spent": wall, "ran": len(times),
            "last": ham, "per_sweep": float(np.median(times)) if times else float("nan"),
            "compile": t_init + t_compile}


def mixing_run(emission, seed, version, args):
    """One emission x seed x version of the mixing benchmark (a dict of measurements)."""
    y, mask, z_true, info = generate(emission, seed, num_frames=args.mix_frames,
                                     return_info=True)
    config = BPHMMConfig(num_features=args.features, emission=emission,
                         ar_bias=emission == "ar", moves=VERSIONS[version])
    key_fit, key_trace = jax.random.split(jax.random.PRNGKey(1000 + seed))
    t0 = time.perf_counter()
    result = fit_bphmm(key_fit, y, mask, config, args.warmup, args.samples,
                       num_chains=args.chains, chain_method="sequential", progress_bar=False)
    seg = result.segmentation
    t_fit = time.perf_counter() - t0
    row = {"emission": emission, "seed": seed, "version": version,
           "true_states": states_over(z_true, mask), "K": info["num_behaviours"],
           "unique": len(info["unique"]), "separation": info["min_separation"],
           "states": states_over(seg, mask), "hamming": normalised_hamming(z_true, seg, mask),
           "rhat_k": chain_rhat(result, "num_active_states"),
           "rhat_ll": chain_rhat(result, "obs_log_lik"),
           "accept": result.diagnostics["acceptance"], "fit_seconds": t_fit}
    jy, jm = jnp.asarray(y), jnp.asarray(mask)
    row["trace"] = time_to_hamming(config, jy, jm, z_true, key_trace,
                                   args.trace_sweeps or args.warmup + args.samples)
    return row


def _fmt_rhat(value):
    return "inf" if value == float("inf") else (f"{value:.2f}" if value < 100 else ">100")


def _fmt_vals(values, fmt):
    return "/".join("-" if v is None else format(v, fmt) for v in values)


def _reached(row):
    return row["trace"]["seconds"] is not None


def _ratio(full, base):
    """full / baseline of the time to Hamming <= target, with censoring: a run that never got
    there is known only to take longer than the sweep seconds it spent."""
    f_ok, b_ok = _reached(full), _reached(base)
    f = full["trace"]["seconds"] if f_ok else full["trace"]["spent"]
    b = base["trace"]["seconds"] if b_ok else base["trace"]["spent"]
    if not f_ok and not b_ok:
        return "n/a"
    if b == 0:
        return "n/a" if f_ok and f == 0 else "inf"
    r = f / b
    return f"{r:.2f}" if f_ok and b_ok else (f"<{r:.2f}" if f_ok else f">{r:.2f}")


def print_mixing(rows, total_seconds, args):
    def verdict(ok):
        return "PASS" if ok else "FAIL"

    print("\nPer run (states: >= 1% of frames, segmentation / truth; t->0.05: sweeps, seconds "
          "of one extra chain)")
    print(f"{'emission':<9}{'seed':>4} {'version':<9}{'K':>2}{'uniq':>5}{'sep':>5}"
          f"{'states':>8}{'Hamming':>9}{'Rhat K':>8}{'Rhat ll':>8}{'t->0.05':>14}"
          f"{'s/sweep':>9}{'fit s':>7}  accept b/d/s/m")
    for r in rows:
        t = r["trace"]
        hit = (f"{t['sweeps']} / {t['seconds']:.1f}s" if _reached(r)
               else f">{t['ran']} ({t['last']:.3f})")
        acc = "/".join("-" if not np.isfinite(v) else f"{v:.2f}" for v in r["accept"].values())
        print(f"{r['emission']:<9}{r['seed']:>4} {r['version']:<9}{r['K']:>2}{r['unique']:>5}"
              f"{r['separation']:>5.2f}{r['states']:>4} / {r['true_states']:<2}"
              f"{r['hamming']:>8.3f}{_fmt_rhat(r['rhat_k']):>8}{_fmt_rhat(r['rhat_ll']):>8}"
              f"{hit:>14}"
              f"{t['per_sweep']:>9.3f}{r['fit_seconds']:>7.0f}  {acc}")

    print(f"\nMixing: {args.chains} chains x ({args.warmup} warmup + {args.samples} samples), "
          f"{len(args.seed_list)} seeds {args.seed_list}, data 3 x {args.mix_frames} x 4, "
          f"L = {args.features}; values per seed separated by '/'")
    print(f"{'emission':<9}{'version':<9}{'states (true)':>16}{'Hamming':>22}{'max Rhat K':>11}"
          f"{'max Rhat ll':>12}{'sweeps->0.05':>14}{'s->0.05':>16}  states  Hamming  Rhat")
    for emission in args.emissions:
        for version in VERSIONS:
            rs = [r for r in rows if r["emission"] == emission and r["version"] == version]
            if not rs:
                continue
            states = _fmt_vals([r["states"] for r in rs], "d")
            truth = _fmt_vals([r["true_states"] for r in rs], "d")
            ham = _fmt_vals([r["hamming"] for r in rs], ".3f")
            rk = max(r["rhat_k"] for r in rs)
            rl = max(r["rhat_ll"] for r in rs)
            sweeps = _fmt_vals([r["trace"]["sweeps"] for r in rs], "d")
            secs = _fmt_vals([r["trace"]["seconds"] for r in rs], ".1f")
            ok_states = all(r["states"] == r["true_states"] for r in rs)
            ok_ham = all(r["hamming"] <= TARGET_HAMMING for r in rs)
            ok_rhat = all(max(r["rhat_k"], r["rhat_ll"]) <= TARGET_RHAT for r in rs)
            print(f"{emission:<9}{version:<9}{states + ' (' + truth + ')':>16}{ham:>22}"
                  f"{_fmt_rhat(rk):>11}{_fmt_rhat(rl):>12}{sweeps:>14}{secs:>16}  "
                  f"{verdict(ok_states):<8}{verdict(ok_ham):<9}{verdict(ok_rhat)}")
    print("('-': Hamming <= 0.05 not reached within the trace's sweeps)")
    print("\nTime to Hamming <= 0.05, full / baseline (per seed; '<' / '>': one side never got "
          "there, so the ratio is bounded by the sweep seconds it spent):")
    for emission in args.emissions:
        pairs = []
        for seed in args.seed_list:
            get = {r["version"]: r for r in rows if r["emission"] == emission
                   and r["seed"] == seed}
            if "full" in get and "baseline" in get:
                pairs.append(_ratio(get["full"], get["baseline"]))
        print(f"  {emission:<9}" + "  ".join(pairs))
    print(f"\nTotal mixing benchmark time: {total_seconds:.0f} s ({total_seconds / 60:.1f} min)")


def _rhat_measure(label, value):
    if value == float("inf") or value >= 100:
        return common.measure(label, None, "", text=_fmt_rhat(value))
    return common.measure(label, value, "")


def mixing_rows(rows, args):
    """One README row: every move against feature flips only, over emissions and seeds."""
    def summary(version):
        rs = [r for r in rows if r["version"] == version]
        right = sum(r["states"] == r["true_states"] for r in rs)
        return rs, [common.measure("states right in", right, f"of {len(rs)} runs"),
                    common.measure("max Hamming", max(r["hamming"] for r in rs), ""),
                    max(r["rhat_k"] for r in rs), max(r["rhat_ll"] for r in rs)]

    full, (right, ham, rk, rl) = summary("full")
    _, (b_right, b_ham, b_rk, b_rl) = summary("baseline")
    ours = [right, ham, _rhat_measure("max R-hat of states used", rk),
            _rhat_measure("of obs_log_lik", rl)]
    base = [common.baseline("feature flips only: " + b_right["label"], b_right["value"],
                            b_right["unit"], None),
            common.baseline("max Hamming", b_ham["value"], "", None),
            _rhat_measure("max R-hat of states used", b_rk) | {"ratio": None, "quoted": False},
            _rhat_measure("of obs_log_lik", b_rl) | {"ratio": None, "quoted": False}]
    met = all(r["states"] == r["true_states"] and r["hamming"] <= TARGET_HAMMING
              and max(r["rhat_k"], r["rhat_ll"]) <= TARGET_RHAT for r in full)
    names = "/".join(EMISSION_NAMES[e] for e in args.emissions)
    return [common.row(
        f"mixing on generated data, 3 x {args.mix_frames} x 4, 5-8 behaviours shared and "
        f"unique, {names}, {len(args.seed_list)} seeds, {args.chains} chains x "
        f"({args.warmup} + {args.samples}) sweeps (`benchmarks/bench_bphmm.py --mode mixing`)",
        ours, base, target=f"states right, Hamming <= {TARGET_HAMMING} and R-hat <= "
                           f"{TARGET_RHAT} in every run", met=met)]


def _set_cache(cache):
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _isolated_run(emission, seed, version, args, cache):
    _set_cache(cache)
    return mixing_run(emission, seed, version, args)


def mixing(args):
    """Every emission x seed x version in a fresh (spawned) process: XLA's CPU backend keeps
    every executable it has loaded mapped, and a dozen compiled sweeps in one process exceed
    Linux's default limit of 65530 memory maps ("LLVM ERROR: Unable to allocate section
    memory"). The persistent compilation cache, shared by the processes, still compiles each
    configuration once."""
    import json
    import multiprocessing
    import shutil
    import tempfile
    from concurrent.futures import ProcessPoolExecutor

    cache = args.jax_cache or tempfile.mkdtemp(prefix="bench_bphmm_jax_")
    spawn = multiprocessing.get_context("spawn")
    t_start = time.perf_counter()
    rows = []
    try:
        for emission in args.emissions:
            for seed in args.seed_list:
                for version in VERSIONS:
                    t0 = time.perf_counter()
                    with ProcessPoolExecutor(max_workers=1, mp_context=spawn) as pool:
                        r = pool.submit(_isolated_run, emission, seed, version, args,
                                        cache).result()
                    rows.append(r)
                    print(f"[{emission} seed {seed} {version}] states {r['states']} "
                          f"(true {r['true_states']}), Hamming {r['hamming']:.3f}, R-hat "
                          f"{_fmt_rhat(r['rhat_k'])}/{_fmt_rhat(r['rhat_ll'])}, t->0.05 "
                          f"{r['trace']['sweeps']} sweeps, "
                          f"{time.perf_counter() - t0:.0f} s", flush=True)
    finally:
        if args.jax_cache is None:
            shutil.rmtree(cache, ignore_errors=True)
    total = time.perf_counter() - t_start
    print_mixing(rows, total, args)
    common.write_result("bench_bphmm_mixing", mixing_rows(rows, args), quick=args.quick,
                        raw={"rows": rows, "total_seconds": total},
                        cmd=common.command("benchmarks.bench_bphmm", args.argv),
                        out_dir=args.results_dir)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": {k: v for k, v in vars(args).items()}, "rows": rows,
                       "total_seconds": total}, fh, indent=1, default=float)
    return rows


def scale_run(emission, num_seq, num_frames, num_sweeps=5):
    """One size, in this process: dict of seconds per sweep, compile seconds, peak RSS (MB)."""
    import resource

    y, mask, _ = six_state_data(emission, num_seq=num_seq, num_frames=num_frames)
    config = BPHMMConfig(num_features=20, emission=emission, ar_bias=emission == "ar")
    state, sweep, t_init, t_compile = compiled_kernel(config, y, mask, jax.random.PRNGKey(0))
    times = []
    for _ in range(num_sweeps):
        t0 = time.perf_counter()
        state = jax.block_until_ready(sweep(state, y, mask))
        times.append(time.perf_counter() - t0)
    per_sweep = float(np.median(times))
    frames = num_seq * num_frames
    return {"emission": emission, "N": num_seq, "T": num_frames, "frames": frames,
            "seconds_per_sweep": per_sweep, "seconds_per_1e5_frames": per_sweep * 1e5 / frames,
            "compile_seconds": t_init + t_compile,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "cache_mb": frames * config.num_features * y.dtype.itemsize / 2**20}


def scale(args):
    """Every size in a fresh process (clean peak memory), one table."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    rows = []
    for emission in args.emissions:
        for size in args.scale_sizes.split(","):
            n, t = (int(v) for v in size.lower().split("x"))
            code = ("import json; from benchmarks.bench_bphmm import scale_run; "
                    f"print('ROW', json.dumps(scale_run({emission!r}, {n}, {t})))")
            out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True,
                                 text=True, check=True)
            rows.append(json.loads(out.stdout.split("ROW", 1)[1]))
            r = rows[-1]
            print(f"[{emission}] N={n:4d} T={t:6d} ({r['frames']:7d} frames): "
                  f"{r['seconds_per_sweep']:.3f} s/sweep, {r['seconds_per_1e5_frames']:.3f} s "
                  f"per 1e5 frames, peak RSS {r['peak_rss_mb']:.0f} MB (likelihood cache "
                  f"{r['cache_mb']:.0f} MB), compile {r['compile_seconds']:.0f} s", flush=True)
    common.write_result("bench_bphmm_scale", scale_rows(rows), quick=args.quick,
                        raw={"rows": rows},
                        cmd=common.command("benchmarks.bench_bphmm", args.argv),
                        out_dir=args.results_dir)
    return rows


def scale_rows(rows):
    """One README row per size: seconds per sweep and peak memory of each emission."""
    out = []
    for size in dict.fromkeys((r["N"], r["T"]) for r in rows):
        rs = [r for r in rows if (r["N"], r["T"]) == size]
        ours = []
        for r in rs:
            name = EMISSION_NAMES[r["emission"]]
            ours += [common.measure(name, r["seconds_per_sweep"], "s / sweep"),
                     common.measure("per 10^5 frames", r["seconds_per_1e5_frames"], "s"),
                     common.measure("peak RSS", r["peak_rss_mb"] / 1024, "GB")]
        out.append(common.row(
            f"scale, N x T = {size[0]} x {size[1]}, D = 9, L = 20, all moves, one process per "
            "size (`benchmarks/bench_bphmm.py --mode scale`)", ours,
            note=f"likelihood cache {rs[0]['cache_mb']:.0f} MB"))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=["speed", "mixing", "scale", "all"], default="all")
    parser.add_argument("--emission", choices=["gaussian", "ar", "both"], default="both")
    speed = parser.add_argument_group("speed mode")
    speed.add_argument("--frames", type=int, default=14000)
    speed.add_argument("--sweeps", type=int, default=5, help="sweeps timed at least")
    speed.add_argument("--max-sweeps", type=int, default=200)
    speed.add_argument("--check-every", type=int, default=5)
    parser.add_argument("--scale-sizes", default="4x14000,128x2000,4x100000",
                        help="scale mode: comma-separated NxT sizes")
    mix = parser.add_argument_group("mixing mode")
    mix.add_argument("--mix-frames", type=int, default=1500, help="frames per sequence")
    mix.add_argument("--warmup", type=int, default=100)
    mix.add_argument("--samples", type=int, default=100)
    mix.add_argument("--chains", type=int, default=4)
    mix.add_argument("--seeds", type=int, default=3, help="data seeds 0..seeds-1")
    mix.add_argument("--trace-sweeps", type=int, default=None,
                     help="most sweeps of the time-to-0.05 chain (default warmup + samples)")
    mix.add_argument("--features", type=int, default=20, help="truncation L")
    mix.add_argument("--json", default=None, help="also write the per-run rows there")
    mix.add_argument("--jax-cache", default=None,
                     help="persistent compilation cache directory (default: a temporary one)")
    common.add_arguments(parser)
    args = parser.parse_args(argv)
    args.argv = argv
    if args.quick:  # seconds: small data, few sweeps (a smoke test, not a measurement)
        args.frames, args.sweeps, args.max_sweeps = min(args.frames, 500), 2, 4
        args.check_every = 2
        args.warmup, args.samples = 3, 3
        args.chains, args.seeds, args.trace_sweeps = 2, 1, 3
        args.scale_sizes = "2x500"
    args.emissions = ["gaussian", "ar"] if args.emission == "both" else [args.emission]
    args.seed_list = list(range(args.seeds))
    if args.mode in ("speed", "all"):
        runs = [bench(emission, args.frames, args.sweeps, args.max_sweeps, args.check_every)
                for emission in args.emissions]
        common.write_result("bench_bphmm_speed", speed_rows(runs), quick=args.quick,
                            raw={"runs": runs},
                            cmd=common.command("benchmarks.bench_bphmm", argv),
                            out_dir=args.results_dir)
    if args.mode in ("mixing", "all"):
        mixing(args)
    if args.mode in ("scale", "all"):
        scale(args)


if __name__ == "__main__":
    main()
