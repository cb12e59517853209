"""The Hamming distance that no pose model on 12-frame blocks can beat on the testbed (issue 10).

The testbed labels the frames of a pose change (``TestbedConfig.travel_s`` of smoothstep
travel) with the behaviour being entered, while the pose is still between the old one and the
new. An emission model of poses (the pipeline's Gaussian on block averages) sees the first
part of each travel as the old behaviour. This script measures how much of the segmentation
error that costs with everything else known: the **oracle decoder** labels each block with
the behaviour whose Gaussian, fitted from the truth to the settled blocks of that behaviour
(at least ``ceil(travel_frames / block) + 1`` blocks after a switch), gives it the highest
density, with no HMM and no learning. ``--per-driver`` fits each driver's own Gaussians.

Data exactly as the pipeline fits them (``inference.pipeline.fit_states``): demonstrations
from ``PRNGKey(seed)`` split as the pipeline does, at the scale's size, standardised, masked
frames zeroed, ``models.recordings.block_average``; the truth is the behaviour at each block's
first frame, as ``benchmarks/chain_modes.py`` scores the fit. Prints, per ``travel_s``, the
oracle decoder's Hamming (one-to-one matching, ``inference.segmentation.normalised_hamming``),
its part on settled blocks and on the rest, and the error rate of the blocks at each offset
from a switch.

Measured (seed 0, default scale, 2026-12-23; the fit's Hamming from
``benchmarks/chain_modes.py [--testbed travel_s=0.1]``, the pipeline's BP-HMM fit, 4 chains)::

    | travel_s          | oracle decoder | of which travel blocks | the pipeline's fit |
    | 0.4 (the default) | 0.083          | 0.077                  | 0.108              |
    | 0.1               | 0.027          | 0.019                  | 0.039              |

At the default the first three blocks of each switch are decoded as the behaviour being left
at rates 0.97, 0.63 and 0.42 even with the truth's Gaussians: a 0.05 Hamming target there is
beyond any pose model; it needs one of the approach (dynamics towards the entered pose) or
another labelling of the travel frames. At 0.1 s (issue 10's harder settings) the fit is within
0.012 of the oracle.

Usage: PYTHONPATH=. python benchmarks/travel_floor.py [--seed 0] [--scale default]
       [--travel 0.4,0.1] [--per-driver]
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from inference.segmentation import normalised_hamming


def settled_blocks(truth, pure, mask, settle):
    """[N, B] bool: blocks of one behaviour at least ``settle`` blocks after its switch."""
    since = np.zeros_like(truth)
    for b in range(1, truth.shape[1]):
        since[:, b] = np.where(truth[:, b] == truth[:, b - 1], since[:, b - 1] + 1, 0)
    return (since >= settle) & pure & mask


def oracle_decode(yb, truth, settled, num_behaviours, per_driver=False):
    """[N, B] labels: the behaviour whose Gaussian (fitted to its settled blocks, per driver or
    pooled) has the highest density at each block."""
    num_seq, num_blocks, dim = yb.shape
    log_density = np.full((num_seq, num_blocks, num_behaviours), -np.inf)
    for k in range(num_behaviours):
        for i in range(num_seq):
            rows = settled & (truth == k)
            if per_driver:
                rows = rows & (np.arange(num_seq) == i)[:, None]
            points = yb[rows]
            if len(points) < dim + 2:
                continue
            chol = np.linalg.cholesky(np.cov(points.T) + 1e-6 * np.eye(dim))
            white = np.linalg.solve(chol, (yb[i] - points.mean(0)).T)
            log_density[i, :, k] = -0.5 * (white**2).sum(0) - np.log(np.diag(chol)).sum()
    return log_density.argmax(-1)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scale", default="default")
    parser.add_argument("--travel", default="0.4,0.1", help="travel_s values, comma-separated")
    parser.add_argument("--per-driver", action="store_true")
    args = parser.parse_args(argv)

    from inference import pipeline
    from models import driving
    from models.recordings import block_average, standardise

    s = pipeline.scale_settings(args.scale)
    block = s["block_frames"]
    for travel in (float(t) for t in args.travel.split(",")):
        config = driving.TestbedConfig(travel_s=travel)
        k_demo = jax.random.split(jax.random.PRNGKey(args.seed), 8)[0]
        demos = driving.demonstrations(k_demo, config, s["num_sequences"], s["num_frames"])
        y, _ = standardise(demos.y, demos.mask)
        y = np.where(demos.mask[..., None], y, 0.0)
        yb, mask = (np.asarray(a) for a in block_average(y, demos.mask, block))
        behaviour = np.asarray(demos.behaviour)
        num_blocks = yb.shape[1]
        truth = behaviour[:, ::block][:, :num_blocks]
        pure = np.array([[np.all(row[b * block:(b + 1) * block] == row[b * block])
                          for b in range(num_blocks)] for row in behaviour])
        settle = -(-config.travel_frames // block) + 1
        settled = settled_blocks(truth, pure, mask, settle)
        seg = oracle_decode(yb, truth, settled, int(behaviour.max()) + 1, args.per_driver)
        wrong = (seg != truth) & mask
        total = mask.sum()
        print(f"travel_s {travel}: oracle decoder Hamming "
              f"{normalised_hamming(truth, seg, mask):.3f} (settled blocks "
              f"{(wrong & settled).sum() / total:.3f}, the rest "
              f"{(wrong & ~settled).sum() / total:.3f} of {(mask & ~settled).sum() / total:.3f}"
              " of the blocks)")
        switches = [(i, b) for i in range(truth.shape[0]) for b in range(1, num_blocks)
                    if truth[i, b] != truth[i, b - 1]]
        rates = []
        for offset in range(-1, settle + 1):
            hits = [wrong[i, b + offset] for i, b in switches
                    if 0 <= b + offset < num_blocks and mask[i, b + offset]]
            rates.append(f"{offset:+d}: {np.mean(hits):.2f}")
        print("  error rate by block from a switch:", ", ".join(rates))


if __name__ == "__main__":
    main()
