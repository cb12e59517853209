"""The Gaussian emission family (BP-HMM) with its normal-inverse-Wishart prior.

``y_t | z_t = k ~ N(mean_k, cov_k)``, ``cov_k ~ IW(dof, scale)``,
``mean_k | cov_k ~ N(loc, cov_k / kappa)`` (:class:`NIW`). :class:`GaussianFamily` exposes the
unvalidated jitted cores; the module-level functions validate their inputs, then call them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import solve_triangular

from models.emissions.wishart import (
    HIGHEST,
    Array,
    as_float_tuple,
    batch_shape,
    check_positive,
    check_spd,
    check_y_mask,
    check_z,
    inv_wishart_draw,
    inv_wishart_logpdf,
    label_weighted_sums,
    log_marginal_iw_part,
    logdet_chol,
    mvn_logpdf_resid,
    outer,
    sym,
)
from models.validation import check_finite, check_int

__all__ = [
    "NIW",
    "GaussianFamily",
    "GaussianParams",
    "GaussianStats",
    "default_niw",
    "gaussian_log_likelihood",
    "gaussian_stats",
    "niw_log_marginal",
    "niw_log_prob",
    "niw_posterior",
    "sample_niw",
    "validate_gaussian_params",
    "validate_niw",
]


class NIW(NamedTuple):
    """Normal-inverse-Wishart: ``Sigma ~ IW(dof, scale)``, ``mu | Sigma ~ N(loc, Sigma/kappa)``."""

    loc: Array  # [..., D]
    kappa: Array  # [...]
    dof: Array  # [...]  (dof > D - 1)
    scale: Array  # [..., D, D]  (SPD)


class GaussianParams(NamedTuple):
    """Gaussian emission parameters, one per state."""

    mean: Array  # [K, D]
    cov: Array  # [K, D, D]


class GaussianStats(NamedTuple):
    """Sufficient statistics of the frames assigned to each state."""

    count: Array  # [K] (the weight of the mean term)
    sum_y: Array  # [K, D]
    sum_yy: Array  # [K, D, D]
    # [K] frames behind the covariance where they differ from `count` (sequence offsets
    # integrated out, :func:`offset_stats`); None: `count`.
    dof_count: Array | None = None


# --------------------------------------------------------------------------------------------
# Validation and default prior


def validate_niw(niw: NIW, name: str = "niw") -> NIW:
    """Check shapes and values of an NIW; return it with float fields of one dtype."""
    niw = as_float_tuple(niw, NIW)
    if niw.loc.ndim < 1:
        raise ValueError(f"{name}.loc must have shape [..., D], got {niw.loc.shape}")
    d = niw.loc.shape[-1]
    if niw.scale.shape[-2:] != (d, d):
        raise ValueError(f"{name}.scale must have shape [..., {d}, {d}], got {niw.scale.shape}")
    batch_shape(name, niw.loc.shape[:-1], niw.kappa.shape, niw.dof.shape, niw.scale.shape[:-2])
    check_positive(f"{name}.kappa", niw.kappa)
    check_positive(f"{name}.dof", niw.dof, d - 1, f"> D - 1 = {d - 1}")
    check_spd(f"{name}.scale", niw.scale)
    check_finite(f"{name}.loc", niw.loc)
    return niw


def validate_gaussian_params(params: GaussianParams, name: str = "params") -> GaussianParams:
    """Check ``mean[K, D]``, ``cov[K, D, D]`` (SPD, finite)."""
    params = as_float_tuple(params, GaussianParams)
    if params.mean.ndim != 2:
        raise ValueError(f"{name}.mean must have shape [K, D], got {params.mean.shape}")
    k, d = params.mean.shape
    if params.cov.shape != (k, d, d):
        raise ValueError(f"{name}.cov must have shape [{k}, {d}, {d}], got {params.cov.shape}")
    check_finite(f"{name}.mean", params.mean)
    check_spd(f"{name}.cov", params.cov)
    return params


def default_niw(dim: int, *, kappa: float = 0.1, dof: float | None = None,
                cov_scale: float = 1.0, loc=None, scale=None, dtype=None) -> NIW:
    """Weakly informative NIW for standardised data (unbatched; see :func:`broadcast_prior`).

    ``loc = 0``, ``kappa = 0.1`` (prior sd of the mean ``sqrt(cov_scale / kappa)``),
    ``dof = dim + 2`` (finite ``E[Sigma]``, weight of about two frames), and
    ``scale = (dof - dim - 1) * cov_scale * I`` so that ``E[Sigma] = cov_scale * I``.
    """
    dim = check_int("dim", dim, 1)
    dtype = dtype or jnp.result_type(float)
    dof = dim + 2.0 if dof is None else dof
    if dof <= dim + 1 and scale is None:
        raise ValueError(f"dof must be > dim + 1 = {dim + 1} to set scale from cov_scale; "
                         f"pass scale explicitly")
    loc = jnp.zeros(dim, dtype) if loc is None else jnp.asarray(loc, dtype)
    if scale is None:
        scale = (dof - dim - 1) * cov_scale * jnp.eye(dim, dtype=dtype)
    niw = NIW(loc, jnp.asarray(kappa, dtype), jnp.asarray(dof, dtype), jnp.asarray(scale, dtype))
    return validate_niw(niw, "default_niw")


# --------------------------------------------------------------------------------------------
# Jitted cores (valid input assumed)


@partial(jax.jit, static_argnames=("batch_size",))
def _log_likelihood(params: GaussianParams, y: Array, mask: Array,
                    batch_size: int | None = None) -> Array:
    y = jnp.where(mask[..., None], y, 0)  # before any arithmetic: NaN never propagates

    def one_state(p):
        mean, cov = p
        return mvn_logpdf_resid(y - mean, cov)

    ll = lax.map(one_state, tuple(params), batch_size=batch_size)  # [K, N, T]
    return jnp.where(mask[..., None], jnp.moveaxis(ll, 0, -1), 0)


@partial(jax.jit, static_argnames=("num_states",))
def _stats(y: Array, mask: Array, z: Array, num_states: int) -> GaussianStats:
    y = jnp.where(mask[..., None], y, 0)
    w = jax.nn.one_hot(z, num_states, dtype=y.dtype) * mask[..., None]  # [N, T, K]
    count = jnp.sum(w, axis=(0, 1))
    sum_y = jnp.einsum("ntk,ntd->kd", w, y, precision=HIGHEST)
    (sum_yy,) = label_weighted_sums(z, mask.astype(y.dtype), num_states, [(y, y)])
    return GaussianStats(count, sum_y, sum_yy)


@jax.jit
def _posterior(prior: NIW, stats: GaussianStats) -> NIW:
    n = stats.count
    kappa_n = prior.kappa + n
    dof_n = prior.dof + (n if stats.dof_count is None else stats.dof_count)
    # Written as prior + correction so zero statistics return the prior exactly.
    loc_n = prior.loc + (stats.sum_y - n[..., None] * prior.loc) / kappa_n[..., None]
    ybar = stats.sum_y / jnp.where(n > 0, n, 1)[..., None]  # weights may be < 1
    scatter = stats.sum_yy - outer(stats.sum_y, ybar)  # sum (y - ybar)(y - ybar)^T
    diff = ybar - prior.loc
    shrink = (prior.kappa * n / kappa_n)[..., None, None]
    scale_n = prior.scale + sym(scatter) + shrink * outer(diff, diff)
    return NIW(loc_n, kappa_n, dof_n, scale_n)


def _sample(key: Array, niw: NIW) -> GaussianParams:
    d = niw.loc.shape[-1]
    batch = jnp.broadcast_shapes(niw.loc.shape[:-1], niw.kappa.shape, niw.dof.shape,
                                 niw.scale.shape[:-2])
    loc = jnp.broadcast_to(niw.loc, batch + (d,))
    kappa = jnp.broadcast_to(niw.kappa, batch)
    dof = jnp.broadcast_to(niw.dof, batch)
    scale = jnp.broadcast_to(niw.scale, batch + (d, d))
    key_cov, key_mean = jax.random.split(key)
    cov, g = inv_wishart_draw(key_cov, dof, scale)
    return GaussianParams(_mean_draw(key_mean, loc, kappa, g), cov)


@jax.jit
def _mean_draw(key: Array, loc: Array, kappa: Array, g: Array) -> Array:
    # Any square root of Sigma works for N(loc, Sigma / kappa); G is already at hand.
    eps = jax.random.normal(key, loc.shape, loc.dtype)
    return (loc + jnp.einsum("...ij,...j->...i", g, eps, precision=HIGHEST)
            / jnp.sqrt(kappa)[..., None])


@jax.jit
def _log_prob(params: GaussianParams, niw: NIW) -> Array:
    d = niw.loc.shape[-1]
    cov_chol = jnp.linalg.cholesky(params.cov)
    w = solve_triangular(cov_chol, (params.mean - niw.loc)[..., None], lower=True)[..., 0]
    log_normal = (-0.5 * d * math.log(2 * math.pi) - 0.5 * logdet_chol(cov_chol)
                  + 0.5 * d * jnp.log(niw.kappa) - 0.5 * niw.kappa * jnp.sum(w * w, axis=-1))
    return log_normal + inv_wishart_logpdf(cov_chol, niw.dof, niw.scale)


@jax.jit
def _log_marginal(prior: NIW, post: NIW) -> Array:
    d = prior.loc.shape[-1]
    return (log_marginal_iw_part(prior, post, d)
            + 0.5 * d * (jnp.log(prior.kappa) - jnp.log(post.kappa)))


@jax.jit
def _point(post: NIW) -> GaussianParams:
    d = post.loc.shape[-1]
    return GaussianParams(post.loc, post.scale / (post.dof + d + 1)[..., None, None])


# --------------------------------------------------------------------------------------------
# Sequence offsets (random effects): sequence i's mean of state k is mean_k + offset_ik with
# offset_ik ~ N(0, cov_k / c). Integrating the offset out of sequence i's n frames of state k,
#   prod_t N(y_t; mean_k + offset, cov_k) N(offset; 0, cov_k / c) d offset
#     = (c / (n + c))^{D/2} (2 pi)^{-nD/2} |cov_k|^{-n/2}
#       exp(-tr(cov_k^{-1} [S_w + w (ybar - mean_k)(ybar - mean_k)^T]) / 2),
# w = n c / (n + c) and S_w the within-sequence scatter: the plain likelihood with the mean
# term's weight shrunk from n to w (Gaussian algebra: the frames' covariance is
# (I + J / c) (x) cov_k). The NIW prior stays conjugate, with kappa updated by the summed w and
# the dof by the summed n (:func:`offset_stats`).


@partial(jax.jit, static_argnames=("num_states",))
def sequence_stats(y: Array, mask: Array, z: Array, num_states: int) -> GaussianStats:
    """Per-sequence statistics ``[N, K, ...]`` of each state's observed frames."""
    y = jnp.where(mask[..., None], y, 0)
    w = jax.nn.one_hot(z, num_states, dtype=y.dtype) * mask[..., None]  # [N, T, K]
    return GaussianStats(jnp.sum(w, axis=1), jnp.einsum("ntk,ntd->nkd", w, y, precision=HIGHEST),
                         jnp.einsum("ntk,ntd,nte->nkde", w, y, y, precision=HIGHEST))


