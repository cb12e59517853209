"""Gibbs sampler for the BP-(AR-)HMM under ``numpyro.infer.MCMC`` (DESIGN.md, stage 1).

One :class:`BPHMMGibbs` step is a full sweep, in pure JAX with static shapes:

  (a) each ``f_ik`` (k = 1..L sequentially, all sequences at once) by exact Gibbs with ``z^i``
      summed out by the forward algorithm; the current marginal is cached so each k costs one
      forward pass for the flipped configuration; the all-off configuration has zero
      likelihood, so a sequence always keeps >= 1 feature;
  (b) data-driven birth / death moves: Metropolis-Hastings on ``(theta_k, f_ik)`` for a
      feature no other sequence uses, a birth re-seeding theta_k from a window of data,
      ``z`` still summed out (see :func:`_birth_move` for why it is valid);
  (c) ``z`` by forward filtering, backward sampling. (a)-(c) form a partially collapsed Gibbs
      sampler (van Dyk & Park 2008): (a) and (b) target the z-marginal, so (c) must follow
      them directly, with no z-conditional block in between;
  (d) ``eta^i``: Dirichlet(gamma + kappa [j==k] + counts) over the active block times an
      independent Gamma(sum of the block's prior shapes) scale; other entries from the prior;
  (e) ``theta_k`` from the conjugate NIW/MNIW posterior given the frames assigned to k;
  (f) ``omega_k ~ Beta(ibp_mass / L + m_k, 1 + N - m_k)``;
  (g) stickiness and transition concentration by random-walk MH on the log scale (Jacobian
      included) given eta; ibp_mass from its conjugate Gamma posterior given omega.

The emission log-likelihood ``[N, T, L]`` is computed once per sweep (after (e), for the next
sweep) and kept in the state together with the forward-algorithm marginal ``log p(y_i | f_i,
eta_i, theta)`` of the current draw (reported as ``log_likelihood``).

Memory: the state sequences are stored as int8 (int16 when L > 127): N*T bytes per draw
(56 kB at 4 x 14000). ``fit_bphmm(thinning=...)`` reduces the number of stored draws.

Numerics: forward passes run in scaled probability space with a per-frame shift equal to the
maximum log-likelihood over the features active in the configuration being scored, so the
best active state of every frame has scaled likelihood 1 and nothing underflows to 0/0.
``omega`` is kept in ``[tiny, 1 - eps]`` and ``eta`` >= tiny so logs stay finite.
"""

from __future__ import annotations

import os
import pickle
import tempfile
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.special import gammaln
from numpyro import handlers
from numpyro.infer import MCMC
from numpyro.infer.mcmc import MCMCKernel
from numpyro.infer.util import log_density

from inference import hmm
from models import emissions as em
from models.bphmm import BPHMMConfig, bphmm_model, emission_sites, extent_mask

__all__ = [
    "BPHMMGibbs",
    "BPHMMResult",
    "BPHMMState",
    "fit_bphmm",
    "normalised_hamming",
    "relabel_first_appearance",
]

# Unrolling the time scan gave no speed-up on a 2-core CPU (N=4, T=14000, L=20) but
# multiplies compile time, so the scans are not unrolled.
_UNROLL = 1
_HYPERS = ("ibp_mass", "transition_concentration", "stickiness")


class BPHMMState(NamedTuple):
    """Kernel state. ``z`` is the dict of latent site values (numpyro's sample field)."""

    z: dict
    rng_key: Any
    iteration: Any  # sweeps done
    log_joint: Any  # numpyro log density of the model at z
    num_active_states: Any  # features used by the states at observed frames
    log_likelihood: Any  # [N] forward-algorithm log p(y_i | f_i, eta_i, theta)
    birth_accept: Any  # accepted re-seeding proposals in the last sweep
    hyper_accept: Any  # [2] MH acceptance (stickiness, transition_concentration), last sweep
    log_lik_cache: Any  # [T, N, L] emission log-likelihood at z's theta (0 at unusable frames)


# ---------------------------------------------------------------------------------------------
# Emission families (thin adaptors over models.emissions)


class _Family:
    def __init__(self, config: BPHMMConfig):
        self.config = config
        self.gaussian = config.emission == "gaussian"
        self.params_cls = em.GaussianParams if self.gaussian else em.ARParams

    def usable(self, mask):
        return mask if self.gaussian else em._ar_mask(mask, self.config.ar_order)

    def log_lik(self, params, y, mask):
        if self.gaussian:
            return em._gaussian_log_likelihood(params, y, mask)
        return em._ar_log_likelihood(params, y, mask, self.config.ar_order, self.config.ar_bias)

    def stats(self, y, mask, z, num_states):
        if self.gaussian:
            return em._gaussian_stats(y, mask, z, num_states)
        return em._ar_stats(y, mask, z, num_states, self.config.ar_order, self.config.ar_bias)

    def posterior(self, prior, stats):
        return (em._niw_posterior if self.gaussian else em._mniw_posterior)(prior, stats)

    def sample(self, key, post):
        return (em._sample_niw if self.gaussian else em._sample_mniw)(key, post)

    def log_prob(self, params, prior):
        return (em._niw_log_prob if self.gaussian else em._mniw_log_prob)(params, prior)


# ---------------------------------------------------------------------------------------------
# Pure cores


