"""Exact HMM message passing, batched over sequences with a padding mask.

Public functions (the README lists the public interface):

    forward_filter(log_init, log_trans, log_lik, mask) -> (log_marginal[N], log_filtered[N,T,K])
    frame_log_marginals(log_init, log_trans, log_lik, mask) -> c[N,T]  (log p(y_t | y_{<t}))
    ffbs(key, log_init, log_trans, log_lik, mask)      -> z[N,T] int32   (posterior path draw)
    viterbi(log_init, log_trans, log_lik, mask)        -> z[N,T] int32   (joint MAP path)
    smoothed_marginals(log_init, log_trans, log_lik, mask) -> p[N,T,K]

Shapes: `log_init` is `[K]` (shared) or `[N,K]`; `log_trans` is `[K,K]` or `[N,K,K]` with
`log_trans[..., i, j] = log p(z_t = j | z_{t-1} = i)` (row = from); `log_lik[n,t,k] =
log p(y_t | z_t = k)`; `mask[N,T]` is boolean, True = observed frame.

Mask semantics (CONTRIBUTING.md): a masked frame is a *missing observation*. Its `log_lik` is
ignored (treated as 0, even if it holds NaN), while the hidden chain still evolves through it. So
trailing padding never changes `log_marginal` or any result at an observed frame, and interior
masked frames are missing data; `z` at masked frames is the model's imputation.

Numerics: the forward and backward recursions run in scaled probability space (each step
multiplies by `P = exp(log_trans)` and renormalises, accumulating the log normalisers), which is
exact up to rounding, much cheaper than a K x K logsumexp per step, and finite for T = 10^6.
Zero-probability transitions (`-inf` in `log_trans`) are fine. Viterbi runs in max-plus log space
with a per-step shift; it is the joint argmax over each sequence's extent (interior masked frames
included), continued through trailing padding by the chain's most probable continuation, so that
padding cannot change the path at observed frames. FFBS draws the backward pass by inverse CDF
from uniforms drawn up front. The N sequences are batched inside one `lax.scan` step.

The public functions validate shapes from static information (so they can be called under
`jit` at no extra cost) and check values (mask rows, NaN log-likelihoods, normalisation) only
when the inputs are concrete. The jitted cores `_forward_core`, `_ffbs_core`, `_viterbi_core`
and `_smoothed_core` take the same arguments without any validation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from models.validation import is_concrete

__all__ = ["ffbs", "forward_filter", "frame_log_marginals", "smoothed_marginals", "viterbi"]

# lax.scan unroll factor for the time recursions. With the fused multiply-reduce steps below,
# unrolling (2-32) measured no faster on a 2-core CPU at N=4, T=14000, K=20, and it multiplies
# compile time.
_UNROLL = 1


# ---------------------------------------------------------------------------------------------
# Jitted cores (no validation). Internally everything is time-major: [T, N, K].
# ---------------------------------------------------------------------------------------------


def _prepare(log_init, log_trans, log_lik, mask):
    """Common preprocessing: dtype, masked log-likelihoods, per-frame scaled likelihoods.

    Returns init [N,K] probabilities, trans [K,K] or [N,K,K] probabilities, the scaled
    likelihoods e[T,N,K] = exp(l - c) and the shifts c[T,N] (l = masked log_lik).
    """
    dtype = jnp.result_type(log_init, log_trans, log_lik)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    num_seq = log_lik.shape[0]
    log_init = jnp.broadcast_to(log_init.astype(dtype), (num_seq, log_lik.shape[-1]))
    # where() rather than multiplication so that NaN at masked frames is dropped.
    ll = jnp.where(mask[..., None], log_lik.astype(dtype), 0.0)
    ll = jnp.swapaxes(ll, 0, 1)  # [T,N,K]
    shift = jnp.max(ll, axis=-1)
    # A frame impossible under every state has shift -inf; use 0 so e = 0 rather than NaN.
    shift = jnp.where(jnp.isfinite(shift), shift, 0.0)
    scaled = jnp.exp(ll - shift[..., None])
    return jnp.exp(log_init), jnp.exp(log_trans.astype(dtype)), scaled, shift


def _propagate(alpha, trans):
    """alpha[N,K] @ trans ([K,K] shared or [N,K,K] per sequence) -> [N,K]."""
    # Broadcast-multiply-reduce, not a dot: XLA:CPU fuses it into one loop, while a tiny
    # [N,K]x[K,K] dot per step pays a library-call overhead (about 3x slower at K = 20).
    return jnp.sum(alpha[:, :, None] * trans, axis=-2)


def _normalise(v):
    """Divide the last axis by its sum; return (v / s, s). A zero row stays zero (no NaN)."""
    s = jnp.sum(v, axis=-1, keepdims=True)
    return v / jnp.where(s > 0, s, 1.0), s[..., 0]


def _forward_scaled(init, trans, scaled, log_output=False):
    """Scaled forward pass over all T frames.

    Returns the filtered probabilities alpha[T,N,K] (their logs if `log_output`) and the per-step
    normalisers [T,N]. The carry is the predictive distribution of the current frame, so the
    first frame needs no special case (no concatenation of [T,N,K] outputs, which is slow).
    """

    def step(pred, e_t):
        alpha_t, s_t = _normalise(pred * e_t)
        out = jnp.log(alpha_t) if log_output else alpha_t
        return _propagate(alpha_t, trans), (out, s_t)

    _, (alphas, norms) = lax.scan(step, init, scaled, unroll=_UNROLL)
    return alphas, norms


@jax.jit
def _forward_core(log_init, log_trans, log_lik, mask):
    """Unvalidated forward filter: (log_marginal[N], log_filtered[N,T,K])."""
    init, trans, scaled, shift = _prepare(log_init, log_trans, log_lik, mask)
    log_alphas, norms = _forward_scaled(init, trans, scaled, log_output=True)
    # Summing the per-step log normalisers outside the scan (a tree reduction) is more
    # accurate than a running sum in the carry.
    log_marginal = jnp.sum(jnp.log(norms) + shift, axis=0)
    return log_marginal, jnp.swapaxes(log_alphas, 0, 1)


@jax.jit
def _frame_core(log_init, log_trans, log_lik, mask):
    """Unvalidated per-frame log predictive densities c[N,T] (0 at masked frames)."""
    init, trans, scaled, shift = _prepare(log_init, log_trans, log_lik, mask)
    _, norms = _forward_scaled(init, trans, scaled)
    return jnp.swapaxes(jnp.where(jnp.swapaxes(mask, 0, 1), jnp.log(norms) + shift, 0.0), 0, 1)


def _draw_index(weights, u, upper):
    """Inverse-CDF draws from unnormalised weights[N,K] >= 0 with u[N] in (0, 1].

    Returns the number of k with cdf_k < u * total, which is an index of positive weight:
    cdf is computed as weights @ upper (upper[i, j] = [i <= j]) by one fused multiply-reduce
    (jnp.cumsum is several times slower inside a scan on CPU), so a zero weight repeats the
    previous cdf value exactly and can never be the first to reach the threshold, and u > 0
    keeps the threshold above 0. An all-zero row (an impossible sequence) gives 0.
    """
    cdf = jnp.sum(weights[:, :, None] * upper, axis=1)
    return jnp.sum(cdf < u[:, None] * cdf[:, -1:], axis=-1).astype(jnp.int32)


def _trans_column(trans_t, z):
    """Column z of the transition matrix for each sequence: trans_t is trans transposed."""
    if trans_t.ndim == 2:
        return trans_t[z]
    return jnp.take_along_axis(trans_t, z[:, None, None], axis=1)[:, 0, :]


@jax.jit
def _ffbs_core(key, log_init, log_trans, log_lik, mask):
    """Unvalidated forward-filter backward-sample: z[N,T] int32."""
    init, trans, scaled, _ = _prepare(log_init, log_trans, log_lik, mask)
    alphas, _ = _forward_scaled(init, trans, scaled)
    num_steps, num_seq, num_states = scaled.shape
    # One uniform per (frame, sequence), all drawn at once outside the scan; 1 - U is in (0, 1].
    uniforms = 1.0 - jax.random.uniform(key, (num_steps, num_seq), dtype=alphas.dtype)
    # Columns of P scaled to max 1 (a constant factor per draw, so the same distribution):
    # keeps the weights alpha_t(k) P(k, z_{t+1}) far from underflow.
    trans_t = jnp.swapaxes(trans, -1, -2)
    col_max = jnp.max(trans_t, axis=-1, keepdims=True)
    trans_t = trans_t / jnp.where(col_max > 0, col_max, 1.0)
    upper = jnp.triu(jnp.ones((num_states, num_states), alphas.dtype))

    def step(col, inputs):
        # p(z_t | z_{t+1}, y_{1..t}) is proportional to alpha_t(k) P(k, z_{t+1}); the carry is
        # that column P(., z_{t+1}), all ones at the last frame.
        alpha_t, u_t = inputs
        z_t = _draw_index(alpha_t * col, u_t, upper)
        return _trans_column(trans_t, z_t), z_t

    col_last = jnp.ones_like(alphas[-1])
    _, zs = lax.scan(step, col_last, (alphas, uniforms), reverse=True, unroll=_UNROLL)
    return jnp.swapaxes(zs, 0, 1)


def _last_observed(mask):
    """Index of the last observed frame of each sequence, [N] (T-1 for an all-False row)."""
    num_steps = mask.shape[1]
    return num_steps - 1 - jnp.argmax(mask[:, ::-1], axis=1)


@jax.jit
def _viterbi_core(log_init, log_trans, log_lik, mask):
    """Unvalidated Viterbi (max-plus, log space): z[N,T] int32.

    Within each sequence's extent (frames up to its last observed one) the path is the joint
    argmax, interior masked frames included. Trailing padding is imputed by the most probable
    continuation of the chain from the extent's last state, so padding never changes the path at
    observed frames (a joint argmax over the padding would reweight the last state by its best
    future transition score).
    """
    dtype = jnp.result_type(log_init, log_trans, log_lik)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    num_seq, num_steps, num_states = log_lik.shape
    log_init = jnp.broadcast_to(log_init.astype(dtype), (num_seq, num_states))
    log_trans = log_trans.astype(dtype)
    ll = jnp.swapaxes(jnp.where(mask[..., None], log_lik.astype(dtype), 0.0), 0, 1)
    at_end = jnp.arange(num_steps)[:, None] == _last_observed(mask)[None, :]  # [T,N]
    states = jnp.arange(num_states)

    def shift(delta):
        # Keep the scores near 0 (float32 at T = 10^6); an all -inf row stays as it is.
        m = jnp.max(delta, axis=-1, keepdims=True)
        return delta - jnp.where(jnp.isfinite(m), m, 0.0)

    def step(carry, inputs):
        # pred[n, j]: best score of a path ending in state j at frame t, before frame t's
        # likelihood; delta adds it.
        pred, _ = carry
        ll_t, end_t = inputs
        delta = shift(pred + ll_t)
        # At the extent's last frame, commit to its argmax: the padding after it is then the
        # best continuation from that state and cannot change the choice.
        best = states == jnp.argmax(delta, axis=-1, keepdims=True)
        delta = jnp.where(end_t[:, None] & ~best, -jnp.inf, delta)
        scores = delta[:, :, None] + log_trans  # scores[n, i, j] = delta[n, i] + log P(i, j)
        back = jnp.argmax(scores, axis=1).astype(jnp.int32)
        return (jnp.max(scores, axis=1), delta), back

    # backs[t, n, j]: best state at frame t given state j at frame t + 1 (unused at t = T-1).
    init = (log_init, log_init)
    (_, delta_last), backs = lax.scan(step, init, (ll, at_end), unroll=_UNROLL)
    z_last = jnp.argmax(delta_last, axis=-1).astype(jnp.int32)
    is_last = jnp.arange(num_steps) == num_steps - 1

    def backtrack(z_next, inputs):
        back_t, last = inputs
        z_t = jnp.where(last, z_last, jnp.take_along_axis(back_t, z_next[:, None], axis=1)[:, 0])
        return z_t, z_t

    _, zs = lax.scan(backtrack, z_last, (backs, is_last), reverse=True, unroll=_UNROLL)
    return jnp.swapaxes(zs, 0, 1)


@jax.jit
def _smoothed_core(log_init, log_trans, log_lik, mask):
    """Unvalidated scaled forward-backward: p(z_t = k | all observed y), [N,T,K]."""
    init, trans, scaled, _ = _prepare(log_init, log_trans, log_lik, mask)
    alphas, _ = _forward_scaled(init, trans, scaled)
    trans_t = jnp.swapaxes(trans, -1, -2)

    def step(message, e_t):
        # beta_t = normalise(message); the message to frame t-1 is sum_j P(i, j) e_t(j) beta_t(j).
        # (Normalising first and propagating into the carry, as in the forward pass, lets XLA
        # fuse the step: the other order is several times slower on CPU.)
        beta_t, _ = _normalise(message)
        return _propagate(beta_t * e_t, trans_t), beta_t

    _, betas = lax.scan(step, jnp.ones_like(alphas[-1]), scaled, reverse=True, unroll=_UNROLL)
    post, _ = _normalise(alphas * betas)
    return jnp.swapaxes(post, 0, 1)


# ---------------------------------------------------------------------------------------------
# Validation (Python, outside jit).
# ---------------------------------------------------------------------------------------------


@jax.jit
def _first_bad_frame(log_lik, mask):
    """(any, flat n * T + t index of the first) observed frame with a NaN or +inf log_lik.

    On the device, so that only two scalars cross to the host (log_lik can be large).
    """
    bad = jnp.any(jnp.isnan(log_lik) | (log_lik == jnp.inf), axis=-1) & mask
    return jnp.any(bad), jnp.argmax(bad.reshape(-1))


def _check_normalised(name: str, log_rows: np.ndarray) -> None:
    """Each row of log_rows (last axis) must be a log-probability vector."""
    if np.isnan(log_rows).any() or np.isposinf(log_rows).any():
        bad = np.argwhere(np.isnan(log_rows) | np.isposinf(log_rows))[0]
        idx = ", ".join(str(int(i)) for i in bad)
        raise ValueError(f"{name}[{idx}] is {log_rows[tuple(bad)]}; log-probabilities must be "
                         "< +inf and not NaN")
    # Loose enough for rows normalised in float32.
    tol = 1e-6 if log_rows.dtype == np.float64 else 1e-3
    with np.errstate(divide="ignore"):
        m = np.max(log_rows, axis=-1, keepdims=True)
        m_safe = np.where(np.isfinite(m), m, 0.0)
        lse = np.log(np.sum(np.exp(log_rows - m_safe), axis=-1)) + m_safe[..., 0]
    bad = ~(np.abs(lse) <= tol)
    if bad.any():
        row = tuple(int(i) for i in np.argwhere(bad)[0]) if bad.ndim else ()
        where = f"{name}[{', '.join(str(i) for i in row)}]" if row else name
        raise ValueError(f"{where} is not normalised: logsumexp = {lse[row]:.6g} "
                         f"(expected 0 within {tol:g}); pass log-probabilities, not log-weights")


def _validate(log_init, log_trans, log_lik, mask):
    """Shape/dtype checks always; value checks when the inputs are concrete. Returns jnp arrays."""
    log_init, log_trans, log_lik, mask = (jnp.asarray(a)
                                          for a in (log_init, log_trans, log_lik, mask))
    if log_lik.ndim != 3:
        raise ValueError(f"log_lik must have shape [N, T, K], got shape {log_lik.shape}")
    num_seq, num_steps, num_states = log_lik.shape
    if num_seq < 1 or num_steps < 1 or num_states < 1:
        raise ValueError(f"log_lik must have N, T, K >= 1, got shape {log_lik.shape}")
    if mask.shape != (num_seq, num_steps):
        raise ValueError(f"mask must have shape [N, T] = {(num_seq, num_steps)}, got {mask.shape}")
    if mask.dtype != jnp.bool_:
        raise TypeError(f"mask must be boolean (True = observed frame), got dtype {mask.dtype}")
    if log_init.shape not in ((num_states,), (num_seq, num_states)):
        raise ValueError(f"log_init must have shape [K] = {(num_states,)} or [N, K] = "
                         f"{(num_seq, num_states)}, got {log_init.shape}")
    if log_trans.shape not in ((num_states, num_states), (num_seq, num_states, num_states)):
        raise ValueError(f"log_trans must have shape [K, K] = {(num_states, num_states)} or "
                         f"[N, K, K] = {(num_seq, num_states, num_states)}, got {log_trans.shape}")
    for name, arr in (("log_init", log_init), ("log_trans", log_trans), ("log_lik", log_lik)):
        if not jnp.issubdtype(arr.dtype, jnp.floating):
            raise TypeError(f"{name} must be a floating array, got dtype {arr.dtype}")

    if is_concrete(log_init, log_trans, log_lik, mask):
        mask_np = np.asarray(mask)
        empty = np.flatnonzero(~mask_np.any(axis=1))
        if empty.size:
            raise ValueError(f"mask row {int(empty[0])} is all False: sequence {int(empty[0])} has "
                             "no observed frame")
        found, flat = _first_bad_frame(log_lik, mask)
        if bool(found):
            n, t = divmod(int(flat), num_steps)
            frame = np.asarray(log_lik[n, t])
            k = int(np.flatnonzero(np.isnan(frame) | np.isposinf(frame))[0])
            raise ValueError(f"log_lik[{n}, {t}, {k}] is {frame[k]} at an observed frame "
                             f"(sequence {n}, frame {t}); mask the frame or fix the likelihood")
        _check_normalised("log_init", np.asarray(log_init))
        _check_normalised("log_trans", np.asarray(log_trans))
    return log_init, log_trans, log_lik, mask


# ---------------------------------------------------------------------------------------------
# Public interface.
# ---------------------------------------------------------------------------------------------


def forward_filter(log_init: Float[ArrayLike, " K"] | Float[ArrayLike, "N K"],
                   log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "N K K"],
                   log_lik: Float[ArrayLike, "N T K"], mask: Bool[ArrayLike, "N T"],
) -> tuple[Float[Array, " N"], Float[Array, "N T K"]]:
    """Forward algorithm.

    Args:
      log_init: [K] or [N,K] log initial distribution.
      log_trans: [K,K] or [N,K,K] log transition matrix, row = from state.
      log_lik: [N,T,K] per-frame log-likelihoods (ignored at masked frames).
      mask: [N,T] bool, True = observed frame.

    Returns:
      log_marginal: [N], log p(observed y of sequence n).
      log_filtered: [N,T,K], log p(z_t = k | observed y_{1..t}).
    """
    return _forward_core(*_validate(log_init, log_trans, log_lik, mask))


def frame_log_marginals(log_init: Float[ArrayLike, " K"] | Float[ArrayLike, "N K"],
                        log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "N K K"],
                        log_lik: Float[ArrayLike, "N T K"], mask: Bool[ArrayLike, "N T"],
) -> Float[Array, "N T"]:
    """Per-frame one-step predictive log densities from the forward pass.

    Args: as in `forward_filter`.
    Returns: c [N,T] with c[n,t] = log p(y_t | observed y_{<t}) at observed frames and 0 at
    masked ones, so ``c[:, s:].sum(1)`` is log p(y_{s..T} | y_{<s}) and ``c.sum(1)`` is
    `forward_filter`'s log_marginal. Sums over blocks of frames give the pointwise
    log-likelihoods of time-series model comparison.
    """
    return _frame_core(*_validate(log_init, log_trans, log_lik, mask))


def ffbs(key: PRNGKeyArray, log_init: Float[ArrayLike, " K"] | Float[ArrayLike, "N K"],
         log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "N K K"],
         log_lik: Float[ArrayLike, "N T K"], mask: Bool[ArrayLike, "N T"],
) -> Int[Array, "N T"]:
    """Forward filtering, backward sampling: one exact posterior draw of each state path.

    Args: `key` a PRNG key; the rest as in `forward_filter`.
    Returns: z [N,T] int32 drawn from p(z_{1..T} | observed y); masked frames are imputed.
    """
    return _ffbs_core(key, *_validate(log_init, log_trans, log_lik, mask))


def viterbi(log_init: Float[ArrayLike, " K"] | Float[ArrayLike, "N K"],
            log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "N K K"],
            log_lik: Float[ArrayLike, "N T K"], mask: Bool[ArrayLike, "N T"],
) -> Int[Array, "N T"]:
    """Most probable state path.

    The joint argmax over each sequence's extent (up to its last observed frame; interior
    masked frames are part of it), continued through trailing padding by the most probable
    continuation of the chain, so padding never changes the path at observed frames.

    Args: as in `forward_filter`.
    Returns: z [N,T] int32.
    """
    return _viterbi_core(*_validate(log_init, log_trans, log_lik, mask))


def smoothed_marginals(log_init: Float[ArrayLike, " K"] | Float[ArrayLike, "N K"],
                       log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "N K K"],
                       log_lik: Float[ArrayLike, "N T K"], mask: Bool[ArrayLike, "N T"],
) -> Float[Array, "N T K"]:
    """Posterior marginals p(z_t = k | all observed y) by scaled forward-backward.

    Args: as in `forward_filter`.
    Returns: p [N,T,K] (probabilities, rows sum to 1).
    """
    return _smoothed_core(*_validate(log_init, log_trans, log_lik, mask))
