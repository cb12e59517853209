"""The VAR(r) emission family (BP-AR-HMM) with its matrix-normal-inverse-Wishart prior.

``y_t | z_t = k ~ N(coef_k @ x_t, cov_k)`` with the lagged design
``x_t = [y_{t-1}, ..., y_{t-r}, (1)]`` (lag-major columns, ``P = D * r + bias``, the bias
column last), ``cov_k ~ IW(dof, scale)`` and ``coef_k | cov_k ~ MN(loc, cov_k,
inv(col_precision))`` (:class:`MNIW`), i.e. ``vec(coef_k) ~ N(vec(loc), inv(col_precision) (x)
cov_k)``. So ``coef[k, :, (j-1) D : j D]`` is the lag-``j`` matrix ``A_{j,k}`` and, with a bias,
``coef[k, :, -1]`` the intercept: the one VAR parameter layout of the code base.

First frames: a frame ``t`` is modelled only if ``t >= r`` and frames ``t, t-1, ..., t-r`` are
all observed (:func:`ar_mask`). Other frames are *conditioned on, not modelled*: no likelihood
and no statistics (the conditional likelihood of Fox et al. 2014); their state is still part
of the chain. :class:`VARFamily` exposes the unvalidated jitted cores; the module-level
functions validate their inputs, then call them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import cho_solve, solve_triangular

from models.emissions.wishart import (
    HIGHEST,
    Array,
    as_float_tuple,
    batch_shape,
    check_positive,
    check_spd,
    check_y_mask,
    check_z,
    float_dtype,
    inv_wishart_draw,
    inv_wishart_logpdf,
    label_weighted_sums,
    log_marginal_iw_part,
    logdet_chol,
    swap,
    sym,
)
from models.validation import check_finite, check_int

__all__ = [
    "MNIW",
    "ARParams",
    "ARSequenceStats",
    "ARStats",
    "VARFamily",
    "ar_log_likelihood",
    "ar_mask",
    "ar_stats",
    "default_mniw",
    "lagged_design",
    "mniw_log_marginal",
    "mniw_log_prob",
    "mniw_posterior",
    "sample_mniw",
    "validate_ar_params",
    "validate_mniw",
]


class MNIW(NamedTuple):
    """Matrix-normal-inverse-Wishart: ``Sigma ~ IW(dof, scale)``,
    ``A | Sigma ~ MN(loc, row cov Sigma, col cov inv(col_precision))``."""

    loc: Array  # [..., D, P]
    col_precision: Array  # [..., P, P]
    dof: Array  # [...]
    scale: Array  # [..., D, D]


class ARParams(NamedTuple):
    """VAR(r) emission parameters: ``y_t = coef @ x_t + e_t``, ``e_t ~ N(0, cov)``."""

    coef: Array  # [K, D, P]
    cov: Array  # [K, D, D]


class ARStats(NamedTuple):
    """Sufficient statistics of the usable VAR frames assigned to each state."""

    count: Array  # [K]
    sum_xx: Array  # [K, P, P]
    sum_yx: Array  # [K, D, P]
    sum_yy: Array  # [K, D, D]


# --------------------------------------------------------------------------------------------
# Validation and default prior


def validate_mniw(mniw: MNIW, name: str = "mniw") -> MNIW:
    """Check shapes and values of an MNIW; return it with float fields of one dtype."""
    mniw = as_float_tuple(mniw, MNIW)
    if mniw.loc.ndim < 2:
        raise ValueError(f"{name}.loc must have shape [..., D, P], got {mniw.loc.shape}")
    d, p = mniw.loc.shape[-2:]
    if mniw.scale.shape[-2:] != (d, d):
        raise ValueError(f"{name}.scale must have shape [..., {d}, {d}], got {mniw.scale.shape}")
    if mniw.col_precision.shape[-2:] != (p, p):
        raise ValueError(
            f"{name}.col_precision must have shape [..., {p}, {p}], got "
            f"{mniw.col_precision.shape}"
        )
    batch_shape(name, mniw.loc.shape[:-2], mniw.col_precision.shape[:-2], mniw.dof.shape,
                mniw.scale.shape[:-2])
    check_positive(f"{name}.dof", mniw.dof, d - 1, f"> D - 1 = {d - 1}")
    check_spd(f"{name}.scale", mniw.scale)
    check_spd(f"{name}.col_precision", mniw.col_precision)
    check_finite(f"{name}.loc", mniw.loc)
    return mniw


def validate_ar_params(params: ARParams, name: str = "params") -> ARParams:
    """Check ``coef[K, D, P]``, ``cov[K, D, D]`` (SPD, finite)."""
    params = as_float_tuple(params, ARParams)
    if params.coef.ndim != 3:
        raise ValueError(f"{name}.coef must have shape [K, D, P], got {params.coef.shape}")
    k, d, _ = params.coef.shape
    if params.cov.shape != (k, d, d):
        raise ValueError(f"{name}.cov must have shape [{k}, {d}, {d}], got {params.cov.shape}")
    check_finite(f"{name}.coef", params.coef)
    check_spd(f"{name}.cov", params.cov)
    return params


def check_ar_sizes(dim: int, order: int, bias: bool, p: int | None = None,
                   num_frames: int | None = None) -> None:
    """``P = D * order + bias`` columns, and sequences longer than ``order`` frames."""
    if p is not None and p != dim * order + int(bias):
        raise ValueError(
            f"params.coef has P = {p} columns but D * order + bias = {dim} * {order} + "
            f"{int(bias)} = {dim * order + int(bias)}"
        )
    if num_frames is not None and num_frames <= order:
        raise ValueError(f"sequences have T = {num_frames} frames; a VAR({order}) needs T > order")


def default_mniw(dim: int, order: int, *, bias: bool = False, col_precision: float = 10.0,
                 bias_precision: float | None = None, lag1_coef: float = 0.0,
                 dof: float | None = None, cov_scale: float = 1.0, scale=None,
                 dtype=None) -> MNIW:
    """Weakly informative MNIW for a VAR(order) on standardised data (unbatched).

    Prior mean ``M = 0`` (Fox et al. 2014); ``lag1_coef`` sets the lag-1 block to
    ``lag1_coef * I`` instead (e.g. 1.0 for a random-walk prior). Column precision
    ``col_precision * I`` (the bias column uses ``bias_precision``, default the same),
    ``dof = dim + 2`` and ``scale = (dof - dim - 1) * cov_scale * I`` so ``E[Sigma] =
    cov_scale * I``. For smooth, high-rate data the innovation covariance is much smaller
    than the marginal one: set ``cov_scale`` from the data (e.g. the variance of differences).
    """
    dim = check_int("dim", dim, 1)
    order = check_int("order", order, 1)
    dtype = dtype or jnp.result_type(float)
    p = dim * order + int(bool(bias))
    dof = dim + 2.0 if dof is None else dof
    if dof <= dim + 1 and scale is None:
        raise ValueError(f"dof must be > dim + 1 = {dim + 1} to set scale from cov_scale; "
                         f"pass scale explicitly")
    loc = jnp.zeros((dim, p), dtype).at[:, :dim].set(lag1_coef * jnp.eye(dim, dtype=dtype))
    diag = jnp.full(p, col_precision, dtype)
    if bias:
        diag = diag.at[-1].set(col_precision if bias_precision is None else bias_precision)
    if scale is None:
        scale = (dof - dim - 1) * cov_scale * jnp.eye(dim, dtype=dtype)
    mniw = MNIW(loc, jnp.diag(diag), jnp.asarray(dof, dtype), jnp.asarray(scale, dtype))
    return validate_mniw(mniw, "default_mniw")


# --------------------------------------------------------------------------------------------
# Jitted cores (valid input assumed)


@partial(jax.jit, static_argnames=("order", "bias"))
def _lagged_design(y: Array, order: int, bias: bool) -> Array:
    n, t, _ = y.shape
    lags = [jnp.pad(y, ((0, 0), (j, 0), (0, 0)))[:, :t] for j in range(1, order + 1)]
    if bias:
        lags.append(jnp.ones((n, t, 1), y.dtype))
    x = jnp.concatenate(lags, axis=-1)
    # Frames t < order have no full history: zero rows (they are never modelled).
    return jnp.where((jnp.arange(t) >= order)[None, :, None], x, 0)


@partial(jax.jit, static_argnames=("order",))
def _ar_mask(mask: Array, order: int) -> Array:
    t = mask.shape[1]
    ok = mask & (jnp.arange(t) >= order)[None, :]
    for j in range(1, order + 1):
        ok = ok & jnp.pad(mask, ((0, 0), (j, 0)))[:, :t]
    return ok


@partial(jax.jit, static_argnames=("order", "bias", "batch_size"))
def _log_likelihood(params: ARParams, y: Array, mask: Array, order: int, bias: bool,
                    batch_size: int | None = None) -> Array:
    y = jnp.where(mask[..., None], y, 0)
    # Usable frames only see observed lags.
    yx = jnp.concatenate([y, _lagged_design(y, order, bias)], axis=-1)
    usable = _ar_mask(mask, order)

    def one_state(p):
        return _var_logpdf(yx, *p)

    ll = lax.map(one_state, tuple(params), batch_size=batch_size)
    return jnp.where(usable[..., None], jnp.moveaxis(ll, 0, -1), 0)


def _var_logpdf(yx: Array, coef: Array, cov: Array, offset: Array | None = None) -> Array:
    """``[N, T]`` log N(y_t; A x_t (+ offset_n), Sigma) from ``yx = [y, x]`` ``[N, T, D + P]``.

    The whitened residual ``L^{-1} (y - A x) = [L^{-1}, -L^{-1} A] [y; x]`` (Sigma = L L^T)
    is one GEMM over the frames, where the prediction, the residual and its whitening took two
    and a pass between them: 1.6x faster at 4 x 14000 frames (the same arithmetic up to
    rounding)."""
    n, t, dp = yx.shape
    d = cov.shape[-1]
    chol = jnp.linalg.cholesky(cov)
    whiten = solve_triangular(chol, jnp.eye(d, dtype=cov.dtype), lower=True)
    w = jnp.matmul(yx.reshape(n * t, dp), swap(jnp.concatenate(
        [whiten, -jnp.matmul(whiten, coef, precision=HIGHEST)], axis=-1)),
        precision=HIGHEST).reshape(n, t, d)
    if offset is not None:  # [N, D]
        w = w - jnp.matmul(offset, swap(whiten), precision=HIGHEST)[:, None, :]
    maha = jnp.sum(w * w, axis=-1)
    return -0.5 * (d * math.log(2 * math.pi) + logdet_chol(chol) + maha)


@partial(jax.jit, static_argnames=("num_states", "order", "bias"))
def _stats(y: Array, mask: Array, z: Array, num_states: int, order: int, bias: bool) -> ARStats:
    y = jnp.where(mask[..., None], y, 0)
    x = _lagged_design(y, order, bias)
    usable = _ar_mask(mask, order)
    w = jax.nn.one_hot(z, num_states, dtype=y.dtype) * usable[..., None]
    count = jnp.sum(w, axis=(0, 1))
    # One GEMM per state over [x, y] gives all three sums (its blocks): one weighted copy of
    # the frames and one pass, where a GEMM per sum took three of each.
    p = x.shape[-1]
    (sums,) = label_weighted_sums(z, usable.astype(y.dtype), num_states,
                                  [(jnp.concatenate([x, y], -1),) * 2])
    return ARStats(count, sums[:, :p, :p], sums[:, p:, :p], sums[:, p:, p:])


@jax.jit
def _posterior(prior: MNIW, stats: ARStats) -> MNIW:
    m, k0 = prior.loc, prior.col_precision
    k_n = k0 + stats.sum_xx
    # Regress y - M x on x: the prior on A - M has mean 0, so zero stats return the prior.
    e = stats.sum_yx - jnp.matmul(m, stats.sum_xx, precision=HIGHEST)  # sum (y - M x) x^T
    syy_c = (stats.sum_yy - jnp.matmul(m, swap(stats.sum_yx), precision=HIGHEST)
             - jnp.matmul(stats.sum_yx, swap(m), precision=HIGHEST)
             + jnp.matmul(jnp.matmul(m, stats.sum_xx, precision=HIGHEST), swap(m),
                          precision=HIGHEST))
    chol = jnp.linalg.cholesky(k_n)
    w = solve_triangular(chol, swap(e), lower=True)  # [P, D]; e K_n^-1 e^T = w^T w
    loc_n = m + swap(cho_solve((chol, True), swap(e)))
    scale_n = prior.scale + sym(syy_c) - sym(jnp.matmul(swap(w), w, precision=HIGHEST))
    return MNIW(loc_n, sym(k_n), prior.dof + stats.count, scale_n)


def _sample(key: Array, mniw: MNIW) -> ARParams:
    d, p = mniw.loc.shape[-2:]
    batch = jnp.broadcast_shapes(mniw.loc.shape[:-2], mniw.col_precision.shape[:-2],
                                 mniw.dof.shape, mniw.scale.shape[:-2])
    loc = jnp.broadcast_to(mniw.loc, batch + (d, p))
    col_prec = jnp.broadcast_to(mniw.col_precision, batch + (p, p))
    dof = jnp.broadcast_to(mniw.dof, batch)
    scale = jnp.broadcast_to(mniw.scale, batch + (d, d))
    key_cov, key_coef = jax.random.split(key)
    cov, g = inv_wishart_draw(key_cov, dof, scale)
    return ARParams(_coef_draw(key_coef, loc, col_prec, g), cov)


@jax.jit
def _coef_draw(key: Array, loc: Array, col_prec: Array, g: Array) -> Array:
    # A = M + G Z L^{-1} with K = L L^T: rows of Z L^{-1} have covariance K^{-1}.
    z = jax.random.normal(key, loc.shape, loc.dtype)
    chol = jnp.linalg.cholesky(col_prec)
    z_col = swap(solve_triangular(chol, swap(z), lower=True, trans="T"))
    return loc + jnp.matmul(g, z_col, precision=HIGHEST)


@jax.jit
def _log_prob(params: ARParams, mniw: MNIW) -> Array:
    d, p = mniw.loc.shape[-2:]
    cov_chol = jnp.linalg.cholesky(params.cov)
    prec_chol = jnp.linalg.cholesky(mniw.col_precision)
    # tr(K E^T Sigma^{-1} E) = ||L_Sigma^{-1} E L_K||_F^2.
    e = solve_triangular(cov_chol, params.coef - mniw.loc, lower=True)
    quad = jnp.sum(jnp.matmul(e, prec_chol, precision=HIGHEST) ** 2, axis=(-2, -1))
    log_mn = (-0.5 * d * p * math.log(2 * math.pi) - 0.5 * p * logdet_chol(cov_chol)
              + 0.5 * d * logdet_chol(prec_chol) - 0.5 * quad)
    return log_mn + inv_wishart_logpdf(cov_chol, mniw.dof, mniw.scale)


@jax.jit
def _log_marginal(prior: MNIW, post: MNIW) -> Array:
    d = prior.loc.shape[-2]
    return (log_marginal_iw_part(prior, post, d)
            + 0.5 * d * (logdet_chol(jnp.linalg.cholesky(prior.col_precision))
                         - logdet_chol(jnp.linalg.cholesky(post.col_precision))))


@jax.jit
def _point(post: MNIW) -> ARParams:
    d = post.loc.shape[-2]
    return ARParams(post.loc, post.scale / (post.dof + d + 1)[..., None, None])


# --------------------------------------------------------------------------------------------
# Sequence offsets of the intercept (BPHMMConfig.sequence_effects = c, with a bias column):
# sequence i's frames in state k follow ``y_t = coef_k x_t + offset_ik + e_t`` with
# ``offset_ik ~ N(0, cov_k / c)``. Integrating the offset out gives the frames' residuals
# ``Y - X coef_k^T`` the row covariance ``V = I + J / c`` (column covariance cov_k), and
# ``V^{-1} = I - J / (n + c)``, ``|V| = (n + c) / c``: the matrix-normal likelihood with every
# sum shrunk by its sequence's totals, ``Sxx - s_x s_x^T / (n + c)`` and so on, times
# ``(c / (n + c))^{D/2}``. The MNIW prior stays conjugate (:func:`offset_stats`). The Gaussian
# family is the case ``x_t = 1`` (models.emissions.gaussian).


class ARSequenceStats(NamedTuple):
    """Per-sequence statistics ``[N, K, ...]`` of each state's usable VAR frames."""

    count: Array  # [N, K]
    sum_x: Array  # [N, K, P]
    sum_y: Array  # [N, K, D]
    sum_xx: Array  # [N, K, P, P]
    sum_yx: Array  # [N, K, D, P]
    sum_yy: Array  # [N, K, D, D]


