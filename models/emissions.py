"""Emission families of the BP-HMM and BP-AR-HMM, with their conjugate priors.

Two families, shared by every sequence and indexed by the state ``k``:

* **Gaussian** (BP-HMM): ``y_t | z_t = k ~ N(mean_k, cov_k)`` with a normal-inverse-Wishart
  prior ``cov_k ~ IW(dof, scale)``, ``mean_k | cov_k ~ N(loc, cov_k / kappa)`` (:class:`NIW`).
* **VAR(r)** (BP-AR-HMM): ``y_t | z_t = k ~ N(coef_k @ x_t, cov_k)`` with the lagged design
  ``x_t = [y_{t-1}, ..., y_{t-r}, (1)]`` (``P = D * r + bias``) and a matrix-normal-inverse-
  Wishart prior ``cov_k ~ IW(dof, scale)``, ``coef_k | cov_k ~ MN(loc, cov_k, inv(col_precision))``
  (:class:`MNIW`), i.e. ``vec(coef_k) ~ N(vec(loc), inv(col_precision) (x) cov_k)``.

The inverse-Wishart density is ``p(S) ∝ |S|^{-(dof + D + 1)/2} exp(-tr(scale S^{-1}) / 2)``, so
``E[S] = scale / (dof - D - 1)`` when ``dof > D + 1``.

Each family is split, as in dynamax, into a log-likelihood of every frame under every state
(``[N, T, K]``), masked sufficient statistics given state sequences, conjugate posterior
parameters, and a posterior draw; prior draws are posterior draws with zero statistics.

Conventions (see CONTRIBUTING.md):

* ``y[N, T, D]``, ``mask[N, T]`` (bool, True = observed), ``z[N, T]`` int. A masked frame
  contributes nothing to likelihoods or statistics; ``y`` may hold NaN there (it is replaced
  by zero with ``jnp.where`` before any arithmetic, so NaN never reaches values or gradients).
* **VAR(r) first frames.** A frame ``t`` is modelled only if ``t >= r`` and frames
  ``t, t-1, ..., t-r`` are all observed (:func:`ar_mask`). The first ``r`` frames of every
  sequence, and any frame whose lags fall in a dropout, are *conditioned on, not modelled*:
  they contribute no likelihood and no sufficient statistics (the standard conditional
  likelihood, as in Fox et al. 2014). Their state is still part of the chain, driven by the
  transition model alone.
* Memory is bounded in ``K``: the ``[N, T, K]`` log-likelihood maps over states with
  ``lax.map`` (one Cholesky solve over ``[N, T, D]`` per state), never materialising
  ``[N, T, K, D, D]``. Cholesky factors and triangular solves replace explicit inverses.
* Everything is pure JAX and jit-able with static shapes; dtypes follow the inputs (float32 by
  default, float64 under ``jax_enable_x64``). Public wrappers validate shapes always and values
  (SPD, ranges, NaN) only when the inputs are concrete, so they also work inside ``jit``.
  Matrix products use ``Precision.HIGHEST`` so accelerators do not drop to TF32.

Default priors (:func:`default_niw`, :func:`default_mniw`) are weakly informative for
standardised data (zero mean, unit variance per dimension): ``dof = D + 2`` (the smallest
integer with a finite mean), ``E[cov] = cov_scale * I``, a broad prior on the mean
(``kappa = 0.1``: prior standard deviation ``sqrt(cov_scale / 0.1) ~ 3.2`` per dimension) and,
for VAR, coefficients centred at zero (``M = 0`` as in Fox et al. 2014) with column precision
``10 I`` (prior standard deviation ``~0.32`` per coefficient given ``cov = I``).
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.linalg import cho_solve, solve_triangular
from jax.scipy.special import multigammaln

Array = jax.Array
_HI = lax.Precision.HIGHEST

__all__ = [
    "MNIW",
    "NIW",
    "ARParams",
    "ARStats",
    "GaussianParams",
    "GaussianStats",
    "ar_log_likelihood",
    "ar_mask",
    "ar_stats",
    "broadcast_prior",
    "default_mniw",
    "default_niw",
    "gaussian_log_likelihood",
    "gaussian_stats",
    "inv_wishart_log_prob",
    "lagged_design",
    "mniw_log_marginal",
    "mniw_log_prob",
    "mniw_posterior",
    "niw_log_marginal",
    "niw_log_prob",
    "niw_posterior",
    "sample_inv_wishart",
    "sample_mniw",
    "sample_niw",
    "validate_ar_params",
    "validate_gaussian_params",
    "validate_mniw",
    "validate_niw",
]


# --------------------------------------------------------------------------------------------
# Containers


class NIW(NamedTuple):
    """Normal-inverse-Wishart: ``Sigma ~ IW(dof, scale)``, ``mu | Sigma ~ N(loc, Sigma / kappa)``."""

    loc: Array  # [..., D]
    kappa: Array  # [...]
    dof: Array  # [...]  (dof > D - 1)
    scale: Array  # [..., D, D]  (SPD)


class MNIW(NamedTuple):
    """Matrix-normal-inverse-Wishart: ``Sigma ~ IW(dof, scale)``,
    ``A | Sigma ~ MN(loc, row cov Sigma, col cov inv(col_precision))``."""

    loc: Array  # [..., D, P]
    col_precision: Array  # [..., P, P]
    dof: Array  # [...]
    scale: Array  # [..., D, D]


class GaussianParams(NamedTuple):
    """Gaussian emission parameters, one per state."""

    mean: Array  # [K, D]
    cov: Array  # [K, D, D]


class ARParams(NamedTuple):
    """VAR(r) emission parameters: ``y_t = coef @ x_t + e_t``, ``e_t ~ N(0, cov)``."""

    coef: Array  # [K, D, P]
    cov: Array  # [K, D, D]


class GaussianStats(NamedTuple):
    """Sufficient statistics of the frames assigned to each state."""

    count: Array  # [K]
    sum_y: Array  # [K, D]
    sum_yy: Array  # [K, D, D]


class ARStats(NamedTuple):
    """Sufficient statistics of the usable VAR frames assigned to each state."""

    count: Array  # [K]
    sum_xx: Array  # [K, P, P]
    sum_yx: Array  # [K, D, P]
    sum_yy: Array  # [K, D, D]


# --------------------------------------------------------------------------------------------
# Small helpers


def _swap(x: Array) -> Array:
    return jnp.swapaxes(x, -1, -2)


def _sym(x: Array) -> Array:
    return 0.5 * (x + _swap(x))


def _outer(a: Array, b: Array) -> Array:
    return a[..., :, None] * b[..., None, :]


def _logdet_chol(chol: Array) -> Array:
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)


def _float_dtype(*xs) -> jnp.dtype:
    """Common floating dtype of the inputs (default float when all are integers)."""
    dtype = jnp.result_type(*xs)
    if not jnp.issubdtype(dtype, jnp.inexact):
        dtype = jnp.result_type(float)
    return dtype


def _as_float_tuple(tup, cls):
    fields = [jnp.asarray(f) for f in tup]
    dtype = _float_dtype(*fields)
    return cls(*[f.astype(dtype) for f in fields])


def _concrete(x) -> np.ndarray | None:
    """The value of `x` as numpy, or None while tracing (value checks are then skipped)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be a Python int, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


