"""The persistent-state diagnostics of the pipeline's BP-HMM fit of the driver testbed at a
fixed concentration c of the offsets (issue 44: do the chains agree on the persistent states?).

The data and the fit are the pipeline's (`inference.pipeline.fit_states` at the default scale:
4 sequences x 14000 frames, 12-frame blocks, L = 30, 4 chains, 300 + 300 sweeps), except that
c is given (the pipeline chooses it by held-out log predictive; 0.05 on seed 0) so that the
selection fits are not rerun. Prints, as one JSON line: the fit's seconds, H_P and K_P (R-hat,
bulk ESS, chain means), each persistent state's Jaccard R-hat and ESS, the co-assignment
agreement, the acceptance rate of each move and whether the truncation is saturated; then,
for measurement only (never an input of the fit), the Hamming distance of the point
segmentation to the testbed's labels, and the chains' mean collapsed log posteriors.

    python -m benchmarks.testbed_mixing [--c 0.05] [--warmup 300] [--samples 300] [--seed 0]
        [--set FIELD=VALUE ...]   (any BPHMMConfig field of the fit, a Python literal)
"""

from __future__ import annotations

import argparse
import ast
import json
import time

import jax
import numpy as np

from inference import pipeline
from inference.pipeline.states import fit_convergence
from inference.segmentation import normalised_hamming
from models import driving
from models.recordings import standardise


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--c", type=float, default=0.05)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = parser.parse_args(argv)
    s = pipeline.scale_settings("default")
    s.update(num_warmup=args.warmup, num_samples=args.samples, sequence_effects=args.c)
    s["sampler"] = {k: ast.literal_eval(v) for k, v in (x.split("=", 1) for x in args.set)}
    config = driving.TestbedConfig()
    k_demo, k_fit = jax.random.split(jax.random.PRNGKey(args.seed), 8)[:2]
    demos = driving.demonstrations(k_demo, config, s["num_sequences"], s["num_frames"])
    y, _ = standardise(demos.y, demos.mask)
    y = np.where(demos.mask[..., None], y, 0.0)
    start = time.time()
    fit, *_ = pipeline.fit_states(k_fit, y, demos.mask, s, config.epoch_frames)
    seconds = time.time() - start
    conv, _ = fit_convergence(fit, s, config.epoch_frames)
    p = conv["persistent"]
    print(json.dumps({
        "seconds": round(seconds, 1),
        "H_P": [p["H_P"]["rhat"], p["H_P"]["ess_bulk"], p["H_P"]["chain_means"]],
        "K_P": [p["K_P"]["rhat"], p["K_P"]["ess_bulk"], p["K_P"]["chain_means"]],
        "jaccard_rhat": {k: round(v["rhat"], 3) for k, v in p["jaccard"].items()},
        "jaccard_ess": {k: round(v["ess_bulk"], 1) for k, v in p["jaccard"].items()},
        "agreement": p["co_assignment_agreement"],
        "acceptance": fit.diagnostics.get("acceptance"),
        "truncation_saturated": conv["truncation"]["saturated"]}, default=float))
    block = s["block_frames"]
    mask = np.asarray(fit.mask)
    truth = np.asarray(demos.behaviour)[:, ::block][:, :mask.shape[1]]
    print("measurement only: Hamming of the point segmentation to the labels (blocks) "
          f"{normalised_hamming(truth, np.asarray(fit.segmentation), mask):.3f}")
    print("chains' mean collapsed log posterior:", np.round(fit.chain_log_posterior().mean(1), 1))


if __name__ == "__main__":
    main()