@partial(jax.jit, static_argnames=("num_states", "order", "bias"))
def sequence_stats(y: Array, mask: Array, z: Array, num_states: int, order: int,
                   bias: bool) -> ARSequenceStats:
    """Per-sequence statistics of each state's usable frames (:func:`ar_mask`)."""
    y = jnp.where(mask[..., None], y, 0)
    x = _lagged_design(y, order, bias)
    w = jax.nn.one_hot(z, num_states, dtype=y.dtype) * _ar_mask(mask, order)[..., None]

    def sums(a, b):
        return jnp.einsum("ntk,nti,ntj->nkij", w, a, b, precision=HIGHEST)

    return ARSequenceStats(
        jnp.sum(w, axis=1), jnp.einsum("ntk,ntp->nkp", w, x, precision=HIGHEST),
        jnp.einsum("ntk,ntd->nkd", w, y, precision=HIGHEST), sums(x, x), sums(y, x), sums(y, y))


def _outer(a, b):
    return a[..., :, None] * b[..., None, :]


@jax.jit
def offset_stats(seq: ARSequenceStats, concentration) -> tuple[ARStats, Array]:
    """Per-sequence statistics -> (pooled statistics of (coef_k, cov_k) with the offsets
    integrated out, ``[K]`` log normaliser ``(D/2) sum_i log(c / (n_ik + c))``)."""
    d = seq.sum_y.shape[-1]
    inv = 1.0 / (seq.count + concentration)[..., None, None]  # [N, K, 1, 1]
    stats = ARStats(jnp.sum(seq.count, 0),
                    jnp.sum(seq.sum_xx - inv * _outer(seq.sum_x, seq.sum_x), 0),
                    jnp.sum(seq.sum_yx - inv * _outer(seq.sum_y, seq.sum_x), 0),
                    jnp.sum(seq.sum_yy - inv * _outer(seq.sum_y, seq.sum_y), 0))
    keep = concentration / (seq.count + concentration)
    return stats, 0.5 * d * jnp.sum(jnp.log(keep), 0)