# --------------------------------------------------------------------------------------------
# Validation (outside jit; value checks only on concrete inputs)


def _check_spd(name: str, mat) -> None:
    """Raise a clear error if any matrix in the batch `mat[..., D, D]` is not SPD."""
    shape = jnp.shape(mat)
    if len(shape) < 2 or shape[-1] != shape[-2]:
        raise ValueError(f"{name} must have shape [..., D, D], got {shape}")
    m = _concrete(mat)
    if m is None:
        return
    eps = float(np.finfo(m.dtype).eps) if np.issubdtype(m.dtype, np.floating) else 1e-7
    m = m.astype(np.float64).reshape((-1,) + shape[-2:])
    d = shape[-1]
    for i, a in enumerate(m):
        idx = np.unravel_index(i, shape[:-2]) if shape[:-2] else ()
        where = f"{name}[{', '.join(str(int(j)) for j in idx)}]" if idx else name
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where} contains non-finite values")
        top = float(np.max(np.abs(a)))
        if np.max(np.abs(a - a.T)) > math.sqrt(eps) * max(top, 1e-30):
            raise ValueError(f"{where} is not symmetric")
        eig = np.linalg.eigvalsh(a)
        if eig[0] <= 10.0 * d * eps * max(abs(eig[-1]), 1e-30):
            raise ValueError(
                f"{where} is not positive definite or is singular (eigenvalues from "
                f"{eig[0]:.3g} to {eig[-1]:.3g})"
            )


def _check_positive(name: str, x, bound: float = 0.0, what: str = "> 0") -> None:
    v = _concrete(x)
    if v is None:
        return
    if not np.all(np.isfinite(v)) or np.any(v <= bound):
        bad = np.argwhere(~(np.isfinite(v) & (v > bound)))
        raise ValueError(f"{name} must be {what}; bad entries at {bad[:5].tolist()} "
                         f"(values {np.asarray(v)[tuple(bad[:5].T)].tolist()})")


def _batch_shape(name: str, *pairs) -> tuple[int, ...]:
    try:
        return jnp.broadcast_shapes(*pairs)
    except ValueError as err:
        raise ValueError(f"{name}: field batch shapes {list(pairs)} do not broadcast") from err


def validate_niw(niw: NIW, name: str = "niw") -> NIW:
    """Check shapes and values of an NIW; return it with float fields of one dtype."""
    niw = _as_float_tuple(niw, NIW)
    if niw.loc.ndim < 1:
        raise ValueError(f"{name}.loc must have shape [..., D], got {niw.loc.shape}")
    d = niw.loc.shape[-1]
    if niw.scale.shape[-2:] != (d, d):
        raise ValueError(f"{name}.scale must have shape [..., {d}, {d}], got {niw.scale.shape}")
    _batch_shape(name, niw.loc.shape[:-1], niw.kappa.shape, niw.dof.shape, niw.scale.shape[:-2])
    _check_positive(f"{name}.kappa", niw.kappa)
    _check_positive(f"{name}.dof", niw.dof, d - 1, f"> D - 1 = {d - 1}")
    _check_spd(f"{name}.scale", niw.scale)
    v = _concrete(niw.loc)
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError(f"{name}.loc contains non-finite values")
    return niw


