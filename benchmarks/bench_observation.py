"""Benchmark: the 10^6-sample observation matrix (6 states, 9 dims) vs plain NumPy.

All estimate the same confusion matrix of the ML rule. The main NumPy baseline is a tuned one:
it draws with numpy.random, computes all K log-densities through precomputed inverse Cholesky
factors in one matmul and takes the argmax, in chunks; it runs with BLAS's default threads and
with one thread, and the faster counts (`blas_settings`). A second, textbook baseline uses
`multivariate_normal` draws and scipy's `logpdf` per state (one run: it is slow). JAX runs
`inference.observation.observation_matrix` (jit, sampling and decoding fused per chunk). Target
(issue 13): 10x faster than the tuned NumPy baseline in the same run, and under 1 s on a 2-core
CPU. A second row times `inference.observation.observation_matrix_ar` (VAR(1) with an intercept,
lag windows drawn from a pool of 500 per state) against the same tuned NumPy recipe for VAR
(no target). Prints seconds and the ratios, and writes them to
`benchmarks/results/bench_observation.json` for the README's table (`benchmarks/readme_table.py`).

    python -m benchmarks.bench_observation [--num-samples 1000000] [--repeats 3] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import time

import jax
import numpy as np

from benchmarks import common
from inference.observation import observation_matrix, observation_matrix_ar
from models.emissions import ARParams

TARGET_RATIO = 10.0


def make_params(seed=0, num_states=6, dim=9):
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(num_states, dim)) * 1.5
    a = rng.normal(size=(num_states, dim, dim))
    covs = a @ a.transpose(0, 2, 1) / dim + 0.3 * np.eye(dim)
    return means.astype(np.float32), covs.astype(np.float32)


def _decode_counts(num_states, num_samples, chunk_size, scores):
    """Frequencies `[K, K]` of the decoded state `argmax_k scores(i, m)[:, k]` over
    `num_samples` draws from each true state i, `m` draws (at most `chunk_size`) at a time."""
    counts = np.zeros((num_states, num_states), dtype=np.int64)
    for i in range(num_states):
        done = 0
        while done < num_samples:
            m = min(chunk_size, num_samples - done)
            counts[i] += np.bincount(scores(i, m).argmax(axis=1), minlength=num_states)
            done += m
    return counts / num_samples


def numpy_observation_matrix(rng, means, covs, num_samples, chunk_size=50_000):
    """Plain NumPy baseline: sample, whiten against every state, argmax, bincount."""
    num_states, dim = means.shape
    chol = np.linalg.cholesky(covs)
    inv_chol = np.linalg.inv(chol)  # [K, D, D]
    stacked = inv_chol.transpose(2, 0, 1).reshape(dim, num_states * dim)  # y -> all W_k y
    offset = np.einsum("kab,kb->ka", inv_chol, means).reshape(num_states * dim)
    half_logdet = np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)

    def scores(i, m):
        y = means[i] + rng.standard_normal((m, dim), dtype=np.float32) @ chol[i].T
        white = (y @ stacked - offset).reshape(m, num_states, dim)
        return -0.5 * np.einsum("mkd,mkd->mk", white, white) - half_logdet

    return _decode_counts(num_states, num_samples, chunk_size, scores)


def make_ar_params(seed=1, num_states=6, dim=9, pool_size=500):
    """VAR(1) with intercepts: coef `[K, D, D + 1]` (`A_k`, then `b_k`), innovation covariances
    `[K, D, D]` and a pool of lag windows `[K, M, 1, D]` around each state's intercept."""
    means, covs = make_params(seed, num_states, dim)
    rng = np.random.default_rng(seed)
    a = 0.5 * np.eye(dim) + 0.05 * rng.normal(size=(num_states, dim, dim))
    coef = np.concatenate([a, means[:, :, None]], axis=2).astype(np.float32)
    lags = rng.normal(size=(num_states, pool_size, 1, dim)) + means[:, None, None, :]
    return coef, covs, lags.astype(np.float32)