@jax.jit
def offset_stats(seq: GaussianStats, concentration) -> tuple[GaussianStats, Array]:
    """Per-sequence statistics ``[N, K, ...]`` -> (pooled statistics of (mean_k, cov_k) with
    the offsets integrated out, ``[K]`` log normaliser ``(D/2) sum_i log(c / (n_ik + c))``)."""
    d = seq.sum_y.shape[-1]
    keep = concentration / (seq.count + concentration)  # [N, K], 1 where n = 0
    stats = GaussianStats(
        jnp.sum(seq.count * keep, 0), jnp.sum(keep[..., None] * seq.sum_y, 0),
        jnp.sum(seq.sum_yy - outer(seq.sum_y, seq.sum_y)
                / (seq.count + concentration)[..., None, None], 0),
        jnp.sum(seq.count, 0))
    return stats, 0.5 * d * jnp.sum(jnp.log(keep), 0)


def sequence_prior(prior: NIW, concentration) -> NIW:
    """The NIW law of one sequence's mean ``mean_k + offset_ik`` (with cov_k): kappa becomes
    ``kappa c / (kappa + c)``."""
    return prior._replace(kappa=prior.kappa * concentration / (prior.kappa + concentration))


@jax.jit
def offset_mean(params: GaussianParams, seq: GaussianStats, concentration) -> Array:
    """``[N, K, D]`` conditional means of the offsets given (mean_k, cov_k) and the frames:
    ``(sum_y - n mean_k) / (n + c)`` (0 where a sequence has no frame of the state)."""
    return ((seq.sum_y - seq.count[..., None] * params.mean)
            / (seq.count + concentration)[..., None])


