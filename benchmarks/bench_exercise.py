"""BP-AR-HMM on generated exercise routines, the stand-in for the motion-capture benchmark.

Data: :func:`benchmarks.exercise_data.generate` (6 recordings of two people, 12 joint angles,
12 exercises shared unevenly, block-averaged to 10 Hz; people differ in posture, amplitude and
tempo). Versions, all VAR(1) at L = ``--features``, measured in the same run:

* ``no_bias``: no intercept (``ar_bias=False``, as Fox et al. 2014 fit; the default before
  ``ar_bias=True`` became it, on this benchmark's evidence);
* ``bias``: ``BPHMMConfig(emission="ar")``, an intercept per state (the default);
* ``offsets``: with an intercept and each recording's own offsets of it
  (``sequence_effects=1``, the concentration c resampled, Gamma(1, 1) hyperprior), whose
  births then fit windows of similar frames half the time (``birth_similar_weight``'s
  default with offsets);
* ``offsets_contiguous``: ``offsets`` with births fitted to runs of frames only
  (``birth_similar_weight=0``, the sampler before 2026-12-24); ``bias_similar``: ``bias``
  with windows of similar frames half the time;
* ``bias_runs``, ``offsets_runs``: ``bias`` and ``offsets`` with the split proposal's run
  allocation (``split_merge_max_runs=64``; ``inference.split_merge._allocate_runs``);
* ``bias_resplits``, ``offsets_resplits``: with two re-split tries a sweep
  (``num_resplits=2``; ``inference.split_merge.resplit_once``).

For each seed x version: ``fit_bphmm`` with ``--chains`` chains of ``--warmup`` + ``--samples``
sweeps; the number of states with >= 1% of the frames against the truth's 12, the Hamming
distance of ``.segmentation`` to the truth (one-to-one matching), R-hat of the label-invariant
statistics over the chains and the posterior mean of c. Published BP-AR-HMM samplers with
split-merge moves reach Hamming 0.2-0.35 on the real recordings (Hughes et al. 2012; Fox et al.
2014); these data are generated, so the numbers compare versions, not papers.

Measured (``--seeds 3``, defaults otherwise; 2-core CPU shared with other jobs, 3-6 min a
run; R-hat is the largest over the seeds). The tables before the one on birth windows were
measured with births fitted to runs of frames only, so their ``offsets`` rows are today's
``offsets_contiguous``. Today's sampler, whose split-merge allocation
weighs each sequence's options by the collapsed predictive of its frames (with offsets, at
each recording's own offsets; ``inference.split_merge``), with the point segmentation from the
chain with the higher collapsed log posterior (``BPHMMResult.point_from="best_chain"``), then
the same chains with the medoid over both chains, then the sampler before::

    | version | states >= 1% (truth) | Hamming             | mean  | R-hat K / obs_ll |
    | no_bias | 19/25/17 (12/12/12)  | 0.257/0.351/0.194   | 0.267 | 2.62 / 1.10      |
    | bias    | 19/22/16 (12/12/12)  | 0.254/0.291/0.164   | 0.236 | 8.48 / 1.82      |
    | offsets | 17/21/13 (12/12/12)  | 0.181/0.272/0.088   | 0.180 | 2.54 / 2.46      |
    medoid over both chains:
    | no_bias | 19/25/17 (12/12/12)  | 0.257/0.351/0.193   | 0.267 | 2.62 / 1.10      |
    | bias    | 23/22/16 (12/12/12)  | 0.339/0.291/0.164   | 0.264 | 8.48 / 1.82      |
    | offsets | 14/20/13 (12/12/12)  | 0.112/0.252/0.087   | 0.150 | 2.54 / 2.46      |
    before:
    | no_bias | 25/26/21 (12/12/12)  | 0.408/0.442/0.281   | 0.377 | 4.23 / 1.94      |
    | bias    | 22/23/20 (12/12/12)  | 0.330/0.332/0.291   | 0.318 | >100 / 1.83      |
    | offsets | 18/19/15 (12/12/12)  | 0.177/0.210/0.121   | 0.169 | 7.61 / 2.24      |

With the run allocation (``--seeds 3 --versions bias_runs,offsets_runs``, 2026-12-22, 2-core
CPU shared with other jobs; the first "bias" and "offsets" rows above are the same seeds and
keys without it, a chain that has not changed since)::

    | bias_runs    | 19/22/16 (12/12/12)  | 0.255/0.291/0.162   | 0.236 | >100 / 1.81      |
    | offsets_runs | 16/21/12 (12/12/12)  | 0.217/0.258/0.054   | 0.176 | 5.64 / 2.82      |

No change without offsets, and within seed-to-seed noise with them (one seed better, one
worse); ``split_merge_diagnosis.py`` shows why: the merges it enables are taken, and the
states left apart are apart because the model prefers them so. So it is off by default.

With re-splits (``BPHMMConfig.num_resplits=2``; ``--seeds 2 --versions
offsets,offsets_resplits``, 2026-12-23, seed 2 by ``one_run`` with the same key; 2-core
CPU; the "offsets" row reproduces the first table's)::

    | offsets          | 17/21/13 (12/12/12)  | 0.181/0.272/0.088   | 0.180 | 2.55 / 2.46      |
    | offsets_resplits | 14/20/14 (12/12/12)  | 0.155/0.260/0.119   | 0.178 | 6.27 / 1.99      |

Two seeds gain (3 and 1 fewer states), one loses, the mean is unchanged, and a fit takes
1.2-1.3x as long (182 -> 219, 217 -> 266, 223 -> 297 s): re-splits stay off by default; the
driver testbed, where they join the chains' behaviours, uses them
(``experiments/pipeline.py``).

Birth windows of similar frames (``birth_similar_weight``, ``inference.sweep.
_similar_window``; 2026-12-24: ``offsets`` from ``--seeds 3 --versions no_bias,bias,offsets``,
whose other rows reproduce the first table's, ``bias_similar`` by ``one_run`` with the same
keys at seeds 0 and 1; the ``offsets_contiguous`` row is the first table's ``offsets``)::

    | offsets_contiguous | 17/21/13 (12/12/12)  | 0.181/0.272/0.088   | 0.180 | 2.54 / 2.46      |
    | offsets            | 14/19/13 (12/12/12)  | 0.118/0.199/0.091   | 0.136 | 4.20 / 2.21      |
    | bias               | 19/22/16 (12/12/12)  | 0.254/0.291/0.164   | 0.236 | 8.48 / 1.82      |
    | bias_similar       | 20/24/- (12/12/-)    | 0.282/0.338/-       | -     | 23.1 / 1.26      |

With offsets they remove 3 and 2 of the extra states at seeds 0 and 1 and leave seed 2 as
it was; without offsets they add states (seed 2 not run): a recording's nearest frames are
mostly that person's version of an exercise, and a state born from them is a per-person
state. So the default is 0.5 with offsets and 0 without. The chains still disagree (R-hat).

With offsets the more probable chain is the farther from the truth at seeds 0 and 1 (c
learned at ~0.01 lets the offsets absorb differences between exercises), so following the
posterior costs 0.03 of mean Hamming there; without offsets it gains 0.03 (``bias``).

Without offsets nearly every exercise that both people do gets a state per person (seed 0,
counted per exercise and person); with them most do not, and what is left is split by bout
(the tempo differs from bout to bout, so the VAR dynamics do) and transition states. c settles
at ~0.01: offsets of the intercept are large against the innovation covariance of smooth
motion. The chains still disagree on the number of states (R-hat > 1.1 in every version).

Why the split-merge move did not clean this up before (``bias``, seed 0, one chain, 300 + 200
sweeps, Hamming 0.307, 21 states with >= 1% of the frames): in the last 200 sweeps it accepted
0 of 224 merges and 1 of 176 splits. At the last draw, merging a pair of states raises the
collapsed log posterior log p(F, z | y, hyperparameters) by +46.9 nats for two states of one
exercise (one used by recordings 1, 3, 5, the other by recording 1 alone) and by +28.4 and
+22.9 for two small spurious states (5 and 9 frames) into the between-exercise state, so the
model does want those merges. A fourth law for the second anchor that proposes the partner
state by its emission marginal-likelihood gain (since kept: on the driver testbed, without
it, merges with a log ratio of +16 to +32 nats were proposed in 0.04-0.1% of the tries;
``benchmarks/split_merge_diagnosis.py --data testbed``) still accepted 0 of 265 merges here
(Hamming 0.307, 20 states). So on these data choosing
the pair is not the obstacle: the reverse split is. log q(current split |
merged), the probability that the sequential allocation recreates the current split, which
enters every merge's ratio, measured at that draw for 5 random anchor pairs each (anchors'
neighbourhoods or anchored 2-means launch as the provisional assignment): -10.6 to -9450
nats for the +46.9 pair, -211 to -17463 and -488 to -57279 for the other two. These numbers
are printed by ``PYTHONPATH=. python benchmarks/split_merge_diagnosis.py``; the two variants
below were patches measured with the same fit and not kept.
The allocation makes itself near-certain of a split other than the current one, so a merge
can pass only when both anchors fall where it agrees (for the best of the five, 46.9 nats of
gain against 10.6 of q, before the anchors' and free slots' terms). Tempering the
allocation's plug-in log-likelihoods by 0.2 (scored with the same tempering, so still exact:
the invariance test passed) changed nothing (0 of 224 merges, Hamming 0.307), so the
confidence does not come from the emission weights alone. The next suspects are the two-state
chain's stay probability (clipped to [0.5, 0.9999], so each switch that the current split has
and the proposal does not costs up to 9 nats) and the per-sequence choice of (f_ika, f_ikb).
Restricted Gibbs scans for the reverse split (Jain and Neal 2004) avoid both. It was the
per-sequence choice: the options were weighed by plug-in likelihoods, under which two fitted
halves beat one by hundreds of nats in any sequence with some structure inside a behaviour,
so a merge whose reverse needs one half in some sequence was never accepted. Weighing them
by the collapsed predictive (the table above) took the driver testbed's reverse splits from
log q -29000 to about -1 (``benchmarks/bphmm_blocks.py`` docstring).

Four birth / death proposals per sequence a sweep (``num_birth_proposals=4``; ``--seeds 3
--versions bias_births4,offsets_births4``, 2026-12-24, the ``bias`` and ``offsets`` rows the
birth-window table's, same seeds and keys)::

    | bias            | 19/22/16 (12/12/12)  | 0.254/0.291/0.164   | 0.236 | 8.48 / 1.82      |
    | bias_births4    | 23/25/17 (12/12/12)  | 0.369/0.356/0.183   | 0.303 | 5.68 / 1.87      |
    | offsets         | 14/19/13 (12/12/12)  | 0.118/0.199/0.091   | 0.136 | 4.20 / 2.21      |
    | offsets_births4 | 16/17/15 (12/12/12)  | 0.173/0.166/0.101   | 0.146 | 4.39 / 1.98      |

More births keep more states in five of the six runs: the default stays at one a sequence (on
the driver testbed at 0.1 s of travel they raised the chains at seeds 0 and 1,
``benchmarks/chain_modes.py``).

Each run has a process of its own (spawned; as in ``bench_bphmm --mode mixing``), sharing a
persistent compilation cache. Writes ``benchmarks/results/bench_exercise.json``.

Usage: python -m benchmarks.bench_exercise [--seeds 3] [--warmup 300] [--samples 200]
       [--chains 2] [--features 30] [--versions no_bias,bias,offsets] [--quick]
       (versions: no_bias, bias, offsets, offsets_contiguous, bias_similar, bias_runs,
       offsets_runs, bias_resplits, offsets_resplits, bias_births4, offsets_births4)
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from benchmarks import common
from benchmarks.exercise_data import generate
from inference.gibbs import fit_bphmm
from inference.segmentation import normalised_hamming
from models.bphmm import BPHMMConfig

VERSIONS = {
    "no_bias": {"ar_bias": False},
    "bias": {},
    "offsets": {"ar_bias": True, "sequence_effects": 1.0, "resample_sequence_effects": True},
    "offsets_contiguous": {"ar_bias": True, "sequence_effects": 1.0,
                           "resample_sequence_effects": True, "birth_similar_weight": 0.0},
    "bias_similar": {"birth_similar_weight": 0.5},
    # With the split proposal's run allocation (off by default).
    "bias_runs": {"split_merge_max_runs": 64},
    "offsets_runs": {"ar_bias": True, "sequence_effects": 1.0, "resample_sequence_effects": True,
                     "split_merge_max_runs": 64},
    # With two re-split tries a sweep (BPHMMConfig.num_resplits, off by default).
    "bias_resplits": {"num_resplits": 2},
    "offsets_resplits": {"ar_bias": True, "sequence_effects": 1.0,
                         "resample_sequence_effects": True, "num_resplits": 2},
    # Four birth / death proposals per sequence a sweep (BPHMMConfig.num_birth_proposals: 1).
    "bias_births4": {"num_birth_proposals": 4},
    "offsets_births4": {"ar_bias": True, "sequence_effects": 1.0,
                        "resample_sequence_effects": True, "num_birth_proposals": 4},
}
MIN_SHARE = 0.01


def states_over(z, mask, share=MIN_SHARE):
    """Number of labels with at least `share` of the observed frames."""
    counts = np.bincount(np.asarray(z)[np.asarray(mask)])
    return int(np.sum(counts >= share * np.asarray(mask).sum()))


def one_run(seed: int, version: str, args) -> dict:
    y, mask, z_true = generate(seed)
    config = BPHMMConfig(num_features=args.features, emission="ar", **VERSIONS[version])
    t0 = time.perf_counter()
    fit = fit_bphmm(jax.random.PRNGKey(1000 + seed), y, mask, config, args.warmup,
                    args.samples, num_chains=args.chains, progress_bar=False)
    seconds = time.perf_counter() - t0
    seg = np.asarray(fit.segmentation)
    z_scored = np.where(mask, z_true, 0)
    rhat = {k: float(v) for k, v in fit.diagnostics["rhat"].items()}
    c = fit.samples.get("sequence_effects")
    return {"seed": seed, "version": version, "true_states": states_over(z_scored, mask),
            "states": states_over(seg, mask), "num_states": int(fit.num_states),
            "hamming": normalised_hamming(z_scored, seg, mask),
            "rhat_k": rhat["num_active_states"], "rhat_ll": rhat["obs_log_lik"],
            "concentration": None if c is None else float(np.mean(c)), "seconds": seconds}


def _isolated(seed, version, args, cache):
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return one_run(seed, version, args)


def _fmt(v, fmt=".2f"):
    if v is None:
        return "-"
    return ">100" if v > 100 else format(v, fmt)


def summarise(runs: list[dict], versions: list[str], args) -> list[dict]:
    """Print the table of `runs` and return the README row."""
    print(f"\n{args.chains} chains x ({args.warmup} + {args.samples}) sweeps, L = "
          f"{args.features}, seeds 0..{args.seeds - 1}")
    print("| version | states >= 1% (truth) | Hamming | mean | R-hat K / obs_ll (max) |")
    print("|---|---|---|---|---|")
    summary = {}
    for version in versions:
        rs = [r for r in runs if r["version"] == version]
        ham = [r["hamming"] for r in rs]
        summary[version] = (float(np.mean(ham)), [r["states"] for r in rs])
        print(f"| {version} | {'/'.join(str(r['states']) for r in rs)} "
              f"({'/'.join(str(r['true_states']) for r in rs)}) | "
              f"{'/'.join(f'{h:.3f}' for h in ham)} | {np.mean(ham):.3f} | "
              f"{_fmt(max(r['rhat_k'] for r in rs))} / {_fmt(max(r['rhat_ll'] for r in rs))} |")

    def states(v):
        return "/".join(map(str, summary[v][1]))

    # One line of the README's table: the last version against the others (ratio > 1: ours
    # has the smaller mean Hamming).
    ours, others = versions[-1], versions[:-1]
    rows = [common.row(
        f"BP-AR-HMM on generated exercise routines (`benchmarks/bench_exercise.py`: 6 x ~800 x "
        f"12, 12 exercises, two people), {args.seeds} seeds, {args.chains} chains x "
        f"({args.warmup} + {args.samples}) sweeps: mean Hamming (states >= 1%, truth 12)",
        [common.measure(f"`{ours}` ({states(ours)})", summary[ours][0])],
        [common.baseline(f"`{v}` ({states(v)})", summary[v][0], "", summary[ours][0])
         for v in others],
        note="published BP-AR-HMM samplers reach 0.2-0.35 on the real recordings (other data)")]
    return rows


def main(argv=None):
    import multiprocessing
    import shutil
    import tempfile
    from concurrent.futures import ProcessPoolExecutor

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--chains", type=int, default=2)
    parser.add_argument("--features", type=int, default=30)
    parser.add_argument("--versions", default="no_bias,bias,offsets")
    common.add_arguments(parser)
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.warmup, args.samples, args.chains = 1, 10, 10, 2
    versions = args.versions.split(",")
    for v in versions:
        if v not in VERSIONS:
            parser.error(f"unknown version {v!r}; choose from {tuple(VERSIONS)}")
    cache = tempfile.mkdtemp(prefix="bench_exercise_jax_")
    spawn = multiprocessing.get_context("spawn")
    runs = []
    try:
        for seed in range(args.seeds):
            for version in versions:
                with ProcessPoolExecutor(max_workers=1, mp_context=spawn) as pool:
                    r = pool.submit(_isolated, seed, version, args, cache).result()
                runs.append(r)
                print(f"[seed {seed} {version}] states >= 1% {r['states']} (true "
                      f"{r['true_states']}), Hamming {r['hamming']:.3f}, R-hat "
                      f"{_fmt(r['rhat_k'])}/{_fmt(r['rhat_ll'])}, c {_fmt(r['concentration'])}, "
                      f"{r['seconds']:.0f} s", flush=True)
    finally:
        shutil.rmtree(cache, ignore_errors=True)

    rows = summarise(runs, versions, args)
    common.write_result("bench_exercise", rows, quick=args.quick, raw={"runs": runs},
                        cmd=common.command("benchmarks.bench_exercise", argv),
                        out_dir=args.results_dir)
    return runs


if __name__ == "__main__":
    main()