def numpy_observation_matrix_ar(rng, coef, covs, lags, num_samples, chunk_size=50_000):
    """The tuned NumPy recipe for VAR(1): draw a lag window and a noise, predict under every
    state in one matmul, whiten each state's residual through its inverse Cholesky factor,
    argmax, bincount."""
    num_states, dim, cols = coef.shape
    chol = np.linalg.cholesky(covs)
    inv_chol = np.linalg.inv(chol)  # [K, D, D]
    half_logdet = np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
    stacked = coef.transpose(2, 0, 1).reshape(cols, num_states * dim)  # x -> all A_k x + b_k

    def scores(i, m):
        x = lags[i][rng.integers(0, lags.shape[1], m), 0]
        pred = (np.concatenate([x, np.ones((m, 1), x.dtype)], axis=1) @ stacked).reshape(
            m, num_states, dim)
        y = pred[:, i] + rng.standard_normal((m, dim), dtype=np.float32) @ chol[i].T
        score = np.empty((m, num_states), np.float32)
        for k in range(num_states):
            white = (y - pred[:, k]) @ inv_chol[k].T
            score[:, k] = -0.5 * np.einsum("md,md->m", white, white) - half_logdet[k]
        return score

    return _decode_counts(num_states, num_samples, chunk_size, scores)


def textbook_numpy_observation_matrix(rng, means, covs, num_samples, chunk_size=50_000):
    """Textbook NumPy/SciPy: multivariate_normal draws, scipy logpdf per state, argmax."""
    from scipy.stats import multivariate_normal

    num_states = means.shape[0]
    dists = [multivariate_normal(means[k], covs[k]) for k in range(num_states)]

    def scores(i, m):
        y = rng.multivariate_normal(means[i], covs[i], size=m)
        return np.stack([d.logpdf(y) for d in dists], axis=1)

    return _decode_counts(num_states, num_samples, chunk_size, scores)


def timed_runs(run, repeats):
    """(the last result, wall seconds of each call) of `run(r)` for r = 0 .. repeats - 1."""
    out, times = None, []
    for r in range(repeats):
        t0 = time.perf_counter()
        out = run(r)
        times.append(time.perf_counter() - t0)
    return out, times


