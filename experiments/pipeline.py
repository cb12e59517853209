"""End to end (paper Fig. 1 and Problem 1): learn the driver POMDP, plan on it, check on the truth.

    python -m experiments.pipeline [--scale tiny|default|paper] [--seed 0] [--labels FILE]
                                   [--block-frames B]
    python -m experiments.pipeline --data FILE [--labels FILE] [--rewards FILE]
                                   [--calibration FILE] [--epoch-frames F] [--block-frames B]
                                   [--scale ...]
                                   [--seed S] [--out-dir DIR]

Stages (`STAGES`, also drawn as the `framework` figure):
1. demonstrations from the testbed (`models.driving.demonstrations`), standardised;
2. BP-HMM states by Gibbs sampling under numpyro MCMC (`inference.gibbs.fit_bphmm`, four chains
   started over-dispersed), fitted to block averages of `block_frames` frames
   (`models.recordings.block_average`; `--block-frames` overrides the scale's setting); the
   point segmentation (the medoid of the draws of the chain with the highest collapsed log
   posterior, `BPHMMResult.segmentation`) is expanded back to frames (`fit_states`): every
   later stage works on frames;
3. labelling: every learned state gets a behaviour. The paper has a human supervisor do it;
   here the default matches learned states to the true behaviours (Hungarian on frame overlap)
   and writes the mapping to `figures/pipeline_labels.json`, which a user can edit and pass
   back with `--labels`;
4. observation function: the ML rule's Monte Carlo confusion matrix with simultaneous
   intervals (`inference.observation.observation_matrix`), over one Gaussian per persistent
   state for a new driver's frames (`learned_gaussians`), read through the labels: the POMDP
   lives on the designer's behaviours (a behaviour no learned state carries is unobservable),
   lanes and front vehicle are observed exactly (paper Sec. IV-B), so S = O = behaviours x
   lanes x front;
5. transitions: one session (`models.driving.interaction_log`) whose first
   `calibration_epochs` epochs are annotated and the rest is the log, decoded with the learned
   Gaussians moved to the session's driver by the first half of the annotated epochs
   (`driver_adapted_gaussians`; the second half bounds the decoder's errors), each epoch's
   behaviour the label of the state held at its end, and counted per action;
6. PAC report (`inference.pac`): the epsilon the counts certify at confidence delta (the
   paper's Theorem 2 inverted, and the simulation-lemma form), and the samples still missing;
7. planning on the learned model (point-based solver, observe-first convention);
8. evaluation on the true model (testbed T and R; observations = the learned decoder applied to
   true frames, measured by sampling them): V^f_M of the planned policy, V^g_M of the optimum
   (point-based bounds), the loss; and the certificate of `inference.certificate` at one overall
   confidence delta, from calibration frames, the annotated epochs and the log, without the
   truth: [V_lower, V_upper] for V^f_M and `optimistic_value_bound - V_lower` as a bound on the
   loss. Beside it the naive certificate (decoded states taken as true, E's set from the learned
   model) as a negative control, the factored transition estimate, and `truth_checks` (the
   testbed checks each claim and each set against the truth).

Outputs: `segmentation`, `mcmc_diagnostics` and `pipeline` (PNG + JSON each).

With `--data FILE` (`run_data`) the pipeline runs on a user's recordings (`models.recordings`
CSV / NPZ, loaded with `nan_policy="mask"`, which must have the `lane`, `front` and `action`
columns) and skips every stage that needs the testbed's truth (`SKIPPED_TRUTH_STAGES`: Hamming
distance, epoch decoding accuracy, the confusion measured on true frames, V^f and V^g on the
true model, the comparison with the true T and E). The other stages run as above at the same
`SCALE_SETTINGS`: standardise, fit, persistent states, labels (`--labels`; without it each
persistent state k is its own behaviour `state<k>`, written to `pipeline_labels.json`), the
observation function, epochs of `--epoch-frames` frames (default: the testbed's) cut from each
sequence and decoded by `inference.segmentation.decode_epochs` (lane, front vehicle and action
read at each epoch's first frame; epochs decoding to `MISSING` are not counted), transition
counts, the PAC report, planning, the naive certificate and, with `--calibration FILE` (a
labelled recording, `data_calibration`), the sound one. The number of lanes is the data's
largest lane + 1, the number of actions its largest action + 1; the start distribution is the
decoded state of each sequence's first decodable epoch. Rewards come from `--rewards`
(`load_rewards`: `{"behaviours": {"<name>": {"clear": [r per action], "front": [r per
action]}}}`, "front" when a vehicle is in front), or, when every label is a testbed behaviour,
from the testbed's reward table. Outputs in `--out-dir`: `pipeline_data.json` (the report, with
a `skipped` list), `pipeline_data.pomdp` (the learned POMDP in Cassandra's format) and
`segmentation_data.png`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from experiments.common import (
    FIGURES,
    check_scale,
    parse_args,
    save_figure,
    save_outputs,
    use_agg_backend,
    write_json,
    write_text,
)

OUTPUTS = ("segmentation", "mcmc_diagnostics", "pipeline")

STAGES = (
    {"title": "Demonstrations (markers, lane, front vehicle, robot action)",
     "function": "models.driving.demonstrations", "output": "y[N,T,9], mask[N,T]"},
    {"title": "State discovery: BP-HMM, Gibbs under numpyro MCMC",
     "function": "inference.gibbs.fit_bphmm", "output": "number of states, theta_z, segmentation"},
    {"title": "Labelling learned states (Hungarian / editable mapping file)",
     "function": "inference.segmentation.label_states", "output": "state -> behaviour"},
    {"title": "Observation function: ML rule + Monte Carlo",
     "function": "inference.observation.observation_matrix", "output": "E(o|s) with intervals"},
    {"title": "Transitions on S_D x S_R x S_E with actions",
     "function": "inference.pac.count_transitions", "output": "T_hat(s'|s,a), visits"},
    {"title": "Problem 1: PAC report",
     "function": "inference.pac.certified_epsilon",
     "output": "certified eps at delta, samples missing"},
    {"title": "Finite-horizon planning on the learned model",
     "function": "inference.planning.optimal_policy", "output": "policy f (policy graph)"},
    {"title": "Evaluation on the true model + robust certificate",
     "function": "inference.robust.robust_policy_value", "output": "V^f_M, V^g_M, loss, bounds"},
)

SCALE_SETTINGS = {
    # emission family (VAR order, used only by "ar"), frames per block averaged before the fit,
    # the concentration of the drivers' offsets (BPHMMConfig.sequence_effects), sequences x
    # frames, truncation, sweeps, chains (over-dispersed starts), MC draws per state, logged
    # epochs, horizon, labelled calibration frames per behaviour (held poses) and annotated
    # epochs.
    #
    # Gaussian emissions on 12-frame block averages (10 Hz, the preprocessing of the published
    # BP-AR-HMM motion-capture experiments, Fox et al. 2009 / 2014, Hughes et al. 2012), measured
    # with benchmarks/bphmm_blocks.py (table in its docstring) on the harder testbed,
    # TestbedConfig.profile("clean", wobble_tau_s=0.5, travel_s=0.1) (`--testbed harder`; it was
    # TestbedConfig(wobble_tau_s=0.5, travel_s=0.1) then), 4 x 14000 frames, 4 chains, seeds 0-2:
    # every chain recovers the six behaviours (frame Hamming 0.037 / 0.037 / 0.038; 0.023 on
    # the clean profile, seed 0), every draw has exactly six persistent states, and the
    # remaining errors are the travel block of each switch, which gets a transient state of
    # its own (mean run 12 frames, 3.4-3.7% of frames). R-hat of the number of persistent
    # states per draw is 1.00; that of num_active_states and obs_log_lik is 1.00 / 1.00 at
    # seed 2 but > 3 / 1.28 at seeds 0 and 1, where some chains keep two of the five travel
    # states merged (10 states against 11) for all of their 1000 sweeps, though both have the
    # same collapsed log posterior (within 0.1 nats at seed 1): that needs split-merge moves
    # that switch between them, not longer runs (today's sampler, this fit with c = 0.2: Hamming
    # 0.039 / 0.037 / 0.038 with six persistent states, R-hat <= 1.1 at seed 1 only; the chains that
    # stay apart are in worse modes, bphmm_blocks.py). The other settings, same data (100 + 50
    # sweeps on frames): VAR(1) / VAR(2) merge behaviours that differ only in position at every
    # block size (Hamming 0.22-0.35 at blocks of 1, 6 and 12 frames; turn_left or console into
    # straight, phone with mirror), the Gaussian splits behaviours into wobble phases on frames
    # (Hamming 0.54, the truncation's 20 states used) and on 6-frame blocks (0.069).
    # Blocks of 12 also make a sweep ~12x cheaper: 1000 sweeps x 4 chains took ~170 s here,
    # 150 sweeps x 4 chains of VAR(2) on frames 500 s.
    # At the realistic default profile (per-driver posture offsets) that model splits each
    # behaviour by driver (29 states, 23 persistent, Hamming 0.643, seed 0, 300 + 300 sweeps x 4
    # chains, L = 30). So the fit has sequence offsets of the means (BPHMMConfig.
    # sequence_effects = c, held fixed), measured with benchmarks/bphmm_blocks.py --easy at the
    # same settings, seed 0 (rows in benchmarks/bphmm_blocks.json): c = 0.05 Hamming 0.263,
    # c = 0.2 0.117 (each behaviour's main state holds 81-93% of its frames; the rest is the
    # travel block of each switch and one split of phone; seeds 1 and 2: 0.097, 0.169),
    # c = 0.5 0.130; c resampled settles at ~0.02 (the offsets' shape is tied to the
    # within-state covariance, and the wheel marker barely moves within a pose while drivers
    # differ there by ~14 mm), where the offsets bridge phone, console and mirror, which
    # then share one state (Hamming 0.305).
    # Re-splits (BPHMMConfig.num_resplits, two a sweep; off at "tiny", whose fit is a smoke
    # test): at seed 0, default scale, 2026-12-23 (benchmarks/chain_modes.py), all four chains
    # hold each of the six behaviours as one state shared by the drivers, where without them
    # two chains keep one state that is console for two drivers and phone for the other two
    # (the chains' collapsed log posteriors 21174 / 21169 / 21037 / 21168 against 20967 /
    # 21161 / 21145 / 20966); they still differ in the transient states of the travel blocks.
    # At travel_s = 0.1 (2026-12-24, chain_modes.py --testbed travel_s=0.1) the best of the
    # four chains holds driver 3's mirror in the console state (driver 3 has no console; the
    # state's offsets cover both): Hamming 0.080, against 0.039 without re-splits, whose best
    # chain scored higher (mean collapsed log posterior 23303 against 23272). Those runs fitted
    # births to runs of frames only; with windows of similar frames as well (the default with
    # offsets since 2026-12-24, BPHMMConfig.birth_similar_weight) that fit makes 0.039 at
    # seed 0 but 0.059 at seed 1 (0.038 before), and the default profile's 0.109 at seed 0
    # (0.108 before; table in chain_modes.py).
    "tiny": dict(emission="gaussian", ar_order=1, block_frames=12, sequence_effects=0.2,
                 num_sequences=2,
                 num_frames=6000, num_features=10, num_warmup=20, num_samples=15,
                 num_chains=2, mc_samples=20_000, truth_samples=20_000, num_epochs=3000,
                 horizon=3, num_beliefs=32, calibration_frames=2000, calibration_epochs=500),
    "default": dict(emission="gaussian", ar_order=1, block_frames=12, sequence_effects=0.2,
                    num_sequences=4, num_resplits=2,
                    num_frames=14000, num_features=30, num_warmup=300, num_samples=300,
                    num_chains=4, mc_samples=10**6, truth_samples=200_000, num_epochs=40_000,
                    horizon=8, num_beliefs=128, calibration_frames=5000,
                    calibration_epochs=2000),
    "paper": dict(emission="gaussian", ar_order=1, block_frames=12, sequence_effects=0.2,
                  num_sequences=4, num_resplits=2,
                  num_frames=14000, num_features=30, num_warmup=2000, num_samples=2000,
                  num_chains=4, mc_samples=10**6, truth_samples=10**6, num_epochs=200_000,
                  horizon=20, num_beliefs=256, calibration_frames=20000,
                  calibration_epochs=10000),
}
DELTA = 0.95  # confidence level (the paper's convention)
# Epochs are decoded by the pose held at their end (decode_epochs rule "end"): with 0.4 s of
# travel in a 0.5 s epoch, summing a switch epoch's frames decodes the previous pose (measured
# on the testbed with the oracle decoder: 6.7-9.4% of epochs wrong, 36-41% at switches; "end":
# 0.4-3.5%).
EPOCH_RULE = "end"
# The bound-guided belief search, capped: with the realistic profile's observation noise the
# search on the 60-state true model ran past 9 minutes at the planner's defaults (2048
# beliefs, 30 rounds); the gap left is reported (V_g bounds, planner_gap).
PLAN_SEARCH = {"max_beliefs": 512, "search_rounds": 8}
CERTIFICATE_ASSUMPTIONS = (
    "A1: the true states form a controlled Markov chain; actions depend on the past only",
    "A2: given the states, decoding errors at different epochs are independent, at most as "
    "likely as in calibration; missing frames do not depend on the states; the decoder is "
    "fixed (adapted to the driver) by annotated epochs before those that bound its errors",
    "A3: the robot's observation depends only on the state entered, with the calibration "
    "frames' law",
    "A4: the labels (learned state -> behaviour) are fixed before the log",
)


def check_block_frames(block_frames) -> int:
    """`block_frames` as an int >= 1 (the argument named in the error)."""
    from models.validation import check_int

    return check_int("block_frames", block_frames, 1)


def scale_settings(scale: str, block_frames: int | None = None) -> dict:
    """A copy of `SCALE_SETTINGS[scale]`, with `block_frames` replaced when given."""
    s = dict(SCALE_SETTINGS[check_scale(scale)])
    if block_frames is not None:
        s["block_frames"] = check_block_frames(block_frames)
    return s


def _stage(name: str, t0: list) -> None:
    now = time.perf_counter()
    print(f"  pipeline: {name} (+{now - t0[0]:.1f} s)", flush=True)
    t0[0] = now


def load_labels(path: Path, state_ids, behaviours) -> np.ndarray:
    """Read a {learned state: behaviour name} mapping (written by a run, or edited by hand).

    Returns the behaviour index of each of `state_ids` (the BP-HMM segmentation's state ids
    that make up S_D), in that order; every one of them must be labelled.
    """
    mapping = json.loads(Path(path).read_text())["labels"]
    state_ids = [int(k) for k in state_ids]
    labels = np.full(len(state_ids), -1)
    for key, name in mapping.items():
        state = int(key)
        if state not in state_ids:
            raise ValueError(f"{path}: learned state {state} is not one of the persistent "
                             f"states {state_ids}")
        if name not in behaviours:
            raise ValueError(f"{path}: state {state} labelled {name!r}, not one of {behaviours}")
        labels[state_ids.index(state)] = behaviours.index(name)
    if np.any(labels < 0):
        missing = [state_ids[i] for i in np.flatnonzero(labels < 0)]
        raise ValueError(f"{path}: no label for learned state(s) {missing}")
    return labels


def state_gaussians(y, mask, segmentation, state_ids):
    """GaussianParams of the observed frames of each listed state (sample mean and covariance)."""
    from models.emissions import GaussianParams

    means, covs = [], []
    for k in state_ids:
        frames = y[mask & (segmentation == k)]
        means.append(frames.mean(0))
        covs.append(np.cov(frames, rowvar=False) + 1e-9 * np.eye(y.shape[-1]))
    return GaussianParams(np.asarray(means), np.asarray(covs))


def new_driver_gaussians(y, mask, segmentation, state_ids, *, min_frames: int = 10):
    """GaussianParams of each listed state for a frame of a new driver (recordings differ by
    person), by a random-effects estimate over the recordings:

    - mean: the average over the recordings of each recording's mean frame in the state;
    - covariance: the state's within-recording covariance (pooled over its recordings) plus one
      between-recording covariance shared by all states, the covariance of every (recording,
      state) mean about its state's mean, pooled over states (degrees of freedom: pairs minus
      states).

    Pooling the frames instead (:func:`state_gaussians`) gives each state the spread of the
    few drivers it saw: a state whose drivers happened to differ a lot gets a wide Gaussian
    that wins the ML rule for a new driver's frames of other behaviours, and one seen from
    drivers alike gets a narrow one (on the driver testbed, with the true segmentation, the
    smallest diagonal entry of the new-driver confusion matrix goes from 0.14 to 0.68:
    benchmarks/new_driver_decoder.py).
    Recordings with fewer than `min_frames` frames of a state do not enter its estimates (a
    state no recording shows that long is estimated from its frames pooled); without two
    recordings of any state the between part is zero.
    """
    from models.emissions import GaussianParams

    D = y.shape[-1]
    means, within, deviations = [], [], []
    for k in state_ids:
        rec_means, scatter, count = [], np.zeros((D, D)), 0
        for i in range(y.shape[0]):
            frames = y[i][mask[i] & (segmentation[i] == k)]
            if len(frames) >= min_frames:
                rec_means.append(frames.mean(0))
                centred = frames - rec_means[-1]
                scatter += centred.T @ centred
                count += len(frames) - 1
        if not rec_means:  # short visits only: one pooled estimate, no deviation
            frames = y[mask & (segmentation == k)]
            if len(frames) < 2:
                raise ValueError(f"state {k} has {len(frames)} observed frame(s); its "
                                 f"Gaussian needs 2 or more")
            rec_means = [frames.mean(0)]
            centred = frames - rec_means[0]
            scatter, count = centred.T @ centred, len(frames) - 1
        rec_means = np.asarray(rec_means)
        means.append(rec_means.mean(0))
        within.append(scatter / max(count, 1))
        if len(rec_means) > 1:
            deviations.append(rec_means - means[-1])
    between = np.zeros((D, D))
    if deviations:
        dev = np.concatenate(deviations)
        between = dev.T @ dev / (len(dev) - len(deviations))
    covs = np.asarray(within) + between + 1e-9 * np.eye(D)
    return GaussianParams(np.asarray(means), covs)


def measured_confusion(key, params, standardiser, num_behaviours, num_samples, config):
    """C[b, j] = P(learned decoder says j | true behaviour b), from true frames (Monte Carlo)."""
    import jax

    from inference.observation import MISSING, ml_decode
    from models.driving import sample_frames

    K = params.mean.shape[0]
    C = np.zeros((num_behaviours, K))
    for b, kb in enumerate(jax.random.split(key, num_behaviours)):
        y = standardiser.transform(sample_frames(kb, b, num_samples, config))
        decoded = np.asarray(ml_decode(y, params.mean, params.cov))
        if np.any(decoded == MISSING):  # settled frames have no dropouts; never count them
            raise ValueError(f"behaviour {b}: {int(np.sum(decoded == MISSING))} frames are "
                             f"not finite and cannot be decoded")
        C[b] = np.bincount(decoded, minlength=K) / num_samples
    return C


def left_out_states(dwell, persistent):
    """Ids of the learned states used somewhere but left out of S_D (:func:`fit_states`)."""
    return np.setdiff1d(np.flatnonzero(np.asarray(dwell) > 0), persistent)


def hungarian_labels(segmentation, persistent, num_ids: int, behaviour, mask,
                     num_behaviours: int):
    """The behaviour of each persistent state (in the order of `persistent`): the one-to-one
    matching of the persistent states' frames to the annotated behaviours
    (`inference.segmentation.label_states`); frames of the other states are left out."""
    from inference.segmentation import label_states

    index = np.full(num_ids, -1)
    index[persistent] = np.arange(len(persistent))
    in_s_d = np.asarray(mask) & (index[segmentation] >= 0)
    return label_states(np.maximum(index[segmentation], 0), behaviour, in_s_d, len(persistent),
                        num_behaviours)


def fit_states(key, y, mask, s: dict, epoch_frames: int):
    """BP-HMM fit at the scale settings `s` and the persistent learned states.

    y `[N, T, D]` standardised (zeros at masked frames), mask `[N, T]`. The sampler fits the
    averages of blocks of `s["block_frames"]` frames (`models.recordings.block_average`: the
    mean of each block's observed frames, a block without one masked, the trailing partial
    block kept), and the point segmentation of the blocks is expanded back to frames
    (`models.recordings.expand_blocks`; block_frames = 1 fits the frames themselves). `fit`
    therefore lives on blocks (its `segmentation`, `mask` and draws are `[N, ceil(T / B)]`);
    everything returned besides it is in frames. `s["sampler"]` (optional): other
    `BPHMMConfig` fields of the fit (benchmarks/chain_modes.py's experiments). Returns (fit,
    bp_config, segmentation `[N, T]`, num_ids, mean dwell per id in frames, persistent state
    ids): a POMDP state must persist across decisions and recur, so learned states whose runs
    are shorter than one decision epoch (`epoch_frames` frames) on average (transition poses
    between behaviours) or that hold less than 1% of the observed frames (a run or two of one
    demonstration, whose rows of T and E no log would estimate; the large states of
    `inference.gibbs.LARGE_STATE_FRACTION`) are left out of S_D; their frames are decoded into
    the persistent states.
    """
    from inference.gibbs import LARGE_STATE_FRACTION, fit_bphmm
    from inference.segmentation import mean_dwell
    from models.bphmm import BPHMMConfig
    from models.recordings import block_average, expand_blocks

    block = check_block_frames(s["block_frames"])
    # 120 Hz markers: VAR coefficients near the identity, so the coefficient prior is centred
    # on the pooled fit (models.bphmm.BPHMMConfig.prior_coef_from explains the measurement).
    bp_config = BPHMMConfig(num_features=s["num_features"], emission=s["emission"],
                            ar_order=s["ar_order"], ar_bias=s["emission"] == "ar",
                            prior_coef_from="data",
                            sequence_effects=s.get("sequence_effects"),
                            num_resplits=s.get("num_resplits", 0))
    bp_config = bp_config.replace(**s.get("sampler", {}))  # other BPHMMConfig fields, if any
    y_fit, mask_fit = block_average(y, mask, block)
    y_fit = np.where(mask_fit[..., None], y_fit, 0.0).astype(y_fit.dtype)
    fit = fit_bphmm(key, y_fit, mask_fit, bp_config, s["num_warmup"], s["num_samples"],
                    num_chains=s["num_chains"], progress_bar=True)
    segmentation = expand_blocks(np.asarray(fit.segmentation), block, y.shape[1])
    # Ids >= num_states can occur at masked frames only (imputed states never seen at a real
    # frame).
    num_ids = int(segmentation.max()) + 1
    dwell = mean_dwell(segmentation, mask, num_ids)
    share = np.bincount(segmentation[mask], minlength=num_ids) / max(int(mask.sum()), 1)
    persistent = np.flatnonzero((dwell >= epoch_frames) & (share >= LARGE_STATE_FRACTION))
    if len(persistent) == 0:
        raise RuntimeError(f"no learned state persists for one decision epoch with at least "
                           f"{LARGE_STATE_FRACTION:.0%} of the observed frames (mean runs "
                           f"{np.round(dwell, 1).tolist()} frames, shares "
                           f"{np.round(share, 4).tolist()}); run the sampler longer")
    return fit, bp_config, segmentation, num_ids, dwell, persistent


def learned_gaussians(fit, bp_config, y, mask, segmentation, persistent, *,
                      block_frames: int = 1):
    """One Gaussian per persistent state, for the paper's ML decision rule on single frames.

    With Gaussian emissions fitted to frames (block_frames = 1) they are the learned emission
    parameters; otherwise they are estimated from the frames each persistent state was
    assigned: VAR likelihoods need the lagged frames, so they cannot decode a single frame, and
    a Gaussian fitted to block averages describes averages of `block_frames` frames (a smaller
    spread), not frames. With sequence offsets (recordings of different people) that estimate
    is for a new driver's frames (:func:`new_driver_gaussians`); without them the frames are
    pooled (:func:`state_gaussians`), as the model assumes the recordings alike.
    """
    from models.emissions import GaussianParams

    if bp_config.emission == "gaussian" and check_block_frames(block_frames) == 1:
        learned = fit.emission_params()
        # With sequence offsets, a new driver's frame: its offset integrated out.
        c = bp_config.sequence_effects
        inflate = 1.0 if c is None else 1.0 + 1.0 / c
        return GaussianParams(np.asarray(learned.mean)[persistent],
                              inflate * np.asarray(learned.cov)[persistent])
    if bp_config.sequence_effects is not None:
        return new_driver_gaussians(y, mask, segmentation, persistent)
    return state_gaussians(y, mask, segmentation, persistent)


def observation_stage(key, fit, bp_config, y, mask, segmentation, persistent, mc_samples, *,
                      block_frames: int = 1):
    """The ML rule's confusion matrix over the persistent states, with simultaneous intervals.

    y, mask, segmentation are frames (`fit_states`' outputs); block_frames: the fit's blocks.
    Returns (the states' Gaussians, E `[K, K]`, its lower and upper bounds), float64.
    """
    from inference.observation import observation_matrix

    params = learned_gaussians(fit, bp_config, y, mask, segmentation, persistent,
                               block_frames=block_frames)
    obs = observation_matrix(key, params.mean, params.cov, mc_samples, simultaneous="matrix")
    return params, *(np.asarray(a, np.float64) for a in (obs.probs, obs.simultaneous_lower,
                                                          obs.simultaneous_upper))


def pac_stage(counts, horizon: int, reward_max: float):
    """PAC report and planning model from transition counts `[A, S, S]`.

    Returns (estimate, certified epsilon, samples missing for epsilon = 1, the joint confidence
    set, T_hat for planning). The confidence set holds for every entry of every visited row at
    once (exact binomial intervals + Bonferroni); unvisited rows are the whole simplex. Planning
    needs a full model: unvisited rows are planned with a uniform row.
    """
    from inference import pac

    estimate = pac.estimate_transitions(counts)
    certified = pac.certified_epsilon(counts, horizon, reward_max, DELTA)
    problem1 = pac.plan_samples(counts, horizon, reward_max, DELTA, epsilon=1.0)
    box = pac.transition_confidence_set(counts, DELTA)
    S = counts.shape[-1]
    T_hat = np.where(estimate.unvisited[..., None], 1.0 / S, estimate.T_hat)
    return estimate, certified, problem1, box, T_hat


def label_confusion(E, labels, weights, num_labels: int) -> np.ndarray:
    """A confusion matrix over the persistent states `E[k, j]` read through the labels.

    Row b is the `weights`-average (the states' frame shares) of the rows of b's states, its
    columns summed by label. A behaviour no state carries has no emission model: its row is
    uniform (the robot learns nothing about it). Bounds map to bounds (fixed weights).
    """
    E = np.asarray(E, np.float64) @ np.eye(num_labels)[labels]  # [K, num_labels]
    out = np.full((num_labels, num_labels), 1.0 / num_labels)
    for b in range(num_labels):
        rows = labels == b
        if rows.any():
            w = weights[rows] / weights[rows].sum()
            out[b] = w @ E[rows]
    return out


def to_labels(decoded, labels) -> np.ndarray:
    """Learned-state decodes -> behaviour indices; `MISSING` stays `MISSING`."""
    from inference.observation import MISSING

    decoded = np.asarray(decoded)
    return np.where(decoded == MISSING, MISSING,
                    np.asarray(labels)[np.maximum(decoded, 0)]).astype(np.int32)


def calibration_stage(key, params, standardiser, labels, frames_per_behaviour: int, config):
    """Labelled calibration frames, decoded by the robot's ML rule and read through the labels.

    The testbed records `frames_per_behaviour` settled frames of each behaviour (its stationary
    law, `models.driving.sample_frames`), as a calibration session in which the driver is asked
    to hold each pose would. Returns (true behaviour, decoded behaviour), int arrays.
    """
    import jax

    from inference.observation import MISSING, ml_decode
    from models.driving import BEHAVIOURS, sample_frames

    nb = len(BEHAVIOURS)
    true, decoded = [], []
    for b, kb in enumerate(jax.random.split(key, nb)):
        frames = standardiser.transform(sample_frames(kb, b, frames_per_behaviour, config))
        d = np.asarray(ml_decode(frames, params.mean, params.cov))
        if np.any(d == MISSING):
            raise ValueError(f"calibration frames of behaviour {b} are not finite")
        true.append(np.full(d.size, b, np.int32))
        decoded.append(to_labels(d, labels))
    return np.concatenate(true), np.concatenate(decoded)


def certify_stage(graph, T_set, E_set_D, R, b0, horizon: int, num_lanes: int, num_env: int,
                  budget: dict, planner_gap: float, T_hat) -> dict:
    """The sound certificate (`inference.certificate.certify`) as a report dict."""
    from inference import certificate
    from models.pomdp import product_observation

    E_set = certificate.ObservationConfidenceSet(
        product_observation(E_set_D.lower, num_lanes, num_env),
        product_observation(E_set_D.upper, num_lanes, num_env), E_set_D.counts, E_set_D.delta)
    cert = certificate.certify(graph, T_set, E_set, R, b0, horizon, budget=budget,
                               planner_gap=max(0.0, float(planner_gap)), T_hat=T_hat)
    return {**cert._asdict(), "transition_set": T_set.method,
            "observation_set": "Clopper-Pearson on calibration frames + Bonferroni",
            "assumptions": CERTIFICATE_ASSUMPTIONS}


def naive_certificate(graph, box, E_lo, E_hi, R, b0, horizon: int, num_lanes: int,
                      num_env: int) -> dict:
    """Negative control: decoded states taken as true (fixed-n Clopper-Pearson + Bonferroni on
    the decoded counts), E's set from the learned model's Monte Carlo intervals."""
    from inference import robust
    from models.pomdp import product_observation

    E_lo, E_hi = (product_observation(E, num_lanes, num_env) for E in (E_lo, E_hi))
    args = (box.lower, box.upper, E_lo, E_hi, R, b0)
    lo = robust.robust_policy_value(graph, *args)
    hi = robust.robust_policy_value(graph, *args, maximise=True)
    opt = robust.optimistic_value_bound(box.lower, box.upper, R, b0, horizon)
    return {"value_lower": lo, "value_upper": hi, "optimal_upper": opt, "loss_bound": opt - lo,
            "description": "decoded states taken as true states; E from the learned model"}


def truth_in_set(C, num_samples: int, lower, upper) -> bool:
    """Does the set hold the true E, known only through `num_samples` Monte Carlo frames per
    row (`C`)? Yes when every entry's exact interval at 1e-6 meets [lower, upper]: an entry the
    truth's sample never saw (C = 0) may be positive, as a calibration frame can show."""
    from inference.certificate import clopper_pearson

    lo, hi = clopper_pearson(np.round(np.asarray(C) * num_samples), num_samples, 1e-6)
    return bool(np.all((lower - 1e-12 <= hi) & (lo <= upper + 1e-12)))


def driver_adapted_gaussians(frames, mask, behaviour, params, labels, *,
                             min_frames: int = 50, prior_frames: float = 100.0):
    """The learned states' Gaussians moved to one driver, from that driver's annotated epochs.

    For each state, the driver's observed frames in the epochs that hold its behaviour (the
    epoch and the one before it show it, so no frame is travel between poses) give its mean,
    and its covariance is theirs shrunk towards the learned one, as an inverse-Wishart
    posterior mean would: (n S + prior_frames Sigma) / (n + prior_frames), S their covariance
    about that mean. A state with fewer than `min_frames` such frames keeps its Gaussian.

    The learned Gaussians are a new driver's (offsets integrated out: population means, wider
    covariances), and a driver far from the recorded ones has poses in another behaviour's
    region. Moving the means alone is not enough: a state whose learned covariance is wide
    then takes a narrow neighbour's frames. Measured 2026-12-24 (`benchmarks/driver_adaptation.py`;
    epoch errors after the annotated epochs, decoded with rule "end"):

    - the pipeline's fit (seed 0), eight sessions of 4000 epochs, 1000 adapting: in all 4265
      errors as learned (0.017-0.660 a session), 466 with the means moved, 404 with both
      (0.005-0.022 a session);
    - the coverage study's fixed model, sixteen sessions of 1000 epochs, 500 adapting: 1011,
      1152 and 279, the means alone worse in nine sessions, both never more than 2 errors
      worse than none.

    frames `[E, F, D]` in the model's units, mask `[E, F]`, behaviour `[E]` (the annotation),
    labels: the behaviour of each state of `params`.
    """
    from models.emissions import GaussianParams

    frames, mask, behaviour = np.asarray(frames), np.asarray(mask), np.asarray(behaviour)
    hold = np.r_[False, behaviour[1:] == behaviour[:-1]]
    mean = np.array(params.mean, dtype=np.float64, copy=True)
    cov = np.array(params.cov, dtype=np.float64, copy=True)
    for k, b in enumerate(np.asarray(labels)):
        epochs = hold & (behaviour == b)
        x = frames[epochs][mask[epochs]].astype(np.float64)
        n = len(x)
        if n >= min_frames:
            mean[k] = x.mean(axis=0)
            scatter = (x - mean[k]).T @ (x - mean[k])
            cov[k] = (scatter + prior_frames * cov[k]) / (n + prior_frames)
    dtype = np.asarray(params.mean).dtype
    return GaussianParams(mean.astype(dtype), cov.astype(dtype))


def session_stage(log, standardiser, params, labels, num_behaviours: int, annotated: int,
                  num_lanes: int, num_env: int, num_actions: int, budget: dict, *,
                  known=None, adapt_share: float = 0.5) -> dict:
    """A session's decoded log, the decoder's error bounds and the transition set.

    The first `annotated` epochs carry their true behaviour. The first `adapt_share` of them
    adapt the decoder to the session's driver (:func:`driver_adapted_gaussians`; 0: the learned
    Gaussians as they are), the rest bound the adapted decoder's error rate
    (`inference.certificate.decoder_error_bound`), so the decoder is fixed before the epochs
    that bound it; the remaining epochs are the log. The epochs are decoded as one recording
    (`decode_epochs(rule="end")`: the pose held at each epoch's end, since travel between poses
    can fill most of a switch epoch).
    """
    from inference import certificate, pac
    from inference.observation import MISSING
    from inference.segmentation import decode_epochs

    if not 0.0 <= adapt_share < 1.0:
        raise ValueError(f"adapt_share must be in [0, 1), got {adapt_share}")
    frames = standardiser.transform(log.frames)
    adapt = int(adapt_share * annotated)
    if adapt > 0:
        params = driver_adapted_gaussians(frames[:adapt], log.mask[:adapt],
                                          log.behaviour[:adapt], params, labels)
    decoded = to_labels(decode_epochs(frames, log.mask, params, rule=EPOCH_RULE), labels)
    decodable = decoded != MISSING  # epochs with no observed frame are not counted
    states = pac.product_index(np.maximum(decoded, 0), log.lane, log.front, num_lanes, num_env)
    cal = slice(adapt, annotated)
    cal_ok = decodable[cal]
    p_bar, p_label = certificate.decoder_error_bound(
        log.behaviour[cal][cal_ok], decoded[cal][cal_ok], num_behaviours, budget["decoder"])
    counts, T_set, contamination = certificate.log_transition_confidence_set(
        states[annotated:], log.actions[annotated:], decodable[annotated:], num_behaviours,
        num_lanes * num_env, num_actions, p_label, delta_transitions=budget["transitions"],
        delta_contamination=budget["contamination"], known=known)
    return {"decoded": decoded, "decodable": decodable, "states": states, "p_bar": p_bar,
            "p_label": p_label, "counts": counts, "T_set": T_set,
            "contamination": contamination, "adapted_epochs": adapt,
            "calibration_errors": int(np.sum(decoded[cal][cal_ok]
                                             != log.behaviour[cal][cal_ok]))}


# The random streams of one run, split from the seed in this order.
RUN_KEYS = ("demo", "fit", "obs", "truth", "log", "plan", "plan_true", "calib")


def run_pipeline(*, scale: str = "default", seed: int = 0, labels_path: Path | None = None,
                 out_dir: Path = FIGURES, block_frames: int | None = None) -> tuple[dict, dict]:
    """Run every stage; return (report, extras), extras holding what the figures need.

    block_frames: frames per block averaged before the fit (None: the scale's setting)."""
    import jax

    from inference import certificate, planning, robust
    from inference.segmentation import normalised_hamming
    from models import driving
    from models.pomdp import POMDP, product_observation
    from models.recordings import standardise

    s = scale_settings(scale, block_frames)
    config = driving.TestbedConfig()
    keys = dict(zip(RUN_KEYS, jax.random.split(jax.random.PRNGKey(seed), len(RUN_KEYS))))
    t0 = [time.perf_counter()]

    demos = driving.demonstrations(keys["demo"], config, s["num_sequences"], s["num_frames"])
    y, standardiser = standardise(demos.y, demos.mask)
    y = np.where(demos.mask[..., None], y, 0.0)
    _stage("demonstrations generated", t0)

    fit, bp_config, segmentation, num_ids, dwell, persistent = fit_states(
        keys["fit"], y, demos.mask, s, config.epoch_frames)
    K_all, K = int(fit.num_states), len(persistent)
    hamming = normalised_hamming(demos.behaviour, segmentation, demos.mask)
    _stage(f"BP-HMM: {K_all} states ({K} persistent), Hamming {hamming:.4f}", t0)

    nb = len(driving.BEHAVIOURS)
    if labels_path is not None:
        labels = load_labels(labels_path, persistent, driving.BEHAVIOURS)
        label_source = str(labels_path)
    else:
        labels = hungarian_labels(segmentation, persistent, num_ids, demos.behaviour,
                                  demos.mask, nb)
        label_source = "hungarian"
        write_json(Path(out_dir) / "pipeline_labels.json", {
            "comment": "BP-HMM state (segmentation id) -> behaviour, for the persistent "
                       "states; edit and rerun with --labels this_file",
            "labels": {str(int(k)): driving.BEHAVIOURS[int(b)]
                       for k, b in zip(persistent, labels)},
            "transient_states": [int(k) for k in left_out_states(dwell, persistent)]})
    one_to_one = K == nb and len(set(labels.tolist())) == nb
    index_of = np.full(num_ids, -1)
    index_of[persistent] = np.arange(K)

    params, E_D, E_D_lo, E_D_hi = observation_stage(keys["obs"], fit, bp_config, y, demos.mask,
                                                    segmentation, persistent, s["mc_samples"],
                                                    block_frames=s["block_frames"])
    share = np.array([np.mean(segmentation[demos.mask] == k) for k in persistent])
    # The POMDP lives on the designer's behaviours: a decode is read through the labels.
    E_L, E_L_lo, E_L_hi = (label_confusion(M, labels, share, nb) for M in (E_D, E_D_lo, E_D_hi))
    C = measured_confusion(keys["truth"], params, standardiser, nb, s["truth_samples"], config)
    C_L = C @ np.eye(nb)[labels]  # P(decoded label | true behaviour): the true E
    _stage("observation function", t0)

    # One session: its first epochs are annotated (calibration), the rest is the log.
    m = s["calibration_epochs"]
    log = driving.interaction_log(keys["log"], config, m + s["num_epochs"])
    nl, ne, na = config.num_lanes, 2, len(driving.ACTIONS)
    budget = certificate.split_budget(1.0 - DELTA)
    session = session_stage(log, standardiser, params, labels, nb, m, nl, ne, na, budget)
    decoded, decodable = session["decoded"], session["decodable"]
    states, p_bar, p_label = session["states"], session["p_bar"], session["p_label"]
    counts, T_set, contamination = session["counts"], session["T_set"], session["contamination"]
    calibration = calibration_stage(keys["calib"], params, standardiser, labels,
                                    s["calibration_frames"], config)
    E_set_D = certificate.observation_confidence_set(*calibration, nb, nb,
                                                     budget["observations"])
    live = decodable[m:]
    decode_accuracy = float(np.mean(decoded[m:][live] == log.behaviour[m:][live]))
    _stage("transitions counted", t0)

    truth = driving.decision_model(config)
    H, Rmax = s["horizon"], float(np.max(np.abs(truth.R)))
    estimate, certified, problem1, box, T_hat = pac_stage(counts, H, Rmax)
    _stage("PAC report", t0)

    # Learned model on S_D = the behaviours: counted T, the ML rule's E read through the
    # labels, the designer's rewards and start distribution.
    learned = POMDP(T=T_hat, E=product_observation(E_L, nl, ne), R=truth.R, b0=truth.b0)
    plan = planning.optimal_policy(learned, H, "point_based", key=keys["plan"],
                                   num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    graph = robust.policy_graph_from_alpha_policy(plan.policy)
    _stage(f"planned: value {plan.value:.3f} (upper {plan.upper:.3f}) on the learned model", t0)

    # True model: testbed T, R, b0; observations = the learned decoder on true frames.
    true_eval = driving.decision_pomdp(C_L, config)
    v_f = robust.policy_graph_value(graph, true_eval.T, true_eval.E, truth.R, truth.b0)
    plan_true = planning.optimal_policy(true_eval, H, "point_based", key=keys["plan_true"],
                                        num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    v_g_lower, v_g_upper = float(plan_true.value), float(plan_true.upper)
    sound = certify_stage(graph, T_set, E_set_D, truth.R, truth.b0, H, nl, ne, budget,
                          plan.upper - plan.value, T_hat)
    naive = naive_certificate(graph, box, E_L_lo, E_L_hi, truth.R, truth.b0, H, nl, ne)
    _stage("evaluated on the true model", t0)

    # Item 4: count only the human's factor, with the testbed's known lane and front-vehicle
    # dynamics (an alternative to the joint counts, at the same confidence).
    known = driving.environment_factor(config)
    _, T_set_f, _ = certificate.log_transition_confidence_set(
        states[m:], log.actions[m:], decodable[m:], nb, nl * ne, na, p_label,
        delta_transitions=budget["transitions"], delta_contamination=budget["contamination"],
        known=known)
    T_hat_f = certificate.factored_estimate(counts, known, nb)
    plan_f = planning.optimal_policy(POMDP(T=T_hat_f, E=learned.E, R=truth.R, b0=truth.b0), H,
                                     "point_based", key=keys["plan"],
                                     num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    graph_f = robust.policy_graph_from_alpha_policy(plan_f.policy)
    v_f_f = robust.policy_graph_value(graph_f, true_eval.T, true_eval.E, truth.R, truth.b0)
    factored = {
        "description": "human factor H(d' | d, lane, front, a) counted; lane and front-vehicle "
                       "dynamics known (models.driving.environment_factor); an alternative to "
                       "the joint counts at the same confidence, not both at once",
        "V_f_learned_model": float(plan_f.value), "V_learned_model_upper": float(plan_f.upper),
        "V_f_true": v_f_f,
        "certificate": certify_stage(graph_f, T_set_f, E_set_D, truth.R, truth.b0, H, nl, ne,
                                     budget, plan_f.upper - plan_f.value, T_hat_f),
    }
    support = truth.T > 0
    _stage("factored transition estimate", t0)

    report = {
        "scale": scale, "seed": seed, "horizon": H, "delta": DELTA, "reward_max": Rmax,
        "block_frames": s["block_frames"], "sequence_effects": s["sequence_effects"],
        "num_resplits": s.get("num_resplits", 0),
        "true_num_states": nb, "learned_num_states": K, "bphmm_num_states": K_all,
        "transient_states": {str(int(k)): {
            "mean_dwell_frames": float(dwell[k]),
            "frame_share": float(np.mean(segmentation[demos.mask] == k))}
                             for k in left_out_states(dwell, persistent)},
        "hamming": hamming,
        # Frames whose learned state's label is not the true behaviour (transient states carry
        # no label and count as wrong): what the POMDP, which lives on labels, sees.
        "hamming_after_labels": float(np.mean(
            np.where(index_of[segmentation] >= 0, labels[np.maximum(index_of[segmentation], 0)],
                     -1)[demos.mask] != demos.behaviour[demos.mask])),
        "num_states_posterior": {str(k): float(v) for k, v in fit.num_states_posterior.items()},
        "labels": [driving.BEHAVIOURS[int(b)] for b in labels], "label_source": label_source,
        "one_to_one_labels": bool(one_to_one),
        "behaviours_without_state": [driving.BEHAVIOURS[b] for b in range(nb)
                                     if b not in set(labels.tolist())],
        "epoch_decode_accuracy": decode_accuracy,
        "num_epochs": s["num_epochs"], "calibration_epochs": m,
        "unvisited_pairs": int(estimate.unvisited.sum()),
        "unvisited_rows_planned_as": "uniform", "confidence_set": box.method + " + Bonferroni",
        "num_pairs": int(estimate.unvisited.size),
        "min_visits": int(estimate.visits.min()),
        "median_visits": float(np.median(estimate.visits)),
        "observation": {
            "mc_samples_per_state": s["mc_samples"], "E_learned": E_L,
            "E_learned_states": E_D, "E_measured_on_truth": C_L,
            "E_calibration_lower": E_set_D.lower, "E_calibration_upper": E_set_D.upper,
            "calibration_frames_per_behaviour": s["calibration_frames"],
        },
        "certified_epsilon_paper_theorem2": certified.epsilon["paper"],
        "certified_epsilon": dict(certified.epsilon),
        "samples_missing_for_epsilon_1": dict(problem1.total_missing),
        "V_f_learned_model": float(plan.value), "V_learned_model_upper": float(plan.upper),
        "V_f_true": v_f, "V_g_true_lower": v_g_lower, "V_g_true_upper": v_g_upper,
        "loss_lower": max(0.0, v_g_lower - v_f), "loss_upper": max(0.0, v_g_upper - v_f),
        "epoch_rule": EPOCH_RULE,
        "certificate": {**sound, "decoder_error_upper": p_bar,
                        "decoder_error_upper_per_behaviour": p_label,
                        "decoder_errors_in_calibration": session["calibration_errors"],
                        "decoder_adapted_on_epochs": session["adapted_epochs"],
                        "contamination_max": int(contamination.max(initial=0)),
                        "contamination_per_group": contamination},
        "naive_certificate": naive,
        "factored": factored,
    }
    # The testbed knows the truth: check the certificate's claims and premises against it.
    T_true = truth.T
    visited = ~estimate.unvisited
    checks = {
        "V_f_inside_certificate": bool(sound["value_lower"] - 1e-6 <= v_f
                                       <= sound["value_upper"] + 1e-6),
        "loss_within_certificate": bool(report["loss_upper"] <= sound["loss_bound"] + 1e-6),
        "T_inside_set": bool(np.all((T_set.lower - 1e-12 <= T_true)
                                    & (T_true <= T_set.upper + 1e-12))),
        "E_inside_set": truth_in_set(C_L, s["truth_samples"], E_set_D.lower, E_set_D.upper),
        "V_f_inside_naive": bool(naive["value_lower"] - 1e-6 <= v_f
                                 <= naive["value_upper"] + 1e-6),
        "loss_within_naive": bool(report["loss_upper"] <= naive["loss_bound"] + 1e-6),
        "T_inside_naive_set": bool(np.all((box.lower - 1e-12 <= T_true)
                                          & (T_true <= box.upper + 1e-12))),
        "E_inside_naive_set": truth_in_set(C_L, s["truth_samples"], E_L_lo, E_L_hi),
        # Decoding errors put counts into transitions the true model forbids.
        "counted_impossible_transitions": int(counts[T_true == 0].sum()),
        "max_abs_T_error": float(np.append(np.abs(estimate.T_hat - T_true)[visited], 0.0).max()),
        "max_abs_E_difference": float(np.max(np.abs(E_L - C_L))),
        # Joint against factored counts, side by side (item 4).
        "mean_T_set_width_on_support": float(np.mean((T_set.upper - T_set.lower)[support])),
        "factored_mean_T_set_width_on_support": float(np.mean(
            (T_set_f.upper - T_set_f.lower)[support])),
        "factored_max_abs_T_error": float(np.max(np.abs(T_hat_f - T_true))),
        "factored_T_inside_set": bool(np.all((T_set_f.lower - 1e-12 <= T_true)
                                             & (T_true <= T_set_f.upper + 1e-12))),
        "factored_V_f_inside_certificate": bool(
            factored["certificate"]["value_lower"] - 1e-6 <= v_f_f
            <= factored["certificate"]["value_upper"] + 1e-6),
    }
    report["truth_checks"] = checks
    full_labels = np.full(num_ids, -1)
    full_labels[persistent] = labels
    extras = {"demos": demos, "segmentation": segmentation, "fit": fit, "labels": full_labels,
              "counts": counts, "visits": estimate.visits}
    return report, extras


def plot_segmentation(demos, segmentation, labels, behaviours, *, truth: bool = True):
    """Learned segmentation in behaviour colours, above the true one when `truth`."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    n = len(behaviours)
    colours = (plt.get_cmap("tab10").colors[:n] if n <= 10
               else [plt.get_cmap("hsv")(i / n) for i in range(n)])
    cmap = ListedColormap(colours)
    N = demos.y.shape[0]
    fig, axes = plt.subplots(N, 1, figsize=(10, 1.0 * N + 0.8), squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        # Transient learned states (label -1) show as blank, like dropouts.
        learned_as_behaviour = np.where(demos.mask[i], labels[segmentation[i]], -1)
        rows = (np.stack([demos.behaviour[i], learned_as_behaviour]) if truth
                else learned_as_behaviour[None]).astype(float)
        rows[rows < 0] = np.nan
        ax.imshow(rows, aspect="auto", interpolation="nearest", cmap=cmap, vmin=-0.5,
                  vmax=len(behaviours) - 0.5)
        if truth:
            ax.set_yticks([0, 1], ["truth", "learned"])
        else:
            ax.set_yticks([0], ["learned"])
        ax.set_ylabel(f"seq {i}", rotation=0, ha="right", va="center")
        if i < N - 1:
            ax.set_xticks([])
    axes[-1, 0].set_xlabel("frame (120 Hz)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours]
    fig.legend(handles, behaviours, ncol=len(behaviours), loc="upper center", fontsize=8)
    fig.subplots_adjust(top=0.85)
    return fig


# Label-invariant per-draw statistics: R-hat across chains is meaningful for these (feature
# labels are exchangeable, so a per-label quantity can disagree between converged chains).
DIAGNOSTIC_STATS = ("num_active_states", "num_large_states", "obs_log_lik", "hamming_to_point",
                    "num_shared_features")


def mcmc_diagnostics(fit):
    """Trace and rank plots of the label-invariant statistics, their R-hat / ESS, and the
    acceptance rate of each move (:attr:`inference.gibbs.BPHMMResult.diagnostics`)."""
    import arviz as az
    import matplotlib.pyplot as plt

    names = list(DIAGNOSTIC_STATS)
    stats = fit.idata.sample_stats
    # A statistic with one value in every draw of every chain (e.g. all chains on the same
    # segmentation: hamming_to_point = 0) has no density or ranks to plot: its trace is drawn
    # by hand and its R-hat reported as NaN.
    constant = [n for n in names if np.ptp(np.asarray(stats[n])) == 0]
    varying = [n for n in names if n not in constant]
    diag = fit.diagnostics
    # One row per statistic: density and trace (arviz's trace plot), then its rank plot.
    fig, axes = plt.subplots(len(names), 3, figsize=(15, 2.6 * len(names)), squeeze=False)
    # Densities per chain, except for a float statistic that some chain holds constant (no
    # density to estimate there): its density is over all chains together.
    def chain_constant(n):
        values = np.asarray(stats[n])
        return not np.issubdtype(values.dtype, np.integer) and np.any(np.ptp(values, 1) == 0)

    for group, combined in (([n for n in varying if not chain_constant(n)], False),
                            ([n for n in varying if chain_constant(n)], True)):
        if group:
            rows = np.array([names.index(n) for n in group])
            az.plot_trace(az.InferenceData(posterior=stats[group]), var_names=group,
                          axes=axes[rows, :2], compact=True, combined=combined)
    if varying:
        az.plot_rank(az.InferenceData(posterior=stats[varying]), var_names=varying,
                     ax=axes[[names.index(n) for n in varying], 2])
    for name in constant:
        i = names.index(name)
        value = float(np.asarray(stats[name]).flat[0])
        axes[i, 0].text(0.5, 0.5, f"{name} = {value:g} in every draw of every chain",
                        ha="center", va="center", transform=axes[i, 0].transAxes)
        axes[i, 0].set_axis_off()
        axes[i, 1].plot(np.asarray(stats[name]).T)
        axes[i, 1].set_xlabel("draw")
        axes[i, 2].set_axis_off()
    for ax, name in zip(axes[:, 0], names):
        if name in varying:
            ax.set_title(f"{name}  (R-hat {diag['rhat'][name]:.3f}, "
                         f"ESS {diag['ess_bulk'][name]:.0f})", fontsize=9)
    fig.tight_layout()
    return fig, diag


def plot_report(report):
    import matplotlib.pyplot as plt

    cert, naive = report["certificate"], report["naive_certificate"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    ax = axes[0]
    names = ["V^f on true M", f"certificate\n(confidence {cert['confidence']:.2f})",
             "naive (decoded\nstates as true)", "V^g on true M\n[bounds]"]
    ax.errorbar([0], [report["V_f_true"]], fmt="o", color="C0")
    ax.vlines(1, cert["value_lower"], cert["value_upper"], color="C1", lw=6)
    ax.vlines(2, naive["value_lower"], naive["value_upper"], color="C7", lw=6)
    ax.vlines(3, report["V_g_true_lower"], report["V_g_true_upper"], color="C2", lw=6)
    ax.plot([3], [report["V_g_true_lower"]], "o", color="C2")
    ax.axhline(report["V_f_true"], color="C0", lw=0.5, ls=":")
    ax.set_xticks(range(4), names, fontsize=8)
    ax.set_ylabel(f"{report['horizon']}-step expected reward")
    ax.set_title("Planned policy on the true model")
    ax = axes[1]
    eps = [report["loss_upper"], cert["loss_bound"], naive["loss_bound"],
           report["certified_epsilon"].get("l1_model", np.nan),
           report["certified_epsilon"].get("hoeffding_model", np.nan),
           report["certified_epsilon_paper_theorem2"]]
    labels = ["measured loss\n(upper)", "certificate", "naive", "simulation\nlemma (L1)",
              "Theorem 2\n(Hoeffding,\njoint)", "Theorem 2\n(paper bound,\nper entry)"]
    eps = np.asarray(eps, float)
    finite = np.isfinite(eps)
    top = 10 * np.max(eps[finite], initial=1.0)
    heights = np.where(finite, np.maximum(eps, 1e-6), top)
    ax.bar(range(len(eps)), heights, color=["C0", "C1", "C7", "C3", "C4", "C5"],
           hatch=[None if f else "//" for f in finite])
    for i in np.flatnonzero(~finite):
        ax.text(i, top, "inf", ha="center", va="bottom", fontsize=7)
    ax.set_yscale("log")
    ax.set_ylim(top=top * 3)
    ax.set_xticks(range(len(eps)), labels, fontsize=7)
    ax.set_title(f"Loss and certified bounds (certificate at {cert['confidence']:.2f}; "
                 f"the rest at delta = {report['delta']})\n"
                 f"(hatched: infinite, {report['unvisited_pairs']} pairs never visited)",
                 fontsize=8)
    ax = axes[2]
    E_l = np.asarray(report["observation"]["E_learned"])
    im = ax.imshow(E_l, vmin=0, vmax=1, cmap="viridis")
    for (i, j), v in np.ndenumerate(E_l):
        ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=6,
                color="k" if v > 0.5 else "w")
    ax.set_title("E learned (rows: behaviours)")
    ax.set_xlabel("decoded behaviour")
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(f"Pipeline: {report['learned_num_states']} persistent states learned "
                 f"(truth {report['true_num_states']}), Hamming {report['hamming']:.3f}")
    fig.tight_layout()
    return fig


def print_table(report) -> None:
    cert, naive = report["certificate"], report["naive_certificate"]
    fact = report["factored"]["certificate"]
    checks = report.get("truth_checks", {})
    rows = [
        ("states learned / true", f"{report['learned_num_states']} / {report['true_num_states']}"),
        ("Hamming distance", f"{report['hamming']:.4f}"),
        ("epoch decoding accuracy", f"{report['epoch_decode_accuracy']:.4f}"),
        ("decoder error bound (calibration)", f"{cert['decoder_error_upper']:.4f}"),
        ("min diagonal of E learned",
         f"{np.min(np.diag(np.asarray(report['observation']['E_learned']))):.4f}"),
        ("max |T_hat - T| (visited)", f"{checks.get('max_abs_T_error', float('nan')):.4f}"),
        ("T inside the certificate's set", str(checks.get("T_inside_set"))),
        ("V^f on true model", f"{report['V_f_true']:.4f}"),
        ("V^g on true model (bounds)", f"[{report['V_g_true_lower']:.4f}, "
                                       f"{report['V_g_true_upper']:.4f}]"),
        ("loss (upper)", f"{report['loss_upper']:.4f}"),
        (f"certificate at {cert['confidence']:.2f} [V_lower, V_upper]",
         f"[{cert['value_lower']:.4f}, {cert['value_upper']:.4f}]"),
        ("certified loss bound", f"{cert['loss_bound']:.4f}"),
        ("naive [V_lower, V_upper]", f"[{naive['value_lower']:.4f}, "
                                     f"{naive['value_upper']:.4f}]"),
        ("factored counts: certificate",
         f"[{fact['value_lower']:.4f}, {fact['value_upper']:.4f}], loss bound "
         f"{fact['loss_bound']:.4f}"),
        ("mean T-set width, joint / factored",
         f"{checks.get('mean_T_set_width_on_support', float('nan')):.4f} / "
         f"{checks.get('factored_mean_T_set_width_on_support', float('nan')):.4f}"),
        ("certified eps, Theorem 2 (paper)", f"{report['certified_epsilon_paper_theorem2']:.4g}"),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"  {name.ljust(width)}  {value}")


def run(*, scale: str = "default", seed: int = 0, out_dir: Path = FIGURES,
        labels_path: Path | None = None, block_frames: int | None = None) -> dict:
    use_agg_backend()
    from inference.segmentation import normalised_hamming
    from models.driving import BEHAVIOURS

    report, extras = run_pipeline(scale=scale, seed=seed, labels_path=labels_path,
                                  out_dir=out_dir, block_frames=block_frames)
    demos, seg, fit = extras["demos"], extras["segmentation"], extras["fit"]
    per_seq = [normalised_hamming(demos.behaviour[i], seg[i], demos.mask[i])
               for i in range(seg.shape[0])]
    save_outputs(out_dir, "segmentation", {
        "num_states": report["learned_num_states"], "true_num_states": report["true_num_states"],
        "bphmm_num_states": report["bphmm_num_states"],
        "transient_states": report["transient_states"],
        "hamming": report["hamming"], "hamming_per_sequence": per_seq,
        "num_states_posterior": report["num_states_posterior"], "labels": report["labels"],
    }, plot_segmentation(demos, seg, extras["labels"], BEHAVIOURS))
    fig, diag = mcmc_diagnostics(fit)
    save_outputs(out_dir, "mcmc_diagnostics", {
        "num_chains": int(fit.idata.posterior.sizes["chain"]),
        "num_draws": int(fit.idata.posterior.sizes["draw"]),
        "statistics": list(DIAGNOSTIC_STATS),
        "rhat": {k: diag["rhat"][k] for k in DIAGNOSTIC_STATS},
        "ess_bulk": {k: diag["ess_bulk"][k] for k in DIAGNOSTIC_STATS},
        "acceptance": diag["acceptance"],
        # The point segmentation's chain, and why: each chain's mean collapsed log posterior.
        "point_from": fit.point_from, "point_chain": fit.point_chain,
        "chain_log_posterior_mean": fit.chain_log_posterior().mean(1).round(1).tolist(),
    }, fig)
    save_outputs(out_dir, "pipeline", report, plot_report(report))
    print_table(report)
    return report


# --------------------------------------------------------------------------- the user's data

DATA_COLUMNS = ("lane", "front", "action")
DATA_OUTPUTS = ("pipeline_data.json", "pipeline_data.pomdp", "pipeline_labels.json",
                "segmentation_data.png")
SKIPPED_TRUTH_STAGES = (
    {"stage": "hamming", "reason": "Hamming distance to the true behaviours needs the true "
                                   "segmentation; recordings have none"},
    {"stage": "epoch_decode_accuracy", "reason": "needs the true behaviour of each epoch"},
    {"stage": "measured_confusion", "reason": "E measured on true frames needs the true "
                                              "behaviours' frame distributions"},
    {"stage": "V_f_true", "reason": "V^f of the planned policy on the true model needs the "
                                    "true T, E and R"},
    {"stage": "V_g_true", "reason": "V^g (the optimum on the true model) needs the true model"},
    {"stage": "true_T_E_comparison", "reason": "max |T_hat - T|, coverage of the true T by the "
                                               "confidence set and |E_learned - E_true| need "
                                               "the true T and E"},
)


def load_rewards(path: Path, behaviours, num_actions: int) -> dict:
    """Read a rewards file: `{"behaviours": {name: {"clear": [r per action], "front": [...]}}}`.

    "clear" is the reward of each action when no vehicle is in front (front = 0), "front" when
    one is (front = 1). Every name of `behaviours` must be given, with `num_actions` finite
    numbers per list. Returns {name: float64 array [2, num_actions]} (row = front).
    """
    table = json.loads(Path(path).read_text())
    if not isinstance(table, dict) or not isinstance(table.get("behaviours"), dict):
        raise ValueError(f"{path}: expected an object with a 'behaviours' object, e.g. "
                         f'{{"behaviours": {{"name": {{"clear": [...], "front": [...]}}}}}}')
    rewards = {}
    for name in behaviours:
        entry = table["behaviours"].get(name)
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: no rewards for behaviour {name!r}")
        rows = []
        for key in ("clear", "front"):
            row = np.asarray(entry.get(key, []), dtype=np.float64)
            if row.shape != (num_actions,) or not np.all(np.isfinite(row)):
                raise ValueError(f"{path}: behaviours.{name}.{key} must be {num_actions} finite "
                                 f"numbers (one per action), got {entry.get(key)!r}")
            rows.append(row)
        rewards[name] = np.stack(rows)
    return rewards


def testbed_rewards(behaviours, num_actions: int) -> dict:
    """The testbed's reward table for testbed behaviour names, as `load_rewards` returns it."""
    from models import driving

    if num_actions != len(driving.ACTIONS):
        raise ValueError(f"the testbed's reward table has {len(driving.ACTIONS)} actions "
                         f"{driving.ACTIONS}, the data {num_actions}; pass --rewards")
    table = np.asarray(driving.TestbedConfig().reward_table, dtype=np.float64)
    return {name: table[driving.reward_category(driving.BEHAVIOURS.index(name), np.arange(2))]
            for name in behaviours}


def epochs_of(rec, epoch_frames: int, y):
    """Cut each sequence into epochs of `epoch_frames` frames (the last one padded, masked).

    Returns frames `[N, E, F, D]`, mask `[N, E, F]`, lane / front / action `[N, E]` taken at
    each epoch's first frame, and valid `[N, E]` (the first frame lies inside the sequence).
    """
    N, T, D = y.shape
    F = int(epoch_frames)
    E = -(-T // F)
    pad = E * F - T
    frames = np.pad(y, ((0, 0), (0, pad), (0, 0))).reshape(N, E, F, D)
    mask = np.pad(rec.mask, ((0, 0), (0, pad))).reshape(N, E, F)
    first = np.arange(E) * F
    valid = first[None, :] < np.asarray(rec.lengths)[:, None]
    cols = {name: np.where(valid, getattr(rec, name)[:, np.minimum(first, T - 1)], 0)
            for name in DATA_COLUMNS}
    return frames, mask & valid[..., None], cols["lane"], cols["front"], cols["action"], valid


def data_calibration(path: Path, standardiser, params, labels, num_behaviours: int,
                     epoch_frames: int, min_length: int, delta_observations: float) -> dict:
    """Labelled calibration from a recording with a `label` column (behaviour indices, in the
    order of the labels file's behaviours).

    Frames: every observed frame with a label, decoded by the robot's ML rule (-> the
    observation set's counts). Epochs: each sequence cut into epochs of `epoch_frames` frames;
    an epoch's label is the label of its last labelled observed frame (the pose held at the
    decision), decoded as the log's epochs are (-> the decoder's error bound). Epochs with no
    labelled observed frame are not used (their number is reported).
    """
    from inference import certificate
    from inference.observation import MISSING, ml_decode
    from inference.segmentation import decode_epochs
    from models.recordings import load_recordings

    cal = load_recordings(path, nan_policy="mask", num_labels=num_behaviours,
                          min_length=min_length)
    if cal.label is None:
        raise ValueError(f"{path}: a calibration recording needs a label column (behaviour "
                         f"index 0..{num_behaviours - 1} per frame)")
    if cal.y.shape[-1] != standardiser.mean.shape[-1]:
        raise ValueError(f"{path}: {cal.y.shape[-1]} value columns, the data has "
                         f"{standardiser.mean.shape[-1]}")
    y = np.asarray(standardiser.transform(cal.y))
    labelled = cal.mask & (cal.label >= 0)
    frame_obs = to_labels(np.asarray(ml_decode(y[labelled], params.mean, params.cov)), labels)
    frame_true = cal.label[labelled].astype(np.int32)
    keep = frame_obs != MISSING
    E_set = certificate.observation_confidence_set(frame_true[keep], frame_obs[keep],
                                                   num_behaviours, num_behaviours,
                                                   delta_observations)
    N, T, D = y.shape
    F = int(epoch_frames)
    E = T // F
    yy = np.where(cal.mask[..., None], y, 0.0)[:, :E * F].reshape(N, E, F, D)
    mm = labelled[:, :E * F].reshape(N, E, F)
    dec = np.stack([decode_epochs(yy[i], mm[i], params, rule=EPOCH_RULE)
                    for i in range(N)]).reshape(-1)
    mm = mm.reshape(N * E, F)
    has = mm.any(axis=1)
    last = F - 1 - np.argmax(mm[:, ::-1], axis=1)  # the epoch's last labelled frame
    epoch_true = cal.label[:, :E * F].reshape(N * E, F)[np.arange(N * E), last][has]
    epoch_true = epoch_true.astype(np.int32)
    epoch_dec = to_labels(dec[has], labels)
    ok = epoch_dec != MISSING
    return {"frames": (frame_true[keep], frame_obs[keep]), "E_set": E_set,
            "epochs": (epoch_true[ok], epoch_dec[ok]),
            "summary": {"file": str(path), "frames": int(keep.sum()),
                        "frames_per_behaviour": np.bincount(frame_true[keep],
                                                            minlength=num_behaviours),
                        "epochs": int(ok.sum()),
                        "epochs_without_label": int((~has).sum()),
                        "epoch_errors": int(np.sum(epoch_dec[ok] != epoch_true[ok]))}}


def run_data_pipeline(data_path: Path, *, scale: str = "default", seed: int = 0,
                      labels_path: Path | None = None, rewards_path: Path | None = None,
                      epoch_frames: int | None = None, out_dir: Path = FIGURES,
                      calibration_path: Path | None = None, block_frames: int | None = None):
    """The pipeline on recordings without truth; return (report, extras).

    Runs standardisation, the BP-HMM fit, labelling, the observation function, transition
    counts on the recording's own epochs, the PAC report, planning and the robust certificate;
    the stages that need the testbed's truth are listed in the report's "skipped". The POMDP
    lives on the behaviours (the labels' names) x lanes x front vehicle. With
    `calibration_path` (a recording with a `label` column) the sound certificate
    (`inference.certificate`) is computed; without it, only the naive one.
    """
    import jax

    from inference import certificate, pac, planning, robust
    from inference.observation import MISSING
    from inference.segmentation import decode_epochs
    from models import driving
    from models.pomdp import POMDP, product_observation, to_cassandra
    from models.recordings import load_recordings, standardise

    s = scale_settings(scale, block_frames)
    F = driving.TestbedConfig().epoch_frames if epoch_frames is None else int(epoch_frames)
    if F < 1:
        raise ValueError(f"--epoch-frames must be >= 1, got {F}")
    # A VAR(r) needs r + 1 blocks: r full blocks and at least one frame of the next.
    lags = s["ar_order"] if s["emission"] == "ar" else 0
    rec = load_recordings(data_path, nan_policy="mask", min_length=lags * s["block_frames"] + 1)
    missing = [name for name in DATA_COLUMNS if getattr(rec, name) is None]
    if missing:
        raise ValueError(f"{data_path}: the pipeline needs the columns {list(DATA_COLUMNS)}; "
                         f"missing: {missing}")
    keys = dict(zip(("fit", "obs", "plan"), jax.random.split(jax.random.PRNGKey(seed), 3)))
    t0 = [time.perf_counter()]
    out_dir = Path(out_dir)

    y, standardiser = standardise(rec.y, rec.mask)
    y = np.where(rec.mask[..., None], y, 0.0)
    inside = np.arange(y.shape[1])[None, :] < rec.lengths[:, None]
    nl = int(rec.lane[inside].max()) + 1
    na = int(rec.action[inside].max()) + 1
    ne = 2
    _stage(f"{rec.y.shape[0]} recordings loaded ({int(rec.mask.sum())} observed frames, "
           f"{nl} lanes, {na} actions)", t0)

    fit, bp_config, segmentation, num_ids, dwell, persistent = fit_states(
        keys["fit"], y, rec.mask, s, F)
    K_all, K = int(fit.num_states), len(persistent)
    transient = left_out_states(dwell, persistent)
    _stage(f"BP-HMM: {K_all} states ({K} persistent)", t0)

    if labels_path is not None:
        content = json.loads(Path(labels_path).read_text())
        # The designer's behaviour set and order (calibration labels index it): an explicit
        # "behaviours" list, else the labels' names in order of appearance.
        behaviours = list(content.get("behaviours") or dict.fromkeys(content["labels"].values()))
        if len(set(behaviours)) != len(behaviours):
            raise ValueError(f"{labels_path}: 'behaviours' lists a name twice: {behaviours}")
        labels = load_labels(labels_path, persistent, behaviours)
        label_source = str(labels_path)
    else:
        behaviours = [f"state{int(k)}" for k in persistent]  # one behaviour per state
        labels = np.arange(K)
        label_source = "one behaviour per persistent state"
        write_json(out_dir / "pipeline_labels.json", {
            "comment": "BP-HMM state (segmentation id) -> behaviour, for the persistent "
                       "states; edit and rerun with --labels this_file",
            "labels": {str(int(k)): behaviours[i] for i, k in enumerate(persistent)},
            "transient_states": [int(k) for k in transient]})
    used = [behaviours[int(b)] for b in labels]
    if rewards_path is not None:
        rewards = load_rewards(rewards_path, behaviours, na)
        reward_source = str(rewards_path)
    elif all(name in driving.BEHAVIOURS for name in behaviours):
        rewards = testbed_rewards(behaviours, na)
        reward_source = "testbed reward table (models.driving.reward_category)"
    else:
        raise ValueError(f"behaviours {sorted(set(behaviours) - set(driving.BEHAVIOURS))} are not "
                         f"the testbed's {driving.BEHAVIOURS}: pass --rewards FILE "
                         f'({{"behaviours": {{"<name>": {{"clear": [r per action], '
                         f'"front": [r per action]}}}}}})')

    params, E_D, E_D_lo, E_D_hi = observation_stage(keys["obs"], fit, bp_config, y, rec.mask,
                                                    segmentation, persistent, s["mc_samples"],
                                                    block_frames=s["block_frames"])
    nb = len(behaviours)
    share = np.array([np.mean(segmentation[rec.mask] == k) for k in persistent])
    E_L, E_L_lo, E_L_hi = (label_confusion(M, labels, share, nb) for M in (E_D, E_D_lo, E_D_hi))
    _stage("observation function", t0)

    frames, emask, lane, front, action, valid = epochs_of(rec, F, y)
    N, E = valid.shape
    decoded = to_labels(np.stack([decode_epochs(frames[i], emask[i], params, rule=EPOCH_RULE)
                                  for i in range(N)]), labels)
    decodable = valid & (decoded != MISSING)  # epochs with no observed frame are not counted
    if not decodable.any():
        raise ValueError(f"{data_path}: no epoch of {F} frames has an observed frame")
    S = nb * nl * ne
    states = pac.product_index(np.maximum(decoded, 0), lane, front, nl, ne)
    budget = certificate.split_budget(1.0 - DELTA)
    calibration = None
    if calibration_path is not None:
        calibration = data_calibration(calibration_path, standardiser, params, labels, nb, F,
                                       s["ar_order"] + 1, budget["observations"])
        p_bar, p_label = certificate.decoder_error_bound(*calibration["epochs"], nb,
                                                         budget["decoder"])
        counts, T_set, contamination = certificate.log_transition_confidence_set(
            states, action, decodable, nb, nl * ne, na, p_label,
            delta_transitions=budget["transitions"],
            delta_contamination=budget["contamination"])
    else:
        counts = np.asarray(pac.count_transitions(states, action, S, na, decodable))
    _stage(f"transitions counted ({int(counts.sum())} from {int(decodable.sum())} epochs)", t0)

    d_l, lane_l, env_l = pac.split_index(np.arange(S), nl, ne)
    R_l = np.stack([rewards[behaviours[d]][f] for d, f in zip(d_l, env_l)])  # [S, A]
    H, Rmax = s["horizon"], float(max(np.max(np.abs(R_l)), 1e-12))
    estimate, certified, problem1, box, T_hat = pac_stage(counts, H, Rmax)
    _stage("PAC report", t0)

    # Start distribution: the decoded state of each sequence's first decodable epoch.
    first = np.argmax(decodable, axis=1)
    starts = states[np.arange(N), first][decodable.any(axis=1)]
    b0_l = np.bincount(starts, minlength=S).astype(np.float64)
    b0_l /= b0_l.sum()
    E_full = product_observation(E_L, nl, ne)
    state_names = tuple(f"{behaviours[d]}_lane{lane_}_{'front' if f else 'clear'}"
                        for d, lane_, f in zip(d_l, lane_l, env_l))
    learned = POMDP(T=T_hat, E=E_full, R=R_l, b0=b0_l, state_names=state_names,
                    action_names=tuple(f"a{a}" for a in range(na)),
                    obs_names=tuple(f"o_{name}" for name in state_names))
    plan = planning.optimal_policy(learned, H, "point_based", key=keys["plan"],
                                   num_beliefs=s["num_beliefs"], **PLAN_SEARCH)
    graph = robust.policy_graph_from_alpha_policy(plan.policy)
    naive = naive_certificate(graph, box, E_L_lo, E_L_hi, R_l, b0_l, H, nl, ne)
    skipped = [dict(entry) for entry in SKIPPED_TRUTH_STAGES]
    if calibration is None:
        sound = None
        skipped.append({"stage": "certificate", "reason": "the sound certificate bounds the "
                        "decoder's errors from labelled calibration frames: pass "
                        "--calibration FILE (a recording with a label column); the naive "
                        "certificate treats decoded states as true and is no guarantee"})
    else:
        sound = certify_stage(graph, T_set, calibration["E_set"], R_l, b0_l, H, nl, ne,
                              budget, plan.upper - plan.value, T_hat)
        sound.update(decoder_error_upper=p_bar, decoder_error_upper_per_behaviour=p_label,
                     contamination_max=int(contamination.max(initial=0)),
                     calibration=calibration["summary"])
    _stage(f"planned: value {plan.value:.3f} (upper {plan.upper:.3f}); certificate", t0)

    pomdp_path = write_text(out_dir / "pipeline_data.pomdp", to_cassandra(learned))
    report = {
        "data": str(data_path), "scale": scale, "seed": seed, "horizon": H, "delta": DELTA,
        "reward_max": Rmax, "reward_source": reward_source, "block_frames": s["block_frames"],
        "sequence_effects": s["sequence_effects"], "num_sequences": int(N),
        "observed_frames": int(rec.mask.sum()),
        "epoch_frames": F, "num_lanes": nl, "num_lanes_source": "max lane in the data + 1",
        "num_actions": na, "num_actions_source": "max action in the data + 1",
        "learned_num_states": K, "bphmm_num_states": K_all,
        "transient_states": {str(int(k)): {
            "mean_dwell_frames": float(dwell[k]),
            "frame_share": float(np.mean(segmentation[rec.mask] == k))} for k in transient},
        "num_states_posterior": {str(k): float(v) for k, v in fit.num_states_posterior.items()},
        "persistent_states": [int(k) for k in persistent],
        "behaviours": list(behaviours), "labels": used, "label_source": label_source,
        "pomdp": {"num_states": S, "num_actions": na, "num_obs": int(E_full.shape[-1]),
                  "state_space": "behaviours x lanes x front vehicle",
                  "file": pomdp_path.name, "start": "first decodable epoch of each sequence"},
        "num_epochs": int(valid.sum()), "decoded_epochs": int(decodable.sum()),
        "num_transitions": int(counts.sum()),
        "unvisited_pairs": int(estimate.unvisited.sum()), "num_pairs": int(estimate.unvisited.size),
        "unvisited_rows_planned_as": "uniform", "confidence_set": box.method + " + Bonferroni",
        "min_visits": int(estimate.visits.min()),
        "median_visits": float(np.median(estimate.visits)),
        "observation": {"mc_samples_per_state": s["mc_samples"], "E_learned": E_L,
                        "E_learned_states": E_D},
        "certified_epsilon_paper_theorem2": certified.epsilon["paper"],
        "certified_epsilon": dict(certified.epsilon),
        "samples_missing_for_epsilon_1": dict(problem1.total_missing),
        "V_f_learned_model": float(plan.value), "V_learned_model_upper": float(plan.upper),
        "certificate": sound, "naive_certificate": naive,
        "skipped": skipped,
    }
    write_json(out_dir / "pipeline_data.json", report)
    full_labels = np.full(num_ids, -1)
    full_labels[persistent] = labels
    extras = {"rec": rec, "segmentation": segmentation, "labels": full_labels,
              "behaviours": behaviours, "counts": counts, "pomdp": learned}
    return report, extras


def print_data_table(report) -> None:
    """The short summary of a run on recordings."""
    pomdp, naive, cert = report["pomdp"], report["naive_certificate"], report["certificate"]
    sound = [] if cert is None else [
        (f"certificate at {cert['confidence']:.2f} [V_lower, V_upper]",
         f"[{cert['value_lower']:.4f}, {cert['value_upper']:.4f}]"),
        ("certified loss bound", f"{cert['loss_bound']:.4f}"),
        ("decoder error bound (calibration)", f"{cert['decoder_error_upper']:.4f}")]
    rows = [
        ("states learned (persistent / all)",
         f"{report['learned_num_states']} / {report['bphmm_num_states']}"),
        ("POMDP |S|, |A|, |O|", f"{pomdp['num_states']}, {pomdp['num_actions']}, "
                                f"{pomdp['num_obs']}"),
        ("epochs decoded / transitions", f"{report['decoded_epochs']} / "
                                         f"{report['num_transitions']}"),
        ("unvisited (s, a) pairs", f"{report['unvisited_pairs']} / {report['num_pairs']}"),
        ("value on the learned model", f"{report['V_f_learned_model']:.4f} "
                                       f"(upper {report['V_learned_model_upper']:.4f})"),
        ("naive [V_lower, V_upper]", f"[{naive['value_lower']:.4f}, "
                                     f"{naive['value_upper']:.4f}]"),
        ("certified eps, Theorem 2 (paper)", f"{report['certified_epsilon_paper_theorem2']:.4g}"),
        *sound,
        ("skipped", ", ".join(e["stage"] for e in report["skipped"])),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"  {name.ljust(width)}  {value}")


def run_data(data_path: Path, *, scale: str = "default", seed: int = 0, out_dir: Path = FIGURES,
             labels_path: Path | None = None, rewards_path: Path | None = None,
             epoch_frames: int | None = None, calibration_path: Path | None = None,
             block_frames: int | None = None) -> dict:
    """`run_data_pipeline`, then the segmentation figure and the table; return the report."""
    use_agg_backend()
    report, extras = run_data_pipeline(data_path, scale=scale, seed=seed,
                                       labels_path=labels_path, rewards_path=rewards_path,
                                       epoch_frames=epoch_frames, out_dir=out_dir,
                                       calibration_path=calibration_path,
                                       block_frames=block_frames)
    save_figure(plot_segmentation(extras["rec"], extras["segmentation"], extras["labels"],
                                  extras["behaviours"], truth=False),
                Path(out_dir) / "segmentation_data.png")
    print_data_table(report)
    return report


def main(argv=None):
    def data_options(parser):
        parser.add_argument("--labels", type=Path, default=None,
                            help="JSON mapping learned state -> behaviour "
                                 "(see pipeline_labels.json)")
        parser.add_argument("--data", type=Path, default=None,
                            help="run on these recordings (.csv / .npz, models.recordings "
                                 "format, with lane, front and action columns) instead of "
                                 "the testbed; stages that need the truth are skipped")
        parser.add_argument("--rewards", type=Path, default=None,
                            help='with --data: JSON {"behaviours": {name: {"clear": [r per '
                                 'action], "front": [r per action]}}}')
        parser.add_argument("--calibration", type=Path, default=None,
                            help="with --data: a labelled recording (label column: behaviour "
                                 "index in the labels file's order) for the sound certificate")
        parser.add_argument("--epoch-frames", type=int, default=None,
                            help="with --data: frames per decision epoch (default: the "
                                 "testbed's epoch_frames)")
        parser.add_argument("--block-frames", type=int, default=None,
                            help="average blocks of this many frames before the BP-HMM fit "
                                 "(default: the scale's block_frames; 1 fits the frames)")

    args = parse_args(__doc__.splitlines()[0], argv, data_options)
    if args.data is None:
        for name in ("rewards", "epoch_frames", "calibration"):
            if getattr(args, name) is not None:
                raise SystemExit(f"--{name.replace('_', '-')} needs --data")
        run(scale=args.scale, seed=args.seed, out_dir=args.out_dir, labels_path=args.labels,
            block_frames=args.block_frames)
    else:
        run_data(args.data, scale=args.scale, seed=args.seed, out_dir=args.out_dir,
                 labels_path=args.labels, rewards_path=args.rewards,
                 epoch_frames=args.epoch_frames, calibration_path=args.calibration,
                 block_frames=args.block_frames)


if __name__ == "__main__":
    main()
