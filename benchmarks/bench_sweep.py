"""The full sweep with compact forward passes against passes over all L, and seconds per sweep
by move set (issue 13: where the sweep's time goes).

The speed benchmark's data and kernel (``benchmarks.bench_bphmm.six_state_data`` and
``compiled_kernel``: 4 x 14000 x 9, L = 20, six behaviours).

Default: the full sweep (every move) compiled twice, with the forward passes and FFBS over
each sequence's active features (``inference.sweep.COMPACT_WIDTHS``, the default) and over all L
(the reference path), 10 sweeps to warm up, then both timed on the same states, interleaved
(this machine's speed drifts by up to 2x within minutes, so only same-run ratios compare).
Prints the medians, the minima and their ratio, checks that both give the same next state, and
writes the README's row to ``benchmarks/results/bench_sweep.json``.

``--by-move-set``: one compiled sweep per move set, 10 sweeps to warm up, then the median of
7; each row adds moves to the one above, so the differences are roughly the moves' costs
(FFBS and the conjugate draws run in every row; each row's chain is its own, so its state
differs too, and rows of different runs compare badly). Measured (Gaussian, 2-core CPU,
2026-12-21), before the compact passes: features 118 ms, + births 172 ms, + split-merge (2
tries) 298 ms, + hyper 280 ms, + swaps 277 ms; after them (and the split-merge's two-state
chain in log-odds), a later and slower hour: 77, 173, 245, 223 and 224 ms.

``--against REV``: this checkout's full sweep against the one at git revision REV (checked out
in a temporary worktree), each in a process of its own importing its own code, from the same
initial state; the two are timed one sweep each in turn, and their states are compared after
every sweep (an exact speed change keeps them equal). Prints only; no result file.

Usage: python -m benchmarks.bench_sweep [--emission gaussian|ar|both] [--sweeps 15]
       [--by-move-set] [--against REV] [--quick]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks import common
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


def by_move_set(emission, num_frames):
    y, mask, _ = six_state_data(emission, num_frames=num_frames)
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


def compare_compact(emission, num_frames, num_sweeps):
    """(compact ms, all-L ms) medians and minima, and whether every next state agreed."""
    y, mask, _ = six_state_data(emission, num_frames=num_frames)
    config = BPHMMConfig(num_features=20, emission=emission, ar_bias=emission == "ar")
    state, compact, _, _ = compiled_kernel(config, y, mask, jax.random.PRNGKey(0))
    widths = sw.COMPACT_WIDTHS
    sw.COMPACT_WIDTHS = ()  # read when the sweep is traced: this one runs over all L
    try:
        _, full, _, _ = compiled_kernel(config, y, mask, jax.random.PRNGKey(0))
    finally:
        sw.COMPACT_WIDTHS = widths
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
    out = {"compact_ms": 1e3 * float(np.median(t_compact)),
           "all_ms": 1e3 * float(np.median(t_full)),
           "compact_min_ms": 1e3 * float(np.min(t_compact)),
           "all_min_ms": 1e3 * float(np.min(t_full)), "same_states": same,
           "active_per_sequence": np.asarray(state.sweep.features).sum(1).tolist()}
    print(f"{emission}: compact {out['compact_ms']:.0f} ms (min {out['compact_min_ms']:.0f}), "
          f"all L {out['all_ms']:.0f} ms (min {out['all_min_ms']:.0f}): all L / compact "
          f"{out['all_ms'] / out['compact_ms']:.2f}x (minima "
          f"{out['all_min_ms'] / out['compact_min_ms']:.2f}x); active features per sequence "
          f"{out['active_per_sequence']}; same states and features in every sweep: {same}",
          flush=True)
    return out


def worker(emission, num_frames):
    """One side of ``--against``: compile, warm up, then one sweep per line read from stdin,
    answering "seconds hash-of-(features, states)"."""
    y, mask, _ = six_state_data(emission, num_frames=num_frames)
    config = BPHMMConfig(num_features=20, emission=emission, ar_bias=emission == "ar")
    state, sweep, _, _ = compiled_kernel(config, y, mask, jax.random.PRNGKey(0))
    for _ in range(10):
        state = jax.block_until_ready(sweep(state, y, mask))
    print("ready", flush=True)
    for _ in sys.stdin:
        state, seconds = timed(sweep, state, y, mask)
        digest = hashlib.sha1(np.asarray(state.sweep.features).tobytes()
                              + np.asarray(state.sweep.states).tobytes()).hexdigest()
        print(seconds, digest, flush=True)


def against(rev, emission, num_frames, num_sweeps):
    """This checkout's sweep against revision ``rev``'s, in turn (see the module docstring)."""
    here = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        other = Path(tmp) / "rev"
        subprocess.run(["git", "-C", str(here), "worktree", "add", "--detach", "-q", str(other),
                        rev], check=True)
        try:
            procs = {name: subprocess.Popen(
                [sys.executable, "-u", __file__, "--worker", "--emission", emission,
                 "--frames", str(num_frames)], cwd=root, stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(root)))
                for name, root in ((rev, other), ("this checkout", here))}
            for name, proc in procs.items():
                if proc.stdout.readline().strip() != "ready":
                    raise RuntimeError(f"the {name} worker failed to start")
            times = {name: [] for name in procs}
            first_differing = None  # the first timed sweep after which the states differ
            for sweep_number in range(num_sweeps):
                digests = set()
                for name, proc in procs.items():
                    proc.stdin.write("\n")
                    proc.stdin.flush()
                    seconds, digest = proc.stdout.readline().split()
                    times[name].append(float(seconds))
                    digests.add(digest)
                if len(digests) > 1 and first_differing is None:
                    first_differing = sweep_number
            for proc in procs.values():
                proc.stdin.close()
                proc.wait()
        finally:
            subprocess.run(["git", "-C", str(here), "worktree", "remove", "--force", str(other)],
                           check=False)
    med = {name: 1e3 * np.median(t) for name, t in times.items()}
    low = {name: 1e3 * np.min(t) for name, t in times.items()}
    (a, b) = procs
    same = ("True" if first_differing is None else
            f"False (they differ from timed sweep {first_differing} of {num_sweeps} on)")
    print(f"{emission}: {a} {med[a]:.0f} ms (min {low[a]:.0f}), {b} {med[b]:.0f} ms "
          f"(min {low[b]:.0f}): {a} / {b} {med[a] / med[b]:.2f}x (minima "
          f"{low[a] / low[b]:.2f}x); same states and features in every sweep: {same}",
          flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--emission", choices=("gaussian", "ar", "both"), default="both")
    parser.add_argument("--sweeps", type=int, default=15)
    parser.add_argument("--by-move-set", action="store_true")
    parser.add_argument("--against", metavar="REV", help="compare with git revision REV")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--frames", type=int, help=argparse.SUPPRESS)
    common.add_arguments(parser)
    args = parser.parse_args(argv)
    num_frames, num_sweeps = (1000, 3) if args.quick else (14000, args.sweeps)
    emissions = ("gaussian", "ar") if args.emission == "both" else (args.emission,)
    if args.worker:
        return worker(args.emission, args.frames)
    if args.against:
        for emission in emissions:
            against(args.against, emission, num_frames, num_sweeps)
        return
    if args.by_move_set:
        for emission in emissions:
            by_move_set(emission, num_frames)
        return
    raw = {e: compare_compact(e, num_frames, num_sweeps) for e in emissions}
    names = {"gaussian": "Gaussian", "ar": "AR(1)"}
    ours = [common.measure(names[e], r["compact_ms"] / 1e3, "s") for e, r in raw.items()]
    base = [common.baseline(f"{names[e]} over all L", r["all_ms"] / 1e3, "s",
                            r["compact_ms"] / 1e3) for e, r in raw.items()]
    same = all(r["same_states"] for r in raw.values())
    row = common.row(
        f"BP-HMM full sweep, forward passes and FFBS over each sequence's active features "
        f"against over all L, 4 x {num_frames} x 9, L = 20, same states, interleaved, median of "
        f"{num_sweeps} (`benchmarks/bench_sweep.py`)", ours, base,
        note="same chain both ways" if same else "the two paths' states DIFFER")
    common.write_result("bench_sweep", [row], quick=args.quick,
                        cmd=common.command("benchmarks.bench_sweep", argv), raw=raw,
                        out_dir=args.results_dir)


if __name__ == "__main__":
    main()