def _transition_probs(f, eta):
    """Initial [N,L] and transition [N,L,L] probabilities restricted to the active features."""
    fw = f.astype(eta.dtype)
    w = eta * fw[:, None, :]
    w_sum = jnp.sum(w, -1, keepdims=True)
    f_sum = jnp.sum(fw, -1, keepdims=True)
    return fw / jnp.where(f_sum > 0, f_sum, 1.0), w / jnp.where(w_sum > 0, w_sum, 1.0)


def _marginal(f, eta, ll_t):
    """log p(y_i | f_i, eta_i, theta) [N] by the scaled forward algorithm; ll_t is [T,N,L]."""
    init, trans = _transition_probs(f, eta)
    ll = jnp.where(f[None], ll_t, -jnp.inf)
    shift = jnp.max(ll, -1)
    shift = jnp.where(jnp.isfinite(shift), shift, 0.0)
    e = jnp.exp(ll - shift[..., None])

    def norm(a):
        s = jnp.sum(a, -1)
        return a / jnp.where(s > 0, s, 1.0)[:, None], s

    a0, s0 = norm(init * e[0])

    def step(a, e_t):
        # Broadcast-multiply-sum rather than a batched dot: 2x faster for these small
        # [N, L] x [N, L, L] products on CPU (XLA fuses it into one loop).
        return norm(jnp.sum(a[:, :, None] * trans, axis=1) * e_t)

    _, s = lax.scan(step, a0, e[1:], unroll=_UNROLL)
    # Sum of per-step log normalisers outside the scan (tree reduction, better rounding).
    log_z = jnp.log(s0) + jnp.sum(jnp.log(s), 0) + jnp.sum(shift, 0)
    return jnp.where(jnp.any(f, -1), log_z, -jnp.inf)


def _update_features(key, f, cur, omega, eta, ll_t):
    """Step (a): sequential exact Gibbs over k, vectorised over sequences."""
    num_seq, num_feat = f.shape
    prior_logit = jnp.log(omega) - jnp.log1p(-omega)
    u = jax.random.uniform(key, (num_feat, num_seq), dtype=eta.dtype)

    def body(k, carry):
        f, cur = carry
        fk = f[:, k]
        flip = _marginal(f.at[:, k].set(~fk), eta, ll_t)
        on = jnp.where(fk, cur, flip)
        off = jnp.where(fk, flip, cur)
        # off = -inf when k is the last active feature: the all-off configuration is impossible.
        logit = jnp.where(off == -jnp.inf, jnp.inf, prior_logit[k] + on - off)
        new = u[k] < jax.nn.sigmoid(logit)
        return f.at[:, k].set(new), jnp.where(new, on, off)

    return lax.fori_loop(0, num_feat, body, (f, cur))


def _birth_move(key, params, f, cur, omega, eta, ll_t, data, prior1, fam, config):
    """Step (b): data-driven birth / death of feature k in sequence i, z summed out.

    Choice: a sequence i and a window of ``birth_window`` observed frames, uniform and
    independent of the state; then k uniform among the features that no *other* sequence
    uses. That set depends only on f_{-i}, which the move leaves unchanged, so the choice has
    the same probability forwards and backwards (on each slice of f_{-i} the kernel is a
    fixed mixture of MH kernels). Given k, sequence i's other features are untouched and the
    other sequences do not use k, so the target is the conditional of (theta_k, f_ik) with z
    summed out: prior(theta_k) Bern(f_ik; omega_k) p(y_i | f_i, eta_i, theta).
      * f_ik = 0 (birth): propose f_ik' = 1, theta_k' ~ q_w, the conjugate posterior given the
        window's frames (it depends on the data only);
      * f_ik = 1 (death): propose f_ik' = 0, theta_k' ~ prior (what an unused feature's
        theta is, so the pair is each other's reverse).
    Birth ratio: prior(theta') / q_w(theta') * p(y_i | on) / p(y_i | off) * omega / (1 - omega)
    (the old theta_k's prior density cancels against the reverse proposal); death is its
    inverse with q_w(theta) / prior(theta).
    """
    num_seq, num_frames = data.mask.shape
    key_seq, key_start, key_feat, key_theta, key_acc = jax.random.split(key, 5)
    i = jax.random.randint(key_seq, (), 0, num_seq)
    width = min(config.birth_window, num_frames)
    start = jax.random.randint(key_start, (), 0, num_frames - width + 1)
    t = jnp.arange(num_frames)
    window = ((jnp.arange(num_seq) == i)[:, None] & (t >= start)[None] & (t < start + width)[None]
              & data.mask)
    others = jnp.any(f & (jnp.arange(num_seq) != i)[:, None], axis=0)
    free = ~others
    k = jax.random.categorical(key_feat, jnp.where(free, 0.0, -jnp.inf))
    k = jnp.where(jnp.any(free), k, 0)

    stats = fam.stats(data.y, window, jnp.zeros((num_seq, num_frames), jnp.int32), 1)
    stats = jax.tree.map(lambda a: a * config.birth_sharpness, stats)
    q = fam.posterior(prior1, stats)
    birth = ~f[i, k]
    # One draw from q_w (birth) or from the prior (death): both are NIW/MNIW, so select the
    # distribution's parameters and sample once.
    dist = type(q)(*[jnp.where(birth, a, b) for a, b in zip(q, prior1)])
    new = fam.sample(key_theta, dist)
    old = fam.params_cls(*[p[k][None] for p in params])

    col = fam.log_lik(new, data.y, data.mask)[..., 0]  # [N, T], 0 at unusable frames
    ll_new = ll_t.at[:, :, k].set(col.T)
    f_new = f.at[i, k].set(birth)
    marg_new = _marginal(f_new, eta, ll_new)

    log_odds = jnp.log(omega[k]) - jnp.log1p(-omega[k])
    log_birth = (fam.log_prob(new, prior1)[0] - fam.log_prob(new, q)[0] + log_odds)
    log_death = (fam.log_prob(old, q)[0] - fam.log_prob(old, prior1)[0] - log_odds)
    log_ratio = marg_new[i] - cur[i] + jnp.where(birth, log_birth, log_death)
    log_u = jnp.log(jax.random.uniform(key_acc, dtype=eta.dtype))
    accept = jnp.any(free) & (log_u < log_ratio)  # NaN ratio -> reject
    params = fam.params_cls(*[p.at[k].set(jnp.where(accept, n[0], p[k]))
                              for p, n in zip(params, new)])
    return (params, jnp.where(accept, f_new, f), jnp.where(accept, marg_new, cur),
            jnp.where(accept, ll_new, ll_t), accept)


