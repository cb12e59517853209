r"""A BP-HMM fit spread over several processes: the script ``inference.launch`` runs in each.

One machine, two processes of two CPU devices each (4 chains, one per device)::

    python -m inference.launch --num-processes 2 --devices-per-process 2 \\
        experiments/distributed_fit.py --out fit.nc

A cluster, one task per machine (``jax.distributed.initialize()`` reads SLURM's variables)::

    srun --ntasks 4 python -m inference.launch --cluster experiments/distributed_fit.py \\
        --chains 16 --out fit.nc

``--shard-sequences`` splits the sequences instead: each process generates only its own
share, as it would load only its own recordings (the sweep still gathers the data every
sweep, and is slow across processes: docs/usage.md).
Every
process runs the same fit; process 0 prints the summary and writes ``--out`` (atomically, by
``BPHMMResult.save``). Without the launcher it is a plain one-process fit.
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from inference.gibbs import fit_bphmm
from models.bphmm import BPHMMConfig


def generated_sequences(first: int, count: int, num_frames: int, seed: int):
    """Sequences ``first .. first + count - 1`` of a generated data set (each from its own
    seed, so a process can make its share alone): 3-D Gaussian data switching among four
    behaviours every 50-150 frames."""
    means = 3.0 * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, 0, 1]])
    y = np.empty((count, num_frames, 3))
    for i in range(count):
        rng = np.random.default_rng([seed, first + i])
        t = 0
        while t < num_frames:
            run = int(rng.integers(50, 150))
            run = min(run, num_frames - t)
            y[i, t:t + run] = means[rng.integers(4)] + rng.normal(size=(run, 3))
            t += run
    return y, np.ones(y.shape[:2], bool)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--chains", type=int, default=None,
                        help="chains (default: one per device of every process)")
    parser.add_argument("--sequences", type=int, default=4, help="sequences in all")
    parser.add_argument("--frames", type=int, default=600, help="frames per sequence")
    parser.add_argument("--warmup", type=int, default=100)
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--shard-sequences", action="store_true",
                        help="split the sequences over the devices instead of the chains")
    parser.add_argument("--checkpoint", default=None, help="checkpoint path (resumes if present)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="where process 0 saves the fit (.nc)")
    opts = parser.parse_args(argv)

    processes, me = jax.process_count(), jax.process_index()
    if opts.shard_sequences:
        if opts.sequences % processes:
            raise SystemExit(f"--sequences {opts.sequences} must be a multiple of the "
                             f"{processes} processes")
        share = opts.sequences // processes
        y, mask = generated_sequences(me * share, share, opts.frames, opts.seed)
        kw = {"shard_sequences": True, "num_chains": opts.chains or 1}
    else:
        y, mask = generated_sequences(0, opts.sequences, opts.frames, opts.seed)
        kw = {"chain_method": "sharded", "num_chains": opts.chains or jax.device_count()}
    result = fit_bphmm(jax.random.PRNGKey(opts.seed), y, mask, BPHMMConfig(), opts.warmup,
                       opts.samples, checkpoint=opts.checkpoint, **kw)
    if me == 0:
        print(f"{processes} process(es), {jax.device_count()} devices, {kw['num_chains']} "
              f"chain(s): states used per draw {np.mean(result.stats['num_active_states']):.2f}")
        if opts.out:
            result.save(opts.out)
            print(f"wrote {opts.out}")


if __name__ == "__main__":
    main()