@jax.jit
def offset_mean(params: ARParams, seq: ARSequenceStats, concentration) -> Array:
    """``[N, K, D]`` conditional means of the offsets given (coef_k, cov_k) and the frames:
    ``(s_y - coef_k s_x) / (n + c)`` (0 where a sequence has no frame of the state)."""
    resid = seq.sum_y - jnp.einsum("kdp,nkp->nkd", params.coef, seq.sum_x, precision=HIGHEST)
    return resid / (seq.count + concentration)[..., None]


@jax.jit
def offset_draw(key: Array, params: ARParams, seq: ARSequenceStats, concentration) -> Array:
    """``[N, K, D]`` offsets from their conditional given (coef_k, cov_k) and the frames:
    ``N((s_y - coef_k s_x) / (n + c), cov_k / (n + c))``."""
    prec = seq.count + concentration  # [N, K]
    loc = offset_mean(params, seq, concentration)
    eps = jax.random.normal(key, loc.shape, loc.dtype)
    chol = jnp.linalg.cholesky(params.cov)
    return loc + jnp.einsum("kij,nkj->nki", chol, eps, precision=HIGHEST) / jnp.sqrt(
        prec)[..., None]


@partial(jax.jit, static_argnames=("order", "bias"))
def offset_residuals(params: ARParams, y: Array, mask: Array, order: int, bias: bool) -> Array:
    """``[N, T, K, D]`` residuals ``y_t - coef_k x_t`` of every frame under every state (zero
    where masked), whose mean the state's intercept offset shifts."""
    y = jnp.where(mask[..., None], y, 0)
    x = _lagged_design(y, order, bias)
    return y[:, :, None, :] - jnp.einsum("kdp,ntp->ntkd", params.coef, x, precision=HIGHEST)