def _sample_states(key, f, eta, ll_t, usable):
    """Step (c): FFBS over the active features (inference.hmm), z [N,T] int32."""
    init, trans = _transition_probs(f, eta)
    log_lik = jnp.where(f[:, None, :], jnp.swapaxes(ll_t, 0, 1), -jnp.inf)
    return hmm.ffbs(key, jnp.log(init), jnp.log(trans), log_lik, usable)


def _transition_counts(z, extent, num_feat, dtype):
    """n[i, j, k] = #{t in extent: z_{t-1} = j, z_t = k}."""
    num_seq = z.shape[0]
    idx = z[:, :-1] * num_feat + z[:, 1:]
    counts = jnp.zeros((num_seq, num_feat * num_feat), dtype)
    counts = counts.at[jnp.arange(num_seq)[:, None], idx].add(extent[:, 1:].astype(dtype))
    return counts.reshape(num_seq, num_feat, num_feat)


def _prior_shape(gamma, kappa, num_feat, dtype):
    return gamma + kappa * jnp.eye(num_feat, dtype=dtype)


def _eta_shapes(z, f, extent, gamma, kappa):
    """Gamma shapes of step (d): a + counts [N,L,L] and the block scales' shapes [N,L]."""
    num_feat = f.shape[1]
    dtype = jnp.result_type(gamma)
    a = _prior_shape(gamma, kappa, num_feat, dtype)
    counts = _transition_counts(z, extent, num_feat, dtype)
    block = f[:, :, None] & f[:, None, :]
    scale_shape = jnp.sum(jnp.where(block, a, 0.0), -1)
    return a + counts, jnp.where(f, scale_shape, 1.0)


def _eta_from_log_gammas(f, log_g, log_s):
    """Step (d): eta^i | z^i, f_i from log Gamma(a + n) draws log_g and scale draws log_s.

    Over the active block, pi_j = normalised Gamma(a_jk + n_jk) ~ Dirichlet(a_j + n_j) and
    eta_j = pi_j * S_j with S_j ~ Gamma(sum_k a_jk) (the likelihood sees only pi_j, so the
    scale keeps its prior); entries outside the block have n = 0: prior Gamma(a) draws.
    """
    block = f[:, :, None] & f[:, None, :]
    log_pi = jax.nn.log_softmax(jnp.where(block, log_g, -jnp.inf), axis=-1)
    log_eta = jnp.where(block, log_pi + log_s[..., None], log_g)
    return jnp.maximum(jnp.exp(log_eta), jnp.finfo(log_g.dtype).tiny)


def _update_eta(key, z, f, extent, gamma, kappa):
    """Step (d) on its own (one loggamma draw): eta [N,L,L]."""
    shape_g, shape_s = _eta_shapes(z, f, extent, gamma, kappa)
    key_g, key_s = jax.random.split(key)
    return _eta_from_log_gammas(f, jax.random.loggamma(key_g, shape_g),
                                jax.random.loggamma(key_s, shape_s))


def _omega_shapes(f, ibp_mass):
    """Beta(mass / L + m_k, 1 + N - m_k) parameters of step (f), [L] each."""
    num_seq, num_feat = f.shape
    m = jnp.sum(f, 0).astype(jnp.result_type(ibp_mass))
    return ibp_mass / num_feat + m, 1.0 + num_seq - m


def _omega_from_log_gammas(log_x, log_y):
    """Beta draw X / (X + Y) from log-Gamma draws (stable for small shapes)."""
    return _clip_unit(jnp.exp(log_x - jnp.logaddexp(log_x, log_y)))


def _multi_loggamma(key, shapes):
    """One loggamma call for a list of shape arrays (one compiled sampler instead of many)."""
    flat = jnp.concatenate([jnp.ravel(s) for s in shapes])
    draws = jax.random.loggamma(key, flat)
    out, start = [], 0
    for s in shapes:
        out.append(draws[start:start + s.size].reshape(s.shape))
        start += s.size
    return out


def _clip_unit(x):
    dtype = x.dtype
    return jnp.clip(x, jnp.finfo(dtype).tiny, 1.0 - jnp.finfo(dtype).epsneg)


def _update_omega(key, f, ibp_mass):
    """Step (f) on its own: omega_k | f ~ Beta(mass / L + m_k, 1 + N - m_k)."""
    a, b = _omega_shapes(f, ibp_mass)
    log_x, log_y = _multi_loggamma(key, [a, b])
    return _omega_from_log_gammas(log_x, log_y)


