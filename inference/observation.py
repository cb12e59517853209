"""Observation function: ML decoding of frames and its Monte Carlo confusion matrix.

The paper (Sec. IV-B) maps a frame `y_t` to the discrete observation
`o(t) = argmax_j N(y_t; mu_j, Sigma_j)` and estimates `E[i, j] = P(o = j | s = i)` by drawing
`num_samples` frames from state i's Gaussian and decoding them. Here every entry also carries its
binomial Monte Carlo standard error `sqrt(p (1 - p) / n)`, a per-entry confidence interval
(Wilson or Clopper-Pearson) and a simultaneous (Bonferroni) one: the paper's future work names
the uncertainty of the observation function, and these are it.

Decision rule details:
- log-densities are computed through precision Cholesky factors `W_k = L_k^{-1}`
  (`Sigma_k = L_k L_k^T`): `log N(y; mu_k, Sigma_k) = -0.5 ||W_k (y - mu_k)||^2
  - sum(log diag L_k) - D/2 log(2 pi)`;
- ties (probability zero for continuous frames) go to the lowest state index (`argmax`).

AR emissions (BP-AR-HMM). The likelihood of a frame depends on its lags, so the rule decodes a
frame *given its observed lags* `(y_{t-1}, ..., y_{t-r})`:
`o(t) = argmax_k N(y_t; coef_k x_t, Sigma_k)` (`ml_decode_ar`), with the parameters in the
layout of `models.emissions` (`ARParams.coef[K, D, P]`, design `x_t = [y_{t-1}, ..., y_{t-r},
(1)]`, so `coef_k x_t = sum_j A_{j,k} y_{t-j} + b_k`; see `models.emissions.var`). Its confusion
matrix is not a property of the parameters alone: it depends on where the lags are. The Monte
Carlo estimate `observation_matrix_ar` is therefore *conditional on a lag distribution supplied
by the user*: for true state i, a lag window is drawn uniformly from `lags[i]` (for instance the
windows preceding the frames segmented as state i), then `y ~ N(A_i x + b_i, Sigma_i)`, then
decoded. The lagged frames are taken as observed exactly (no error propagates through them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, PRNGKeyArray
from scipy import stats

from models.emissions import ARParams, VARFamily
from models.validation import is_concrete

__all__ = [
    "MISSING",
    "ObservationMatrix",
    "binomial_interval",
    "gaussian_log_likelihoods",
    "ml_decode",
    "ml_decode_ar",
    "observation_matrix",
    "observation_matrix_ar",
]

METHODS = ("wilson", "clopper-pearson")
SIMULTANEOUS = ("matrix", "row")
# Default chunk: chunk * K * K * D = 2**21 elements, the size of the [chunk, K, K, D]
# intermediate of the matmul decoder and the AR path (the fused Gaussian decoder holds only
# [chunk, D] normals and [K, chunk] labels). It also fixes the draws: chunk c uses
# fold_in(key, c), so a different chunk size gives different (equally valid) numbers.
_CHUNK_ELEMENTS = 2**21


class ObservationMatrix(NamedTuple):
    """Monte Carlo estimate of `E[i, j] = P(decode j | true state i)`; all arrays `[K, K]`.

    `probs` frequencies, `stderr` binomial standard errors `sqrt(p (1 - p) / n)`, `lower` /
    `upper` per-entry intervals at `confidence`, `simultaneous_lower` / `simultaneous_upper`
    Bonferroni intervals holding jointly over the whole matrix (`simultaneous="matrix"`, K*K
    entries) or over each row (`"row"`, K entries), `counts` the raw decoded counts,
    `num_samples` the number of draws per true state.
    """

    probs: jax.Array
    stderr: jax.Array
    lower: jax.Array
    upper: jax.Array
    simultaneous_lower: jax.Array
    simultaneous_upper: jax.Array
    counts: jax.Array
    num_samples: int
    confidence: float
    method: str
    simultaneous: str


# ----------------------------------------------------------------------------- pure cores


def _precision_factors(covs):
    """Inverse Cholesky factors `W[K,D,D]` (W_k Sigma_k W_k^T = I) and `log|L_k|` `[K]`."""
    chol = jnp.linalg.cholesky(covs)
    eye = jnp.broadcast_to(jnp.eye(covs.shape[-1], dtype=covs.dtype), covs.shape)
    inv_chol = jax.scipy.linalg.solve_triangular(chol, eye, lower=True)
    half_logdet = jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    return chol, inv_chol, half_logdet


def _log_lik_from_residuals(resid, inv_chol, half_logdet):
    """`resid[..., K, D]` (y - mean_k) -> log N `[..., K]`."""
    dim = resid.shape[-1]
    white = jnp.einsum("kij,...kj->...ki", inv_chol, resid)
    quad = jnp.sum(white**2, axis=-1)
    return -0.5 * quad - half_logdet - 0.5 * dim * jnp.log(2 * jnp.pi).astype(resid.dtype)


@jax.jit
def gaussian_log_likelihoods(y, means, covs):
    """`log N(y; mu_k, Sigma_k)` for every state: `y[..., D]` -> `[..., K]` (no validation)."""
    _, inv_chol, half_logdet = _precision_factors(covs)
    return _log_lik_from_residuals(y[..., None, :] - means, inv_chol, half_logdet)


# What ml_decode / ml_decode_ar return for a frame (or lag window) that is not finite.
MISSING = -1


@jax.jit
def _ml_decode(y, means, covs):
    decoded = jnp.argmax(gaussian_log_likelihoods(y, means, covs), axis=-1).astype(jnp.int32)
    return jnp.where(jnp.all(jnp.isfinite(y), axis=-1), decoded, MISSING)


@partial(jax.jit, static_argnames=("bias",))
def _ml_decode_ar(y, lags, coef, covs, bias):
    _, inv_chol, half_logdet = _precision_factors(covs)
    # mean_k = coef_k x for every state k: [..., K, D]
    x = VARFamily(lags.shape[-2], bias).window_design(lags)
    pred = jnp.einsum("kdp,...p->...kd", coef, x)
    log_lik = _log_lik_from_residuals(y[..., None, :] - pred, inv_chol, half_logdet)
    decoded = jnp.argmax(log_lik, axis=-1).astype(jnp.int32)
    finite = jnp.all(jnp.isfinite(y), axis=-1) & jnp.all(jnp.isfinite(lags), axis=(-2, -1))
    return jnp.where(finite, decoded, MISSING)


def _draw_key(key):
    """A `threefry2x32` key derived deterministically from any user key, whatever its impl.

    On this jax (0.10) and a 2-core CPU threefry makes the bits of a chunk of draws faster than
    XLA's RngBitGenerator (`rbg`, used here before): the whole Gaussian observation matrix at
    10^6 draws x 6 states x 9 dims took 107 ms against 166 ms, interleaved in one process
    (`benchmarks/bench_observation.py` times it against NumPy).
    """
    return jax.random.wrap_key_data(jax.random.bits(key, (2,), jnp.uint32), impl="threefry2x32")


# Taylor coefficients of sin x / x and cos x in x^2, enough for |x| <= pi/4: the first term left
# out is below 2e-9 (float32, whose unit roundoff is 6e-8) or 1e-19 (float64).
_SIN_TERMS = {4: 5, 8: 9}
_COS_TERMS = {4: 6, 8: 10}


def _sincos_turns(t):
    """`(cos 2 pi t, sin 2 pi t)` for `t` in [0, 1], with no library sine or cosine.

    XLA's CPU sine and cosine are not vectorised (each cost ~15 logarithms). Here the angle
    is reduced exactly to the nearest quarter turn, `4 t = q + f` with `q = round(4 t)` and
    `|f| <= 1/2` (the subtraction is exact in floating point), and `x = f pi / 2` in
    `[-pi/4, pi/4]` goes through the Taylor polynomials of `sin` and `cos`, truncated below
    the dtype's rounding error; the quadrant `q mod 4` then permutes and negates `(cos x,
    sin x)`. Both come within a few units in the last place of `cos(2 pi t)` and
    `sin(2 pi t)`, closer than the library calls on the rounded angle `fl(2 pi t)`.
    """
    t4 = 4 * t
    q = jnp.round(t4)
    x = (t4 - q) * (0.5 * math.pi)
    quadrant = q.astype(jnp.int32) & 3
    x2 = x * x
    size = jnp.dtype(t.dtype).itemsize
    sin_c = [(-1) ** j / math.factorial(2 * j + 1) for j in range(_SIN_TERMS[size])]
    cos_c = [(-1) ** j / math.factorial(2 * j) for j in range(_COS_TERMS[size])]
    sin_x = sin_c[-1]
    for c in reversed(sin_c[:-1]):
        sin_x = sin_x * x2 + c
    sin_x = sin_x * x
    cos_x = cos_c[-1]
    for c in reversed(cos_c[:-1]):
        cos_x = cos_x * x2 + c
    # 2 pi t = q pi/2 + x
    cos_t = jnp.select([quadrant == 0, quadrant == 1, quadrant == 2], [cos_x, -sin_x, -cos_x],
                       sin_x)
    sin_t = jnp.select([quadrant == 0, quadrant == 1, quadrant == 2], [sin_x, cos_x, -sin_x],
                       -cos_x)
    return cos_t, sin_t


def _box_muller_normal(key, shape, dtype):
    """Standard normals by Box-Muller from 32-bit uniforms (cheaper than erfinv on CPU).

    `u1 = (bits + 0.5) 2^-32` lies in (0, 1], so the radius is finite (at most ~6.8: the
    truncated tail has probability ~1e-10, far below any Monte Carlo resolution here); the
    angle is `2 pi u2` with `u2 = bits 2^-32`, through `_sincos_turns`.
    """
    size = math.prod(shape)
    bits = jax.random.bits(key, (2, (size + 1) // 2), jnp.uint32)
    u1 = (bits[0].astype(dtype) + 0.5) * (2.0**-32)
    u2 = bits[1].astype(dtype) * (2.0**-32)
    radius = jnp.sqrt(-2.0 * jnp.log(u1))
    cos_t, sin_t = _sincos_turns(u2)
    z = jnp.concatenate([radius * cos_t, radius * sin_t])
    return z[:size].reshape(shape)


def _chunk_counts(num_states, labels_chunk, key, num_samples, chunk_size):
    """Sum the decodes of ceil(n / chunk) chunks, `labels_chunk(key_c) -> [K_true, C]` int.

    Memory is one chunk whatever `num_samples`; the tail of the last chunk is masked out. The
    counting runs in a loop of its own over the decoded state: a loop is a fusion barrier, so
    XLA materialises the labels once instead of fusing the decoder into every comparison
    (which recomputed it once per state).
    """
    num_chunks = -(-num_samples // chunk_size)

    def body(c, counts):
        labels = labels_chunk(jax.random.fold_in(key, c))  # [K_true, C]
        valid = jnp.arange(chunk_size) < (num_samples - c * chunk_size)

        def count(k, counts):
            hits = jnp.sum((labels == k) & valid, axis=1, dtype=jnp.int32)
            return counts.at[:, k].add(hits)

        return jax.lax.fori_loop(0, num_states, count, counts)

    init = jnp.zeros((num_states, num_states), dtype=jnp.int32)
    return jax.lax.fori_loop(0, num_chunks, body, init)


def _pair_whitening(means, covs):
    """The decoder's view of a draw `y = mu_i + L_i z` from true state i: for every pair
    (i, k), `W_k (y - mu_k) = G_ik z + s_ik` with `G_ik = W_k L_i` (lower triangular, a
    product of lower-triangular factors) and `s_ik = W_k (mu_i - mu_k)`.

    Returns `gain[i, k, D, D]`, `shift[i, k, D]` and `half_logdet[K]`.
    """
    chol, inv_chol, half_logdet = _precision_factors(covs)
    gain = jnp.tril(jnp.einsum("kab,ibc->ikac", inv_chol, chol))
    shift = jnp.einsum("kab,ikb->ika", inv_chol, means[:, None, :] - means[None, :, :])
    return gain, shift, half_logdet


# The unrolled decoder writes K * D (D + 1) / 2 multiply-adds into the program (one true state's
# row); above this many, compiling it would take longer than it saves, and `_decode_matmul`
# runs instead.
_UNROLL_LIMIT = 2048


def _unrolled_terms(num_states, dim):
    return num_states * dim * (dim + 1) // 2


def _decode_unrolled(z, gain, shift, half_logdet):
    """ML labels `[K_true, C]` of the draws `y_i = mu_i + L_i z` (`z[C, D]`), one fused loop a row.

    Every score is the whitened quadratic form `-0.5 ||G_ik z + s_ik||^2 - log|L_k|` (squared
    norms of exact whitened residuals, no expanded quadratic form and so no cancellation),
    written out term by term over the lower triangle of `G_ik`, with the decoded states and
    the dims unrolled: for each true state i (a `fori_loop`, which keeps the program small)
    XLA fuses the whole row into one loop over the draws, with nothing of shape `[C, K, D]`
    in memory. The running maximum keeps the first of equal scores, as `argmax` and
    `ml_decode` do.
    """
    num_states, _, dim, _ = gain.shape
    zt = z.T  # [D, C]: one row per dimension, contiguous over draws

    def row(i, labels):
        g = jax.lax.dynamic_index_in_dim(gain, i, keepdims=False)  # [K, D, D]
        s = jax.lax.dynamic_index_in_dim(shift, i, keepdims=False)  # [K, D]
        best = label = None
        for k in range(num_states):
            quad = 0.0
            for a in range(dim):
                white = s[k, a]
                for b in range(a + 1):
                    white = white + g[k, a, b] * zt[b]
                quad = quad + white * white
            score = -0.5 * quad - half_logdet[k]
            if best is None:
                best, label = score, jnp.zeros(zt.shape[1], jnp.int32)
            else:
                better = score > best
                best = jnp.where(better, score, best)
                label = jnp.where(better, k, label)
        return jax.lax.dynamic_update_index_in_dim(labels, label, i, 0)

    init = jnp.zeros((num_states, zt.shape[1]), jnp.int32)
    return jax.lax.fori_loop(0, num_states, row, init)


def _decode_matmul(z, gain, shift, half_logdet):
    """`_decode_unrolled` for many states or dims: one `[C, D] x [D, K*K*D]` matmul against
    every `G_ik`, then squared norms and `argmax` (materialises `[C, K, K, D]`)."""
    num_states, _, dim, _ = gain.shape
    flat_gain = jnp.transpose(gain, (3, 0, 1, 2)).reshape(dim, num_states * num_states * dim)
    white = (z @ flat_gain + shift.reshape(1, -1)).reshape(-1, num_states, num_states, dim)
    scores = -0.5 * jnp.sum(white**2, axis=-1) - half_logdet  # [C, K_true, K]
    return jnp.argmax(scores, axis=-1).astype(jnp.int32).T


def _decode_draws(z, gain, shift, half_logdet):
    """ML labels `[K_true, C]` of `y_i = mu_i + L_i z` for standard normals `z[C, D]`."""
    num_states, _, dim, _ = gain.shape
    if _unrolled_terms(num_states, dim) <= _UNROLL_LIMIT:
        return _decode_unrolled(z, gain, shift, half_logdet)
    return _decode_matmul(z, gain, shift, half_logdet)


@partial(jax.jit, static_argnames=("num_samples", "chunk_size"))
def _gaussian_counts(key, means, covs, num_samples, chunk_size):
    """Counts `[K, K]` of ML decodes of `num_samples` draws from each state's Gaussian.

    Common random numbers: the same standard normals z drive every true state's draws
    y_i = mu_i + L_i z. Each row is still an exact estimate from `num_samples` i.i.d. draws, so
    per-entry and Bonferroni (simultaneous) intervals keep their coverage; only the rows become
    correlated with one another. Drawing normals is a large part of the cost, and this draws K
    times fewer than independent draws per row would. Sampling and decoding are fused per
    chunk (`_decode_draws`).
    """
    _, dim = means.shape
    gain, shift, half_logdet = _pair_whitening(means, covs)

    def labels_chunk(key_c):
        z = _box_muller_normal(key_c, (chunk_size, dim), means.dtype)
        return _decode_draws(z, gain, shift, half_logdet)

    return _chunk_counts(means.shape[0], labels_chunk, _draw_key(key), num_samples, chunk_size)


@partial(jax.jit, static_argnames=("bias", "num_samples", "chunk_size"))
def _ar_counts(key, lag_pool, pool_sizes, coef, covs, bias, num_samples, chunk_size):
    """AR counts `[K, K]`; `lag_pool[K, M, r, D]` padded, `pool_sizes[K]` valid windows.

    As in `_gaussian_counts`, every true state's draws share the standard normals z (common
    random numbers, Box-Muller from threefry bits): each row stays an exact i.i.d. estimate,
    and the normals cost K times less. Measured at 10^6 draws x 6 states x 9 dims, VAR(1) with
    an intercept, on a 2-core CPU: 0.82 s against 2.5 s with K independent `jax.random.normal`
    draws per chunk.
    """
    num_states, _, order, dim = lag_pool.shape
    chol, inv_chol, half_logdet = _precision_factors(covs)
    family = VARFamily(order, bias)

    def score_chunk(key_c):
        key_idx, key_noise = jax.random.split(key_c)
        idx = jax.random.randint(key_idx, (num_states, chunk_size), 0, pool_sizes[:, None])
        lags = jnp.take_along_axis(lag_pool, idx[:, :, None, None], axis=1)  # [K, C, r, D]
        pred = jnp.einsum("kdp,scp->sckd", coef, family.window_design(lags))  # [K_true, C, K, D]
        z = _box_muller_normal(key_noise, (chunk_size, dim), coef.dtype)
        true_pred = pred[jnp.arange(num_states), :, jnp.arange(num_states)]  # [K_true, C, D]
        y = true_pred + jnp.einsum("sij,cj->sci", chol, z)
        scores = _log_lik_from_residuals(y[:, :, None, :] - pred, inv_chol, half_logdet)
        return jnp.argmax(scores, axis=-1)  # [K_true, C]

    return _chunk_counts(num_states, score_chunk, _draw_key(key), num_samples, chunk_size)


# ------------------------------------------------------------------------------ intervals


def binomial_interval(counts, num_trials, confidence, method="wilson"):
    """Two-sided interval for a binomial proportion; `counts` array, returns (lower, upper).

    "wilson": score interval (good coverage, never outside [0, 1]); "clopper-pearson": exact
    beta-quantile interval (coverage >= confidence, conservative). Float64 NumPy.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    k = np.asarray(counts, dtype=np.float64)
    n = float(num_trials)
    tail = 0.5 * (1.0 - confidence)
    if method == "wilson":
        z = stats.norm.isf(tail)
        p = k / n
        denom = 1.0 + z**2 / n
        centre = (p + z**2 / (2 * n)) / denom
        half = z / denom * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))
        # the score interval contains p; min/max only guard against rounding at p = 0 or 1
        lower = np.clip(np.minimum(centre - half, p), 0.0, 1.0)
        return lower, np.clip(np.maximum(centre + half, p), 0.0, 1.0)
    lower = np.where(k > 0, stats.beta.ppf(tail, k, n - k + 1), 0.0)
    upper = np.where(k < n, stats.beta.ppf(1 - tail, k + 1, n - k), 1.0)
    return np.nan_to_num(lower, nan=0.0), np.nan_to_num(upper, nan=1.0)


def _summarise(counts, num_samples, dtype, confidence, method, simultaneous):
    counts_np = np.asarray(counts, dtype=np.int64)
    num_states = counts_np.shape[0]
    probs = counts_np / num_samples
    stderr = np.sqrt(probs * (1 - probs) / num_samples)
    lower, upper = binomial_interval(counts_np, num_samples, confidence, method)
    num_tests = num_states * num_states if simultaneous == "matrix" else num_states
    joint = 1.0 - (1.0 - confidence) / num_tests  # Bonferroni
    sim_lower, sim_upper = binomial_interval(counts_np, num_samples, joint, method)
    as_dtype = partial(jnp.asarray, dtype=dtype)
    return ObservationMatrix(
        probs=as_dtype(probs),
        stderr=as_dtype(stderr),
        lower=as_dtype(lower),
        upper=as_dtype(upper),
        simultaneous_lower=as_dtype(sim_lower),
        simultaneous_upper=as_dtype(sim_upper),
        counts=jnp.asarray(counts_np),
        num_samples=int(num_samples),
        confidence=float(confidence),
        method=method,
        simultaneous=simultaneous,
    )


# ----------------------------------------------------------------------------- validation


def _float_array(x):
    arr = jnp.asarray(x)
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    return arr


def _check_params(means, covs):
    means = _float_array(means)
    covs = _float_array(covs)
    dtype = jnp.result_type(means.dtype, covs.dtype)
    means, covs = means.astype(dtype), covs.astype(dtype)
    if means.ndim != 2:
        raise ValueError(f"means must have shape [K, D], got shape {means.shape}")
    num_states, dim = means.shape
    if num_states < 1 or dim < 1:
        raise ValueError(f"means must have K >= 1 states and D >= 1 dims, got {means.shape}")
    if covs.shape != (num_states, dim, dim):
        raise ValueError(
            f"covs must have shape [K, D, D] = {(num_states, dim, dim)} to match means, "
            f"got {covs.shape}"
        )
    if not is_concrete(means, covs):  # traced (under jit): shapes only
        return means, covs
    _check_covs(covs, "covs")
    if not np.all(np.isfinite(np.asarray(means))):
        bad = int(np.argwhere(~np.isfinite(np.asarray(means)))[0, 0])
        raise ValueError(f"means[{bad}] (state {bad}) has non-finite entries")
    return means, covs


def _check_covs(covs, name):
    """Each covariance symmetric, finite, positive definite and not numerically singular."""
    c = np.asarray(covs, dtype=np.float64)
    eps = float(jnp.finfo(covs.dtype).eps)
    for k in range(c.shape[0]):
        ck = c[k]
        if not np.all(np.isfinite(ck)):
            raise ValueError(f"{name}[{k}] (state {k}) has non-finite entries")
        scale = max(np.max(np.abs(ck)), np.finfo(np.float64).tiny)
        if np.max(np.abs(ck - ck.T)) > 1e3 * eps * scale:
            raise ValueError(f"{name}[{k}] (state {k}) is not symmetric")
        eig = np.linalg.eigvalsh(0.5 * (ck + ck.T))
        if eig[0] <= 0:
            raise ValueError(
                f"{name}[{k}] (state {k}) is not positive definite "
                f"(smallest eigenvalue {eig[0]:.3g})"
            )
        if eig[0] <= ck.shape[0] * eps * eig[-1]:
            raise ValueError(
                f"{name}[{k}] (state {k}) is numerically singular "
                f"(eigenvalue ratio {eig[0] / eig[-1]:.3g} in {covs.dtype})"
            )


def _check_mc_options(num_samples, chunk_size, confidence, method, simultaneous, per_sample):
    if isinstance(num_samples, bool) or not isinstance(num_samples, (int, np.integer)):
        raise TypeError(f"num_samples must be an int, got {num_samples!r}")
    num_samples = int(num_samples)
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    if num_samples >= 2**31:
        raise ValueError(f"num_samples must be < 2**31 (int32 counts), got {num_samples}")
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if simultaneous not in SIMULTANEOUS:
        raise ValueError(f"simultaneous must be one of {SIMULTANEOUS}, got {simultaneous!r}")
    if chunk_size is None:
        chunk_size = max(256, _CHUNK_ELEMENTS // max(per_sample, 1))
    elif isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)):
        raise TypeError(f"chunk_size must be an int, got {chunk_size!r}")
    elif chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    return num_samples, int(min(chunk_size, num_samples))


# -------------------------------------------------------------------------------- public


def ml_decode(y: Float[ArrayLike, "... D"], means: Float[ArrayLike, "K D"],
              covs: Float[ArrayLike, "K D D"]) -> Int[Array, "..."]:
    """ML decision rule `argmax_j log N(y; mu_j, Sigma_j)`: `y[..., D]` -> int32 `[...]`.

    `means[K, D]`, `covs[K, D, D]` (SPD). Ties go to the lowest index. A frame with a NaN or
    infinite value decodes to `MISSING` (-1), never to a state: count or mask it explicitly.
    """
    means, covs = _check_params(means, covs)
    y = jnp.asarray(y, dtype=means.dtype)
    if y.ndim < 1 or y.shape[-1] != means.shape[1]:
        raise ValueError(f"y must have shape [..., D] with D = {means.shape[1]}, got {y.shape}")
    return _ml_decode(y, means, covs)


def observation_matrix(
    key: PRNGKeyArray,
    means: Float[ArrayLike, "K D"],
    covs: Float[ArrayLike, "K D D"],
    num_samples: int = 10**6,
    *,
    chunk_size: int | None = None,
    confidence: float = 0.95,
    method: str = "wilson",
    simultaneous: str = "matrix",
) -> ObservationMatrix:
    """Monte Carlo confusion matrix of the ML rule for Gaussian emissions.

    Args:
      key: PRNG key (any impl); a threefry key derived from it drives the draws, chunk c
        using `fold_in(.., c)`.
      means: `[K, D]` state means.  covs: `[K, D, D]` SPD covariances.
      num_samples: draws *per true state* (the paper uses 10**6).
      chunk_size: draws per state per chunk (memory bound); default 2**21 / (K K D) (at
        K = 6, D = 9 that is 6472, measured as fast as 2048-32768 on a 2-core CPU). Results
        are deterministic given `key` and `chunk_size`.
      confidence: level of the per-entry intervals.
      method: "wilson" or "clopper-pearson".
      simultaneous: Bonferroni family for the simultaneous intervals, "matrix" (K*K entries)
        or "row" (the K entries of each row).

    Returns:
      ObservationMatrix with `probs[i, j] ~ P(decode j | state i)` and its uncertainty.
    """
    means, covs = _check_params(means, covs)
    num_states, dim = means.shape
    num_samples, chunk_size = _check_mc_options(
        num_samples, chunk_size, confidence, method, simultaneous, num_states * num_states * dim
    )
    counts = _gaussian_counts(key, means, covs, num_samples, chunk_size)
    return _summarise(counts, num_samples, means.dtype, confidence, method, simultaneous)


def _check_ar_params(params, bias):
    """`ARParams` in the layout of `models.emissions` -> (coef, covs, order)."""
    if not isinstance(bias, (bool, np.bool_)):
        raise TypeError(f"bias must be a bool, got {bias!r}")
    coef, covs = (_float_array(a) for a in params)
    dtype = jnp.result_type(coef.dtype, covs.dtype)
    coef, covs = coef.astype(dtype), covs.astype(dtype)
    if coef.ndim != 3:
        raise ValueError(f"params.coef must have shape [K, D, P], got {coef.shape}")
    num_states, dim, p = coef.shape
    order, rest = divmod(p - int(bias), dim)
    if order < 1 or rest:
        raise ValueError(f"params.coef has P = {p} columns; it must be D * r + bias = "
                         f"{dim} * r + {int(bias)} for an order r >= 1")
    if covs.shape != (num_states, dim, dim):
        raise ValueError(f"params.cov must have shape {(num_states, dim, dim)}, got {covs.shape}")
    if not is_concrete(coef, covs):  # traced (under jit): shapes only
        return coef, covs, order
    _check_covs(covs, "params.cov")
    if not np.all(np.isfinite(np.asarray(coef))):
        raise ValueError("params.coef must be finite")
    return coef, covs, order


def ml_decode_ar(y: Float[ArrayLike, "... D"], lags: Float[ArrayLike, "... r D"],
                 params: ARParams, *, bias: bool = False) -> Int[Array, "..."]:
    """ML rule for VAR(r) emissions, decoding a frame given its observed lags.

    `o = argmax_k N(y; coef_k x, Sigma_k)`, `x = [y_{t-1}, ..., y_{t-r}, (1)]`.

    Args:
      y: `[..., D]` frames. lags: `[..., r, D]`, `lags[..., j-1, :] = y_{t-j}`.
      params: `models.emissions.ARParams`: `coef[K, D, P]` with `P = D r + bias` lag-major
        columns (`coef[k, :, (j-1) D : j D] = A_{j,k}`, the intercept `b_k` last if `bias`),
        as `models.emissions.lagged_design` builds them; `cov[K, D, D]` innovation covariances.
      bias: whether `coef` has the intercept column (`BPHMMConfig.ar_bias`).
    Returns: int32 `[...]`; `MISSING` (-1) where the frame or one of its lags is not finite.
    """
    coef, covs, order = _check_ar_params(params, bias)
    dim = coef.shape[1]
    y = jnp.asarray(y, coef.dtype)
    lags = jnp.asarray(lags, coef.dtype)
    if y.ndim < 1 or y.shape[-1] != dim:
        raise ValueError(f"y must have shape [..., D] with D = {dim}, got {y.shape}")
    if lags.shape != y.shape[:-1] + (order, dim):
        raise ValueError(f"lags must have shape {y.shape[:-1] + (order, dim)}, got {lags.shape}")
    return _ml_decode_ar(y, lags, coef, covs, bool(bias))


def observation_matrix_ar(
    key: PRNGKeyArray,
    lags: Sequence,
    params: ARParams,
    num_samples: int = 10**6,
    *,
    bias: bool = False,
    chunk_size: int | None = None,
    confidence: float = 0.95,
    method: str = "wilson",
    simultaneous: str = "matrix",
) -> ObservationMatrix:
    """Monte Carlo confusion matrix of `ml_decode_ar`, conditional on a lag distribution.

    For true state i each draw picks a lag window uniformly from `lags[i]`, draws
    `y ~ N(coef_i x, Sigma_i)` and decodes it given `x`. So `probs[i, j]` estimates
    `E_x[P(decode j | state i, lags x)]` with `x` from the user's empirical distribution
    (e.g. the windows preceding the frames segmented as state i). The true states' draws share
    their standard normals (common random numbers, as in `observation_matrix`), so the rows
    are correlated but each is an exact estimate.

    Args:
      lags: sequence of K arrays, `lags[i]` of shape `[M_i, r, D]` (M_i >= 1, finite), or one
        array `[K, M, r, D]`.
      params, bias: as in `ml_decode_ar`.
      num_samples, chunk_size, confidence, method, simultaneous: as in `observation_matrix`.
    """
    coef, covs, order = _check_ar_params(params, bias)
    num_states, dim, _ = coef.shape
    if len(lags) != num_states:
        raise ValueError(f"lags must hold one lag pool per state ({num_states}), got {len(lags)}")
    pools = []
    for i, pool in enumerate(lags):
        pool = np.asarray(pool, dtype=np.float64)
        if pool.ndim != 3 or pool.shape[1:] != (order, dim) or pool.shape[0] < 1:
            raise ValueError(
                f"lags[{i}] (state {i}) must have shape [M, r, D] = [M >= 1, {order}, {dim}], "
                f"got {pool.shape}"
            )
        if not np.all(np.isfinite(pool)):
            raise ValueError(f"lags[{i}] (state {i}) has non-finite entries; drop masked frames")
        pools.append(pool)
    sizes = np.array([p.shape[0] for p in pools])
    padded = np.zeros((num_states, sizes.max(), order, dim))
    for i, pool in enumerate(pools):
        padded[i, : sizes[i]] = pool
    num_samples, chunk_size = _check_mc_options(
        num_samples, chunk_size, confidence, method, simultaneous, num_states * num_states * dim
    )
    counts = _ar_counts(
        key,
        jnp.asarray(padded, coef.dtype),
        jnp.asarray(sizes, jnp.int32),
        coef,
        covs,
        bool(bias),
        num_samples,
        chunk_size,
    )
    return _summarise(counts, num_samples, coef.dtype, confidence, method, simultaneous)