def blas_settings():
    """[(name, context manager)]: BLAS's default threads and, when threadpoolctl is installed
    (it comes with the bench extra), one thread. The NumPy baselines keep the faster: on the
    shared 2-core machine OpenBLAS's two threads measured 3x slower than one (5.5 s against
    1.8 s) while other jobs ran."""
    settings = [("default BLAS threads", contextlib.nullcontext)]
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return settings
    settings.append(("1 BLAS thread", lambda: threadpool_limits(limits=1)))
    return settings


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-samples", type=int, default=10**6)
    parser.add_argument("--repeats", type=int, default=3)
    common.add_arguments(parser)
    args = parser.parse_args(argv)
    if args.quick:
        args.num_samples, args.repeats = min(args.num_samples, 20_000), 1
    means, covs = make_params()
    n = args.num_samples

    def jax_gaussian(r):
        return jax.block_until_ready(observation_matrix(jax.random.PRNGKey(r), means, covs, n))

    _, (compile_s,) = timed_runs(jax_gaussian, 1)
    res, jax_times = timed_runs(lambda r: jax_gaussian(r + 1), args.repeats)

    rng = np.random.default_rng(0)
    np_times, textbook_times = {}, {}
    for name, limit in blas_settings():
        with limit():
            ref, np_times[name] = timed_runs(
                lambda _: numpy_observation_matrix(rng, means, covs, n), args.repeats)
            textbook, (textbook_times[name],) = timed_runs(
                lambda _: textbook_numpy_observation_matrix(rng, means, covs, n), 1)

    coef, ar_covs, lags = make_ar_params()
    ar_params = ARParams(coef=coef, cov=ar_covs)

    def jax_ar(r):
        return jax.block_until_ready(
            observation_matrix_ar(jax.random.PRNGKey(r), lags, ar_params, n, bias=True))

    jax_ar(0)  # compile
    ar, ar_times = timed_runs(lambda r: jax_ar(r + 1), args.repeats)
    np_ar_times = {}
    for name, limit in blas_settings():
        with limit():
            ar_ref, np_ar_times[name] = timed_runs(
                lambda _: numpy_observation_matrix_ar(rng, coef, ar_covs, lags, n), args.repeats)
    np_ar_setting = min(np_ar_times, key=lambda name: min(np_ar_times[name]))
    jax_ar_s, np_ar_s = min(ar_times), min(np_ar_times[np_ar_setting])
    ar_diff = np.abs(np.asarray(ar.probs) - ar_ref).max()

    np_setting = min(np_times, key=lambda name: min(np_times[name]))
    textbook_setting = min(textbook_times, key=textbook_times.get)
    textbook_s = textbook_times[textbook_setting]

    jax_s, np_s = min(jax_times), min(np_times[np_setting])
    diff = np.abs(np.asarray(res.probs) - ref).max()
    print(f"observation matrix, K=6, D=9, {n} samples per state, {jax.device_count()} "
          f"{jax.devices()[0].platform} device(s)")
    print(f"  jax   (first call incl. compile) {compile_s:8.3f} s")
    print(f"  jax   best of {args.repeats}                {jax_s:8.3f} s")
    for name in np_times:
        print(f"  numpy best of {args.repeats}, {name:20s} {min(np_times[name]):8.3f} s")
        print(f"  textbook numpy/scipy (1 run), {name:20s} {textbook_times[name]:8.3f} s")
    print(f"  numpy baseline: {np_setting} {np_s:.3f} s; textbook: {textbook_setting} "
          f"{textbook_s:.3f} s")
    print(f"  ratio numpy / jax                {np_s / jax_s:8.2f}x  (target >= 10x, jax < 1 s)")
    print(f"  ratio textbook / jax             {textbook_s / jax_s:8.2f}x")
    print(f"  max |P_numpy - P_textbook| = {np.abs(ref - textbook).max():.2e}")
    print(f"  max |P_jax - P_numpy| = {diff:.2e} (max MC stderr {float(res.stderr.max()):.2e})")
    print(f"VAR(1) with intercept: jax best of {args.repeats} {jax_ar_s:.3f} s; numpy "
          f"({np_ar_setting}) {np_ar_s:.3f} s; ratio {np_ar_s / jax_ar_s:.2f}x; max |P_jax - "
          f"P_numpy| = {ar_diff:.2e} (max MC stderr {float(ar.stderr.max()):.2e})")

    label = "10^6" if n == 10**6 else str(n)
    rows = [common.row(
        f"observation matrix, {label} samples x 6 states, D = 9, best of {args.repeats} "
        "(`benchmarks/bench_observation.py`)",
        [common.measure("", jax_s, "s")],
        [common.baseline(f"tuned NumPy (precomputed whitening, one matmul; {np_setting})",
                         np_s, "s", jax_s),
         common.baseline(f"textbook NumPy/SciPy (`logpdf` per state, 1 run; {textbook_setting})",
                         textbook_s, "s", jax_s)],
        target=f">= {TARGET_RATIO:.0f}x faster than the tuned NumPy baseline",
        met=np_s / jax_s >= TARGET_RATIO),
        common.row(
            f"observation matrix, VAR(1) with intercept, {label} samples x 6 states, D = 9, "
            f"best of {args.repeats} (`benchmarks/bench_observation.py`)",
            [common.measure("", jax_ar_s, "s")],
            [common.baseline(f"tuned NumPy (one matmul for the predictions; {np_ar_setting})",
                             np_ar_s, "s", jax_ar_s)])]
    raw = {"num_samples": n, "repeats": args.repeats, "jax_seconds": jax_times,
           "jax_first_call_seconds": compile_s, "numpy_seconds": np_times,
           "textbook_seconds": textbook_times, "max_abs_diff_jax_numpy": float(diff),
           "max_abs_diff_numpy_textbook": float(np.abs(ref - textbook).max()),
           "max_mc_stderr": float(res.stderr.max()), "ar_jax_seconds": ar_times,
           "ar_numpy_seconds": np_ar_times, "ar_max_abs_diff_jax_numpy": float(ar_diff),
           "ar_max_mc_stderr": float(ar.stderr.max())}
    common.write_result("bench_observation", rows, quick=args.quick, raw=raw,
                        cmd=common.command("benchmarks.bench_observation", argv),
                        out_dir=args.results_dir)
    return rows


if __name__ == "__main__":
    main()