def validate_mniw(mniw: MNIW, name: str = "mniw") -> MNIW:
    """Check shapes and values of an MNIW; return it with float fields of one dtype."""
    mniw = _as_float_tuple(mniw, MNIW)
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
    _batch_shape(name, mniw.loc.shape[:-2], mniw.col_precision.shape[:-2], mniw.dof.shape,
                 mniw.scale.shape[:-2])
    _check_positive(f"{name}.dof", mniw.dof, d - 1, f"> D - 1 = {d - 1}")
    _check_spd(f"{name}.scale", mniw.scale)
    _check_spd(f"{name}.col_precision", mniw.col_precision)
    v = _concrete(mniw.loc)
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError(f"{name}.loc contains non-finite values")
    return mniw


def validate_gaussian_params(params: GaussianParams, name: str = "params") -> GaussianParams:
    """Check ``mean[K, D]``, ``cov[K, D, D]`` (SPD, finite)."""
    params = _as_float_tuple(params, GaussianParams)
    if params.mean.ndim != 2:
        raise ValueError(f"{name}.mean must have shape [K, D], got {params.mean.shape}")
    k, d = params.mean.shape
    if params.cov.shape != (k, d, d):
        raise ValueError(f"{name}.cov must have shape [{k}, {d}, {d}], got {params.cov.shape}")
    v = _concrete(params.mean)
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError(f"{name}.mean contains non-finite values")
    _check_spd(f"{name}.cov", params.cov)
    return params


def validate_ar_params(params: ARParams, name: str = "params") -> ARParams:
    """Check ``coef[K, D, P]``, ``cov[K, D, D]`` (SPD, finite)."""
    params = _as_float_tuple(params, ARParams)
    if params.coef.ndim != 3:
        raise ValueError(f"{name}.coef must have shape [K, D, P], got {params.coef.shape}")
    k, d, _ = params.coef.shape
    if params.cov.shape != (k, d, d):
        raise ValueError(f"{name}.cov must have shape [{k}, {d}, {d}], got {params.cov.shape}")
    v = _concrete(params.coef)
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError(f"{name}.coef contains non-finite values")
    _check_spd(f"{name}.cov", params.cov)
    return params


def _check_y_mask(y, mask, dim: int | None = None) -> tuple[Array, Array]:
    y = jnp.asarray(y)
    mask = jnp.asarray(mask)
    if y.ndim != 3:
        raise ValueError(f"y must have shape [N, T, D], got {y.shape}")
    if not jnp.issubdtype(y.dtype, jnp.floating):
        y = y.astype(_float_dtype(y))
    if mask.shape != y.shape[:2]:
        raise ValueError(f"mask must have shape [N, T] = {y.shape[:2]}, got {mask.shape}")
    if mask.dtype != jnp.bool_:
        raise TypeError(f"mask must be boolean (True = observed frame), got dtype {mask.dtype}")
    if dim is not None and y.shape[2] != dim:
        raise ValueError(f"y has D = {y.shape[2]} dimensions but the parameters have D = {dim}")
    yv, mv = _concrete(y), _concrete(mask)
    if yv is not None and mv is not None:
        bad = mv & ~np.all(np.isfinite(yv), axis=-1)
        if bad.any():
            n, t = np.argwhere(bad)[0]
            raise ValueError(
                f"y is not finite at an observed frame (sequence {n}, frame {t}); mask it out "
                f"or fix the data ({int(bad.sum())} such frames)"
            )
    return y, mask


def _check_z(z, shape, num_states: int, mask) -> Array:
    z = jnp.asarray(z)
    if z.shape != shape:
        raise ValueError(f"z must have shape [N, T] = {shape}, got {z.shape}")
    if not jnp.issubdtype(z.dtype, jnp.integer):
        raise TypeError(f"z must be an integer array, got dtype {z.dtype}")
    zv, mv = _concrete(z), _concrete(mask)
    if zv is not None and mv is not None:
        bad = mv & ((zv < 0) | (zv >= num_states))
        if bad.any():
            n, t = np.argwhere(bad)[0]
            raise ValueError(
                f"z out of range [0, {num_states}) at sequence {n}, frame {t} (value {zv[n, t]})"
            )
    return z


# --------------------------------------------------------------------------------------------
# Default priors


def default_niw(dim: int, *, kappa: float = 0.1, dof: float | None = None,
                cov_scale: float = 1.0, loc=None, scale=None, dtype=None) -> NIW:
    """Weakly informative NIW for standardised data (unbatched; see :func:`broadcast_prior`).

    ``loc = 0``, ``kappa = 0.1`` (prior sd of the mean ``sqrt(cov_scale / kappa)``),
    ``dof = dim + 2`` (finite ``E[Sigma]``, weight of about two frames), and
    ``scale = (dof - dim - 1) * cov_scale * I`` so that ``E[Sigma] = cov_scale * I``.
    """
    dim = _check_int("dim", dim, 1)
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
    dim = _check_int("dim", dim, 1)
    order = _check_int("order", order, 1)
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


def broadcast_prior(prior, num_states: int):
    """Stack an unbatched NIW/MNIW ``num_states`` times along a new leading axis."""
    num_states = _check_int("num_states", num_states, 1)
    return type(prior)(*[jnp.broadcast_to(f, (num_states,) + jnp.shape(f)) for f in prior])


# --------------------------------------------------------------------------------------------
# VAR design