def _log_gamma_density(x, shape, rate):
    return shape * jnp.log(rate) - gammaln(shape) + (shape - 1) * jnp.log(x) - rate * x


def _eta_log_density(eta, gamma, kappa):
    """log p(eta | gamma, kappa) up to terms free of (gamma, kappa)."""
    a = _prior_shape(gamma, kappa, eta.shape[-1], eta.dtype)
    return jnp.sum((a - 1.0) * jnp.log(eta) - gammaln(a))


def _mh_log_scale(key, value, log_target, prior, step):
    """Random-walk MH on log(value) for a Gamma(prior) variable; returns (new, accepted)."""
    key_prop, key_acc = jax.random.split(key)
    prop = value * jnp.exp(step * jax.random.normal(key_prop, dtype=value.dtype))
    shape, rate = prior

    def total(x):  # target in log(x): density times the Jacobian x
        return log_target(x) + _log_gamma_density(x, shape, rate) + jnp.log(x)

    log_ratio = total(prop) - total(value)
    accept = jnp.log(jax.random.uniform(key_acc, dtype=value.dtype)) < log_ratio
    return jnp.where(accept, prop, value), accept


def _ibp_mass_posterior(omega, prior):
    """ibp_mass | omega ~ Gamma(shape + L, rate - sum(log omega) / L) (conjugate): (shape, rate)."""
    shape, rate = prior
    num_feat = omega.shape[0]
    return shape + num_feat, rate - jnp.sum(jnp.log(omega)) / num_feat


def _num_active(z, mask, num_feat):
    used = jnp.zeros(num_feat + 1, bool).at[jnp.where(mask, z, num_feat)].set(True)
    return jnp.sum(used[:num_feat]).astype(jnp.int32)


class _Data(NamedTuple):
    y: Any  # [N,T,D], zero at masked frames
    mask: Any  # [N,T] observed
    usable: Any  # [N,T] frames with a likelihood (AR: lags observed)
    extent: Any  # [N,T] frames up to the last observed one


# ---------------------------------------------------------------------------------------------
# The kernel


