"""Seconds per sweep by move set (issue 13: where the full sweep's time goes).

The speed benchmark's data and kernel (``benchmarks.bench_bphmm.six_state_data`` and
``compiled_kernel``: 4 x 14000 x 9, L = 20), one compiled sweep per move set, 10 sweeps to warm
up, then the median of 7. Each row adds moves to the one above, so the differences are the
moves' costs (FFBS and the conjugate draws run in every row).

Measured (Gaussian, 2-core CPU, 2026-12-21): features 118 ms, + births 172 ms, + split-merge
(2 tries) 298 ms, + hyper 280 ms, + swaps 277 ms (the last three within the machine's noise).

Usage: python -m benchmarks.sweep_profile [--emission gaussian|ar]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from benchmarks.bench_bphmm import compiled_kernel, six_state_data
from models.bphmm import BPHMMConfig

MOVE_SETS = (("features",), ("features", "births"), ("features", "births", "split_merge"),
             ("features", "births", "split_merge", "hyper"),
             ("features", "births", "split_merge", "swaps", "hyper"))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--emission", choices=("gaussian", "ar"), default="gaussian")
    args = parser.parse_args(argv)
    y, mask, _ = six_state_data(args.emission)
    for moves in MOVE_SETS:
        config = BPHMMConfig(num_features=20, emission=args.emission,
                             ar_bias=args.emission == "ar", moves=moves)
        state, sweep, _, _ = compiled_kernel(config, y, mask, jax.random.PRNGKey(0))
        for _ in range(10):
            state = jax.block_until_ready(sweep(state, y, mask))
        times = []
        for _ in range(7):
            t0 = time.perf_counter()
            state = jax.block_until_ready(sweep(state, y, mask))
            times.append(time.perf_counter() - t0)
        print(f"{args.emission} {' + '.join(moves)}: {1e3 * np.median(times):.0f} ms per sweep",
              flush=True)


if __name__ == "__main__":
    main()