@partial(jax.jit, static_argnames=("order", "bias"))
def _lagged_design(y: Array, order: int, bias: bool) -> Array:
    n, t, _ = y.shape
    lags = [jnp.pad(y, ((0, 0), (j, 0), (0, 0)))[:, :t] for j in range(1, order + 1)]
    if bias:
        lags.append(jnp.ones((n, t, 1), y.dtype))
    x = jnp.concatenate(lags, axis=-1)
    # Frames t < order have no full history: zero rows (they are never modelled).
    return jnp.where((jnp.arange(t) >= order)[None, :, None], x, 0)


def lagged_design(y, order: int, *, bias: bool = False, mask=None) -> Array:
    """VAR design ``x[N, T, P]``, ``x_t = [y_{t-1}, ..., y_{t-order}, (1)]``, ``P = D*order + bias``.

    Rows with ``t < order`` are all zero (bias included). With ``mask`` given, masked frames
    of ``y`` are zeroed first so NaN there cannot leak into the design.
    """
    order = _check_int("order", order, 1)
    y = jnp.asarray(y)
    if y.ndim != 3:
        raise ValueError(f"y must have shape [N, T, D], got {y.shape}")
    if not jnp.issubdtype(y.dtype, jnp.floating):
        y = y.astype(_float_dtype(y))
    if mask is not None:
        y, mask = _check_y_mask(y, mask)
        y = jnp.where(mask[..., None], y, 0)
    return _lagged_design(y, order, bool(bias))


@partial(jax.jit, static_argnames=("order",))
def _ar_mask(mask: Array, order: int) -> Array:
    t = mask.shape[1]
    ok = mask & (jnp.arange(t) >= order)[None, :]
    for j in range(1, order + 1):
        ok = ok & jnp.pad(mask, ((0, 0), (j, 0)))[:, :t]
    return ok


def ar_mask(mask, order: int) -> Array:
    """Usable VAR frames ``[N, T]``: ``t >= order`` and frames ``t, t-1, ..., t-order`` observed."""
    order = _check_int("order", order, 1)
    mask = jnp.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must have shape [N, T], got {mask.shape}")
    if mask.dtype != jnp.bool_:
        raise TypeError(f"mask must be boolean (True = observed frame), got dtype {mask.dtype}")
    return _ar_mask(mask, order)


# --------------------------------------------------------------------------------------------
# Log-likelihoods  [N, T, K]


def _mvn_logpdf_resid(resid: Array, cov: Array) -> Array:
    """log N(resid; 0, cov) for resid[N, T, D] and one cov[D, D]."""
    n, t, d = resid.shape
    chol = jnp.linalg.cholesky(cov)
    # Whitening matrix L^{-1} by one [D, D] triangular solve, then a GEMM over the frames:
    # the same arithmetic as a per-frame forward substitution (Sigma^{-1} is never formed),
    # and about 10x faster on CPU than XLA's triangular solve with N*T right-hand sides.
    whiten = solve_triangular(chol, jnp.eye(d, dtype=cov.dtype), lower=True)
    w = jnp.matmul(resid.reshape(n * t, d), _swap(whiten), precision=_HI)  # [N*T, D]
    maha = jnp.sum(w * w, axis=-1).reshape(n, t)
    return -0.5 * (d * math.log(2 * math.pi) + _logdet_chol(chol) + maha)


@partial(jax.jit, static_argnames=("batch_size",))
def _gaussian_log_likelihood(params: GaussianParams, y: Array, mask: Array,
                             batch_size: int | None = None) -> Array:
    y = jnp.where(mask[..., None], y, 0)  # before any arithmetic: NaN never propagates

    def one_state(p):
        mean, cov = p
        return _mvn_logpdf_resid(y - mean, cov)

    ll = lax.map(one_state, tuple(params), batch_size=batch_size)  # [K, N, T]
    return jnp.where(mask[..., None], jnp.moveaxis(ll, 0, -1), 0)


def gaussian_log_likelihood(params: GaussianParams, y, mask, *,
                            batch_size: int | None = None) -> Array:
    """``log N(y[n, t]; mean_k, cov_k)`` as ``[N, T, K]``; 0 at masked frames (y may be NaN there).

    ``batch_size`` (keyword) evaluates that many states at once inside ``lax.map``
    (memory ``O(batch_size * N * T * D)``); default one at a time.
    """
    params = validate_gaussian_params(params)
    y, mask = _check_y_mask(y, mask, params.mean.shape[1])
    return _gaussian_log_likelihood(params, y, mask, batch_size=batch_size)


@partial(jax.jit, static_argnames=("order", "bias", "batch_size"))
def _ar_log_likelihood(params: ARParams, y: Array, mask: Array, order: int, bias: bool,
                       batch_size: int | None = None) -> Array:
    y = jnp.where(mask[..., None], y, 0)
    x = _lagged_design(y, order, bias)  # usable frames only see observed lags
    usable = _ar_mask(mask, order)

    def one_state(p):
        coef, cov = p
        pred = jnp.einsum("ntp,dp->ntd", x, coef, precision=_HI)
        return _mvn_logpdf_resid(y - pred, cov)

    ll = lax.map(one_state, tuple(params), batch_size=batch_size)
    return jnp.where(usable[..., None], jnp.moveaxis(ll, 0, -1), 0)


