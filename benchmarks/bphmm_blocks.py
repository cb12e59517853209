"""Block averaging before the BP-(AR-)HMM fit on the driver testbed (issue 10).

The published BP-AR-HMM motion-capture experiments (Fox et al. 2009, 2014; Hughes et al. 2012)
average 120 Hz markers over blocks of 12 frames (10 Hz) before fitting. This script measures
what that does on the testbed (``--testbed``: ``harder``, issue 10's harder settings, the clean
profile with ``wobble_tau_s=0.5, travel_s=0.1``; ``default`` or ``--easy``, the realistic
default profile; without either ``TestbedConfig(wobble_tau_s=0.5, travel_s=0.1)``, which was
the harder settings until the realistic profile became the default and is now the realistic
profile with short travel), 4 x 14000 frames, exactly as
``inference.pipeline.fit_states`` fits: demonstrations and fit keys split from
``PRNGKey(seed)`` as the pipeline does, standardised, masked frames zeroed,
``models.recordings.block_average``, ``fit_bphmm`` (sequential chains, over-dispersed starts),
the point segmentation expanded back to frames (``models.recordings.expand_blocks``).

For every block x model x seed (one spawned process each, run one after the other, sharing a
persistent compilation cache): the number of states of the point segmentation, the number
with >= 1% of the frames, the persistent ones (mean run >= one decision epoch, 60 frames),
the frame Hamming distance to the true behaviour (``inference.segmentation.
normalised_hamming``), wall time of ``fit_bphmm`` (compile included), R-hat over the chains of
``num_active_states`` and ``obs_log_lik`` (``arviz.rhat`` on the per-draw arrays that
``fit.idata.sample_stats`` holds, without computing the rest of ``idata``) and of the number of
persistent states per draw, per chain the last draw's Hamming to the truth and states used,
the counts of each number of states over its draws and the collapsed log posterior of its last
draw, and, per learned state with >= 0.5% of the frames, its share, mean dwell (frames) and
the behaviours it covers (to say which merge or split).

Usage: python benchmarks/bphmm_blocks.py [--blocks 1,6,12] [--models ar1,ar2,gaussian]
       [--seeds 0] [--warmup 200] [--samples 100] [--chains 4] [--features 20]
       [--coef-prior data|zero] [--cov-from auto|data|first_differences|fixed]
       [--frames 14000] [--easy | --testbed harder|default|realistic_travel01]
       [--json PATH] [--table PATH ...]
``--table`` only prints the table of earlier JSON files (``--table benchmarks/bphmm_blocks.json``
prints every row measured so far). Run from the repository root with
``PYTHONPATH=. python benchmarks/bphmm_blocks.py ...`` so the spawned fits import this checkout.

Measured (2-core CPU shared with other jobs, so wall times vary by up to 1.5x; rows in
``benchmarks/bphmm_blocks.json``), harder testbed, 4 x 14000 frames, L = 20, prior_coef_from
"data" for VAR, 4 chains. Columns: states of the point segmentation / with >= 1% of frames /
persistent (mean run >= 60 frames), frame Hamming, R-hat of num_active_states, obs_log_lik and
of the number of persistent states per draw (">99": chains constant at different values; "-":
not recorded in that run), wall seconds of fit_bphmm::

    block model     seed sweeps/chain states  1%  60f  Hamming  Rhat_K Rhat_ll Rhat_P  wall
      1   VAR(2)      0     100+50      9      4   4   0.217     9.2    2.78   >99    502
      1   VAR(1)      0     100+50     10      7   6   0.287     >99    3.21   8.8    482
      1   Gaussian    0     100+50     20     15   6   0.539     1.0*   2.56   2.06   242
      6   VAR(2)      0    200+100      9      9   4   0.248    16.4    2.68    -     226
      6   VAR(1)      0    200+100      9      8   4   0.234    16.4    2.82    -     296
      6   Gaussian    0    200+100     10      8   6   0.069     2.4    2.08    -     193
     12   VAR(2)      0    200+100      8      8   3   0.353     >99    2.50    -     124
     12   VAR(1)      0    200+100      9      7   3   0.337    15.6    2.08    -     132
     12   Gaussian    0    200+100     11      6   6   0.037     >99    1.21    -      74
     12   Gaussian    1    200+100     11      6   6   0.037     3.0    1.13    -      78
     12   Gaussian    2    200+100     11      7   6   0.038     2.4    1.03    -      83
     12   Gaussian    0    500+500     10      7   6   0.037     3.6    1.28   1.00    174
     12   Gaussian    1    500+500     10      7   6   0.037     >99    1.28   1.00    158
     12   Gaussian    2    500+500     11      7   6   0.038     1.00   1.00   1.00    167
     12   Gaussian    0    200+100 (num_split_merge 10)      0.037     3.4    1.11    -     184
     12   Gaussian    1    200+100 (num_split_merge 10)      0.037     3.6    1.11    -     171
     12   Gaussian    2    200+100 (num_split_merge 10)      0.038     1.00   1.02    -     178
     12   Gaussian    0    500+500 (num_split_merge 10)      0.037     1.5    1.17    -     530
     12   Gaussian    0    200+100 (prior_cov_from first_differences, 16 states)  0.417   10.5
     20   Gaussian    0    200+100     10     10   6   0.051     2.3    2.42    -      73
     30   Gaussian    0    200+100      8      8   6   0.046     6.3    1.44    -      66
     12   Gaussian    0    200+100 (default testbed) 9  7   6   0.023     >99    1.71    -      70
    (* all chains at the truncation, 20 states)

What the fits do. VAR(1) and VAR(2) merge behaviours that differ only in position at every
block size (one or both turns, or console, into straight; phone, mirror and console two or
three in one state; both turns in one state; prior_coef_from "zero" on 12-frame blocks, one
chain: the same, Hamming 0.23). The Gaussian on frames splits every behaviour into wobble
phases (mean runs 27-100 frames), on 6-frame blocks it splits mirror in two. On 12-frame blocks
every chain of every seed has the six behaviours, each as one state (>= 99.9% of its frames are
that behaviour; it holds 94.5-97.5% of the behaviour's frames) and exactly six persistent
states in every draw (counted in the 500+500 runs); the rest (3.4-3.7% of frames) is the travel
block of each switch (straight <-> each of the five others), which the model gives a transient
state of its own (mean run 12 frames, one block). There are five such transitions; a chain
holds one state for each (11 states), or two of them merged into one (10: mirror with console
at seed 0, console with turn_right at seed 1; one chain held 12), and with 2 split-merge tries
a sweep it rarely switches (most chains never do in 1000 sweeps): that is all of the R-hat of
num_active_states and obs_log_lik (10-state chains score ~70 nats less obs_log_lik). The two
are equally probable: at seed 1 (500+500, rerun to record it) the collapsed log posterior log
p(F, z | y, hyperparameters) of the chains' last draws, at their own hyperparameters, is
22644.0 and 22633.9 for the 11-state chains and 22643.9 and 22643.9 for the 10-state ones, so
R-hat <= 1.1 needs chains that move between them, i.e. split-merge proposals for the small
travel states that are accepted. Larger blocks (20, 30 frames) lengthen the travel block and
raise the Hamming; first-difference covariance priors split behaviours into wobble phases.

The default testbed (``--easy``: ``TestbedConfig()``, the realistic profile, drivers with
their own posture offsets), 12-frame blocks, Gaussian, L = 30, 300 + 300 sweeps x 4 chains;
``sequence_effects`` = c gives each sequence its own means (``BPHMMConfig.sequence_effects``,
with the swap move), held fixed::

    c          seed states  1%  60f  Hamming  Rhat_K Rhat_ll Rhat_P  wall  last-draw Hamming
    none         0     29   22   23   0.643    >99    1.25   6.6    242  0.642 0.643 0.644 0.643
    0.05         0     11   10    8   0.263    5.0    2.58   3.5    209  0.263 0.286 0.172 0.267
    0.2          0     12    9    7   0.117    2.7    2.37   3.0    212  0.256 0.160 0.121 0.118
    0.2          1      9    8    6   0.097    4.0    2.01   2.5    320  0.154 0.147 0.137 0.132
    0.2          2     13   11   11   0.169    1.3    2.02   4.5    164  0.129 0.169 0.199 0.201
    0.5          0     11   11    8   0.130    2.8    2.45   4.0    320  0.217 0.216 0.155 0.130
    learned      0     10   10    8   0.305    2.1    2.25   1.5    220  0.271 0.294 0.294 0.275

Without offsets every behaviour is split by driver (23 persistent states for six behaviours,
each state mostly one behaviour). With c = 0.2 at seed 0 each behaviour has one main state
holding 81-93% of its frames (straight 87%, phone 81% with a second phone state of 1.6% of the
frames), and the rest is the travel blocks' transient states. The chains still disagree
(R-hat 1.3-4.5): chains whose last draw is closer to the truth have the higher collapsed log
posterior (seed 0: 21036.7 and 20980.9 for the chains at Hamming 0.12, 20561.0 for the one at
0.26), so it is mixing, not the model. With c resampled ("learned": from 0.2, Gamma(1, 1)
prior) every chain settles at c = 0.018-0.020 (the offsets' covariance is cov_k / c, and the
wheel marker, which barely moves within a pose, differs between drivers by ~14 mm), and at
that c the offsets absorb the differences between phone, console and mirror, which share one
state (their main states hold 40-54% of their frames); those chains' collapsed log posteriors
at their own c (21277-21684) are above the c = 0.2 chains' at 0.2, so the tied covariance is
the limit: offsets with a covariance of their own (not conjugate) are the next model.

The split-merge move since scores each driver at its own offsets (``inference.split_merge``;
c = 0.2, seed 0, same command, rows in the JSON of that run only)::

    version                             Hamming  Rhat_K Rhat_ll Rhat_P  last-draw Hamming
    partner law by merge gain             0.118   5.88   2.28   7.22   (three chains ~21100)
    + own offsets, collapsed options      0.118   2.83   1.74   2.76   0.120 0.107 0.109 0.119
    + one offset where a half is empty    0.194   1.26   1.65   1.71   0.194 0.107 0.193 0.119
      the same, seed 1                    0.110   3.09   1.46   1.39   0.114 0.110 0.112 0.111

Every behaviour's per-driver states now merge (before, the reverse split of a +249-nat merge
of driver 0's state into drivers 1-3's had log q -29000 to -62000; now -1 to -128). In the
last version two chains hold phone and console in one state; their collapsed log posteriors
(20957, 21045) are below the others' (21191, 21101), yet splitting that state along the true
labels alone lowers it by 255 nats (chain 0's last draw): the better mode also moves phone
and console frames between three other states, which no single split or merge does. At seed
1 every chain has one main state per behaviour (81-92% of its frames) and the chains differ
only in their transient travel states (8 or 9 states; collapsed log posteriors 20113-20140).

Those point segmentations were medoids over all four chains, so at seed 0 a draw of a chain
with phone and console merged. ``BPHMMResult.segmentation`` now takes the medoid of the chain
with the highest mean ``chain_log_posterior`` (log p(y, F, z, h), ten draws per chain): at
seed 0 (the same chains, from ``make reproduce``) that is chain 1 (means 20967, 21161, 21012,
20964), Hamming 0.194 -> 0.107, 10 states of which 7 persistent (turn_right in two).

Issue 10's criterion is stated at the harder settings (``--testbed harder``), which the rows at
the top were measured on with the sampler of the time. With today's sampler and the pipeline's
fit (c = 0.2, L = 30, 300 + 300 sweeps x 4 chains; rows in the JSON), point from the best
chain (all-chains medoid in brackets)::

    seed states  1%  60f  Hamming         Rhat_K Rhat_ll Rhat_P  last-draw Hamming per chain
      0     9     8   6   0.039 (0.035)   2.15   1.68    >99    0.035 0.062 0.037 0.039
      1     9     8   6   0.037 (0.037)   1.00   1.03    1.00   0.037 0.037 0.040 0.037
      2     9     8   6   0.038 (0.053)   2.79   1.38    1.00   0.038 0.053 0.041 0.053

Every point segmentation has the six behaviours as six persistent states, Hamming <= 0.05 at
every seed; R-hat <= 1.1 only at seed 1. At seed 0 one chain splits phone by sequence (states
used by sequences {1, 3} and {0, 2}; merging them alone costs 338 nats of collapsed log
posterior, ``split_merge_diagnosis.py --data harder --chain 1 --of 4``) and sits ~450 below the
best chain; at seed 2 two chains keep a 2-3-block state at the end of the travel into mirror
and into phone (~180-260 below). In both the better mode also moves the travel frames to another
state, which no single split or merge does. Longer runs do get out at seed 0: 1000 + 1000
sweeps x 4 chains (538 s) give Hamming 0.037, six persistent states in every draw of every
chain (R-hat 1.00; chain 1 no longer splits phone) and last-draw scores within 62 nats
(22417-22479), but R-hat of num_active_states / obs_log_lik stays 2.14 / 1.54: two chains
alternate between 8 and 9 states (a transient travel state comes and goes), two hold 9 for
all 1000 kept sweeps.

Commands (each appends to its JSON)::

    B="PYTHONPATH=. python benchmarks/bphmm_blocks.py"
    $B --blocks 1 --models ar2,gaussian,ar1 --warmup 100 --samples 50
    $B --blocks 12,6 --models gaussian,ar2,ar1 --warmup 200 --samples 100
    $B --blocks 20,30 --models gaussian
    $B --blocks 12 --models gaussian --cov-from first_differences
    $B --blocks 12 --models gaussian --seeds 1,2
    $B --blocks 12 --models gaussian --seeds 0,1,2 --warmup 500 --samples 500
    $B --blocks 12 --models gaussian --seeds 0,1,2 --extra '{"num_split_merge": 10}'
    $B --blocks 12 --models gaussian --warmup 500 --samples 500 --extra '{"num_split_merge": 10}'
    $B --blocks 12 --models gaussian --easy
    $B --blocks 12 --models ar1,ar2,gaussian --chains 1
    $B --blocks 12 --models ar1,ar2 --coef-prior zero --chains 1
    D="$B --blocks 12 --models gaussian --easy --warmup 300 --samples 300 --features 30"
    $D; $D --extra '{"sequence_effects": 0.05}'; $D --extra '{"sequence_effects": 0.5}'
    $D --seeds 0,1,2 --extra '{"sequence_effects": 0.2}'
    $D --extra '{"sequence_effects": 0.2, "resample_sequence_effects": true}'
    H="$B --blocks 12 --models gaussian --testbed harder --warmup 300 --samples 300"
    $H --features 30 --seeds 0,1,2 --extra '{"sequence_effects": 0.2}'
    $H --features 30 --warmup 1000 --samples 1000 --extra '{"sequence_effects": 0.2}'
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np

MODELS = {"gaussian": ("gaussian", 1), "ar1": ("ar", 1), "ar2": ("ar", 2), "ar3": ("ar", 3)}


def rhat_of(draws) -> float:
    """arviz R-hat of draws [C, M]; arviz gives NaN (or inf) for a statistic constant within
    every chain: then 1 when all chains hold the same value, inf when they differ (each chain
    stuck on its own value)."""
    import arviz as az

    draws = np.asarray(draws, np.float64)
    if draws.std(axis=1).max() > 0:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return float(az.rhat(az.convert_to_dataset({"x": draws}))["x"])
    return 1.0 if np.ptp(draws) == 0 else float("inf")


def persistent_per_draw(states, block, num_frames, mask, epoch_frames) -> np.ndarray:
    """[C, M] number of states whose mean run over the observed frames is >= epoch_frames, in
    every draw of states [C, M, N, B] (expanded to frames first, as fit_states does)."""
    from inference.segmentation import mean_dwell
    from models.recordings import expand_blocks

    C, M = states.shape[:2]
    out = np.zeros((C, M), np.int64)
    for c in range(C):
        for m in range(M):
            z = expand_blocks(np.asarray(states[c, m], np.int64), block, num_frames)
            out[c, m] = int(np.sum(mean_dwell(z, mask, int(z.max()) + 1) >= epoch_frames))
    return out


def last_draw_collapsed(fit, config, y, mask) -> list:
    """log p(y, F, z | hyperparameters) of each chain's last draw, every continuous variable
    integrated out (:func:`inference.collapsed.collapsed_log_posterior`), at that draw's
    hyperparameters and at the config's values: [C] pairs (own, fixed)."""
    import jax.numpy as jnp

    from inference import sweep as sw

    fam = sw.EmissionFamily(config)
    data = sw.make_data(fam, jnp.asarray(y), jnp.asarray(mask))
    fixed = {"transition_concentration": config.transition_concentration,
             "stickiness": config.stickiness, "ibp_mass": config.ibp_mass}
    prior = fam.prior(data, config.num_features)
    out = []
    for c in range(fit.samples["states"].shape[0]):
        f = jnp.asarray(np.asarray(fit.samples["features"])[c, -1].astype(bool))
        z = jnp.asarray(np.asarray(fit.samples["states"])[c, -1].astype(np.int32))
        fam_c = fam
        if "sequence_effects" in fit.samples:  # offsets integrated out at the draw's c
            fam_c = fam.with_concentration(float(fit.samples["sequence_effects"][c, -1]))
        own = {k: float(np.asarray(fit.samples[k])[c, -1]) if k in fit.samples else v
               for k, v in fixed.items()}
        out.append([round(float(sum(sw.collapsed_log_posterior(
            f, z, data, fam_c, prior, h["transition_concentration"], h["stickiness"],
            h["ibp_mass"]))), 1) for h in (own, fixed)])
    return out