class BPHMMGibbs(MCMCKernel):
    """One full Gibbs sweep of the BP-(AR-)HMM per MCMC step (see the module docstring).

    Args:
      config: the :class:`models.bphmm.BPHMMConfig` of the model.
      model: the NumPyro model (default :func:`models.bphmm.bphmm_model`), called as
        ``model(y, mask, config=config)``. The kernel reads it: the prototype trace gives the
        site names, shapes and initial prior draws, and ``log_joint`` is numpyro's
        ``log_density`` of the model at the current values.

    ``MCMC.run(key, y, mask)`` passes the data. Collected fields by default: the site values
    (``z``), ``log_joint``, ``num_active_states`` and ``log_likelihood``.
    """

    sample_field = "z"

    def __init__(self, config: BPHMMConfig, model=bphmm_model):
        if not isinstance(config, BPHMMConfig):
            raise TypeError(f"config must be a BPHMMConfig, got {type(config).__name__}")
        self.config = config
        self.model = model
        self._family = _Family(config)
        self._param_sites = emission_sites(config)
        self._latent_sites = None

    @property
    def default_fields(self):
        return ("z", "log_joint", "num_active_states", "log_likelihood")

    # -- helpers ---------------------------------------------------------------------------

    def _data(self, model_args, model_kwargs):
        y = model_kwargs.get("y", model_args[0] if model_args else None)
        mask = model_kwargs.get("mask", model_args[1] if len(model_args) > 1 else None)
        mask = jnp.asarray(mask, bool)
        y = jnp.where(mask[..., None], jnp.asarray(y), 0.0)
        return _Data(y, mask, self._family.usable(mask), extent_mask(mask))

    def _hyper(self, values, name):
        if getattr(self.config, f"resample_{name}"):
            return values[name]
        return jnp.asarray(getattr(self.config, name), self._dtype(values))

    @staticmethod
    def _dtype(values):
        return values["feature_weights"].dtype

    def _prior(self, dim, dtype, num):
        return em.broadcast_prior(self.config.emission_prior(dim, dtype), num)

    def _log_joint(self, data, values, ll_t):
        """log p(all sites) of the model: numpyro's log_density of every latent site, plus the
        observation term gathered from the [T, N, L] log-likelihood cache (the same number as
        the "obs" site's log_prob, without a second pass over the frames; tested)."""
        params = dict(values)
        z = params["states"] = params["states"].astype(jnp.int32)
        latent = log_density(handlers.block(self.model, hide=["obs"]), (data.y, data.mask),
                             {"config": self.config}, params)[0]
        obs = jnp.take_along_axis(jnp.swapaxes(ll_t, 0, 1), z[..., None], axis=-1)[..., 0]
        return latent + jnp.sum(jnp.where(data.usable, obs, 0.0))

    def model_log_density(self, values, y, mask):
        """numpyro's log_density of the full model (all sites, "obs" included) at values."""
        params = dict(values)
        params["states"] = params["states"].astype(jnp.int32)
        mask = jnp.asarray(mask, bool)
        y = jnp.where(mask[..., None], jnp.asarray(y), 0.0)
        return log_density(self.model, (y, mask), {"config": self.config}, params)[0]

    def _finish(self, values, data, rng_key, iteration, birth_acc, hyper_acc):
        """Caches, diagnostics and the new state after the values are updated."""
        fam = self._family
        params = fam.params_cls(*[values[s] for s in self._param_sites])
        ll_t = jnp.swapaxes(fam.log_lik(params, data.y, data.mask), 0, 1)
        f = values["features"].astype(bool)
        marg = _marginal(f, values["transition_weights"], ll_t)
        z = values["states"]
        return BPHMMState(
            values, rng_key, iteration, self._log_joint(data, values, ll_t),
            _num_active(z.astype(jnp.int32), data.mask, self.config.num_features), marg,
            birth_acc, hyper_acc, ll_t)

    def with_data(self, state, y, mask):
        """The same site values with caches recomputed for new data (Geweke tests)."""
        data = self._data((y, mask), {})
        return self._finish(dict(state.z), data, state.rng_key, state.iteration,
                            state.birth_accept, state.hyper_accept)

    # -- MCMCKernel API --------------------------------------------------------------------

    def init(self, rng_key, num_warmup, init_params, model_args, model_kwargs):
        cfg, fam = self.config, self._family
        data = self._data(model_args, model_kwargs)
        num_seq, num_frames, dim = data.y.shape
        num_feat = cfg.num_features
        key_proto, key_seq, key_start, key_theta, key_z, rng_key = jax.random.split(rng_key, 6)
        proto = handlers.trace(handlers.seed(self.model, key_proto)).get_trace(
            data.y, data.mask, config=cfg)
        self._latent_sites = tuple(
            name for name, site in proto.items()
            if site["type"] == "sample" and not site["is_observed"])
        values = {name: proto[name]["value"] for name in self._latent_sites}
        dtype = self._dtype(values)
        values["feature_weights"] = _clip_unit(values["feature_weights"])
        values["transition_weights"] = jnp.maximum(values["transition_weights"],
                                                   jnp.finfo(dtype).tiny)
        if init_params is None:
            # Data-driven start: features 0..n-1 on for every sequence, the rest prior draws
            # switched off. n = 1: one feature fitted to all observed frames; n > 1: each
            # fitted to a random window of birth_window frames.
            n_init = cfg.initial_features
            width = min(cfg.birth_window, num_frames)
            seqs = jax.random.randint(key_seq, (num_feat,), 0, num_seq)
            starts = jax.random.randint(key_start, (num_feat,), 0, num_frames - width + 1)
            t = jnp.arange(num_frames)

            def window_stats(i, s):
                win = ((jnp.arange(num_seq) == i)[:, None] & (t >= s)[None]
                       & (t < s + width)[None] & data.mask)
                win = win | (n_init == 1)  # a single feature sees all frames
                win = win & data.mask
                st = fam.stats(data.y, win, jnp.zeros((num_seq, num_frames), jnp.int32), 1)
                return jax.tree.map(lambda a: a[0], st)

            stats = jax.vmap(window_stats)(seqs[:n_init], starts[:n_init])
            theta = fam.sample(key_theta, fam.posterior(self._prior(dim, dtype, n_init), stats))
            for name, value in zip(self._param_sites, theta):
                values[name] = values[name].at[:n_init].set(value)
            values["features"] = jnp.broadcast_to(
                (jnp.arange(num_feat) < n_init).astype(values["features"].dtype),
                (num_seq, num_feat))
        else:
            values.update({k: jnp.asarray(v) for k, v in init_params.items()})
        if init_params is None or "states" not in init_params:
            params = fam.params_cls(*[values[s] for s in self._param_sites])
            ll_t = jnp.swapaxes(fam.log_lik(params, data.y, data.mask), 0, 1)
            values["states"] = _sample_states(key_z, values["features"].astype(bool),
                                              values["transition_weights"], ll_t, data.usable)
        values["states"] = values["states"].astype(cfg.state_dtype)
        zero = jnp.zeros((), jnp.int32)
        return self._finish(values, data, rng_key, zero, zero, jnp.zeros(2, dtype))

    def sample(self, state, model_args, model_kwargs):
        cfg, fam = self.config, self._family
        data = self._data(model_args, model_kwargs)
        dim = data.y.shape[-1]
        num_feat = cfg.num_features
        values = dict(state.z)
        dtype = self._dtype(values)
        (rng_key, k_feat, k_birth, k_z, k_gamma_draws, k_theta, k_kappa,
         k_gamma) = jax.random.split(state.rng_key, 8)

        f = values["features"].astype(bool)
        omega = values["feature_weights"]
        eta = values["transition_weights"]
        params = fam.params_cls(*[values[s] for s in self._param_sites])
        ll_t, cur = state.log_lik_cache, state.log_likelihood

        # (a) features, z summed out.
        f, cur = _update_features(k_feat, f, cur, omega, eta, ll_t)
        # (b) data-driven re-seeding, z summed out.
        prior1 = self._prior(dim, dtype, 1)
        birth_keys = jax.random.split(k_birth, max(cfg.num_birth_proposals, 1))

        def birth(b, carry):
            params, f, cur, ll_t, accepted = carry
            params, f, cur, ll_t, acc = _birth_move(birth_keys[b], params, f, cur, omega, eta,
                                                     ll_t, data, prior1, fam, cfg)
            return params, f, cur, ll_t, accepted + acc.astype(jnp.int32)

        params, f, cur, ll_t, accepted = lax.fori_loop(
            0, cfg.num_birth_proposals, birth,
            (params, f, cur, ll_t, jnp.zeros((), jnp.int32)))
        # (c) states: directly after the collapsed blocks (partially collapsed Gibbs).
        z = _sample_states(k_z, f, eta, ll_t, data.usable)
        # (d) transition weights, (f) feature weights and the unit-rate Gamma of the ibp_mass
        # update share one loggamma call (each call site costs seconds of compile time).
        gamma = self._hyper(values, "transition_concentration")
        kappa = self._hyper(values, "stickiness")
        shape_g, shape_s = _eta_shapes(z, f, data.extent, gamma, kappa)
        mass_shape = cfg.ibp_mass_prior[0]
        shape_a, shape_b = _omega_shapes(f, self._hyper(values, "ibp_mass"))
        log_g, log_s, log_x, log_y, log_m = _multi_loggamma(
            k_gamma_draws, [shape_g, shape_s, shape_a, shape_b,
                            jnp.full((1,), mass_shape + num_feat, dtype)])
        eta = _eta_from_log_gammas(f, log_g, log_s)
        # (e) emission parameters.
        post = fam.posterior(self._prior(dim, dtype, num_feat),
                             fam.stats(data.y, data.mask, z, num_feat))
        params = fam.sample(k_theta, post)
        # (f) feature weights.
        omega = _omega_from_log_gammas(log_x, log_y)
        # (g) hyperparameters.
        hyper_acc = jnp.zeros(2, dtype)
        step = cfg.hyper_step_size
        if cfg.resample_stickiness:
            kappa, acc = _mh_log_scale(k_kappa, kappa,
                                       lambda x: _eta_log_density(eta, gamma, x),
                                       cfg.stickiness_prior, step)
            values["stickiness"] = kappa
            hyper_acc = hyper_acc.at[0].set(acc)
        if cfg.resample_transition_concentration:
            gamma, acc = _mh_log_scale(k_gamma, gamma,
                                       lambda x: _eta_log_density(eta, x, kappa),
                                       cfg.transition_concentration_prior, step)
            values["transition_concentration"] = gamma
            hyper_acc = hyper_acc.at[1].set(acc)
        if cfg.resample_ibp_mass:
            _, rate = _ibp_mass_posterior(omega, cfg.ibp_mass_prior)
            values["ibp_mass"] = jnp.exp(log_m[0]) / rate

        values["features"] = f.astype(state.z["features"].dtype)
        values["feature_weights"] = omega
        values["transition_weights"] = eta
        values["states"] = z.astype(cfg.state_dtype)
        for name, value in zip(self._param_sites, params):
            values[name] = value
        return self._finish(values, data, rng_key, state.iteration + 1, accepted, hyper_acc)


