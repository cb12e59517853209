"""Pieces shared by both emission families: the inverse-Wishart, Gaussian residual densities,
masked weighted sums, small linear-algebra helpers and the input validation.

The inverse-Wishart density is ``p(S) ∝ |S|^{-(dof + D + 1)/2} exp(-tr(scale S^{-1}) / 2)``, so
``E[S] = scale / (dof - D - 1)`` when ``dof > D + 1``.

Names without an underscore here are shared with :mod:`models.emissions.gaussian` and
:mod:`models.emissions.var`; only those in ``__all__`` are re-exported by
:mod:`models.emissions`. The helpers assume valid input (see CONTRIBUTING.md, "Validation").
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.linalg import solve_triangular
from jax.scipy.special import multigammaln

from models.validation import check_int, concrete_value

Array = jax.Array
# Matrix products use HIGHEST so accelerators do not drop to TF32.
HIGHEST = lax.Precision.HIGHEST

__all__ = [
    "broadcast_prior",
    "inv_wishart_draw",
    "inv_wishart_log_prob",
    "sample_inv_wishart",
]


# --------------------------------------------------------------------------------------------
# Small helpers


def swap(x: Array) -> Array:
    return jnp.swapaxes(x, -1, -2)


def sym(x: Array) -> Array:
    return 0.5 * (x + swap(x))


def outer(a: Array, b: Array) -> Array:
    return a[..., :, None] * b[..., None, :]


def logdet_chol(chol: Array) -> Array:
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)


def float_dtype(*xs) -> jnp.dtype:
    """Common floating dtype of the inputs (default float when all are integers)."""
    dtype = jnp.result_type(*xs)
    if not jnp.issubdtype(dtype, jnp.inexact):
        dtype = jnp.result_type(float)
    return dtype


def as_float_tuple(tup, cls):
    fields = [jnp.asarray(f) for f in tup]
    dtype = float_dtype(*fields)
    return cls(*[f.astype(dtype) for f in fields])


def broadcast_prior(prior, num_states: int):
    """Stack an unbatched NIW/MNIW ``num_states`` times along a new leading axis."""
    num_states = check_int("num_states", num_states, 1)
    return type(prior)(*[jnp.broadcast_to(f, (num_states,) + jnp.shape(f)) for f in prior])


# --------------------------------------------------------------------------------------------
# Validation (outside jit; value checks only on concrete inputs)


def check_spd(name: str, mat) -> None:
    """Raise a clear error if any matrix in the batch `mat[..., D, D]` is not SPD."""
    shape = jnp.shape(mat)
    if len(shape) < 2 or shape[-1] != shape[-2]:
        raise ValueError(f"{name} must have shape [..., D, D], got {shape}")
    m = concrete_value(mat)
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


def check_positive(name: str, x, bound: float = 0.0, what: str = "> 0") -> None:
    v = concrete_value(x)
    if v is None:
        return
    if not np.all(np.isfinite(v)) or np.any(v <= bound):
        bad = np.argwhere(~(np.isfinite(v) & (v > bound)))
        raise ValueError(f"{name} must be {what}; bad entries at {bad[:5].tolist()} "
                         f"(values {np.asarray(v)[tuple(bad[:5].T)].tolist()})")


def batch_shape(name: str, *pairs) -> tuple[int, ...]:
    try:
        return jnp.broadcast_shapes(*pairs)
    except ValueError as err:
        raise ValueError(f"{name}: field batch shapes {list(pairs)} do not broadcast") from err


def check_y_mask(y, mask, dim: int | None = None) -> tuple[Array, Array]:
    y = jnp.asarray(y)
    mask = jnp.asarray(mask)
    if y.ndim != 3:
        raise ValueError(f"y must have shape [N, T, D], got {y.shape}")
    if not jnp.issubdtype(y.dtype, jnp.floating):
        y = y.astype(float_dtype(y))
    if mask.shape != y.shape[:2]:
        raise ValueError(f"mask must have shape [N, T] = {y.shape[:2]}, got {mask.shape}")
    if mask.dtype != jnp.bool_:
        raise TypeError(f"mask must be boolean (True = observed frame), got dtype {mask.dtype}")
    if dim is not None and y.shape[2] != dim:
        raise ValueError(f"y has D = {y.shape[2]} dimensions but the parameters have D = {dim}")
    yv, mv = concrete_value(y), concrete_value(mask)
    if yv is not None and mv is not None:
        bad = mv & ~np.all(np.isfinite(yv), axis=-1)
        if bad.any():
            n, t = np.argwhere(bad)[0]
            raise ValueError(
                f"y is not finite at an observed frame (sequence {n}, frame {t}); mask it out "
                f"or fix the data ({int(bad.sum())} such frames)"
            )
    return y, mask


def check_z(z, shape, num_states: int, mask) -> Array:
    z = jnp.asarray(z)
    if z.shape != shape:
        raise ValueError(f"z must have shape [N, T] = {shape}, got {z.shape}")
    if not jnp.issubdtype(z.dtype, jnp.integer):
        raise TypeError(f"z must be an integer array, got dtype {z.dtype}")
    zv, mv = concrete_value(z), concrete_value(mask)
    if zv is not None and mv is not None:
        bad = mv & ((zv < 0) | (zv >= num_states))
        if bad.any():
            n, t = np.argwhere(bad)[0]
            raise ValueError(
                f"z out of range [0, {num_states}) at sequence {n}, frame {t} (value {zv[n, t]})"
            )
    return z


# --------------------------------------------------------------------------------------------
# Frame densities and statistics


def mvn_logpdf_resid(resid: Array, cov: Array) -> Array:
    """log N(resid; 0, cov) for resid[N, T, D] and one cov[D, D]."""
    n, t, d = resid.shape
    chol = jnp.linalg.cholesky(cov)
    # Whitening matrix L^{-1} by one [D, D] triangular solve, then a GEMM over the frames:
    # the same arithmetic as a per-frame forward substitution (Sigma^{-1} is never formed),
    # and about 10x faster on CPU than XLA's triangular solve with N*T right-hand sides.
    whiten = solve_triangular(chol, jnp.eye(d, dtype=cov.dtype), lower=True)
    w = jnp.matmul(resid.reshape(n * t, d), swap(whiten), precision=HIGHEST)  # [N*T, D]
    maha = jnp.sum(w * w, axis=-1).reshape(n, t)
    return -0.5 * (d * math.log(2 * math.pi) + logdet_chol(chol) + maha)


def weighted_sums(w: Array, a: Array, b: Array) -> Array:
    """sum_{n,t} w[n,t,k] a[n,t,i] b[n,t,j] -> [K, I, J].

    One [I, N*T] x [N*T, J] GEMM per state under lax.map: memory O(N*T*(I + J)), and
    about 3x faster on CPU than contracting the one-hot weights with [N*T, I*J] outer products.
    A state with no weight skips its GEMM (its sums are exact zeros either way): most of the
    sampler's L candidate states have no frames.
    """
    k, i, j = w.shape[-1], a.shape[-1], b.shape[-1]
    a, b = a.reshape(-1, i), b.reshape(-1, j)

    def one_state(wk):
        return lax.cond(jnp.any(wk != 0),
                        lambda: jnp.matmul(swap(a * wk[:, None]), b, precision=HIGHEST),
                        lambda: jnp.zeros((i, j), jnp.result_type(a, b, wk)))

    return lax.map(one_state, w.reshape(-1, k).T)


def label_weighted_sums(z: Array, weight: Array, num_states: int,
                        pairs: Sequence[tuple[Array, Array]]) -> tuple[Array, ...]:
    """For each (a, b) in pairs, ``sum_{n,t: z[n,t] = k} weight[n,t] a[n,t,i] b[n,t,j]`` ->
    [K, I, J]: :func:`weighted_sums` with the one-hot weights of labels z (outside 0..K-1:
    none), the same GEMMs and so the same numbers.

    Each state's weights are built from z inside the map, and a state without weight skips
    every pair's GEMM on one check: no [N*T, K] one-hot is transposed, and the L - K_used
    unused states of the sampler cost a cond each (about half of the sums' time at L = 20).
    """
    z, weight = z.reshape(-1), weight.reshape(-1)
    flat = [(a.reshape(-1, a.shape[-1]), b.reshape(-1, b.shape[-1])) for a, b in pairs]
    dtype = jnp.result_type(weight, *[x for ab in flat for x in ab])
    in_range = (z >= 0) & (z < num_states)
    occupied = jnp.zeros(num_states + 1, bool).at[jnp.where(in_range, z, num_states)].max(
        weight != 0)[:num_states]

    def one_state(inp):
        k, has = inp
        wk = jnp.where(z == k, weight, 0).astype(dtype)
        return lax.cond(
            has, lambda: tuple(jnp.matmul(swap(a * wk[:, None]), b, precision=HIGHEST)
                               for a, b in flat),
            lambda: tuple(jnp.zeros((a.shape[-1], b.shape[-1]), dtype) for a, b in flat))

    return lax.map(one_state, (jnp.arange(num_states, dtype=z.dtype), occupied))


# --------------------------------------------------------------------------------------------
# Inverse-Wishart draws and densities


@jax.jit
def inv_wishart_draw(key: Array, dof: Array, scale: Array) -> tuple[Array, Array]:
    """Bartlett draw of ``Sigma ~ IW(dof, scale)``; returns ``(Sigma, G)`` with ``G G^T = Sigma``.

    Fast path, no validation: ``dof[...]`` and ``scale[..., D, D]`` must share one batch shape.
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
    g_t = solve_triangular(a, swap(chol), lower=True)
    g = swap(g_t)
    return sym(jnp.matmul(g, g_t, precision=HIGHEST)), g


# The samplers are plain Python around jitted pieces so that the costly compile of the gamma
# draw is shared by all of them (under an outer jit everything is inlined anyway).


def sample_inv_wishart(key: Array, dof, scale) -> Array:
    """Exact draw ``Sigma[..., D, D] ~ IW(dof[...], scale[..., D, D])`` (Bartlett)."""
    dtype = float_dtype(dof, scale)
    dof, scale = jnp.asarray(dof, dtype), jnp.asarray(scale, dtype)
    d = scale.shape[-1] if scale.ndim >= 2 else None
    if d is None or scale.shape[-2] != d:
        raise ValueError(f"scale must have shape [..., D, D], got {scale.shape}")
    batch = batch_shape("sample_inv_wishart", dof.shape, scale.shape[:-2])
    check_positive("dof", dof, d - 1, f"> D - 1 = {d - 1}")
    check_spd("scale", scale)
    scale = jnp.broadcast_to(scale, batch + scale.shape[-2:])
    return inv_wishart_draw(key, jnp.broadcast_to(dof, batch), scale)[0]


def inv_wishart_logpdf(cov_chol: Array, dof: Array, scale: Array) -> Array:
    """``log IW(cov; dof, scale)`` from the Cholesky factor of ``cov`` (no validation)."""
    d = scale.shape[-1]
    scale_chol = jnp.linalg.cholesky(scale)
    # tr(scale cov^{-1}) = ||L_cov^{-1} C||_F^2 with scale = C C^T.
    # Broadcast explicitly: batched solve_triangular warns on implicit broadcasting.
    batch = jnp.broadcast_shapes(cov_chol.shape[:-2], scale_chol.shape[:-2])
    scale_b = jnp.broadcast_to(scale_chol, batch + scale_chol.shape[-2:])
    cov_b = jnp.broadcast_to(cov_chol, batch + cov_chol.shape[-2:])
    trace = jnp.sum(solve_triangular(cov_b, scale_b, lower=True) ** 2, axis=(-2, -1))
    return (0.5 * dof * logdet_chol(scale_chol) - 0.5 * dof * d * math.log(2.0)
            - multigammaln(0.5 * dof, d) - 0.5 * (dof + d + 1) * logdet_chol(cov_chol)
            - 0.5 * trace)


@jax.jit
def _inv_wishart_log_prob(cov: Array, dof: Array, scale: Array) -> Array:
    return inv_wishart_logpdf(jnp.linalg.cholesky(cov), dof, scale)


def inv_wishart_log_prob(cov, dof, scale) -> Array:
    """``log IW(cov[..., D, D]; dof, scale)`` -> ``[...]`` (NaN if ``cov`` is not SPD)."""
    dtype = float_dtype(cov, dof, scale)
    return _inv_wishart_log_prob(*(jnp.asarray(a, dtype) for a in (cov, dof, scale)))


def log_marginal_iw_part(prior, post, d: int) -> Array:
    """The terms of a conjugate NIW / MNIW log marginal likelihood shared by both families."""
    n = post.dof - prior.dof
    return (-0.5 * n * d * math.log(math.pi)
            + multigammaln(0.5 * post.dof, d) - multigammaln(0.5 * prior.dof, d)
            + 0.5 * prior.dof * logdet_chol(jnp.linalg.cholesky(prior.scale))
            - 0.5 * post.dof * logdet_chol(jnp.linalg.cholesky(post.scale)))