def with_offsets(coef: Array, offsets: Array) -> Array:
    """Sequence-specific coefficients: ``offsets[..., D]`` added to the intercept column of
    ``coef[..., D, P]`` (broadcast over leading axes)."""
    coef = jnp.broadcast_to(coef, offsets.shape[:-1] + coef.shape[-2:])
    return coef.at[..., -1].add(offsets)


def sequence_prior(prior: MNIW, concentration) -> MNIW:
    """The MNIW law of one sequence's own coefficients (intercept + offset, with cov_k): the
    column covariance gains ``e e^T / c`` (e the intercept column), so by Sherman-Morrison
    the column precision becomes ``K - (K e)(K e)^T / (c + K_PP)``."""
    k_e = prior.col_precision[..., :, -1]
    k_pp = prior.col_precision[..., -1, -1]
    col = prior.col_precision - _outer(k_e, k_e) / (concentration + k_pp)[..., None, None]
    return prior._replace(col_precision=sym(col))


def offset_given_sequence_coef(key: Array, prior: MNIW, own: ARParams, concentration) -> Array:
    """A draw of the offset given one sequence's own coefficients ``coef_k + offset e^T`` and
    cov_k (the only sequence that uses the state; then ``coef_k`` is ``own`` less the offset
    in the intercept): ``N((own - M) K e / (c + K_PP), cov_k / (c + K_PP))``."""
    k_pp = prior.col_precision[..., -1, -1]
    k_e = prior.col_precision[..., :, -1]
    prec = concentration + k_pp
    loc = jnp.einsum("...dp,...p->...d", own.coef - prior.loc, k_e,
                     precision=HIGHEST) / prec[..., None]
    eps = jax.random.normal(key, loc.shape, loc.dtype)
    return loc + jnp.einsum("...ij,...j->...i", jnp.linalg.cholesky(own.cov), eps,
                            precision=HIGHEST) / jnp.sqrt(prec)[..., None]


