"""Decoders of the persistent states: one Gaussian per state (for a new driver, or moved to
the session's driver), the ML rule's confusion matrix E, and E read through the labels."""

from __future__ import annotations

import numpy as np

from inference.pipeline.settings import check_block_frames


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
    params = learned_gaussians(fit, bp_config, y, mask, segmentation, persistent,
                               block_frames=block_frames)
    return params, *ml_confusion(key, params, mc_samples)


def ml_confusion(key, params, mc_samples: int):
    """The ML rule's confusion matrix among `params`' Gaussians by Monte Carlo (the paper's
    observation function), with simultaneous intervals: (E, lower, upper) `[K, K]` float64."""
    from inference.observation import observation_matrix

    obs = observation_matrix(key, params.mean, params.cov, mc_samples, simultaneous="matrix")
    return tuple(np.asarray(a, np.float64) for a in (obs.probs, obs.simultaneous_lower,
                                                     obs.simultaneous_upper))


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
