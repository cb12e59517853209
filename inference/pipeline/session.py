"""A session's log: epochs decoded, counted per action, with the decoder's error bounds from
annotated epochs (or a labelled calibration recording)."""

from __future__ import annotations

import numpy as np

from inference.pipeline.decoders import driver_adapted_gaussians, to_labels
from inference.pipeline.settings import EPOCH_RULE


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

    Frames: every observed frame with a label, decoded by the robot's ML rule (-> the
    observation set's counts). Epochs: each sequence cut into epochs of `epoch_frames` frames;
    an epoch's label is the label of its last labelled observed frame (the pose held at the
    decision), decoded as the log's epochs are (-> the decoder's error bound). Epochs with no
    labelled observed frame are not used (their number is reported).
    """
    from inference import certificate
    from inference.observation import MISSING, ml_decode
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
            "summary": {"file": path, "frames": int(keep.sum()),
                        "frames_per_behaviour": np.bincount(frame_true[keep],
                                                            minlength=num_behaviours),
                        "epochs": int(ok.sum()),
                        "epochs_without_label": int((~has).sum()),
                        "epoch_errors": int(np.sum(epoch_dec[ok] != epoch_true[ok]))}}