@partial(jax.jit, static_argnames=("order", "bias"))
def offset_log_likelihood(params: ARParams, offsets: Array, y: Array, mask: Array, order: int,
                          bias: bool) -> Array:
    """`[N, T, K]` frame log-likelihoods with sequence offsets `[N, K, D]` of the intercept
    (0 at unusable frames)."""
    y = jnp.where(mask[..., None], y, 0)
    yx = jnp.concatenate([y, _lagged_design(y, order, bias)], axis=-1)
    usable = _ar_mask(mask, order)

    def one_state(p):
        return _var_logpdf(yx, *p)  # coef [D, P], cov [D, D], offsets [N, D]

    ll = lax.map(one_state, (params.coef, params.cov, jnp.swapaxes(offsets, 0, 1)))
    return jnp.where(usable[..., None], jnp.moveaxis(ll, 0, -1), 0)


@dataclass(frozen=True)
class VARFamily:
    """The VAR(``order``) family's fast paths (no validation), following
    :class:`models.emissions.EmissionFamily`; ``bias`` adds an intercept column."""

    order: int = 1
    bias: bool = False
    params_cls = ARParams

    def num_columns(self, dim: int) -> int:
        """``P = D * order + bias``, the columns of ``coef`` and of the design."""
        return dim * self.order + int(self.bias)

    def usable(self, mask: Array) -> Array:
        """Frames with a likelihood: ``t >= order`` and the frame and its lags observed."""
        return _ar_mask(mask, self.order)

    def design(self, y: Array) -> Array:
        """``x[N, T, P]`` of ``y[N, T, D]`` (zero rows for ``t < order``; NaN-free ``y``)."""
        return _lagged_design(y, self.order, self.bias)

    def window_design(self, lags: Array) -> Array:
        """``x[..., P]`` of lag windows ``lags[..., order, D]``, ``lags[..., j-1, :] = y_{t-j}``
        (the row of :meth:`design` at a frame whose lags these are)."""
        x = lags.reshape(lags.shape[:-2] + (-1,))
        if self.bias:
            x = jnp.concatenate([x, jnp.ones(x.shape[:-1] + (1,), x.dtype)], axis=-1)
        return x

    def log_likelihood(self, params: ARParams, y: Array, mask: Array, *,
                       batch_size: int | None = None) -> Array:
        """`[N, T, K]` frame log-likelihoods under every state (0 at unusable frames)."""
        return _log_likelihood(params, y, mask, self.order, self.bias, batch_size=batch_size)

    def stats(self, y: Array, mask: Array, z: Array, num_states: int) -> ARStats:
        """Sufficient statistics of each state's usable frames (z outside 0..K-1: none)."""
        return _stats(y, mask, z, num_states, self.order, self.bias)

    def posterior(self, prior: MNIW, stats: ARStats) -> MNIW:
        """Conjugate posterior of each state given its statistics."""
        return _posterior(prior, stats)

    def sample(self, key: Array, posterior: MNIW) -> ARParams:
        """One draw of every state's parameters from `posterior`."""
        return _sample(key, posterior)

    def log_prob(self, params: ARParams, prior: MNIW) -> Array:
        """Log density of `params` under `prior`, per state."""
        return _log_prob(params, prior)

    def log_marginal(self, prior: MNIW, posterior: MNIW) -> Array:
        """Log marginal likelihood of the frames behind `posterior` (parameters integrated out)."""
        return _log_marginal(prior, posterior)

    def point(self, posterior: MNIW) -> ARParams:
        """Coefficients ``loc`` and the inverse-Wishart mode ``scale / (dof + D + 1)``."""
        return _point(posterior)

    # Sequence offsets of the intercept (needs ``bias``; see :func:`offset_stats`).

    def sequence_stats(self, y: Array, mask: Array, z: Array,
                       num_states: int) -> ARSequenceStats:
        """Per-sequence statistics of each state's usable frames."""
        return sequence_stats(y, mask, z, num_states, self.order, self.bias)

    def offset_stats(self, seq: ARSequenceStats, concentration) -> tuple[ARStats, Array]:
        """Pooled statistics with the offsets integrated out, and the ``[K]`` log normaliser."""
        return offset_stats(seq, concentration)

    def offset_mean(self, params: ARParams, seq: ARSequenceStats, concentration) -> Array:
        """``[N, K, D]`` conditional means of the offsets given the parameters and frames."""
        return offset_mean(params, seq, concentration)

    def offset_draw(self, key: Array, params: ARParams, seq: ARSequenceStats,
                    concentration) -> Array:
        """``[N, K, D]`` offsets from their conditional given the parameters and the frames."""
        return offset_draw(key, params, seq, concentration)

    def offset_log_likelihood(self, params: ARParams, offsets: Array, y: Array,
                              mask: Array) -> Array:
        """`[N, T, K]` frame log-likelihoods with sequence offsets."""
        return offset_log_likelihood(params, offsets, y, mask, self.order, self.bias)

    def offset_residuals(self, params: ARParams, y: Array, mask: Array) -> Array:
        """``[N, T, K, D]`` residuals ``y_t - coef_k x_t``, whose mean an offset shifts."""
        return offset_residuals(params, y, mask, self.order, self.bias)

    def sequence_prior(self, prior: MNIW, concentration) -> MNIW:
        """The prior of one sequence's own parameters (shared ones plus its offset)."""
        return sequence_prior(prior, concentration)

    def with_offset(self, params: ARParams, offsets: Array) -> ARParams:
        """One sequence's own parameters: ``offsets[K, D]`` added to the intercepts."""
        return params._replace(coef=with_offsets(params.coef, offsets))

    def shared_given_own(self, key: Array, prior: MNIW, own: ARParams,
                         concentration) -> tuple[ARParams, Array]:
        """(shared parameters, offset) drawn given one sequence's own parameters, which only
        that sequence uses: the offset from its conditional, the intercept less it."""
        offset = offset_given_sequence_coef(key, prior, own, concentration)
        return own._replace(coef=with_offsets(own.coef, -offset)), offset


