"""Seconds per sweep by move set, and the compact forward passes against passes over all L
(issue 13: where the full sweep's time goes).

The speed benchmark's data and kernel (``benchmarks.bench_bphmm.six_state_data`` and
``compiled_kernel``: 4 x 14000 x 9, L = 20).

Default: one compiled sweep per move set, 10 sweeps to warm up, then the median of 7. Each row
adds moves to the one above, so the differences are roughly the moves' costs (FFBS and the
conjugate draws run in every row; each row's chain is its own, so its state differs too).
Measured (Gaussian, 2-core CPU, 2026-12-21), before the compact passes: features 118 ms,
+ births 172 ms, + split-merge (2 tries) 298 ms, + hyper 280 ms, + swaps 277 ms; after them
(and the split-merge's two-state chain in log-odds), a later and slower hour of the same
machine: 77, 173, 245, 223 and 224 ms. Rows of different runs compare badly here (the
machine's speed drifts); ``--compare-compact`` below is the same-run comparison.

``--compare-compact``: the full sweep (every move) compiled twice, with the forward passes and
FFBS over each sequence's active features (``inference.sweep.COMPACT_WIDTH``, the default) and
over all L (the reference path), both timed on the same states, interleaved (this machine's
speed drifts by up to 2x within minutes, so only same-run ratios are comparable); prints the
medians, the minima and their ratio, and checks that both give the same next state.

Usage: python -m benchmarks.sweep_profile [--emission gaussian|ar|both] [--compare-compact]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from benchmarks.bench_bphmm import compiled_kernel, six_state_data
from inference import sweep as sw
from models.bphmm import BPHMMConfig

MOVE_SETS = (("features",), ("features", "births"), ("features", "births", "split_merge"),
             ("features", "births", "split_merge", "hyper"),
             ("features", "births", "split_merge", "swaps", "hyper"))


def timed(sweep, state, y, mask):
    t0 = time.perf_counter()
    out = jax.block_until_ready(sweep(state, y, mask))
    return out, time.perf_counter() - t0


def by_move_set(emission):
    y, mask, _ = six_state_data(emission)
    for moves in MOVE_SETS:
        config = BPHMMConfig(num_features=20, emission=emission, ar_bias=emission == "ar",
                             moves=moves)
        state, sweep, _, _ = compiled_kernel(config, y, mask, jax.random.PRNGKey(0))
        for _ in range(10):
            state = jax.block_until_ready(sweep(state, y, mask))
        times = []
        for _ in range(7):
            state, seconds = timed(sweep, state, y, mask)
            times.append(seconds)
        print(f"{emission} {' + '.join(moves)}: {1e3 * np.median(times):.0f} ms per sweep",
              flush=True)


def compare_compact(emission, num_sweeps=15):
    y, mask, _ = six_state_data(emission)
    config = BPHMMConfig(num_features=20, emission=emission, ar_bias=emission == "ar")
    state, compact, _, _ = compiled_kernel(config, y, mask, jax.random.PRNGKey(0))
    width = sw.COMPACT_WIDTH
    sw.COMPACT_WIDTH = 10**9  # read when the sweep is traced: this one runs over all L
    try:
        _, full, _, _ = compiled_kernel(config, y, mask, jax.random.PRNGKey(0))
    finally:
        sw.COMPACT_WIDTH = width
    for _ in range(10):
        state = jax.block_until_ready(compact(state, y, mask))
    t_compact, t_full, same = [], [], True
    for _ in range(num_sweeps):
        ref, seconds = timed(full, state, y, mask)
        t_full.append(seconds)
        state, seconds = timed(compact, state, y, mask)
        t_compact.append(seconds)
        same &= bool(np.array_equal(state.sweep.states, ref.sweep.states)
                     and np.array_equal(state.sweep.features, ref.sweep.features))
    active = np.asarray(state.sweep.features).sum(1)
    med_c, med_f = 1e3 * np.median(t_compact), 1e3 * np.median(t_full)
    min_c, min_f = 1e3 * np.min(t_compact), 1e3 * np.min(t_full)
    print(f"{emission}: compact {med_c:.0f} ms (min {min_c:.0f}), all L {med_f:.0f} ms "
          f"(min {min_f:.0f}): all L / compact {med_f / med_c:.2f}x (minima "
          f"{min_f / min_c:.2f}x); active features per sequence {active.tolist()}; "
          f"same states and features in every sweep: {same}", flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--emission", choices=("gaussian", "ar", "both"), default="gaussian")
    parser.add_argument("--compare-compact", action="store_true")
    args = parser.parse_args(argv)
    for emission in ("gaussian", "ar") if args.emission == "both" else (args.emission,):
        (compare_compact if args.compare_compact else by_move_set)(emission)


if __name__ == "__main__":
    main()