def _check_ar_sizes(y: Array, order: int, bias: bool, p: int | None = None) -> None:
    d = y.shape[2]
    if p is not None and p != d * order + int(bias):
        raise ValueError(
            f"params.coef has P = {p} columns but D * order + bias = {d} * {order} + "
            f"{int(bias)} = {d * order + int(bias)}"
        )
    if y.shape[1] <= order:
        raise ValueError(f"sequences have T = {y.shape[1]} frames; a VAR({order}) needs T > order")


def ar_log_likelihood(params: ARParams, y, mask, *, order: int, bias: bool = False,
                      batch_size: int | None = None) -> Array:
    """``log N(y_t; coef_k @ x_t, cov_k)`` as ``[N, T, K]``; 0 where :func:`ar_mask` is False."""
    order = _check_int("order", order, 1)
    params = validate_ar_params(params)
    y, mask = _check_y_mask(y, mask, params.coef.shape[1])
    _check_ar_sizes(y, order, bias, params.coef.shape[2])
    return _ar_log_likelihood(params, y, mask, order, bool(bias), batch_size=batch_size)


# --------------------------------------------------------------------------------------------
# Sufficient statistics


def _weighted_sums(w: Array, a: Array, b: Array) -> Array:
    """sum_{n,t} w[n,t,k] a[n,t,i] b[n,t,j] -> [K, I, J].

    One [I, N*T] x [N*T, J] GEMM per state under lax.map: memory O(N*T*(I + J)), and
    about 3x faster on CPU than contracting the one-hot weights with [N*T, I*J] outer products.
    """
    k, i, j = w.shape[-1], a.shape[-1], b.shape[-1]
    a, b = a.reshape(-1, i), b.reshape(-1, j)

    def one_state(wk):
        return jnp.matmul(_swap(a * wk[:, None]), b, precision=_HI)

    return lax.map(one_state, w.reshape(-1, k).T)


@partial(jax.jit, static_argnames=("num_states",))
def _gaussian_stats(y: Array, mask: Array, z: Array, num_states: int) -> GaussianStats:
    y = jnp.where(mask[..., None], y, 0)
    w = jax.nn.one_hot(z, num_states, dtype=y.dtype) * mask[..., None]  # [N, T, K]
    count = jnp.sum(w, axis=(0, 1))
    sum_y = jnp.einsum("ntk,ntd->kd", w, y, precision=_HI)
    return GaussianStats(count, sum_y, _weighted_sums(w, y, y))


def gaussian_stats(y, mask, z, num_states: int) -> GaussianStats:
    """Counts, sums and outer-product sums of the observed frames of each state.

    Masked frames contribute nothing (even if NaN); ``z`` there may hold any value.
    """
    num_states = _check_int("num_states", num_states, 1)
    y, mask = _check_y_mask(y, mask)
    z = _check_z(z, y.shape[:2], num_states, mask)
    return _gaussian_stats(y, mask, z, num_states)


@partial(jax.jit, static_argnames=("num_states", "order", "bias"))
def _ar_stats(y: Array, mask: Array, z: Array, num_states: int, order: int,
              bias: bool) -> ARStats:
    y = jnp.where(mask[..., None], y, 0)
    x = _lagged_design(y, order, bias)
    usable = _ar_mask(mask, order)
    w = jax.nn.one_hot(z, num_states, dtype=y.dtype) * usable[..., None]
    count = jnp.sum(w, axis=(0, 1))
    return ARStats(count, _weighted_sums(w, x, x), _weighted_sums(w, y, x),
                   _weighted_sums(w, y, y))


def ar_stats(y, mask, z, num_states: int, *, order: int, bias: bool = False) -> ARStats:
    """VAR statistics ``sum x x^T``, ``sum y x^T``, ``sum y y^T`` over usable frames per state.

    Only frames where :func:`ar_mask` is True count (the first ``order`` frames and frames
    with a missing lag are conditioned on).
    """
    num_states = _check_int("num_states", num_states, 1)
    order = _check_int("order", order, 1)
    y, mask = _check_y_mask(y, mask)
    _check_ar_sizes(y, order, bias)
    z = _check_z(z, y.shape[:2], num_states, ar_mask(mask, order))
    return _ar_stats(y, mask, z, num_states, order, bool(bias))


# --------------------------------------------------------------------------------------------
# Conjugate posteriors


@jax.jit
def _niw_posterior(prior: NIW, stats: GaussianStats) -> NIW:
    n = stats.count
    kappa_n = prior.kappa + n
    dof_n = prior.dof + n
    # Written as prior + correction so zero statistics return the prior exactly.
    loc_n = prior.loc + (stats.sum_y - n[..., None] * prior.loc) / kappa_n[..., None]
    ybar = stats.sum_y / jnp.maximum(n, 1)[..., None]
    scatter = stats.sum_yy - _outer(stats.sum_y, ybar)  # sum (y - ybar)(y - ybar)^T
    diff = ybar - prior.loc
    shrink = (prior.kappa * n / kappa_n)[..., None, None]
    scale_n = prior.scale + _sym(scatter) + shrink * _outer(diff, diff)
    return NIW(loc_n, kappa_n, dof_n, scale_n)