@jax.jit
def offset_draw(key: Array, params: GaussianParams, seq: GaussianStats, concentration) -> Array:
    """``[N, K, D]`` offsets from their conditional given (mean_k, cov_k) and the frames:
    ``N((sum_y - n mean_k) / (n + c), cov_k / (n + c))``."""
    prec = seq.count + concentration  # [N, K]
    loc = offset_mean(params, seq, concentration)
    eps = jax.random.normal(key, loc.shape, loc.dtype)
    chol = jnp.linalg.cholesky(params.cov)  # [K, D, D]
    return loc + jnp.einsum("kij,nkj->nki", chol, eps, precision=HIGHEST) / jnp.sqrt(
        prec)[..., None]


def mean_given_sequence_mean(key: Array, prior: NIW, seq_mean: Array, cov: Array,
                             concentration) -> Array:
    """A draw of mean_k given one sequence's mean ``m = mean_k + offset`` and cov_k (the
    only sequence that uses the state): ``N((kappa loc + c m) / (kappa + c), cov_k /
    (kappa + c))`` (batched over leading axes)."""
    kappa = jnp.asarray(prior.kappa)[..., None]
    loc = (kappa * prior.loc + concentration * seq_mean) / (kappa + concentration)
    eps = jax.random.normal(key, loc.shape, loc.dtype)
    return loc + jnp.einsum("...ij,...j->...i", jnp.linalg.cholesky(cov), eps,
                            precision=HIGHEST) / jnp.sqrt(kappa + concentration)