# --------------------------------------------------------------------------------------------
# Validated public functions


def lagged_design(y, order: int, *, bias: bool = False, mask=None) -> Array:
    """VAR design ``x[N, T, P]``: ``x_t = [y_{t-1}, ..., y_{t-order}, (1)]``, P = D order + bias.

    Rows with ``t < order`` are all zero (bias included). With ``mask`` given, masked frames
    of ``y`` are zeroed first so NaN there cannot leak into the design.
    """
    order = check_int("order", order, 1)
    y = jnp.asarray(y)
    if y.ndim != 3:
        raise ValueError(f"y must have shape [N, T, D], got {y.shape}")
    if not jnp.issubdtype(y.dtype, jnp.floating):
        y = y.astype(float_dtype(y))
    if mask is not None:
        y, mask = check_y_mask(y, mask)
        y = jnp.where(mask[..., None], y, 0)
    return _lagged_design(y, order, bool(bias))


def ar_mask(mask, order: int) -> Array:
    """Usable VAR frames ``[N, T]``: ``t >= order`` and frames ``t, t-1, ..., t-order`` observed."""
    order = check_int("order", order, 1)
    mask = jnp.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must have shape [N, T], got {mask.shape}")
    if mask.dtype != jnp.bool_:
        raise TypeError(f"mask must be boolean (True = observed frame), got dtype {mask.dtype}")
    return _ar_mask(mask, order)