def niw_posterior(prior: NIW, stats: GaussianStats) -> NIW:
    """Conjugate NIW update (Murphy 2007), batched over states.

    ``kappa_n = kappa + n``, ``dof_n = dof + n``, ``loc_n = (kappa loc + sum_y) / kappa_n``,
    ``scale_n = scale + S + kappa n / kappa_n (ybar - loc)(ybar - loc)^T`` with ``S`` the
    scatter about ``ybar``. Zero statistics return the prior.
    """
    prior = validate_niw(prior, "prior")
    stats = GaussianStats(*[jnp.asarray(s, prior.loc.dtype) for s in stats])
    d = prior.loc.shape[-1]
    if stats.sum_y.shape[-1] != d or stats.sum_yy.shape[-2:] != (d, d):
        raise ValueError(f"stats do not match the prior's D = {d}: sum_y {stats.sum_y.shape}, "
                         f"sum_yy {stats.sum_yy.shape}")
    return _niw_posterior(prior, stats)


@jax.jit
def _mniw_posterior(prior: MNIW, stats: ARStats) -> MNIW:
    m, k0 = prior.loc, prior.col_precision
    k_n = k0 + stats.sum_xx
    # Regress y - M x on x: the prior on A - M has mean 0, so zero stats return the prior.
    e = stats.sum_yx - jnp.matmul(m, stats.sum_xx, precision=_HI)  # sum (y - M x) x^T
    syy_c = (stats.sum_yy - jnp.matmul(m, _swap(stats.sum_yx), precision=_HI)
             - jnp.matmul(stats.sum_yx, _swap(m), precision=_HI)
             + jnp.matmul(jnp.matmul(m, stats.sum_xx, precision=_HI), _swap(m), precision=_HI))
    chol = jnp.linalg.cholesky(k_n)
    w = solve_triangular(chol, _swap(e), lower=True)  # [P, D]; e K_n^-1 e^T = w^T w
    loc_n = m + _swap(cho_solve((chol, True), _swap(e)))
    scale_n = prior.scale + _sym(syy_c) - _sym(jnp.matmul(_swap(w), w, precision=_HI))
    return MNIW(loc_n, _sym(k_n), prior.dof + stats.count, scale_n)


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
    return _mniw_posterior(prior, stats)


# --------------------------------------------------------------------------------------------
# Sampling


@jax.jit
def _inv_wishart_draw(key: Array, dof: Array, scale: Array) -> tuple[Array, Array]:
    """Bartlett draw of ``Sigma ~ IW(dof, scale)``; returns ``(Sigma, G)`` with ``G G^T = Sigma``.

    ``Sigma^{-1} = C^{-T} A A^T C^{-1} ~ W(dof, scale^{-1})`` with ``scale = C C^T`` and ``A``
    lower triangular, ``A_ii^2 ~ chi2(dof - i)``, ``A_ij ~ N(0, 1)`` (i > j). Hence
    ``Sigma = G G^T``, ``G^T = A^{-1} C^T``: one triangular solve, no inverse.
    """
    d = scale.shape[-1]
    batch = scale.shape[:-2]
    dtype = scale.dtype
    key_diag, key_tril = jax.random.split(key)
    half_dof = 0.5 * (dof[..., None] - jnp.arange(d, dtype=dtype))  # [..., D]
    # chi2(k) = 2 Gamma(k / 2); log-space draw keeps small shapes from underflowing.
    log_gamma = jax.random.loggamma(key_diag, half_dof, batch + (d,), dtype)
    diag = jnp.exp(0.5 * (log_gamma + math.log(2.0)))
    tril = jnp.tril(jax.random.normal(key_tril, batch + (d, d), dtype), -1)
    a = tril + diag[..., :, None] * jnp.eye(d, dtype=dtype)
    chol = jnp.linalg.cholesky(scale)
    g_t = solve_triangular(a, _swap(chol), lower=True)
    g = _swap(g_t)
    return _sym(jnp.matmul(g, g_t, precision=_HI)), g


# The samplers below are plain Python around jitted pieces so that the costly compile of the
# gamma draw is shared by all of them (under an outer jit everything is inlined anyway).


def _sample_inv_wishart(key: Array, dof: Array, scale: Array) -> Array:
    batch = jnp.broadcast_shapes(dof.shape, scale.shape[:-2])
    scale = jnp.broadcast_to(scale, batch + scale.shape[-2:])
    return _inv_wishart_draw(key, jnp.broadcast_to(dof, batch), scale)[0]


def sample_inv_wishart(key: Array, dof, scale) -> Array:
    """Exact draw ``Sigma[..., D, D] ~ IW(dof[...], scale[..., D, D])`` (Bartlett)."""
    dtype = _float_dtype(dof, scale)
    dof, scale = jnp.asarray(dof, dtype), jnp.asarray(scale, dtype)
    d = scale.shape[-1] if scale.ndim >= 2 else None
    if d is None or scale.shape[-2] != d:
        raise ValueError(f"scale must have shape [..., D, D], got {scale.shape}")
    _batch_shape("sample_inv_wishart", dof.shape, scale.shape[:-2])
    _check_positive("dof", dof, d - 1, f"> D - 1 = {d - 1}")
    _check_spd("scale", scale)
    return _sample_inv_wishart(key, dof, scale)