def offset_log_likelihood(params: GaussianParams, offsets: Array, y: Array,
                          mask: Array) -> Array:
    """`[N, T, K]` frame log-likelihoods with sequence offsets `[N, K, D]` (0 where masked)."""
    y = jnp.where(mask[..., None], y, 0)

    def one_state(p):
        mean, cov, off = p  # [D], [D, D], [N, D]
        return mvn_logpdf_resid(y - mean - off[:, None, :], cov)

    ll = lax.map(one_state, (params.mean, params.cov, jnp.swapaxes(offsets, 0, 1)))
    return jnp.where(mask[..., None], jnp.moveaxis(ll, 0, -1), 0)


@dataclass(frozen=True)
class GaussianFamily:
    """The Gaussian family's fast paths (no validation), following
    :class:`models.emissions.EmissionFamily`."""

    params_cls = GaussianParams

    def usable(self, mask: Array) -> Array:
        """Every observed frame has a likelihood."""
        return mask

    def log_likelihood(self, params: GaussianParams, y: Array, mask: Array, *,
                       batch_size: int | None = None) -> Array:
        """`[N, T, K]` frame log-likelihoods under every state (0 at unusable frames)."""
        return _log_likelihood(params, y, mask, batch_size=batch_size)

    def stats(self, y: Array, mask: Array, z: Array, num_states: int) -> GaussianStats:
        """Sufficient statistics of each state's usable frames (z outside 0..K-1: none)."""
        return _stats(y, mask, z, num_states)

    def posterior(self, prior: NIW, stats: GaussianStats) -> NIW:
        """Conjugate posterior of each state given its statistics."""
        return _posterior(prior, stats)

    def sample(self, key: Array, posterior: NIW) -> GaussianParams:
        """One draw of every state's parameters from `posterior`."""
        return _sample(key, posterior)

    def log_prob(self, params: GaussianParams, prior: NIW) -> Array:
        """Log density of `params` under `prior`, per state."""
        return _log_prob(params, prior)

    def log_marginal(self, prior: NIW, posterior: NIW) -> Array:
        """Log marginal likelihood of the frames behind `posterior` (parameters integrated out)."""
        return _log_marginal(prior, posterior)

    def point(self, posterior: NIW) -> GaussianParams:
        """The mean ``loc`` and the inverse-Wishart mode ``scale / (dof + D + 1)`` (finite for
        every ``dof``)."""
        return _point(posterior)

    # Sequence offsets of the means (see :func:`offset_stats`).

    def sequence_stats(self, y: Array, mask: Array, z: Array, num_states: int) -> GaussianStats:
        """Per-sequence statistics of each state's observed frames."""
        return sequence_stats(y, mask, z, num_states)

    def offset_stats(self, seq: GaussianStats, concentration) -> tuple[GaussianStats, Array]:
        """Pooled statistics with the offsets integrated out, and the ``[K]`` log normaliser."""
        return offset_stats(seq, concentration)

    def offset_mean(self, params: GaussianParams, seq: GaussianStats, concentration) -> Array:
        """``[N, K, D]`` conditional means of the offsets given the parameters and frames."""
        return offset_mean(params, seq, concentration)

    def offset_draw(self, key: Array, params: GaussianParams, seq: GaussianStats,
                    concentration) -> Array:
        """``[N, K, D]`` offsets from their conditional given the parameters and the frames."""
        return offset_draw(key, params, seq, concentration)

    def offset_residuals(self, params: GaussianParams, y: Array, mask: Array) -> Array:
        """``[N, T, K, D]`` residuals ``y_t - mean_k``, whose mean an offset shifts."""
        return jnp.where(mask[..., None], y, 0)[:, :, None, :] - params.mean

    def offset_log_likelihood(self, params: GaussianParams, offsets: Array, y: Array,
                              mask: Array) -> Array:
        """`[N, T, K]` frame log-likelihoods with sequence offsets."""
        return offset_log_likelihood(params, offsets, y, mask)

    def sequence_prior(self, prior: NIW, concentration) -> NIW:
        """The prior of one sequence's own parameters (shared ones plus its offset)."""
        return sequence_prior(prior, concentration)

    def with_offset(self, params: GaussianParams, offsets: Array) -> GaussianParams:
        """One sequence's own parameters: ``offsets[K, D]`` added to the means."""
        return params._replace(mean=params.mean + offsets)

    def shared_given_own(self, key: Array, prior: NIW, own: GaussianParams,
                         concentration) -> tuple[GaussianParams, Array]:
        """(shared parameters, offset) drawn given one sequence's own parameters, which only
        that sequence uses: the shared mean from its conditional, the offset the rest."""
        mean = mean_given_sequence_mean(key, prior, own.mean, own.cov, concentration)
        return own._replace(mean=mean), own.mean - mean


