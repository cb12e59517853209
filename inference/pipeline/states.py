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


def _fit_data(y, mask, block: int):
    """The block averages the sampler fits (masked blocks zeroed) and their mask."""
    from models.recordings import block_average

    y_fit, mask_fit = block_average(y, mask, block)
    return np.where(mask_fit[..., None], y_fit, 0.0).astype(y_fit.dtype), mask_fit


def bp_config_of(s: dict, sequence_effects="setting"):
    """The `BPHMMConfig` of the scale settings `s` (with `sequence_effects` in place of the
    setting's when given)."""
    from models.bphmm import BPHMMConfig

    c = s.get("sequence_effects") if sequence_effects == "setting" else sequence_effects
    if c == "select":
        raise ValueError("sequence_effects is 'select': choose it from the data first "
                         "(inference.pipeline.select_sequence_effects)")
    # 120 Hz markers: VAR coefficients near the identity, so the coefficient prior is centred
    # on the pooled fit (models.bphmm.BPHMMConfig.prior_coef_from explains the measurement).
    config = BPHMMConfig(num_features=s["num_features"], emission=s["emission"],
                         ar_order=s["ar_order"], ar_bias=s["emission"] == "ar",
                         prior_coef_from="data", sequence_effects=c,
                         num_resplits=s.get("num_resplits", 0))
    return config.replace(**s.get("sampler", {}))  # other BPHMMConfig fields, if any


SELECTION_METHOD = "leave-one-demonstrator-out held-out log predictive"


def select_sequence_effects(key, y, mask, s: dict) -> tuple[dict, dict]:
    """Choose the offsets' concentration c (`BPHMMConfig.sequence_effects`) from the data.

    Each candidate of ``s["sequence_effects_candidates"]`` (None: no offsets) is fitted with
    each recording held out in turn (``s["select_sweeps"]`` warmup and kept sweeps, one chain,
    on the same block averages as :func:`fit_states`), and scored by the held-out recording's
    log predictive density (`BPHMMResult.log_predictive`: a new demonstrator, whose offsets
    are integrated out; the robot's decoder faces the same question). The choice is the
    candidate with the highest total over the held-out recordings (every candidate sees the
    same keys, fold by fold, so the differences have common random numbers); the standard
    error of each
    candidate's difference to it is over the held-out blocks (`inference.fitted.
    paired_difference`). With one recording nothing can be held out and offsets between
    demonstrators are not identified: c = None. y, mask are frames, as for `fit_states`.

    Returns (a copy of `s` with the chosen ``sequence_effects``, the record for the report).
    """
    import jax

    from inference.fitted import LogPredictive, paired_difference
    from inference.gibbs import fit_bphmm

    if s.get("sequence_effects") != "select":
        return dict(s), {"method": "fixed by the scale settings", "choice": s["sequence_effects"]}
    candidates = tuple(s["sequence_effects_candidates"])
    N = y.shape[0]
    if N < 2:
        return ({**s, "sequence_effects": None},
                {"method": SELECTION_METHOD, "choice": None, "candidates": list(candidates),
                 "reason": "one recording: no demonstrator to hold out, and offsets between "
                           "demonstrators are not identified"})
    y_fit, mask_fit = _fit_data(y, mask, check_block_frames(s["block_frames"]))
    warmup, samples = s["select_sweeps"]
    scores = []
    for c in candidates:
        config = bp_config_of(s, c)
        folds = []
        for i in range(N):
            keep = np.arange(N) != i
            fit = fit_bphmm(jax.random.fold_in(key, i), y_fit[keep], mask_fit[keep],
                            config, warmup, samples, progress_bar=False)
            folds.append(fit.log_predictive(y_fit[i:i + 1], mask_fit[i:i + 1]))
        blocks = np.concatenate([f.per_block for f in folds], axis=0)
        scores.append(LogPredictive(*(np.concatenate([getattr(f, n) for f in folds])
                                      for n in ("per_sequence", "se", "ess", "num_frames",
                                                "per_frame")),
                                    float(sum(f.total for f in folds)),
                                    float(np.sqrt(sum(f.total_se ** 2 for f in folds))),
                                    blocks))
    best = int(np.argmax([sc.total for sc in scores]))
    record = {
        "method": SELECTION_METHOD, "candidates": list(candidates),
        "held_out_log_predictive": [sc.total for sc in scores],
        "monte_carlo_se": [sc.total_se for sc in scores],
        "difference_to_choice": [paired_difference(sc, scores[best])[0] for sc in scores],
        "difference_se": [paired_difference(sc, scores[best])[1] for sc in scores],
        "per_recording": [sc.per_sequence.tolist() for sc in scores],
        "folds": N, "sweeps": [warmup, samples], "chains": 1,
        "choice": candidates[best],
    }
    return {**s, "sequence_effects": candidates[best]}, record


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
    from inference.diagnostics import persistent_states
    from inference.gibbs import fit_bphmm
    from inference.result import LARGE_STATE_FRACTION
    from inference.segmentation import mean_dwell
    from models.recordings import expand_blocks

    block = check_block_frames(s["block_frames"])
    bp_config = bp_config_of(s)
    y_fit, mask_fit = _fit_data(y, mask, block)
    fit = fit_bphmm(key, y_fit, mask_fit, bp_config, s["num_warmup"], s["num_samples"],
                    num_chains=s["num_chains"], progress_bar=True)
    segmentation = expand_blocks(np.asarray(fit.segmentation), block, y.shape[1])
    # Ids >= num_states can occur at masked frames only (imputed states never seen at a real
    # frame).
    num_ids = int(segmentation.max()) + 1
    dwell = mean_dwell(segmentation, mask, num_ids)
    share = np.bincount(segmentation[mask], minlength=num_ids) / max(int(mask.sum()), 1)
    persistent = persistent_states(segmentation, mask, min_mean_run=epoch_frames,
                                   min_share=LARGE_STATE_FRACTION)
    if len(persistent) == 0:
        raise RuntimeError(f"no learned state persists for one decision epoch with at least "
                           f"{LARGE_STATE_FRACTION:.0%} of the observed frames (mean runs "
                           f"{np.round(dwell, 1).tolist()} frames, shares "
                           f"{np.round(share, 4).tolist()}); run the sampler longer")
    return fit, bp_config, segmentation, num_ids, dwell, persistent


def fit_convergence(fit, s: dict, epoch_frames: int):
    """What the fit says of itself, without the truth: the persistent states' diagnostics over
    every chain's draws (`BPHMMResult.persistent_diagnostics`, the persistence rule of
    :func:`fit_states` in fitted frames: a mean run of ``epoch_frames / block_frames`` blocks,
    at least 1% of them; on blocks the rule is that of the frames up to the partial last
    block) and whether the truncation is saturated. Returns (a JSON-ready dict, the
    `inference.diagnostics.PersistentDiagnostics`)."""
    min_run = epoch_frames / check_block_frames(s["block_frames"])
    persistent = fit.persistent_diagnostics(min_run)
    L = fit.config.num_features
    return {"persistent": persistent.summary,
            "persistent_rule": {"min_mean_run_fitted_frames": min_run, "min_share": 0.01},
            "truncation": {"num_features": L,
                           "saturated": fit.truncation_saturated,
                           "share_of_draws_at_truncation": float(np.mean(
                               fit.num_large_states >= L - 1))}}, persistent