def _sample_niw(key: Array, niw: NIW) -> GaussianParams:
    d = niw.loc.shape[-1]
    batch = jnp.broadcast_shapes(niw.loc.shape[:-1], niw.kappa.shape, niw.dof.shape,
                                 niw.scale.shape[:-2])
    loc = jnp.broadcast_to(niw.loc, batch + (d,))
    kappa = jnp.broadcast_to(niw.kappa, batch)
    dof = jnp.broadcast_to(niw.dof, batch)
    scale = jnp.broadcast_to(niw.scale, batch + (d, d))
    key_cov, key_mean = jax.random.split(key)
    cov, g = _inv_wishart_draw(key_cov, dof, scale)
    return GaussianParams(_niw_mean_draw(key_mean, loc, kappa, g), cov)


@jax.jit
def _niw_mean_draw(key: Array, loc: Array, kappa: Array, g: Array) -> Array:
    # Any square root of Sigma works for N(loc, Sigma / kappa); G is already at hand.
    eps = jax.random.normal(key, loc.shape, loc.dtype)
    return loc + jnp.einsum("...ij,...j->...i", g, eps, precision=_HI) / jnp.sqrt(kappa)[..., None]


def sample_niw(key: Array, niw: NIW) -> GaussianParams:
    """Draw ``(mean[..., D], cov[..., D, D])`` from an NIW batched over its leading dims."""
    return _sample_niw(key, validate_niw(niw))


def _sample_mniw(key: Array, mniw: MNIW) -> ARParams:
    d, p = mniw.loc.shape[-2:]
    batch = jnp.broadcast_shapes(mniw.loc.shape[:-2], mniw.col_precision.shape[:-2],
                                 mniw.dof.shape, mniw.scale.shape[:-2])
    loc = jnp.broadcast_to(mniw.loc, batch + (d, p))
    col_prec = jnp.broadcast_to(mniw.col_precision, batch + (p, p))
    dof = jnp.broadcast_to(mniw.dof, batch)
    scale = jnp.broadcast_to(mniw.scale, batch + (d, d))
    key_cov, key_coef = jax.random.split(key)
    cov, g = _inv_wishart_draw(key_cov, dof, scale)
    return ARParams(_mniw_coef_draw(key_coef, loc, col_prec, g), cov)


@jax.jit
def _mniw_coef_draw(key: Array, loc: Array, col_prec: Array, g: Array) -> Array:
    # A = M + G Z L^{-1} with K = L L^T: rows of Z L^{-1} have covariance K^{-1}.
    z = jax.random.normal(key, loc.shape, loc.dtype)
    chol = jnp.linalg.cholesky(col_prec)
    z_col = _swap(solve_triangular(chol, _swap(z), lower=True, trans="T"))
    return loc + jnp.matmul(g, z_col, precision=_HI)


def sample_mniw(key: Array, mniw: MNIW) -> ARParams:
    """Draw ``(coef[..., D, P], cov[..., D, D])`` from an MNIW batched over its leading dims."""
    return _sample_mniw(key, validate_mniw(mniw))


# --------------------------------------------------------------------------------------------
# Densities (for MH ratios and the joint log density)


def _inv_wishart_logpdf(cov_chol: Array, dof: Array, scale: Array) -> Array:
    d = scale.shape[-1]
    scale_chol = jnp.linalg.cholesky(scale)
    # tr(scale cov^{-1}) = ||L_cov^{-1} C||_F^2 with scale = C C^T.
    # Broadcast explicitly: batched solve_triangular warns on implicit broadcasting.
    batch = jnp.broadcast_shapes(cov_chol.shape[:-2], scale_chol.shape[:-2])
    scale_b = jnp.broadcast_to(scale_chol, batch + scale_chol.shape[-2:])
    cov_b = jnp.broadcast_to(cov_chol, batch + cov_chol.shape[-2:])
    trace = jnp.sum(solve_triangular(cov_b, scale_b, lower=True) ** 2, axis=(-2, -1))
    return (0.5 * dof * _logdet_chol(scale_chol) - 0.5 * dof * d * math.log(2.0)
            - multigammaln(0.5 * dof, d) - 0.5 * (dof + d + 1) * _logdet_chol(cov_chol)
            - 0.5 * trace)


@jax.jit
def _inv_wishart_log_prob(cov: Array, dof: Array, scale: Array) -> Array:
    return _inv_wishart_logpdf(jnp.linalg.cholesky(cov), dof, scale)


def inv_wishart_log_prob(cov, dof, scale) -> Array:
    """``log IW(cov[..., D, D]; dof, scale)`` -> ``[...]`` (NaN if ``cov`` is not SPD)."""
    dtype = _float_dtype(cov, dof, scale)
    return _inv_wishart_log_prob(*(jnp.asarray(a, dtype) for a in (cov, dof, scale)))


@jax.jit
def _niw_log_prob(params: GaussianParams, niw: NIW) -> Array:
    d = niw.loc.shape[-1]
    cov_chol = jnp.linalg.cholesky(params.cov)
    w = solve_triangular(cov_chol, (params.mean - niw.loc)[..., None], lower=True)[..., 0]
    log_normal = (-0.5 * d * math.log(2 * math.pi) - 0.5 * _logdet_chol(cov_chol)
                  + 0.5 * d * jnp.log(niw.kappa) - 0.5 * niw.kappa * jnp.sum(w * w, axis=-1))
    return log_normal + _inv_wishart_logpdf(cov_chol, niw.dof, niw.scale)


