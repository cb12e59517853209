"""Convergence diagnostics of the persistent states of a BP-HMM fit, from every chain's draws.

The POMDP is built on the persistent states only (a state whose mean run is at least one
decision epoch and that holds at least 1% of the observed frames; `persistent_states`), so
convergence is judged on them rather than on transient nuisance states. The draws `states[C,
M, N, T]` (C chains of M draws) carry arbitrary, exchangeable feature ids, so every statistic
here is invariant to relabelling:

- a reference segmentation, the medoid of the pooled draws under Hungarian-matched normalised
  Hamming distance, and its persistent set P;
- per draw, after a one-to-one Hungarian match of its states to P on frame overlap: `H_P`,
  the share of P's frames assigned elsewhere; the Jaccard index of each state of P with its
  match; `K_P`, the draw's own number of persistent states;
- for each, rank-normalised split R-hat, bulk and tail ESS (arviz) and per-chain means;
- co-assignment agreement: for random pairs of P's frames, whether every chain puts them in
  one state as often as the pooled draws do (within 3 Monte Carlo standard errors).

Functions take arrays, not result objects, so this module depends on no sampler code.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
from scipy.optimize import linear_sum_assignment

from inference.segmentation import normalised_hamming

__all__ = ["PersistentDiagnostics", "persistent_diagnostics", "persistent_states"]

# `co_assignment_within_0.05`: the absolute tolerance on each chain's co-assignment frequency.
_ABS_TOLERANCE = 0.05
# A chain's co-assignment frequency agrees when within this many Monte Carlo standard errors.
_NUM_SE = 3.0


def _check_mask(mask, shape: tuple, name: str = "mask") -> np.ndarray:
    m = np.asarray(mask)
    if m.dtype != np.bool_:
        raise TypeError(f"{name} must be a bool array (True = observed), got dtype {m.dtype}")
    if m.shape != tuple(shape):
        raise ValueError(f"{name} {m.shape} must have the shape [N, T] = {tuple(shape)}")
    if not m.any():
        raise ValueError(f"{name} has no observed frame (all False)")
    return m


def _check_rule(min_mean_run, min_share) -> tuple[float, float]:
    for name, value in (("min_mean_run", min_mean_run), ("min_share", min_share)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                             np.floating)):
            raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not (math.isfinite(min_mean_run) and min_mean_run > 0):
        raise ValueError(f"min_mean_run must be a finite number > 0, got {min_mean_run}")
    if not 0.0 < min_share <= 1.0:
        raise ValueError(f"min_share must be in (0, 1], got {min_share}")
    return float(min_mean_run), float(min_share)


def _check_labels(z_obs: np.ndarray, name: str) -> None:
    if not np.issubdtype(z_obs.dtype, np.integer):
        raise TypeError(f"{name} must hold integer state ids, got dtype {z_obs.dtype}")
    if z_obs.size and z_obs.min() < 0:
        raise ValueError(f"{name} has a negative state id ({int(z_obs.min())}) at an observed "
                         f"frame")


def _observed(z: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Observed frames of z[..., N, T] flattened to [..., F], and the bool [F] of the frames
    that open a sequence (runs never cross sequences; masked frames are dropped, so a dropout
    inside a run does not split it, as in `inference.segmentation.mean_dwell`)."""
    lead = z.shape[:-2]
    z_obs = z.reshape(*lead, -1)[..., mask.ravel()]
    first = np.zeros(mask.shape, bool)
    counts = mask.sum(axis=1)
    first[np.arange(mask.shape[0])[counts > 0], np.argmax(mask, axis=1)[counts > 0]] = True
    return z_obs, first[mask]