# ---------------------------------------------------------------------------------------------
# Metrics and relabelling


def normalised_hamming(z_true, z_est, mask=None) -> float:
    """Normalised Hamming distance after optimal one-to-one label matching (Hungarian).

    Args: z_true, z_est int [N, T] (or any matching shapes); mask bool of the same shape
    (frames to score; default all). Labels of either side left without a partner count as
    errors. Returns a float in [0, 1].
    """
    from scipy.optimize import linear_sum_assignment

    a = np.asarray(z_true).astype(np.int64)
    b = np.asarray(z_est).astype(np.int64)
    if a.shape != b.shape:
        raise ValueError(f"z_true {a.shape} and z_est {b.shape} must have the same shape")
    m = np.ones(a.shape, bool) if mask is None else np.asarray(mask, bool)
    if m.shape != a.shape:
        raise ValueError(f"mask {m.shape} must have the shape of z {a.shape}")
    a, b = a[m], b[m]
    if a.size == 0:
        raise ValueError("normalised_hamming: no frame to score (mask is all False)")
    if a.min() < 0 or b.min() < 0:
        raise ValueError("labels must be non-negative integers")
    _, a = np.unique(a, return_inverse=True)
    _, b = np.unique(b, return_inverse=True)
    conf = np.zeros((a.max() + 1, b.max() + 1), np.int64)
    np.add.at(conf, (a, b), 1)
    rows, cols = linear_sum_assignment(-conf)
    return float(1.0 - conf[rows, cols].sum() / a.size)