def niw_log_prob(params: GaussianParams, niw: NIW) -> Array:
    """``log NIW(mean, cov)`` -> batch shape (``[K]`` for ``K`` states); NaN if ``cov`` not SPD."""
    niw = validate_niw(niw)
    params = GaussianParams(*[jnp.asarray(a, niw.loc.dtype) for a in params])
    d = niw.loc.shape[-1]
    if params.mean.shape[-1:] != (d,) or params.cov.shape[-2:] != (d, d):
        raise ValueError(f"params do not match the prior's D = {d}: mean {params.mean.shape}, "
                         f"cov {params.cov.shape}")
    return _niw_log_prob(params, niw)


@jax.jit
def _mniw_log_prob(params: ARParams, mniw: MNIW) -> Array:
    d, p = mniw.loc.shape[-2:]
    cov_chol = jnp.linalg.cholesky(params.cov)
    prec_chol = jnp.linalg.cholesky(mniw.col_precision)
    # tr(K E^T Sigma^{-1} E) = ||L_Sigma^{-1} E L_K||_F^2.
    e = solve_triangular(cov_chol, params.coef - mniw.loc, lower=True)
    quad = jnp.sum(jnp.matmul(e, prec_chol, precision=_HI) ** 2, axis=(-2, -1))
    log_mn = (-0.5 * d * p * math.log(2 * math.pi) - 0.5 * p * _logdet_chol(cov_chol)
              + 0.5 * d * _logdet_chol(prec_chol) - 0.5 * quad)
    return log_mn + _inv_wishart_logpdf(cov_chol, mniw.dof, mniw.scale)


def mniw_log_prob(params: ARParams, mniw: MNIW) -> Array:
    """``log MNIW(coef, cov)`` -> batch shape; NaN if ``cov`` is not SPD."""
    mniw = validate_mniw(mniw)
    params = ARParams(*[jnp.asarray(a, mniw.loc.dtype) for a in params])
    d, p = mniw.loc.shape[-2:]
    if params.coef.shape[-2:] != (d, p) or params.cov.shape[-2:] != (d, d):
        raise ValueError(f"params do not match the prior's D = {d}, P = {p}: coef "
                         f"{params.coef.shape}, cov {params.cov.shape}")
    return _mniw_log_prob(params, mniw)


# --------------------------------------------------------------------------------------------
# Marginal likelihoods and plug-in parameters (collapsed moves of the sampler)


def _log_marginal_iw_part(prior, post, d: int) -> Array:
    """The terms of a conjugate NIW / MNIW log marginal likelihood shared by both families."""
    n = post.dof - prior.dof
    return (-0.5 * n * d * math.log(math.pi)
            + multigammaln(0.5 * post.dof, d) - multigammaln(0.5 * prior.dof, d)
            + 0.5 * prior.dof * _logdet_chol(jnp.linalg.cholesky(prior.scale))
            - 0.5 * post.dof * _logdet_chol(jnp.linalg.cholesky(post.scale)))


@jax.jit
def _niw_log_marginal(prior: NIW, post: NIW) -> Array:
    """``log p(frames)`` with ``(mean, cov)`` integrated out, from the prior and the posterior."""
    d = prior.loc.shape[-1]
    return (_log_marginal_iw_part(prior, post, d)
            + 0.5 * d * (jnp.log(prior.kappa) - jnp.log(post.kappa)))


@jax.jit
def _mniw_log_marginal(prior: MNIW, post: MNIW) -> Array:
    """``log p(frames | lags)`` with ``(coef, cov)`` integrated out (prior and posterior)."""
    d = prior.loc.shape[-2]
    return (_log_marginal_iw_part(prior, post, d)
            + 0.5 * d * (_logdet_chol(jnp.linalg.cholesky(prior.col_precision))
                         - _logdet_chol(jnp.linalg.cholesky(post.col_precision))))


def niw_log_marginal(prior: NIW, stats: GaussianStats) -> Array:
    """Log marginal likelihood of each state's frames under the NIW prior -> ``[K]``.

    ``log p(Y) = -nD/2 log(pi) + log Gamma_D(dof_n / 2) - log Gamma_D(dof / 2)
    + dof/2 log|scale| - dof_n/2 log|scale_n| + D/2 (log kappa - log kappa_n)`` (Murphy 2007).
    """
    prior = validate_niw(prior, "prior")
    return _niw_log_marginal(prior, niw_posterior(prior, stats))


def mniw_log_marginal(prior: MNIW, stats: ARStats) -> Array:
    """Log marginal likelihood of each state's usable frames under the MNIW prior -> ``[K]``.

    As :func:`niw_log_marginal` with ``D/2 (log|K| - log|K_n|)`` for the kappa term.
    """
    prior = validate_mniw(prior, "prior")
    return _mniw_log_marginal(prior, mniw_posterior(prior, stats))


@jax.jit
def _niw_point(post: NIW) -> GaussianParams:
    """Plug-in parameters of an NIW: the mean ``loc`` and the covariance ``scale / (dof + D + 1)``
    (the mode of the inverse-Wishart, finite for every ``dof``)."""
    d = post.loc.shape[-1]
    return GaussianParams(post.loc, post.scale / (post.dof + d + 1)[..., None, None])


@jax.jit
def _mniw_point(post: MNIW) -> ARParams:
    """Plug-in parameters of an MNIW: coefficients ``loc`` and the inverse-Wishart mode."""
    d = post.loc.shape[-2]
    return ARParams(post.loc, post.scale / (post.dof + d + 1)[..., None, None])