def _persistence(z_obs: np.ndarray, seq_start: np.ndarray, num_ids: int, min_mean_run: float,
                 min_share: float) -> tuple[np.ndarray, np.ndarray]:
    """Per draw of z_obs[D, F]: (persistent bool [D, num_ids], frame counts [D, num_ids]).

    The pipeline's rule (`inference.pipeline.fit_states`): mean run >= min_mean_run and
    share of the observed frames >= min_share, computed with the same float operations.
    """
    num_draws, num_frames = z_obs.shape
    starts = np.ones(z_obs.shape, bool)
    starts[:, 1:] = z_obs[:, 1:] != z_obs[:, :-1]
    starts[:, seq_start] = True
    idx = np.arange(num_draws, dtype=np.int64)[:, None] * num_ids + z_obs
    total = np.bincount(idx.ravel(), minlength=num_draws * num_ids).reshape(num_draws, num_ids)
    runs = np.bincount(idx[starts], minlength=num_draws * num_ids).reshape(num_draws, num_ids)
    dwell = np.where(runs > 0, total / np.maximum(runs, 1), 0.0)
    share = total / max(num_frames, 1)
    return (dwell >= min_mean_run) & (share >= min_share), total


def persistent_states(z, mask, *, min_mean_run: float, min_share: float = 0.01) -> np.ndarray:
    """Ids of the persistent states of one segmentation z[N, T] (int) with mask[N, T] (bool).

    A state is persistent when its mean run length over the observed frames is at least
    `min_mean_run` and it holds at least `min_share` of the observed frames: the pipeline's
    rule for S_D (`inference.pipeline.fit_states`). Runs are counted on each sequence's
    observed frames only (`inference.segmentation.mean_dwell`). `min_mean_run` is in the units
    of z: frames for a frame segmentation, blocks for the sampler's block draws. Returns the
    sorted ids, int64.
    """
    z = np.asarray(z)
    if z.ndim != 2:
        raise ValueError(f"z must be [N, T], got shape {z.shape}")
    m = _check_mask(mask, z.shape)
    min_mean_run, min_share = _check_rule(min_mean_run, min_share)
    z_obs, seq_start = _observed(z, m)
    _check_labels(z_obs, "z")
    keep, _ = _persistence(z_obs.astype(np.int64)[None], seq_start, int(z_obs.max()) + 1,
                           min_mean_run, min_share)
    return np.flatnonzero(keep[0]).astype(np.int64)


def _medoid(z_obs: np.ndarray, max_candidates: int) -> tuple[int, float, int]:
    """(flat index, mean distance, number of candidates) of the medoid of evenly spaced draws.

    Each candidate's score is its mean distance to the other candidates: they are an even
    thinning of all chains pooled, so this estimates its mean distance to every draw at a cost
    quadratic in `max_candidates`, not in the number of draws. Ties go to the earliest draw.
    """
    num_draws = z_obs.shape[0]
    cand = np.unique(np.linspace(0, num_draws - 1, min(max_candidates, num_draws))
                     .round().astype(np.int64))
    if cand.size == 1:
        return int(cand[0]), 0.0, 1
    dist = np.zeros((cand.size, cand.size))
    for i in range(cand.size):
        for j in range(i + 1, cand.size):
            dist[i, j] = dist[j, i] = normalised_hamming(z_obs[cand[i]], z_obs[cand[j]])
    score = dist.sum(axis=1) / (cand.size - 1)
    best = int(np.argmin(score))
    return int(cand[best]), float(score[best]), int(cand.size)


