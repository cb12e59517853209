"""The persistent-state diagnostics (`inference.diagnostics`) on two generated cases: a
well-specified one (six-state Gaussian switching data of `benchmarks/bphmm_data.py`, the
model's own family) and the exercise routines of `benchmarks/exercise_data.py` (BP-AR-HMM with
an intercept per state). Prints H_P and K_P (R-hat, bulk ESS, chain means), the smallest and
largest per-state Jaccard R-hat and the co-assignment agreement.

    python -m benchmarks.persistent_cases [--chains 4] [--warmup 100] [--samples 100]
"""

from __future__ import annotations

import argparse
import json

import jax

from benchmarks import bphmm_data, exercise_data
from inference.gibbs import fit_bphmm
from models.bphmm import BPHMMConfig


def summary(fit, min_mean_run: float) -> dict:
    s = fit.persistent_diagnostics(min_mean_run).summary
    jac = [v["rhat"] for v in s["jaccard"].values()]
    return {"P": s["reference"]["num_persistent"],
            "H_P": [s["H_P"]["rhat"], s["H_P"]["ess_bulk"], s["H_P"]["chain_means"]],
            "K_P": [s["K_P"]["rhat"], s["K_P"]["ess_bulk"], s["K_P"]["chain_means"]],
            "jaccard_rhat": [min(jac), max(jac)],
            "co_assignment_agreement": s["co_assignment_agreement"],
            "converged": s["converged"]}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--warmup", type=int, default=100)
    parser.add_argument("--samples", type=int, default=100)
    args = parser.parse_args(argv)
    y, mask, _ = bphmm_data.generate("gaussian", 0, num_behaviours=6)
    fit = fit_bphmm(jax.random.PRNGKey(0), y, mask, BPHMMConfig(num_features=20),
                    args.warmup, args.samples, num_chains=args.chains, progress_bar=False)
    print("well-specified Gaussian:", json.dumps(summary(fit, 10), default=float))
    y, mask, _ = exercise_data.generate(0)
    fit = fit_bphmm(jax.random.PRNGKey(1000), y, mask,
                    BPHMMConfig(num_features=30, emission="ar", ar_bias=True), args.warmup,
                    args.samples, num_chains=args.chains, progress_bar=False)
    print("exercise routines (AR(1) with intercepts):",
          json.dumps(summary(fit, 3), default=float))
    print("(min_mean_run in fitted frames: 10 frames of the Gaussian data, 3 blocks of the "
          "routines; the data's shortest bouts are longer)")


if __name__ == "__main__":
    main()
