"""Segmentations: label matching, Hamming distance, dwell times and epoch decoding.

A segmentation is an int array `z[N, T]` of state labels with a bool `mask[N, T]` of the frames
that count (CONTRIBUTING.md, "Arrays"). Labels are arbitrary, so every comparison first matches
them one to one by the Hungarian method on frame overlap (`overlap`).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike, Bool, Float, Int
from scipy.optimize import linear_sum_assignment

__all__ = [
    "decode_epochs",
    "label_states",
    "match_labels",
    "mean_dwell",
    "normalised_hamming",
    "overlap",
    "relabel_first_appearance",
]


def overlap(a, b, num_a: int, num_b: int) -> np.ndarray:
    """`C[i, j]` = number of frames labelled i in `a` and j in `b` (1-d int arrays)."""
    a, b = np.asarray(a), np.asarray(b)
    for name, x, num in (("a", a, num_a), ("b", b, num_b)):
        if x.size and (x.min() < 0 or x.max() >= num):
            bad = int(np.argmax((x < 0) | (x >= num)))
            raise ValueError(f"{name}[{bad}] = {int(x[bad])} is not a label in [0, {num})")
    conf = np.zeros((num_a, num_b), np.int64)
    np.add.at(conf, (a, b), 1)
    return conf


def normalised_hamming(z_true, z_est, mask=None) -> float:
    """Normalised Hamming distance after optimal one-to-one label matching (Hungarian).

    Args: z_true, z_est int [N, T] (or any matching shapes); mask bool of the same shape
    (frames to score; default all). Labels of either side left without a partner count as
    errors. Returns a float in [0, 1].
    """
    a = np.asarray(z_true).astype(np.int64)
    b = np.asarray(z_est).astype(np.int64)
    if a.shape != b.shape:
        raise ValueError(f"z_true {a.shape} and z_est {b.shape} must have the same shape")
    m = np.ones(a.shape, bool) if mask is None else np.asarray(mask, bool)
    if m.shape != a.shape:
        raise ValueError(f"mask {m.shape} must have the shape of z {a.shape}")
    a, b = a[m], b[m]
    if a.size == 0:
        raise ValueError("normalised_hamming: no frame to score (mask is all False)")
    if a.min() < 0 or b.min() < 0:
        raise ValueError("labels must be non-negative integers")
    _, a = np.unique(a, return_inverse=True)
    _, b = np.unique(b, return_inverse=True)
    conf = overlap(a, b, a.max() + 1, b.max() + 1)
    rows, cols = linear_sum_assignment(-conf)
    return float(1.0 - conf[rows, cols].sum() / a.size)


def relabel_first_appearance(z, mask=None):
    """Relabel states 0..K-1 in order of first appearance (sequence by sequence, frame order).

    Observed frames (mask True) are scanned first; labels seen only at masked frames follow.
    Returns (relabelled z [same shape], original labels [K] in the new order).
    """
    z = np.asarray(z)
    m = np.ones(z.shape, bool) if mask is None else np.asarray(mask, bool)
    order = []
    for values in (z[m], z[~m]):
        _, first = np.unique(values, return_index=True)
        for lab in values[np.sort(first)]:
            if lab not in order:
                order.append(lab)
    lookup = {lab: new for new, lab in enumerate(order)}
    out = np.vectorize(lookup.get, otypes=[np.int32])(z) if z.size else z.astype(np.int32)
    return out, np.asarray(order, dtype=np.int64)


def label_states(segmentation, truth, mask, num_learned, num_true):
    """Learned state -> behaviour by the Hungarian method on frame overlap.

    Learned states left unmatched (when there are more learned states than behaviours) take the
    behaviour they overlap most. Returns int[num_learned].
    """
    conf = overlap(segmentation[mask], truth[mask], num_learned, num_true)
    rows, cols = linear_sum_assignment(-conf)
    labels = conf.argmax(axis=1)
    labels[rows] = cols
    return labels


def mean_dwell(segmentation: Int[ArrayLike, "N T"], mask: Bool[ArrayLike, "N T"],
               num_states: int) -> Float[np.ndarray, " K"]:
    """Mean run length of each state over the observed frames of z[N, T]; 0 for unused states.

    Runs are counted on each sequence's observed frames only, so imputed values at dropouts
    and padding never count, and a dropout inside a run does not split it.
    """
    total = np.zeros(num_states)
    runs = np.zeros(num_states)
    for z_seq, m_seq in zip(np.asarray(segmentation), np.asarray(mask)):
        z = z_seq[m_seq]
        if z.size == 0:
            continue
        starts = np.flatnonzero(np.r_[True, z[1:] != z[:-1]])
        lengths = np.diff(np.r_[starts, z.size])
        np.add.at(total, z[starts], lengths)
        np.add.at(runs, z[starts], 1)
    return np.where(runs > 0, total / np.maximum(runs, 1), 0.0)


def match_labels(z, point_labels, mask, num_feat: int) -> np.ndarray:
    """Feature -> label of a reference segmentation, one to one (Hungarian on frame overlap).

    `z` uses features 0..num_feat-1; features matched to no label (or overlapping none) get -1.
    Returns int32[num_feat].
    """
    num_labels = int(point_labels[mask].max()) + 1
    conf = overlap(z[mask], point_labels[mask], num_feat, num_labels)
    rows, cols = linear_sum_assignment(-conf)
    out = np.full(num_feat, -1, np.int32)
    keep = conf[rows, cols] > 0
    out[rows[keep]] = cols[keep]
    return out


def decode_epochs(y: Float[ArrayLike, "E F D"], mask: Bool[ArrayLike, "E F"],
                  params, *, rule: str = "sum", stay: float | None = None,
                  ) -> Int[np.ndarray, " E"]:
    """State of each epoch from its frames.

    rule "sum": the state maximising the epoch's summed frame log-likelihood. rule "end": the
    epochs are one continuous recording; the most probable frame path of a sticky chain
    (self-transition `stay`, default 1 - 1 / F: runs of an epoch on average; uniform
    elsewhere) is read at each epoch's last frame, the pose the driver holds when the decision
    is made. "end" is what a switch epoch needs when travel between poses takes most of the
    epoch: its summed frames belong mostly to the previous pose. rule "epoch_end": the same
    path, but each epoch alone (started afresh at its first frame), so an epoch's decode
    depends on its own frames only and one epoch's error cannot spread to its neighbours, as
    a path through the whole session lets it (what the certificate's counting decoder needs:
    `inference.certificate`, assumption A2).

    Args: y `[E, F, D]` (E epochs of F frames, already in the model's units, e.g. standardised),
    mask bool `[E, F]`, params `models.emissions.GaussianParams` of K states. Returns int32[E];
    an epoch with no observed frame is `inference.observation.MISSING` (-1), never a state.
    """
    import jax.numpy as jnp

    from inference.observation import MISSING
    from models.emissions import gaussian_log_likelihood

    y, mask = np.asarray(y), np.asarray(mask)
    ll = gaussian_log_likelihood(params, jnp.asarray(y), jnp.asarray(mask))  # [E, F, K]
    if rule == "sum":
        decoded = np.asarray(jnp.argmax(ll.sum(axis=1), axis=-1)).astype(np.int32)
    elif rule in ("end", "epoch_end"):
        from inference.hmm import viterbi

        num_epochs, frames, K = ll.shape
        stay = 1.0 - 1.0 / frames if stay is None else float(stay)
        if not 0.0 < stay < 1.0:
            raise ValueError(f"stay must be in (0, 1), got {stay}")
        if K == 1:  # one state: nothing to decode
            return np.where(mask.any(axis=1), 0, MISSING).astype(np.int32)
        log_trans = np.full((K, K), np.log((1.0 - stay) / (K - 1)))
        np.fill_diagonal(log_trans, np.log(stay))
        if rule == "end":
            ll, path_mask = ll.reshape(1, num_epochs * frames, K), mask.reshape(1, -1)
        else:  # one path per epoch; an epoch without frames gets a dummy one, read as MISSING
            ll = jnp.where(jnp.asarray(mask)[..., None], ll, 0.0)
            path_mask = mask | ~mask.any(axis=1, keepdims=True)
        path = viterbi(jnp.full(K, -np.log(K)), jnp.asarray(log_trans), ll,
                       jnp.asarray(path_mask))
        decoded = np.asarray(path).reshape(num_epochs, frames)[:, -1].astype(np.int32)
    else:
        raise ValueError(f"rule must be 'sum', 'end' or 'epoch_end', got {rule!r}")
    return np.where(mask.any(axis=1), decoded, MISSING).astype(np.int32)