def _chain_ess(x: np.ndarray) -> np.ndarray:
    """Effective sample size of each series x[..., M] (Geyer's initial monotone sequence).

    Capped to [1, M]; a constant series gets M. Vectorised over the leading axes (the
    co-assignment indicators of every chain and pair at once).
    """
    m = x.shape[-1]
    xc = x - x.mean(axis=-1, keepdims=True)
    spec = np.fft.rfft(xc, n=2 * m, axis=-1)
    acov = np.fft.irfft(spec * np.conj(spec), n=2 * m, axis=-1)[..., :m]
    var0 = acov[..., :1]
    constant = var0[..., 0] <= 1e-12 * m
    rho = acov / np.where(var0 > 0, var0, 1.0)
    pairs = rho[..., : 2 * (m // 2)].reshape(*rho.shape[:-1], m // 2, 2).sum(axis=-1)
    positive = np.cumprod(pairs > 0, axis=-1).astype(bool)  # up to the first negative pair
    monotone = np.minimum.accumulate(np.where(positive, pairs, np.inf), axis=-1)
    tau = -1.0 + 2.0 * np.where(positive, monotone, 0.0).sum(axis=-1)
    ess = m / np.maximum(tau, 1.0)
    return np.where(constant, float(m), np.clip(ess, 1.0, float(m)))


def _convergence(x: np.ndarray, max_rhat: float, min_ess: float) -> dict:
    """R-hat, bulk and tail ESS and chain means of one statistic x[C, M] (JSON-ready dict).

    A statistic equal at every draw is exact: rhat 1.0, ESS the number of draws, "constant".
    One constant within each half chain yet not everywhere is "stuck" (chains apart): rhat
    inf (arviz would give NaN or a meaningless huge number).
    """
    import arviz as az

    x = np.asarray(x, dtype=np.float64)
    num_chains, num_draws = x.shape
    constant = bool(np.all(x == x.flat[0]))
    half = num_draws // 2
    halves = np.concatenate([x[:, :half], x[:, num_draws - half:]], axis=0)
    stuck = bool(not constant and np.all(halves == halves[:, :1]))
    if constant:
        rhat, ess_bulk, ess_tail = 1.0, float(x.size), float(x.size)
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            rhat = math.inf if stuck else float(az.rhat(x))
            ess_bulk = float(az.ess(x, method="bulk"))
            ess_tail = float(az.ess(x, method="tail"))
        if not math.isfinite(rhat):
            rhat = math.inf
    return {"rhat": rhat, "ess_bulk": ess_bulk, "ess_tail": ess_tail,
            "mean": float(x.mean()), "chain_means": x.mean(axis=1).tolist(),
            "constant": constant, "stuck": stuck,
            "converged": bool(rhat <= max_rhat and ess_bulk >= min_ess)}


@dataclasses.dataclass(frozen=True)
class PersistentDiagnostics:
    """What `persistent_diagnostics` returns.

    Attributes:
        summary: JSON-ready dict (floats, ints, bools, lists, str keys; rhat may be inf,
            which `json.dumps` writes as Infinity and `experiments.common.write_json` as
            "inf"). Keys: "reference" {"draw": [chain, draw], "persistent_states",
            "num_persistent", "persistent_frames", "mean_distance", "num_candidates"};
            "H_P", "K_P" and "jaccard" {"<state id>": ...}, each {"rhat", "ess_bulk",
            "ess_tail", "mean", "chain_means", "constant", "stuck", "converged"};
            "co_assignment_agreement", "co_assignment_within_0.05", "num_pairs";
            "num_chains", "num_draws" (per chain); "thresholds"; "converged".
        draws: per-draw arrays, "H_P" float [C, M], "K_P" int [C, M], "jaccard" float
            [C, M, |P|] (column j is state `persistent_states[j]` of the reference).
        co_assignment: per-pair arrays, "frames" int [num_pairs, 2, 2] ((n, t) of both frames),
            "chain_frequency" [C, num_pairs], "pooled_frequency" [num_pairs], "mcse"
            [C, num_pairs], "ess" [C, num_pairs] (of each chain's indicator series).
        persistent_states: int [|P|], the reference's persistent state ids.
    """

    summary: dict
    draws: dict
    co_assignment: dict
    persistent_states: np.ndarray

    def to_inference_data(self):
        """The per-draw arrays as `az.InferenceData` (posterior group; the Jaccard indices on
        a "persistent_state" dimension named by the reference's ids), for trace/rank plots."""
        import arviz as az

        return az.from_dict(posterior=dict(self.draws),
                            coords={"persistent_state": self.persistent_states.tolist()},
                            dims={"jaccard": ["persistent_state"]})


def persistent_diagnostics(states, mask, *, min_mean_run: float, min_share: float = 0.01,
                           num_pairs: int = 2000, seed: int = 0,
                           max_reference_candidates: int = 50, max_rhat: float = 1.05,
                           min_ess: float = 100.0, min_agreement: float = 0.95,
                           ) -> PersistentDiagnostics:
    """Convergence diagnostics of the persistent states, from every chain's draws.

    Args:
        states: int [C, M, N, T], the draws' segmentations (C >= 2 chains of M >= 4 draws);
            ids are arbitrary and exchangeable across draws.
        mask: bool [N, T], True at observed frames; masked frames never count.
        min_mean_run, min_share: the persistence rule (`persistent_states`); `min_mean_run`
            in the units of `states` (blocks when the sampler fits blocks of frames).
        num_pairs: pairs of the reference's P frames for co-assignment agreement, drawn
            uniformly (two distinct frames) by `np.random.default_rng(seed)`.
        max_reference_candidates: the reference is the medoid of at most this many evenly
            spaced draws of all chains pooled (mean Hungarian-matched normalised Hamming
            distance to the other candidates), not the best chain's point estimate.
        max_rhat, min_ess, min_agreement: `summary["converged"]` is every statistic's rhat <=
            max_rhat and bulk ESS >= min_ess, and co-assignment agreement >= min_agreement.

    Per draw, the states are matched one to one to P (Hungarian, maximising overlap on P's
    frames of the reference). `H_P`: share of P's frames the draw puts in a state other than
    the matched one (unmatched: elsewhere). Jaccard of each state of P and its match (0 if
    unmatched). `K_P`: the draw's own number of persistent states. Co-assignment: for each
    pair, each chain's frequency of "same state" against the pooled frequency p; a chain
    agrees when within 3 Monte Carlo standard errors sqrt(p (1 - p) / ESS), with ESS that of
    the chain's indicator series (autocorrelation included) and p clipped to [1/(M+1),
    M/(M+1)] so a rare event is not judged on a zero variance. Returns `PersistentDiagnostics`.
    """
    states = np.asarray(states)
    if states.ndim != 4:
        raise ValueError(f"states must be [C, M, N, T] (chains, draws, sequences, frames), "
                         f"got shape {states.shape}")
    num_chains, num_draws = states.shape[:2]
    if num_chains < 2 or num_draws < 4:
        raise ValueError(f"states needs at least 2 chains of 4 draws for split R-hat, got "
                         f"{num_chains} chains of {num_draws}")
    m = _check_mask(mask, states.shape[2:])
    min_mean_run, min_share = _check_rule(min_mean_run, min_share)
    for name, value, low in (("num_pairs", num_pairs, 1),
                             ("max_reference_candidates", max_reference_candidates, 1),
                             ("seed", seed, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
        if value < low:
            raise ValueError(f"{name} must be >= {low}, got {value}")
    if not 0.0 <= min_agreement <= 1.0:
        raise ValueError(f"min_agreement must be in [0, 1], got {min_agreement}")

    z_obs, seq_start = _observed(states, m)  # [C, M, F]
    _check_labels(z_obs, "states")
    total_draws = num_chains * num_draws
    z_obs = z_obs.reshape(total_draws, -1).astype(np.int64)
    num_frames = z_obs.shape[1]
    num_ids = int(z_obs.max()) + 1

    persistent, totals = _persistence(z_obs, seq_start, num_ids, min_mean_run, min_share)
    k_p = persistent.sum(axis=1)

    ref, ref_distance, num_candidates = _medoid(z_obs, max_reference_candidates)
    p_ids = np.flatnonzero(persistent[ref])
    if p_ids.size == 0:
        raise ValueError(f"the reference draw (chain {ref // num_draws}, draw "
                         f"{ref % num_draws}) has no persistent state (min_mean_run "
                         f"{min_mean_run}, min_share {min_share}); nothing to diagnose")
    num_p = p_ids.size
    row_of = np.full(num_ids, num_p)
    row_of[p_ids] = np.arange(num_p)
    rows = row_of[z_obs[ref]]  # [F]: the reference's P state (0..|P|-1), |P| elsewhere
    in_p = rows < num_p
    ref_sizes = np.bincount(rows[in_p], minlength=num_p)

    # Overlap of every draw's states with P's states: [D, |P|, num_ids].
    idx = (np.arange(total_draws, dtype=np.int64)[:, None] * num_ids + z_obs)[:, in_p]
    idx = idx + (rows[in_p] * total_draws * num_ids)[None]
    conf = np.bincount(idx.ravel(), minlength=num_p * total_draws * num_ids)
    conf = conf.reshape(num_p, total_draws, num_ids).transpose(1, 0, 2)
    h_p = np.empty(total_draws)
    jaccard = np.zeros((total_draws, num_p))
    for d in range(total_draws):
        r, c = linear_sum_assignment(-conf[d])
        inter = conf[d, r, c]
        h_p[d] = 1.0 - inter.sum() / ref_sizes.sum()
        jaccard[d, r] = inter / (ref_sizes[r] + totals[d, c] - inter)

    # Co-assignment of random pairs of P's frames.
    rng = np.random.default_rng(seed)
    p_frames = np.flatnonzero(in_p)
    if p_frames.size < 2:
        raise ValueError(f"the reference's persistent states hold {p_frames.size} observed "
                         f"frame; co-assignment needs two")
    first = rng.integers(p_frames.size, size=num_pairs)
    second = rng.integers(p_frames.size - 1, size=num_pairs)
    second = second + (second >= first)
    fa, fb = p_frames[first], p_frames[second]
    same = (z_obs[:, fa] == z_obs[:, fb]).reshape(num_chains, num_draws, num_pairs)
    chain_freq = same.mean(axis=1)  # [C, pairs]
    pooled = same.mean(axis=(0, 1))
    ess = _chain_ess(np.moveaxis(same, 1, -1).astype(np.float64))  # [C, pairs]
    p_clip = np.clip(pooled, 1.0 / (num_draws + 1), num_draws / (num_draws + 1))
    mcse = np.sqrt(p_clip * (1.0 - p_clip) / ess)
    gap = np.abs(chain_freq - pooled)
    agreement = float(np.mean(np.all(gap <= _NUM_SE * mcse + 1e-12, axis=0)))
    within = float(np.mean(np.all(gap <= _ABS_TOLERANCE + 1e-12, axis=0)))

    shape = (num_chains, num_draws)
    draws = {"H_P": h_p.reshape(shape), "K_P": k_p.reshape(shape).astype(np.int64),
             "jaccard": jaccard.reshape(*shape, num_p)}
    stats = {"H_P": _convergence(draws["H_P"], max_rhat, min_ess),
             "K_P": _convergence(draws["K_P"], max_rhat, min_ess),
             "jaccard": {str(int(s)): _convergence(draws["jaccard"][..., j], max_rhat, min_ess)
                         for j, s in enumerate(p_ids)}}
    obs_flat = np.flatnonzero(m.ravel())
    frames = np.stack([np.stack(np.divmod(obs_flat[f], m.shape[1]), axis=-1)
                       for f in (fa, fb)], axis=1).astype(np.int64)
    every = [stats["H_P"], stats["K_P"], *stats["jaccard"].values()]
    summary = {
        "reference": {"draw": [int(ref // num_draws), int(ref % num_draws)],
                      "persistent_states": p_ids.tolist(), "num_persistent": int(num_p),
                      "persistent_frames": int(ref_sizes.sum()),
                      "mean_distance": ref_distance, "num_candidates": num_candidates},
        **stats,
        "co_assignment_agreement": agreement,
        "co_assignment_within_0.05": within,
        "num_pairs": int(num_pairs),
        "num_chains": int(num_chains), "num_draws": int(num_draws),
        "num_frames": int(num_frames),
        "thresholds": {"max_rhat": float(max_rhat), "min_ess": float(min_ess),
                       "min_agreement": float(min_agreement)},
        "converged": bool(all(s["converged"] for s in every) and agreement >= min_agreement),
    }
    co = {"frames": frames, "chain_frequency": chain_freq, "pooled_frequency": pooled,
          "mcse": mcse, "ess": ess}
    return PersistentDiagnostics(summary, draws, co, p_ids.astype(np.int64))
