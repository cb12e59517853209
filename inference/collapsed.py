"""Collapsed densities of the BP-HMM: every continuous variable integrated out.

The split-merge moves (:mod:`inference.split_merge`) target ``p(F, z | y)`` through these, and
:func:`collapsed_log_posterior` ranks chains (``BPHMMResult.chain_log_posterior``): feature
weights (Beta-Bernoulli), transition weights (Dirichlet-multinomial per active row) and the
emission parameters (the family's conjugate marginal likelihood).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.scipy.special import betaln, gammaln


def transition_counts(z, extent, num_feat, dtype):
    """n[i, j, k] = #{t in extent: z_{t-1} = j, z_t = k}."""
    num_seq = z.shape[0]
    idx = z[:, :-1] * num_feat + z[:, 1:]
    counts = jnp.zeros((num_seq, num_feat * num_feat), dtype)
    counts = counts.at[jnp.arange(num_seq)[:, None], idx].add(extent[:, 1:].astype(dtype))
    return counts.reshape(num_seq, num_feat, num_feat)


def transition_log_marginal(counts, f, gamma, kappa):
    """log p(z_i | f_i, gamma, kappa) [N] with the transition weights integrated out.

    ``z_1`` is uniform over the active features and each active row ``j`` of counts is
    Dirichlet-multinomial with parameters ``gamma + kappa [j == k]`` over the active ``k``:
    ``sum_j [lgamma(A_j) - lgamma(A_j + n_j.) + sum_k lgamma(a_jk + n_jk) - lgamma(a_jk)]``.
    ``counts`` [N, L, L] from :func:`transition_counts`.
    """
    num_feat = f.shape[-1]
    dtype = counts.dtype
    a = gamma + kappa * jnp.eye(num_feat, dtype=dtype)
    block = f[:, :, None] & f[:, None, :]
    a_row = jnp.sum(jnp.where(block, a, 0.0), -1)  # [N, L]
    n_row = jnp.sum(counts, -1)
    per_entry = jnp.where(block, gammaln(a + counts) - gammaln(a), 0.0)
    per_row = jnp.where(f, gammaln(a_row) - gammaln(a_row + n_row), 0.0)
    num_on = jnp.sum(f, -1).astype(dtype)
    return jnp.sum(per_row, -1) + jnp.sum(per_entry, (-2, -1)) - jnp.log(num_on)


def feature_log_marginal(num_using, num_seq, ibp_mass, num_feat):
    """log p(f_{.k}) of one pattern with ``num_using`` ones, omega_k integrated out: [L].

    ``omega_k ~ Beta(ibp_mass / L, 1)`` gives ``B(a + m, 1 + N - m) / B(a, 1)``.
    """
    a = ibp_mass / num_feat
    m = num_using.astype(jnp.result_type(ibp_mass))
    return betaln(a + m, 1.0 + num_seq - m) - betaln(a, 1.0)


def collapsed_log_posterior(f, z, data, fam, prior, gamma, kappa, ibp_mass):
    """``log p(y, F, z | hyperparameters)``, every continuous variable integrated out (so
    ``log p(F, z | y, hyperparameters)`` up to ``log p(y | hyperparameters)``): feature
    weights (:func:`feature_log_marginal`), transition weights (:func:`transition_log_marginal`,
    transitions inside each sequence's extent: the trailing padding's states sum out),
    emission parameters (conjugate marginal likelihood) and, with sequence offsets, the offsets
    at ``fam``'s concentration. Every term is a normalised density, and the whole is
    label-invariant, so draws of different chains compare: a chain stuck in a worse mode
    scores lower.

    f [N, L] bool, z [N, T] int32; ``prior`` the emission prior of L states
    (:meth:`EmissionFamily.prior`). Returns (transitions, features, emissions) as scalars.
    """
    num_feat = f.shape[1]
    counts = transition_counts(z, data.extent, num_feat, data.y.dtype)
    trans = jnp.sum(transition_log_marginal(counts, f, gamma, kappa))
    feat = jnp.sum(feature_log_marginal(jnp.sum(f, 0), f.shape[0], ibp_mass, num_feat))
    stats, log_norm = fam.state_stats(data.y, data.mask, z, num_feat)
    emis = jnp.sum(fam.log_marginal(prior, fam.posterior(prior, stats)))
    if log_norm is not None:
        emis = emis + jnp.sum(log_norm)
    return trans, feat, emis