# --------------------------------------------------------------------------------------------
# Validated public functions


def gaussian_log_likelihood(params: GaussianParams, y, mask, *,
                            batch_size: int | None = None) -> Array:
    """``log N(y[n, t]; mean_k, cov_k)`` as ``[N, T, K]``; 0 at masked frames (y may be NaN there).

    ``batch_size`` (keyword) evaluates that many states at once inside ``lax.map``
    (memory ``O(batch_size * N * T * D)``); default one at a time.
    """
    params = validate_gaussian_params(params)
    y, mask = check_y_mask(y, mask, params.mean.shape[1])
    return _log_likelihood(params, y, mask, batch_size=batch_size)


def gaussian_stats(y, mask, z, num_states: int) -> GaussianStats:
    """Counts, sums and outer-product sums of the observed frames of each state.

    Masked frames contribute nothing (even if NaN); ``z`` there may hold any value.
    """
    num_states = check_int("num_states", num_states, 1)
    y, mask = check_y_mask(y, mask)
    z = check_z(z, y.shape[:2], num_states, mask)
    return _stats(y, mask, z, num_states)


def niw_posterior(prior: NIW, stats: GaussianStats) -> NIW:
    """Conjugate NIW update (Murphy 2007), batched over states.

    ``kappa_n = kappa + n``, ``dof_n = dof + n``, ``loc_n = (kappa loc + sum_y) / kappa_n``,
    ``scale_n = scale + S + kappa n / kappa_n (ybar - loc)(ybar - loc)^T`` with ``S`` the
    scatter about ``ybar``. Zero statistics return the prior.
    """
    prior = validate_niw(prior, "prior")
    stats = GaussianStats(*[None if s is None else jnp.asarray(s, prior.loc.dtype)
                            for s in stats])
    d = prior.loc.shape[-1]
    if stats.sum_y.shape[-1] != d or stats.sum_yy.shape[-2:] != (d, d):
        raise ValueError(f"stats do not match the prior's D = {d}: sum_y {stats.sum_y.shape}, "
                         f"sum_yy {stats.sum_yy.shape}")
    return _posterior(prior, stats)


def sample_niw(key: Array, niw: NIW) -> GaussianParams:
    """Draw ``(mean[..., D], cov[..., D, D])`` from an NIW batched over its leading dims."""
    return _sample(key, validate_niw(niw))


def niw_log_prob(params: GaussianParams, niw: NIW) -> Array:
    """``log NIW(mean, cov)`` -> batch shape (``[K]`` for ``K`` states); NaN if ``cov`` not SPD."""
    niw = validate_niw(niw)
    params = GaussianParams(*[jnp.asarray(a, niw.loc.dtype) for a in params])
    d = niw.loc.shape[-1]
    if params.mean.shape[-1:] != (d,) or params.cov.shape[-2:] != (d, d):
        raise ValueError(f"params do not match the prior's D = {d}: mean {params.mean.shape}, "
                         f"cov {params.cov.shape}")
    return _log_prob(params, niw)


def niw_log_marginal(prior: NIW, stats: GaussianStats) -> Array:
    """Log marginal likelihood of each state's frames under the NIW prior -> ``[K]``.

    ``log p(Y) = -nD/2 log(pi) + log Gamma_D(dof_n / 2) - log Gamma_D(dof / 2)
    + dof/2 log|scale| - dof_n/2 log|scale_n| + D/2 (log kappa - log kappa_n)`` (Murphy 2007).
    """
    prior = validate_niw(prior, "prior")
    return _log_marginal(prior, niw_posterior(prior, stats))