def ar_log_likelihood(params: ARParams, y, mask, *, order: int, bias: bool = False,
                      batch_size: int | None = None) -> Array:
    """``log N(y_t; coef_k @ x_t, cov_k)`` as ``[N, T, K]``; 0 where :func:`ar_mask` is False."""
    order = check_int("order", order, 1)
    params = validate_ar_params(params)
    y, mask = check_y_mask(y, mask, params.coef.shape[1])
    check_ar_sizes(y.shape[2], order, bias, params.coef.shape[2], y.shape[1])
    return _log_likelihood(params, y, mask, order, bool(bias), batch_size=batch_size)


def ar_stats(y, mask, z, num_states: int, *, order: int, bias: bool = False) -> ARStats:
    """VAR statistics ``sum x x^T``, ``sum y x^T``, ``sum y y^T`` over usable frames per state.

    Only frames where :func:`ar_mask` is True count (the first ``order`` frames and frames
    with a missing lag are conditioned on).
    """
    num_states = check_int("num_states", num_states, 1)
    order = check_int("order", order, 1)
    y, mask = check_y_mask(y, mask)
    check_ar_sizes(y.shape[2], order, bias, num_frames=y.shape[1])
    z = check_z(z, y.shape[:2], num_states, ar_mask(mask, order))
    return _stats(y, mask, z, num_states, order, bool(bias))