def relabel_first_appearance(z, mask=None):
    """Relabel states 0..K-1 in order of first appearance (sequence by sequence, frame order).

    Observed frames (mask True) are scanned first; labels seen only at masked frames follow.
    Returns (relabelled z [same shape], original labels [K] in the new order).
    """
    z = np.asarray(z)
    m = np.ones(z.shape, bool) if mask is None else np.asarray(mask, bool)
    order = []
    for values in (z[m], z[~m]):
        _, first = np.unique(values, return_index=True)
        for lab in values[np.sort(first)]:
            if lab not in order:
                order.append(lab)
    lookup = {lab: new for new, lab in enumerate(order)}
    out = np.vectorize(lookup.get, otypes=[np.int32])(z) if z.size else z.astype(np.int32)
    return out, np.asarray(order, dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# fit_bphmm


def _validate_inputs(y, mask, config):
    if not isinstance(config, BPHMMConfig):
        raise TypeError(f"config must be a BPHMMConfig, got {type(config).__name__}")
    y = np.asarray(y)
    if y.ndim != 3:
        raise ValueError(f"y must have shape [N, T, D] (sequences, frames, dims), got {y.shape}")
    if not np.issubdtype(y.dtype, np.floating):
        raise TypeError(f"y must be a floating-point array, got dtype {y.dtype}")
    num_seq, num_frames, _ = y.shape
    if min(y.shape) < 1:
        raise ValueError(f"y must have N, T, D >= 1, got {y.shape}")
    if mask is None:
        mask = np.ones((num_seq, num_frames), bool)
    mask = np.asarray(mask)
    if mask.shape != (num_seq, num_frames):
        raise ValueError(f"mask must have shape [N, T] = {(num_seq, num_frames)}, got {mask.shape}")
    if mask.dtype != np.bool_:
        raise TypeError(f"mask must be boolean (True = observed frame), got dtype {mask.dtype}")
    bad = mask & ~np.all(np.isfinite(y), axis=-1)
    if bad.any():
        n, t = np.argwhere(bad)[0]
        raise ValueError(f"y is not finite at an observed frame: sequence {n}, frame {t} "
                         f"({int(bad.sum())} such frames); mask them out or fix the data")
    need = config.ar_order + 1 if config.emission == "ar" else 1
    usable = np.asarray(_Family(config).usable(jnp.asarray(mask)))
    for n in range(num_seq):
        if mask[n].sum() < need or not usable[n].any():
            what = (f"{need} observed frames (ar_order + 1, with the lags of at least one frame "
                    f"observed)" if config.emission == "ar" else "one observed frame")
            raise ValueError(f"sequence {n} has {int(mask[n].sum())} observed frames; "
                             f"the {config.emission} model needs at least {what}")
    return jnp.asarray(np.where(mask[..., None], y, 0.0), dtype=jnp.result_type(float)), \
        jnp.asarray(mask)


def _check_count(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def _atomic_pickle(path, obj):
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".ckpt.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            pickle.dump(obj, fh, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@dataclass
class BPHMMResult:
    """Output of :func:`fit_bphmm`.

    Attributes:
      mcmc: the numpyro MCMC object (of the last chunk when checkpointing).
      samples: dict site -> numpy [chains, draws, ...] (states as int8/int16).
      stats: dict with "log_joint" [C, S], "num_active_states" [C, S], "log_likelihood"
        [C, S, N] (forward-algorithm log p(y_i | f_i, eta_i, theta)).
      config, mask: the inputs.
    """

    mcmc: Any
    samples: dict
    stats: dict
    config: BPHMMConfig
    mask: np.ndarray
    max_candidates: int = 50
    _cache: dict = field(default_factory=dict, repr=False)

    @cached_property
    def idata(self):
        """arviz InferenceData: posterior (every site except the state sequences, which are
        in ``samples["states"]``), sample_stats (lp = log joint, num_active_states) and
        log_likelihood (``y``: the forward-algorithm marginal per sequence)."""
        import arviz as az

        posterior = {k: v for k, v in self.samples.items() if k != "states"}
        dims = {"features": ["sequence", "feature"], "feature_weights": ["feature"],
                "transition_weights": ["sequence", "from_feature", "to_feature"],
                "emission_cov": ["feature", "dim", "dim_"], "emission_mean": ["feature", "dim"],
                "ar_coef": ["feature", "dim", "lag_dim"], "y": ["sequence"]}
        return az.from_dict(
            posterior=posterior,
            sample_stats={"lp": self.stats["log_joint"],
                          "num_active_states": self.stats["num_active_states"]},
            log_likelihood={"y": self.stats["log_likelihood"]},
            dims={k: v for k, v in dims.items() if k in posterior or k == "y"})

    @property
    def num_draws(self) -> int:
        return int(self.stats["log_joint"].size)

    def _point(self):
        """Index (flat over chains x draws) of the point estimate; see :attr:`segmentation`."""
        if "point" not in self._cache:
            z = self.samples["states"].reshape((-1,) + self.samples["states"].shape[2:])
            cand = np.unique(np.linspace(0, len(z) - 1, min(self.max_candidates, len(z)))
                             .round().astype(int))
            dist = np.zeros((len(cand), len(cand)))
            for a in range(len(cand)):
                for b in range(a + 1, len(cand)):
                    dist[a, b] = dist[b, a] = normalised_hamming(z[cand[a]], z[cand[b]],
                                                                 self.mask)
            self._cache["point"] = int(cand[np.argmin(dist.mean(1))])
        return self._cache["point"]

    @property
    def segmentation(self) -> np.ndarray:
        """Point estimate z [N, T] int32, states relabelled 0..K-1 by first appearance.

        It is the draw that minimises the mean Hungarian-matched Hamming distance to the
        other draws, among at most ``max_candidates`` evenly spaced draws (all chains).
        """
        z = self.samples["states"].reshape((-1,) + self.samples["states"].shape[2:])
        return relabel_first_appearance(z[self._point()], self.mask)[0]

    @property
    def num_states(self) -> int:
        """Number of states used by :attr:`segmentation` at observed frames."""
        return int(np.unique(self.segmentation[self.mask]).size)

    @property
    def num_states_posterior(self) -> dict:
        """Posterior over the number of states used by z: {K: probability} over all draws."""
        values, counts = np.unique(self.stats["num_active_states"], return_counts=True)
        return {int(v): float(c / counts.sum()) for v, c in zip(values, counts)}

    def emission_params(self):
        """Emission parameters of the point segmentation's states, in its relabelled order."""
        d = self._point()
        z = self.samples["states"].reshape((-1,) + self.samples["states"].shape[2:])[d]
        order = relabel_first_appearance(z, self.mask)[1]
        names = emission_sites(self.config)
        flat = [self.samples[n].reshape((-1,) + self.samples[n].shape[2:])[d][order]
                for n in names]
        cls = em.GaussianParams if self.config.emission == "gaussian" else em.ARParams
        return cls(*flat)


def _collect(mcmc):
    samples = _to_numpy(mcmc.get_samples(group_by_chain=True))
    extra = _to_numpy(mcmc.get_extra_fields(group_by_chain=True))
    return samples, {k: extra[k] for k in ("log_joint", "num_active_states", "log_likelihood")}


def fit_bphmm(key, y, mask, config: BPHMMConfig, num_warmup: int, num_samples: int,
              num_chains: int = 1, *, chain_method: str = "sequential",
              progress_bar: bool = True, thinning: int = 1, checkpoint=None,
              checkpoint_every: int | None = None, stop_after: int | None = None,
              init_params: dict | None = None) -> BPHMMResult | None:
    """Fit the BP-(AR-)HMM by Gibbs sampling under ``numpyro.infer.MCMC``.

    Args:
      key: PRNG key.
      y: [N, T, D] float observations (any value, NaN included, at masked frames).
      mask: [N, T] bool, True = observed (None: all observed).
      config: :class:`models.bphmm.BPHMMConfig`.
      num_warmup, num_samples: sweeps discarded / kept per chain.
      num_chains: independent chains; chain_method "sequential", "parallel" (one device per
        chain, e.g. XLA_FLAGS=--xla_force_host_platform_device_count=2) or "vectorized".
      progress_bar: numpyro's progress bar.
      thinning: keep every ``thinning``-th draw (memory: the states cost N*T bytes a draw).
      checkpoint: path; the last state (and the draws so far) is saved there atomically
        every ``checkpoint_every`` sweeps (default: a tenth of the run). If the file exists,
        the run resumes from it, and gives exactly the chain of an uninterrupted run.
      stop_after: with ``checkpoint``, stop once this many sweeps are done (in total) and
        return None, leaving the checkpoint to resume from.
      init_params: optional dict of initial site values (default: data-driven start).
    Returns: a :class:`BPHMMResult` (None when stopped by ``stop_after``).
    """
    y, mask = _validate_inputs(y, mask, config)
    num_warmup = _check_count("num_warmup", num_warmup, 0)
    num_samples = _check_count("num_samples", num_samples, 1)
    num_chains = _check_count("num_chains", num_chains, 1)
    thinning = _check_count("thinning", thinning, 1)
    if chain_method not in ("sequential", "parallel", "vectorized"):
        raise ValueError(f"chain_method must be 'sequential', 'parallel' or 'vectorized', "
                         f"got {chain_method!r}")
    kernel = BPHMMGibbs(config)

    def make_mcmc(warmup, samples, thin):
        return MCMC(kernel, num_warmup=warmup, num_samples=samples, num_chains=num_chains,
                    chain_method=chain_method, progress_bar=progress_bar, thinning=thin,
                    jit_model_args=True)

    if checkpoint is None:
        if stop_after is not None:
            raise ValueError("stop_after needs a checkpoint path to resume from")
        mcmc = make_mcmc(num_warmup, num_samples, thinning)
        mcmc.run(key, y, mask, init_params=init_params)
        samples, stats = _collect(mcmc)
        return BPHMMResult(mcmc, samples, stats, config, np.asarray(mask))

    total = num_warmup + num_samples
    every = _check_count("checkpoint_every", checkpoint_every or max(1, total // 10), 1)
    run_id = {"config": config, "shape": tuple(y.shape), "num_warmup": num_warmup,
              "num_samples": num_samples, "num_chains": num_chains, "thinning": thinning,
              "key": np.asarray(jax.random.key_data(key) if jnp.issubdtype(
                  key.dtype, jax.dtypes.prng_key) else key).tolist()}
    state, done, kept, mcmc = None, 0, [], None
    if os.path.exists(checkpoint):
        with open(checkpoint, "rb") as fh:
            saved = pickle.load(fh)
        if saved["run"] != run_id:
            raise ValueError(f"checkpoint {checkpoint} belongs to a different run "
                             f"(config, data shape, sizes or key differ)")
        state = jax.tree.map(jnp.asarray, saved["state"])
        done, kept = saved["done"], saved["kept"]
    while done < total and (stop_after is None or done < stop_after):
        n = min(every, total - done)
        if stop_after is not None:
            n = min(n, stop_after - done)
        # One MCMC object per chunk size: it caches its compiled sweep across runs.
        if mcmc is None or mcmc.num_samples != n:
            mcmc = make_mcmc(0, n, 1)
        if state is None:
            mcmc.run(key, y, mask, init_params=init_params)
        else:
            mcmc.post_warmup_state = state
            mcmc.run(state.rng_key, y, mask)
        samples, stats = _collect(mcmc)
        idx = done + np.arange(n)
        keep = (idx >= num_warmup) & ((idx - num_warmup) % thinning == 0)
        if keep.any():
            kept.append(jax.tree.map(lambda a, keep=keep: a[:, keep], (samples, stats)))
        state = mcmc.last_state
        done += n
        _atomic_pickle(checkpoint, {"run": run_id, "state": _to_numpy(state), "done": done,
                                    "kept": kept})
    if done < total:
        return None
    samples, stats = jax.tree.map(lambda *a: np.concatenate(a, axis=1), *kept)
    return BPHMMResult(mcmc, samples, stats, config, np.asarray(mask))
