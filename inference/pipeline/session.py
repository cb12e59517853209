"""A session's log: epochs decoded, counted per action, with the decoder's error bounds from
annotated epochs (or a labelled calibration recording)."""

from __future__ import annotations

import math

import numpy as np

from inference.pipeline.decoders import driver_adapted_gaussians, to_labels
from inference.pipeline.settings import EPOCH_RULE


def session_stage(log, calibration, standardiser, params, labels, num_behaviours: int,
                  num_lanes: int, num_env: int, num_actions: int, budget: dict, *,
                  adapt_epochs: int, known=None, pool=None, decode=None) -> dict:
    """A session's decoded log, the counting decoder's confusion bounds and the transition set.

    calibration: the same driver's annotated calibration epochs (`behaviour`, `switch`,
    `frames`, `mask`, e.g. `models.driving.calibration_session`). Its first `adapt_epochs`
    adapt the decoder to the driver (:func:`driver_adapted_gaussians`; 0: the learned Gaussians
    as they are), the rest bound the adapted decoder's error and pair-confusion rates per
    stratum, held or entered by a switch (`inference.certificate.confusion_bounds`), so the
    decoder is fixed before the epochs that bound it. Every epoch is decoded from its own
    frames (`decode_epochs(rule=EPOCH_RULE)`: the pose held at the epoch's end). The set is the
    log's (`inference.certificate.log_transition_confidence_set` with per-row slack; `known`
    and `pool` as there).

    The observation set is this driver's too: the robot observes the epoch's last frame through
    the paper's ML rule with the Gaussians adapted to the driver (the new-driver Gaussians can
    misread a whole behaviour of one driver), and each calibration epoch after the lead-in
    whose last frame is observed gives one (travel between poses ends inside an epoch, so it
    is a settled pose, held or switched to), with the budget's "observations" share
    (`inference.certificate.observation_confidence_set`).

    decode: None (decode the log's frames), or a function of the adapted decoder's Gaussians
    returning the log's decoded behaviours (e.g. drawn from a measured confusion, for logs too
    long to render: `experiments/certificate_coverage.py`).
    """
    from inference import certificate, pac
    from inference.observation import MISSING
    from inference.segmentation import decode_epochs

    adapt = int(adapt_epochs)
    if not 0 <= adapt < len(calibration.behaviour):
        raise ValueError(f"adapt_epochs must be in 0..{len(calibration.behaviour) - 1} (the "
                         f"calibration's epochs), got {adapt_epochs}")
    cal_frames = standardiser.transform(calibration.frames)
    if adapt > 0:
        params = driver_adapted_gaussians(cal_frames[:adapt], calibration.mask[:adapt],
                                          calibration.behaviour[:adapt], params, labels)
    E_set = certificate.observation_confidence_set(
        *last_frame_observations(cal_frames[adapt:], calibration.mask[adapt:],
                                 calibration.behaviour[adapt:], params, labels),
        num_behaviours, num_behaviours, budget["observations"])
    cal_decoded = to_labels(decode_epochs(cal_frames[adapt:], calibration.mask[adapt:],
                                          params, rule=EPOCH_RULE), labels)
    cal_ok = cal_decoded != MISSING
    cal_true = calibration.behaviour[adapt:][cal_ok]
    stratum = calibration.switch[adapt:][cal_ok].astype(np.int64)
    bounds = certificate.confusion_bounds(cal_true, cal_decoded[cal_ok], num_behaviours,
                                          budget["decoder"], stratum=stratum, num_strata=2)
    if decode is None:
        decoded = to_labels(decode_epochs(standardiser.transform(log.frames), log.mask, params,
                                          rule=EPOCH_RULE), labels)
    else:
        decoded = np.asarray(decode(params), np.int32)
    decodable = decoded != MISSING  # epochs with no observed frame are not counted
    states = pac.product_index(np.maximum(decoded, 0), log.lane, log.front, num_lanes, num_env)
    counts, T_set, slack = certificate.log_transition_confidence_set(
        states, log.actions, decodable, num_behaviours, num_lanes * num_env, num_actions,
        bounds, delta_transitions=budget["transitions"],
        delta_contamination=budget["contamination"], known=known, pool=pool)
    return {"decoded": decoded, "decodable": decodable, "states": states, "bounds": bounds,
            "p_bar": float(bounds.error_upper.max()), "p_label": bounds.error_upper,
            "counts": counts, "T_set": T_set, "contamination": slack, "params": params,
            "E_set": E_set,
            "adapted_epochs": adapt,
            "calibration_epochs_per_stratum": bounds.trials,
            "calibration_errors": int(np.sum(cal_decoded[cal_ok] != cal_true))}


def last_frame_observations(frames, mask, behaviour, params, labels):
    """(true behaviour, observed behaviour) of each epoch whose last frame is observed: the ML
    rule (`inference.observation.ml_decode`) on that frame, read through the labels. Not the
    last *observed* frame: after a dropout that can be a frame of the travel from the previous
    pose, and the observation would depend on more than the state entered (A3); dropouts do
    not depend on the state, so leaving those epochs out biases nothing.
    frames `[E, F, D]` in the model's units, mask `[E, F]`, behaviour `[E]`."""
    from inference.observation import ml_decode

    frames, mask = np.asarray(frames), np.asarray(mask)
    has = mask[:, -1]
    y = frames[has, -1]
    observed = to_labels(np.asarray(ml_decode(y, params.mean, params.cov)), labels)
    return np.asarray(behaviour)[has].astype(np.int32), observed