def one_run(spec: dict) -> dict:
    """One fit, in this process; returns the row (JSON-able)."""
    import jax

    from inference.gibbs import fit_bphmm
    from inference.segmentation import mean_dwell, normalised_hamming, overlap
    from models import driving
    from models.bphmm import BPHMMConfig
    from models.recordings import block_average, expand_blocks, standardise

    if spec.get("jax_cache"):
        jax.config.update("jax_compilation_cache_dir", spec["jax_cache"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    testbed = testbed_config(spec)
    # The pipeline's keys (experiments/pipeline.py, run_pipeline).
    k_demo, k_fit = jax.random.split(jax.random.PRNGKey(spec["seed"]), 7)[:2]
    demos = driving.demonstrations(k_demo, testbed, spec["sequences"], spec["frames"])
    y, _ = standardise(demos.y, demos.mask)
    y = np.where(demos.mask[..., None], y, 0.0)
    block = spec["block"]
    yb, mb = block_average(y, demos.mask, block)
    yb = np.where(mb[..., None], yb, 0.0).astype(y.dtype)
    emission, order = MODELS[spec["model"]]
    config = BPHMMConfig(num_features=spec["features"], emission=emission, ar_order=order,
                         ar_bias=emission == "ar", prior_coef_from=spec["coef_prior"],
                         prior_cov_from=spec["cov_from"], **spec.get("extra", {}))
    t0 = time.perf_counter()
    fit = fit_bphmm(k_fit, yb, mb, config, spec["warmup"], spec["samples"],
                    num_chains=spec["chains"], progress_bar=False)
    wall = time.perf_counter() - t0

    T, F, mask, truth = spec["frames"], testbed.epoch_frames, demos.mask, demos.behaviour
    seg = expand_blocks(np.asarray(fit.segmentation), block, T)
    K = int(seg.max()) + 1
    share = np.bincount(seg[mask], minlength=K) / mask.sum()
    dwell = mean_dwell(seg, mask, K)
    nb = len(driving.BEHAVIOURS)
    conf = overlap(seg[mask], truth[mask], K, nb)  # [K, behaviours] frames
    states = []
    for k in np.argsort(-share):
        if share[k] < 0.005:
            continue
        cover = {driving.BEHAVIOURS[b]: round(float(conf[k, b] / conf[k].sum()), 3)
                 for b in np.argsort(-conf[k]) if conf[k, b] / conf[k].sum() >= 0.05}
        states.append({"state": int(k), "share": round(float(share[k]), 4),
                       "mean_dwell_frames": round(float(dwell[k]), 1), "covers": cover})
    # Which state holds most of each behaviour's frames, and how much of it.
    behaviours = {}
    for b, name in enumerate(driving.BEHAVIOURS):
        k = int(np.argmax(conf[:, b]))
        behaviours[name] = {"main_state": k,
                            "fraction_in_main_state": round(float(conf[k, b] / conf[:, b].sum()),
                                                            3)}
    z = fit.samples["states"]  # [C, M, N, B]
    collapsed = last_draw_collapsed(fit, config, yb, mb)
    chains = []
    for c in range(z.shape[0]):
        last = expand_blocks(np.asarray(z[c, -1]), block, T)
        chains.append({"hamming_last": round(normalised_hamming(truth, last, mask), 4),
                       "states_last": int(np.unique(last[mask]).size),
                       "mean_active_states": round(float(
                           fit.stats["num_active_states"][c].mean()), 2),
                       "mean_obs_log_lik": round(float(fit.stats["obs_log_lik"][c].mean()), 1),
                       "mean_log_joint": round(float(fit.stats["log_joint"][c].mean()), 1),
                       "last_collapsed_log_posterior": collapsed[c],
                       **({"mean_sequence_effects": round(float(np.mean(
                           fit.samples["sequence_effects"][c])), 4)}
                          if "sequence_effects" in fit.samples else {}),
                       "active_states_counts": {int(v): int(n) for v, n in zip(*np.unique(
                           fit.stats["num_active_states"][c], return_counts=True))}})
    row = {k: v for k, v in spec.items() if k != "jax_cache"}
    row.update({
        "blocks_per_sequence": int(yb.shape[1]),
        "states": int(fit.num_states), "states_1pct": int(np.sum(share >= 0.01)),
        "persistent": int(np.sum(dwell >= F)),
        "hamming": round(normalised_hamming(truth, seg, mask), 4), "wall_s": round(wall, 1),
        "state_table": states, "behaviours": behaviours, "chain_results": chains,
        "num_states_posterior": fit.num_states_posterior,
    })
    if spec["chains"] > 1:
        persistent = persistent_per_draw(z, block, T, mask, F)
        row["rhat"] = {"num_active_states": rhat_of(fit.stats["num_active_states"]),
                       "obs_log_lik": rhat_of(fit.stats["obs_log_lik"]),
                       "num_persistent_states": rhat_of(persistent)}
        # The point segmentation's chain (BPHMMResult.point_from) and the chains' ranking.
        row["point_from"], row["point_chain"] = fit.point_from, fit.point_chain
        row["chain_log_posterior_mean"] = fit.chain_log_posterior().mean(1).round(1).tolist()
        for c, res in enumerate(chains):
            res["persistent_counts"] = {int(v): int(n) for v, n in
                                        zip(*np.unique(persistent[c], return_counts=True))}
    return row


def fmt_row(r: dict) -> str:
    rhat = r.get("rhat", {})
    rk, rl, rp = (rhat.get(n, float("nan")) for n in ("num_active_states", "obs_log_lik",
                                                     "num_persistent_states"))
    rk, rl, rp = (f"{v:7.3f}" if not v >= 99 else "    >99" for v in (rk, rl, rp))
    sweeps = f"{r['warmup']}+{r['samples']}x{r['chains']}"
    options = ",".join([r["coef_prior"] if r["model"] != "gaussian" else "",
                        "" if r["cov_from"] == "auto" else f"cov={r['cov_from']}",
                        "default-testbed" if r["easy"] else
                        (f"testbed={r['testbed']}" if r.get("testbed") else "")]
                       + [f"{k}={v}" for k, v in r.get("extra", {}).items()]).strip(",")
    options = ",".join(o for o in options.split(",") if o) or "-"
    return (f"{r['block']:>5} {r['model']:>8} {options:>18} {r['seed']:>4} {sweeps:>12} "
            f"{r['states']:>6} {r['states_1pct']:>6} {r['persistent']:>6} {r['hamming']:>8.4f} "
            f"{rk} {rl} {rp} {r['wall_s']:>7.0f}  "
            + " ".join(f"{c['hamming_last']:.3f}" for c in r["chain_results"]))


HEADER = (f"{'block':>5} {'model':>8} {'options':>18} {'seed':>4} {'sweeps':>12} {'states':>6} "
          f"{'>=1%':>6} {'>=60f':>6} {'Hamming':>8} {'Rhat_K':>7} {'Rhat_ll':>7} {'Rhat_P':>7} "
          f"{'wall_s':>7}  last-draw Hamming per chain")


def testbed_config(spec):
    """The run's TestbedConfig: "default" (``--easy``), "harder" (issue 10's original harder
    settings: the clean profile with ``wobble_tau_s=0.5, travel_s=0.1``) or "realistic_travel01"
    (the realistic default with ``travel_s=0.1``; what ``TestbedConfig(wobble_tau_s=0.5,
    travel_s=0.1)`` means since the realistic profile became the default)."""
    from models import driving

    name = spec.get("testbed") or ("default" if spec["easy"] else "realistic_travel01")
    if name == "default":
        return driving.TestbedConfig()
    if name == "harder":
        return driving.TestbedConfig.profile("clean", wobble_tau_s=0.5, travel_s=0.1)
    if name == "realistic_travel01":
        return driving.TestbedConfig(wobble_tau_s=0.5, travel_s=0.1)
    raise ValueError(f"testbed must be default, harder or realistic_travel01, got {name!r}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", default="1,6,12")
    parser.add_argument("--models", default="ar1,ar2,gaussian")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--features", type=int, default=20)
    parser.add_argument("--sequences", type=int, default=4)
    parser.add_argument("--frames", type=int, default=14000)
    parser.add_argument("--coef-prior", choices=("data", "zero"), default="data")
    parser.add_argument("--cov-from", default="auto",
                        choices=("auto", "data", "first_differences", "fixed"))
    parser.add_argument("--extra", default="{}",
                        help="JSON of further BPHMMConfig fields, e.g. '{\"stickiness\": 50}'")
    parser.add_argument("--easy", action="store_true",
                        help="the default TestbedConfig() (the realistic profile since issue 11)")
    parser.add_argument("--testbed", default=None,
                        choices=("default", "harder", "realistic_travel01"),
                        help="default: TestbedConfig() (same as --easy); harder: the clean "
                             "profile with wobble_tau_s 0.5, travel_s 0.1 (issue 10's original "
                             "harder settings); without either: realistic_travel01")
    parser.add_argument("--json", type=Path, default=None, help="append rows to this file")
    parser.add_argument("--jax-cache", default="/tmp/bphmm_blocks_jax_cache")
    parser.add_argument("--table", type=Path, nargs="*", default=None)
    args = parser.parse_args(argv)
    if args.easy and args.testbed not in (None, "default"):
        parser.error(f"--easy is --testbed default, not --testbed {args.testbed}")

    if args.table is not None:
        print(HEADER)
        for path in args.table:
            for r in json.loads(path.read_text())["rows"]:
                print(fmt_row(r))
        return

    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    spawn = multiprocessing.get_context("spawn")
    rows = []
    if args.json is not None and args.json.exists():
        rows = json.loads(args.json.read_text())["rows"]
    os.makedirs(args.jax_cache, exist_ok=True)
    print(HEADER, flush=True)
    for seed in (int(s) for s in args.seeds.split(",")):
        for block in (int(b) for b in args.blocks.split(",")):
            for model in args.models.split(","):
                spec = {"block": block, "model": model, "seed": seed, "warmup": args.warmup,
                        "samples": args.samples, "chains": args.chains,
                        "features": args.features, "sequences": args.sequences,
                        "frames": args.frames, "coef_prior": args.coef_prior,
                        "cov_from": args.cov_from, "extra": json.loads(args.extra),
                        "easy": args.easy or args.testbed == "default",
                        "testbed": args.testbed, "jax_cache": args.jax_cache}
                # A fresh process per fit: XLA keeps every executable it loaded mapped.
                with ProcessPoolExecutor(max_workers=1, mp_context=spawn) as pool:
                    r = pool.submit(one_run, spec).result()
                rows.append(r)
                print(fmt_row(r), flush=True)
                for s in r["state_table"]:
                    print(f"        state {s['state']:>2}: {100 * s['share']:5.1f}% of frames, "
                          f"mean run {s['mean_dwell_frames']:7.1f} frames, covers "
                          f"{s['covers']}", flush=True)
                if args.json is not None:
                    args.json.parent.mkdir(parents=True, exist_ok=True)
                    tmp = args.json.with_suffix(".tmp")
                    tmp.write_text(json.dumps({"rows": rows}, indent=1, default=float))
                    os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
