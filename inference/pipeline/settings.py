"""The pipeline's settings: the scale presets, the confidence level, the epoch rule, the
planner's search caps and the certificate's assumptions."""

from __future__ import annotations

import time

SCALES = ("tiny", "default", "paper")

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
     "function": "inference.planning.robust.robust_policy_value",
     "output": "V^f_M, V^g_M, loss, bounds"},
)

SCALE_SETTINGS = {
    # emission family (VAR order, used only by "ar"), frames per block averaged before the fit, the
    # concentration of the drivers' offsets (BPHMMConfig.sequence_effects), sequences x frames,
    # truncation, sweeps, chains (over-dispersed starts), MC draws per state, logged epochs,
    # horizon, and a scripted calibration
    # session of the log's driver: `adapt_epochs` that adapt the decoder, then at least
    # `calibration_per_stratum` annotated epochs of each behaviour held and entered by a switch
    # (`models.driving.calibration_session`). Gaussian emissions on 12-frame block averages (10 Hz,
    # as the published BP-AR-HMM motion-capture experiments, Fox et al. 2009 / 2014, Hughes et al.
    # 2012), with sequence offsets of the means (recordings of different people) whose concentration
    # is chosen from the data (select_sequence_effects: leave-one-demonstrator-out held-out log
    # predictive over `sequence_effects_candidates`, None = no offsets, each fold `select_sweeps`
    # warmup and kept sweeps of one chain), and two re-splits a sweep (chosen by the chains'
    # collapsed log posteriors); the measurements behind each choice are in docs/scale_settings.md.
    "tiny": dict(emission="gaussian", ar_order=1, block_frames=12, sequence_effects="select",
                 sequence_effects_candidates=(None, 0.2), select_sweeps=(10, 10),
                 num_sequences=2,
                 num_frames=6000, num_features=10, num_warmup=20, num_samples=15,
                 num_chains=2, mc_samples=20_000, truth_samples=20_000, num_epochs=3000,
                 horizon=3, num_beliefs=32, adapt_epochs=250,
                 calibration_per_stratum=100),
    "default": dict(emission="gaussian", ar_order=1, block_frames=12, sequence_effects="select",
                    sequence_effects_candidates=(None, 0.05, 0.2, 1.0), select_sweeps=(150, 150),
                    num_sequences=4, num_resplits=2,
                    num_frames=14000, num_features=30, num_warmup=300, num_samples=300,
                    num_chains=4, mc_samples=10**6, truth_samples=200_000, num_epochs=40_000,
                    horizon=8, num_beliefs=128,
                    adapt_epochs=1000, calibration_per_stratum=500),
    "paper": dict(emission="gaussian", ar_order=1, block_frames=12, sequence_effects="select",
                  sequence_effects_candidates=(None, 0.05, 0.2, 1.0), select_sweeps=(300, 300),
                  num_sequences=4, num_resplits=2,
                  num_frames=14000, num_features=30, num_warmup=2000, num_samples=2000,
                  num_chains=4, mc_samples=10**6, truth_samples=10**6, num_epochs=200_000,
                  horizon=20, num_beliefs=256,
                  adapt_epochs=5000, calibration_per_stratum=2000),
}


DELTA = 0.95  # confidence level (the paper's convention)


# Epochs are decoded by the pose held at their end: with 0.4 s of travel in a 0.5 s epoch,
# summing a switch epoch's frames decodes the previous pose (measured on the testbed with the
# oracle decoder: 6.7-9.4% of epochs wrong, 36-41% at switches; "end": 0.4-3.5%). Each epoch
# is decoded from its own frames ("epoch_end"), so that the counting decoder's errors do not
# come in runs (a path through the whole session carries one error to the next epochs);
# measured on a 20,000-epoch testbed session with the adapted decoder: 0.69% of epochs wrong
# (0.38% held, 2.1% at switches), lag-1 autocorrelation of the errors 0.067 ("end": 0.58%,
# 0.038; it is not the path that makes them correlate but the driver's wobble).
EPOCH_RULE = "epoch_end"


# The bound-guided belief search, capped: with the realistic profile's observation noise the
# search on the 60-state true model ran past 9 minutes at the planner's defaults (2048
# beliefs, 30 rounds); the gap left is reported (V_g bounds, planner_gap).
PLAN_SEARCH = {"max_beliefs": 512, "search_rounds": 8}


CERTIFICATE_ASSUMPTIONS = (
    "A1: the true states form a controlled Markov chain; actions depend on the past only",
    "A2: given the states, each epoch is decoded from its own frames and errs independently of "
    "the other epochs, with per-pair confusion rates at most the calibration's bounds in its "
    "stratum (held or entered by a switch); missing frames do not depend on the states; the "
    "decoder is fixed (adapted to the driver) before the calibration epochs that bound it",
    "A3: the robot's observation (the ML rule on an epoch's last frame) depends only on the "
    "state entered, with the law of the session driver's calibration epochs",
    "A4: the labels (learned state -> behaviour) are fixed before the log",
    "A5 (declared structure): the lane and front-vehicle dynamics are the designer's, and the "
    "driver's next behaviour does not depend on the lane (human factor pooled over lanes)",
)


def check_scale(scale: str) -> str:
    """`scale` if it names a preset of `SCALE_SETTINGS`, else a ValueError naming the choices."""
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {SCALES}, got {scale!r}")
    return scale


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


def report_stage(name: str, t0: list) -> None:
    """Print a stage's progress line with the seconds since the last one (`t0[0]`, reset)."""
    now = time.perf_counter()
    print(f"  pipeline: {name} (+{now - t0[0]:.1f} s)", flush=True)
    t0[0] = now