def mniw_posterior(prior: MNIW, stats: ARStats) -> MNIW:
    """Conjugate MNIW update (Fox 2009, appendix), batched over states.

    ``K_n = K + Sxx``, ``M_n = (M K + Syx) K_n^{-1}``, ``dof_n = dof + n``,
    ``scale_n = scale + Syy + M K M^T - M_n K_n M_n^T`` (computed in the centred form
    around ``M``). Zero statistics return the prior.
    """
    prior = validate_mniw(prior, "prior")
    stats = ARStats(*[jnp.asarray(s, prior.loc.dtype) for s in stats])
    d, p = prior.loc.shape[-2:]
    if (stats.sum_xx.shape[-2:] != (p, p) or stats.sum_yx.shape[-2:] != (d, p)
            or stats.sum_yy.shape[-2:] != (d, d)):
        raise ValueError(
            f"stats do not match the prior's D = {d}, P = {p}: sum_xx {stats.sum_xx.shape}, "
            f"sum_yx {stats.sum_yx.shape}, sum_yy {stats.sum_yy.shape}"
        )
    return _posterior(prior, stats)


def sample_mniw(key: Array, mniw: MNIW) -> ARParams:
    """Draw ``(coef[..., D, P], cov[..., D, D])`` from an MNIW batched over its leading dims."""
    return _sample(key, validate_mniw(mniw))


def mniw_log_prob(params: ARParams, mniw: MNIW) -> Array:
    """``log MNIW(coef, cov)`` -> batch shape; NaN if ``cov`` is not SPD."""
    mniw = validate_mniw(mniw)
    params = ARParams(*[jnp.asarray(a, mniw.loc.dtype) for a in params])
    d, p = mniw.loc.shape[-2:]
    if params.coef.shape[-2:] != (d, p) or params.cov.shape[-2:] != (d, d):
        raise ValueError(f"params do not match the prior's D = {d}, P = {p}: coef "
                         f"{params.coef.shape}, cov {params.cov.shape}")
    return _log_prob(params, mniw)


def mniw_log_marginal(prior: MNIW, stats: ARStats) -> Array:
    """Log marginal likelihood of each state's usable frames under the MNIW prior -> ``[K]``.

    As :func:`models.emissions.gaussian.niw_log_marginal`, with ``D/2 (log|K| - log|K_n|)``
    for the kappa term.
    """
    prior = validate_mniw(prior, "prior")
    return _log_marginal(prior, mniw_posterior(prior, stats))
