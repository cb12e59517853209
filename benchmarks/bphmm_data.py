"""Generated data for the BP-(AR-)HMM mixing benchmark (``benchmarks/bench_bphmm.py``).

:func:`generate` draws ``num_seq`` sequences of ``num_frames`` frames in ``dim`` dimensions
(default 3 x 1500 x 4, the size of the held-out generated set) from a switching process with
``K`` behaviours, ``K`` uniform on ``{5, ..., 8}``:

* **Sharing.** ``num_unique`` behaviours (uniform on 1..num_seq, at most ``K - 3``) are each
  unique to one sequence (behaviour ``j`` of them belongs to sequence ``j mod num_seq``); the
  other ``K - num_unique`` (>= 3) are shared by every sequence.
* **Segments.** Each sequence is a run of segments with lengths uniform on
  ``[seg_min, seg_max]`` (30-150 frames); the behaviour of a segment is uniform over the
  sequence's behaviours other than the previous segment's (so adjacent segments differ). The
  last segment is cut at ``num_frames``. A sequence whose draw misses one of its behaviours is
  redrawn (every behaviour of a sequence appears there), deterministically in the seed; after
  1000 draws (sequences far shorter than the default) it raises ValueError.
* **Gaussian emissions** (``emission="gaussian"``): ``y_t ~ N(mu_k, S_k)`` with a random
  covariance per behaviour, ``S_k = s_k Q_k diag(lam_k) Q_k^T`` (``Q_k`` a random rotation,
  ``lam_k`` uniform on [0.4, 1.6] with the largest at most 4x the smallest, ``s_k`` uniform on
  [0.6, 1.4]), so the noise is correlated, anisotropic and of different size per behaviour.
* **VAR(1) emissions** (``emission="ar"``, fit with ``ar_bias=True``): ``y_t = A_k y_{t-1} +
  b_k + e_t``, ``e_t ~ N(0, S_k)`` (``S_k`` as above). ``A_k`` is a random matrix rescaled to
  spectral radius uniform on [0.3, 0.8] (stable, and non-symmetric: rotating dynamics); the
  bias is ``b_k = (I - A_k) mu_k``, so each behaviour relaxes towards its own fixed point
  ``mu_k``, and a segment starts where the previous one ended.
* **Separation** (what makes the problem non-trivial). The means / fixed points ``mu_k`` are
  random and then scaled together so that the closest pair of behaviours is exactly
  ``min_separation`` (default uniform on [2, 3], drawn per seed) noise standard deviations
  apart: the Mahalanobis distance ``||mu_i - mu_j||`` under the average of the two behaviours'
  frame covariances (Gaussian: ``S_k``; VAR: the stationary covariance ``Sigma_k = A_k Sigma_k
  A_k^T + S_k``, i.e. the spread of the frames of a long segment). At 2.5 sd a single frame is
  misclassified between that pair about 10% of the time; only the temporal persistence (and,
  for VAR, the dynamics) resolves it. Other pairs are further apart.
* **Standardised**: every dimension has mean 0 and variance 1 over all frames (this changes no
  Mahalanobis distance).

Everything is a deterministic function of ``seed`` (numpy ``default_rng``).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_discrete_lyapunov
from scipy.stats import special_ortho_group

__all__ = ["generate"]


def _covariance(rng, dim):
    rot = special_ortho_group.rvs(dim, random_state=rng) if dim > 1 else np.ones((1, 1))
    lam = rng.uniform(0.4, 1.6, dim)
    lam = np.maximum(lam, lam.max() / 4)  # condition number <= 4
    return rng.uniform(0.6, 1.4) * (rot * lam) @ rot.T


def _dynamics(rng, dim):
    a = rng.standard_normal((dim, dim))
    return a * rng.uniform(0.3, 0.8) / np.max(np.abs(np.linalg.eigvals(a)))


def _min_separation(mu, covs):
    best, pair = np.inf, None
    for i in range(len(mu)):
        for j in range(i + 1, len(mu)):
            d = mu[i] - mu[j]
            dist = float(np.sqrt(d @ np.linalg.solve(0.5 * (covs[i] + covs[j]), d)))
            if dist < best:
                best, pair = dist, (i, j)
    return best, pair


def _segments(rng, behaviours, num_frames, seg_min, seg_max, max_tries=1000):
    for _ in range(max_tries):
        z, t, prev = np.zeros(num_frames, np.int64), 0, -1
        while t < num_frames:
            length = int(rng.integers(seg_min, seg_max + 1))
            choices = [b for b in behaviours if b != prev]
            prev = int(rng.choice(choices))
            z[t:t + length] = prev
            t += length
        if set(np.unique(z)) == set(behaviours):
            return z
    raise ValueError(f"{num_frames} frames with segments of {seg_min}-{seg_max} frames did not "
                     f"show all {len(behaviours)} behaviours of a sequence in {max_tries} "
                     f"draws: use more frames or shorter segments")


def generate(emission: str, seed: int, *, num_seq: int = 3, num_frames: int = 1500,
             dim: int = 4, num_behaviours: int | None = None, seg_min: int = 30,
             seg_max: int = 150, min_separation: float | None = None,
             return_info: bool = False):
    """Generated switching data (see the module docstring).

    Args:
      emission: "gaussian" or "ar" (VAR(1) with a bias per behaviour).
      seed: everything is deterministic in it.
      num_seq, num_frames, dim: data shape.
      num_behaviours: K (default uniform on 5..8).
      seg_min, seg_max: segment lengths, uniform on [seg_min, seg_max] frames.
      min_separation: distance of the closest pair of behaviours in noise sd (default uniform
        on [2, 3]).
      return_info: also return a dict describing the draw.
    Returns: y float32 [N, T, D] (standardised), mask bool [N, T] (all True), z_true int
      [N, T]; with ``return_info`` also {"num_behaviours", "shared", "unique" (behaviour ->
      sequence), "min_separation", "closest_pair", "frames_per_behaviour"}.
    """
    if emission not in ("gaussian", "ar"):
        raise ValueError(f"emission must be 'gaussian' or 'ar', got {emission!r}")
    rng = np.random.default_rng([seed, 0 if emission == "gaussian" else 1])
    k = int(rng.integers(5, 9)) if num_behaviours is None else int(num_behaviours)
    num_unique = min(int(rng.integers(1, num_seq + 1)), k - 3)
    if num_unique < 0 or k - num_unique < 1:
        raise ValueError(f"need at least one shared behaviour, got K={k}")
    sep = float(rng.uniform(2.0, 3.0)) if min_separation is None else float(min_separation)
    shared = list(range(k - num_unique))
    unique = {k - num_unique + j: j % num_seq for j in range(num_unique)}
    per_seq = [shared + [b for b, s in unique.items() if s == i] for i in range(num_seq)]

    noise = np.stack([_covariance(rng, dim) for _ in range(k)])
    if emission == "gaussian":
        coefs = np.zeros((k, dim, dim))
        spread = noise
    else:
        coefs = np.stack([_dynamics(rng, dim) for _ in range(k)])
        spread = np.stack([solve_discrete_lyapunov(coefs[j], noise[j]) for j in range(k)])
    mu = rng.standard_normal((k, dim))
    mu *= sep / _min_separation(mu, spread)[0]
    bias = np.einsum("kij,kj->ki", np.eye(dim) - coefs, mu)
    chol = np.linalg.cholesky(noise)

    z = np.stack([_segments(rng, per_seq[i], num_frames, seg_min, seg_max)
                  for i in range(num_seq)])
    eps = np.einsum("ntij,ntj->nti", chol[z], rng.standard_normal((num_seq, num_frames, dim)))
    if emission == "gaussian":
        y = mu[z] + eps
    else:
        y = np.zeros((num_seq, num_frames, dim))
        for i in range(num_seq):
            prev = mu[z[i, 0]] + np.linalg.cholesky(spread[z[i, 0]]) @ rng.standard_normal(dim)
            for t in range(num_frames):
                prev = coefs[z[i, t]] @ prev + bias[z[i, t]] + eps[i, t]
                y[i, t] = prev
    y = (y - y.mean((0, 1))) / y.std((0, 1))
    mask = np.ones((num_seq, num_frames), bool)
    out = (y.astype(np.float32), mask, z)
    if not return_info:
        return out
    sep_check, pair = _min_separation(mu, spread)
    info = {"num_behaviours": k, "shared": shared, "unique": unique,
            "min_separation": sep_check, "closest_pair": pair,
            "frames_per_behaviour": np.bincount(z.ravel(), minlength=k)}
    return out + (info,)
