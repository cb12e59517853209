"""State discovery: the BP-HMM fit of block averages, its persistent states and their labels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from inference.pipeline.settings import check_block_frames


def parse_labels(content: dict, state_ids, behaviours, *, source: str = "labels") -> np.ndarray:
    """The behaviour index of each of `state_ids` (the BP-HMM segmentation's state ids that
    make up S_D), in that order, from a labels mapping ``{"labels": {state: behaviour name}}``
    (written by a run, or edited by hand); every state must be labelled. `source` names the
    mapping in errors (a file's path)."""
    mapping = content["labels"]
    state_ids = [int(k) for k in state_ids]
    labels = np.full(len(state_ids), -1)
    for key, name in mapping.items():
        state = int(key)
        if state not in state_ids:
            raise ValueError(f"{source}: learned state {state} is not one of the persistent "
                             f"states {state_ids}")
        if name not in behaviours:
            raise ValueError(f"{source}: state {state} labelled {name!r}, not one of "
                             f"{behaviours}")
        labels[state_ids.index(state)] = behaviours.index(name)
    if np.any(labels < 0):
        missing = [state_ids[i] for i in np.flatnonzero(labels < 0)]
        raise ValueError(f"{source}: no label for learned state(s) {missing}")
    return labels


def load_labels(path: Path, state_ids, behaviours) -> np.ndarray:
    """:func:`parse_labels` of a labels file (JSON)."""
    return parse_labels(json.loads(Path(path).read_text()), state_ids, behaviours,
                        source=str(path))


def left_out_states(dwell, persistent):
    """Ids of the learned states used somewhere but left out of S_D (:func:`fit_states`)."""
    return np.setdiff1d(np.flatnonzero(np.asarray(dwell) > 0), persistent)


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
    `inference.result.LARGE_STATE_FRACTION`) are left out of S_D; their frames are decoded into
    the persistent states.
    """
    from inference.gibbs import fit_bphmm
    from inference.result import LARGE_STATE_FRACTION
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