def calibration_epochs_needed(error_rate: float, upper: float, delta: float, *,
                              num_bounds: int = 1) -> int:
    """Annotated epochs a stratum needs for its one-sided Clopper-Pearson bound to be <=
    `upper` when its decoder errs at `error_rate` (errors at their expected number, rounded up),
    at `delta / num_bounds` (the Bonferroni share of one bound). What a user plans a
    calibration session with (`inference.certificate.confusion_bounds` uses 2 K per family of
    K labels and two strata)."""
    from inference.certificate import _cp_upper

    if not 0.0 <= error_rate < upper <= 1.0:
        raise ValueError(f"need 0 <= error_rate < upper <= 1, got {error_rate}, {upper}")
    tail = float(delta) / int(num_bounds)
    n = 1
    while _cp_upper(math.ceil(error_rate * n), n, tail) > upper:
        n *= 2
    lo, hi = n // 2, n
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if _cp_upper(math.ceil(error_rate * mid), mid, tail) <= upper else (
            mid, hi)
    return int(hi)


DATA_COLUMNS = ("lane", "front", "action")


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


def data_calibration(calibration, standardiser, params, labels, num_behaviours: int,
                     epoch_frames: int, min_length: int, delta_observations: float) -> dict:
    """Labelled calibration from a recording with a `label` column (behaviour indices, in the
    order of the labels file's behaviours).

    Each sequence is cut into epochs of `epoch_frames` frames. Frames: the last frame of each
    epoch, when it is observed and labelled, decoded by the robot's ML rule (-> the observation
    set's counts; one frame an epoch, as the robot observes, and frames far enough apart for
    the interval's independence to be nearer the truth than consecutive frames). Epochs:
    an epoch's label is the label of its last labelled observed frame (the pose held at the
    decision), decoded as the log's epochs are (-> the decoder's confusion bounds, per stratum:
    held, or entered by a switch / after an unlabelled epoch). Epochs with no labelled observed
    frame are not used (their number is reported).
    """
    from inference import certificate
    from inference.observation import MISSING
    from inference.segmentation import decode_epochs
    from models.recordings import Recordings, check_recordings, load_recordings

    options = dict(nan_policy="mask", num_labels=num_behaviours, min_length=min_length)
    if isinstance(calibration, Recordings):
        path = "in-memory calibration"
        cal = check_recordings(calibration, name=path, **options)
    else:
        path = str(calibration)
        cal = load_recordings(calibration, **options)
    if cal.label is None:
        raise ValueError(f"{path}: a calibration recording needs a label column (behaviour "
                         f"index 0..{num_behaviours - 1} per frame)")
    if cal.y.shape[-1] != standardiser.mean.shape[-1]:
        raise ValueError(f"{path}: {cal.y.shape[-1]} value columns, the data has "
                         f"{standardiser.mean.shape[-1]}")
    y = np.asarray(standardiser.transform(cal.y))
    labelled = cal.mask & (cal.label >= 0)
    N, T, D = y.shape
    F = int(epoch_frames)
    E = T // F
    yy = np.where(cal.mask[..., None], y, 0.0)[:, :E * F].reshape(N, E, F, D)
    mm = labelled[:, :E * F].reshape(N, E, F)
    frame_true, frame_obs = last_frame_observations(
        yy.reshape(N * E, F, D), mm.reshape(N * E, F),
        cal.label[:, :E * F].reshape(N * E, F)[:, -1], params, labels)
    keep = frame_obs != MISSING
    E_set = certificate.observation_confidence_set(frame_true[keep], frame_obs[keep],
                                                   num_behaviours, num_behaviours,
                                                   delta_observations)
    dec = np.stack([decode_epochs(yy[i], mm[i], params, rule=EPOCH_RULE)
                    for i in range(N)]).reshape(-1)
    mm = mm.reshape(N * E, F)
    has = mm.any(axis=1)
    last = F - 1 - np.argmax(mm[:, ::-1], axis=1)  # the epoch's last labelled frame
    epoch_label = cal.label[:, :E * F].reshape(N * E, F)[np.arange(N * E), last]
    epoch_label = np.where(has, epoch_label, -1).reshape(N, E)
    # Stratum: 1 where the label differs from the previous epoch's, or that is not known (a
    # sequence's first epoch, an epoch after one without labels): switch epochs err more.
    switch = np.ones((N, E), bool)
    switch[:, 1:] = (epoch_label[:, 1:] != epoch_label[:, :-1]) | (epoch_label[:, :-1] < 0)
    epoch_true = epoch_label.reshape(-1)[has].astype(np.int32)
    epoch_stratum = switch.reshape(-1)[has].astype(np.int64)
    epoch_dec = to_labels(dec[has], labels)
    ok = epoch_dec != MISSING
    return {"frames": (frame_true[keep], frame_obs[keep]), "E_set": E_set,
            "epochs": (epoch_true[ok], epoch_dec[ok]), "strata": epoch_stratum[ok],
            "summary": {"file": path, "frames": int(keep.sum()),
                        "frames_per_behaviour": np.bincount(frame_true[keep],
                                                            minlength=num_behaviours),
                        "epochs": int(ok.sum()),
                        "epochs_per_stratum": {"held": int(np.sum(epoch_stratum[ok] == 0)),
                                               "switch": int(np.sum(epoch_stratum[ok] == 1))},
                        "epochs_without_label": int((~has).sum()),
                        "epoch_errors": int(np.sum(epoch_dec[ok] != epoch_true[ok]))}}
