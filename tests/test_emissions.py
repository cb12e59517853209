"""Tests of models/emissions/: likelihoods, statistics, conjugate updates, exact draws.

Exactness tests run in float64 (the `x64` fixture of conftest.py) at 1e-6 against scipy or
plain numpy loops. Stochastic tests use 20000 draws: moment checks allow 5 Monte Carlo
standard errors per entry (two-sided false-alarm rate 5.7e-7 per entry; about 150 entries in
this file, so below 1e-4 per run), distribution checks use Kolmogorov-Smirnov tests against
exact reference laws with a p-value floor of 1e-5 (six tests, false-alarm rate 6e-5 per run).
"""

from __future__ import annotations

import math

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as sps
from scipy.special import multigammaln

from models import emissions as em
from models.emissions.wishart import label_weighted_sums, weighted_sums

NUM_DRAWS = 20_000
NUM_SE = 5.0
KS_FLOOR = 1e-5


# --------------------------------------------------------------------------------------------
# helpers


def rand_spd(rng, d, scale=1.0):
    a = rng.normal(size=(d, d))
    return scale * (a @ a.T / d + 0.5 * np.eye(d))


def ragged_data(rng, n=3, t=9, d=2, k=3):
    """y with NaN at masked frames, a ragged mask with an interior dropout, garbage z there."""
    y = rng.normal(size=(n, t, d))
    mask = np.ones((n, t), bool)
    mask[1, 6:] = False  # trailing padding
    mask[2, 3] = False  # interior dropout
    y[~mask] = np.nan
    z = rng.integers(0, k, size=(n, t))
    z[~mask] = -7  # imputed states may be anything at masked frames
    return y, mask, z


def ref_lags(y, order, bias):
    n, t, d = y.shape
    x = np.zeros((n, t, d * order + int(bias)))
    for i in range(n):
        for s in range(order, t):
            row = [y[i, s - j] for j in range(1, order + 1)]
            if bias:
                row.append(np.ones(1))
            x[i, s] = np.concatenate(row)
    return x


def ref_ar_mask(mask, order):
    n, t = mask.shape
    out = np.zeros_like(mask)
    for i in range(n):
        for s in range(t):
            out[i, s] = s >= order and all(mask[i, s - j] for j in range(order + 1))
    return out


def assert_within_se(draws, expected, what):
    """Per-entry check: |mean(draws) - expected| <= NUM_SE standard errors."""
    draws = np.asarray(draws, np.float64)
    mean = draws.mean(axis=0)
    se = draws.std(axis=0, ddof=1) / math.sqrt(draws.shape[0])
    z = np.abs(mean - expected) / np.maximum(se, 1e-300)
    assert np.all(z <= NUM_SE), (f"{what}: max |z| = {z.max():.2f} (mean {mean}, "
                                 f"expected {expected})")


def murphy_niw_posterior(loc, kappa, dof, scale, ys):
    """Murphy (2007), eqs. 250-254, from the raw data points ys[n, D]."""
    n = ys.shape[0]
    ybar = ys.mean(axis=0)
    s = (ys - ybar).T @ (ys - ybar)
    kappa_n = kappa + n
    loc_n = (kappa * loc + n * ybar) / kappa_n
    scale_n = scale + s + kappa * n / kappa_n * np.outer(ybar - loc, ybar - loc)
    return loc_n, kappa_n, dof + n, scale_n


def murphy_log_marginal(loc, kappa, dof, scale, ys):
    """Murphy (2007), eq. 266: log p(D) under the NIW prior."""
    n, d = ys.shape
    _, kappa_n, dof_n, scale_n = murphy_niw_posterior(loc, kappa, dof, scale, ys)
    return (-0.5 * n * d * math.log(math.pi) + multigammaln(dof_n / 2, d)
            - multigammaln(dof / 2, d) + 0.5 * dof * np.linalg.slogdet(scale)[1]
            - 0.5 * dof_n * np.linalg.slogdet(scale_n)[1] + 0.5 * d * math.log(kappa / kappa_n))


def fox_mniw_posterior(m, k0, dof, s0, ys, xs):
    """Fox (2009), appendix: MNIW update from Y[n, D], X[n, P] with explicit inverses."""
    k_n = k0 + xs.T @ xs
    m_n = (m @ k0 + ys.T @ xs) @ np.linalg.inv(k_n)
    s_n = s0 + ys.T @ ys + m @ k0 @ m.T - m_n @ k_n @ m_n.T
    return m_n, k_n, dof + ys.shape[0], s_n


def rand_niw(rng, d):
    return em.NIW(rng.normal(size=d), 0.7, d + 1.5, rand_spd(rng, d))


def rand_mniw(rng, d, p):
    return em.MNIW(rng.normal(size=(d, p)), rand_spd(rng, p, 2.0), d + 1.5, rand_spd(rng, d))


# --------------------------------------------------------------------------------------------
# design and masks


@pytest.mark.parametrize("order,bias", [(1, False), (2, True), (3, False)])
def test_lagged_design_and_ar_mask_match_loops(order, bias):
    rng = np.random.default_rng(0)
    y, mask, _ = ragged_data(rng, t=8)
    y0 = np.where(mask[..., None], y, 0.0)
    x = em.lagged_design(y, order, bias=bias, mask=mask)
    np.testing.assert_allclose(np.asarray(x), ref_lags(y0, order, bias), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(em.ar_mask(mask, order)), ref_ar_mask(mask, order))


# --------------------------------------------------------------------------------------------
# log-likelihoods


def test_gaussian_log_likelihood_matches_scipy(x64):
    rng = np.random.default_rng(1)
    y, mask, _ = ragged_data(rng, d=3)
    k = 4
    params = em.GaussianParams(rng.normal(size=(k, 3)),
                               np.stack([rand_spd(rng, 3) for _ in range(k)]))
    ll = np.asarray(em.gaussian_log_likelihood(params, y, mask))
    assert ll.shape == (*mask.shape, k) and ll.dtype == np.float64
    ref = np.zeros_like(ll)
    for j in range(k):
        ref[mask, j] = sps.multivariate_normal(params.mean[j], params.cov[j]).logpdf(y[mask])
    np.testing.assert_allclose(ll, ref, rtol=1e-6, atol=1e-9)
    assert np.all(ll[~mask] == 0.0)


@pytest.mark.parametrize("bias", [False, True])
def test_ar_log_likelihood_matches_loop(x64, bias):
    rng = np.random.default_rng(2)
    order, d, k = 2, 2, 3
    y, mask, _ = ragged_data(rng, t=10, d=d)
    p = d * order + int(bias)
    coef = rng.normal(size=(k, d, p)) * 0.4
    cov = np.stack([rand_spd(rng, d) for _ in range(k)])
    ll = np.asarray(em.ar_log_likelihood(em.ARParams(coef, cov), y, mask, order=order,
                                         bias=bias))
    ref = np.zeros(mask.shape + (k,))
    for i in range(y.shape[0]):
        for t in range(order, y.shape[1]):
            if not all(mask[i, t - j] for j in range(order + 1)):
                continue
            for s in range(k):
                pred = sum(coef[s, :, (j - 1) * d:j * d] @ y[i, t - j]
                           for j in range(1, order + 1))
                if bias:
                    pred = pred + coef[s, :, -1]
                ref[i, t, s] = sps.multivariate_normal(pred, cov[s]).logpdf(y[i, t])
    np.testing.assert_allclose(ll, ref, rtol=1e-6, atol=1e-9)
    usable = ref_ar_mask(mask, order)
    assert np.all(ll[~usable] == 0.0) and np.all(ll[usable] != 0.0)


def test_nan_at_masked_frames_never_leaks_into_values_or_gradients():
    rng = np.random.default_rng(3)
    y, mask, _ = ragged_data(rng, d=2)
    gp = em.GaussianParams(jnp.asarray(rng.normal(size=(3, 2)), jnp.float32),
                           jnp.asarray(np.stack([rand_spd(rng, 2)] * 3), jnp.float32))
    ap = em.ARParams(jnp.asarray(rng.normal(size=(3, 2, 2)) * 0.3, jnp.float32), gp.cov)
    yj = jnp.asarray(y, jnp.float32)

    def total(gp, ap, y):
        return (jnp.sum(em.gaussian_log_likelihood(gp, y, mask))
                + jnp.sum(em.ar_log_likelihood(ap, y, mask, order=1)))

    value, grads = jax.value_and_grad(total, argnums=(0, 1, 2))(gp, ap, yj)
    assert np.isfinite(value)
    for g in jax.tree_util.tree_leaves(grads):
        assert np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.asarray(grads[2])[~mask] == 0.0)


def test_log_likelihood_memory_is_bounded_in_states():
    """No intermediate of the jitted cores is as large as [N, T, K, D] (lax.map over states)."""
    n, t, d, k = 2, 50, 3, 16
    y = jnp.zeros((n, t, d))
    mask = jnp.ones((n, t), bool)
    gp = em.GaussianParams(jnp.zeros((k, d)), jnp.broadcast_to(jnp.eye(d), (k, d, d)))
    ap = em.ARParams(jnp.zeros((k, d, 2 * d)), gp.cov)

    def largest(jaxpr):
        sizes = [math.prod(v.aval.shape) for eqn in jaxpr.eqns for v in eqn.outvars]
        for eqn in jaxpr.eqns:
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                sizes.append(largest(sub))
        return max(sizes)

    z = jnp.zeros((n, t), jnp.int32)
    gauss, var = em.GaussianFamily(), em.VARFamily(2)
    for jpr in (jax.make_jaxpr(gauss.log_likelihood)(gp, y, mask),
                jax.make_jaxpr(var.log_likelihood)(ap, y, mask),
                jax.make_jaxpr(lambda y, m, z: var.stats(y, m, z, k))(y, mask, z)):
        assert largest(jpr.jaxpr) < n * t * k * d


# --------------------------------------------------------------------------------------------
# sufficient statistics


def test_gaussian_stats_match_loop(x64):
    rng = np.random.default_rng(4)
    k = 3
    y, mask, z = ragged_data(rng, d=2, k=k)
    st = em.gaussian_stats(y, mask, z, k)
    count, sy, syy = np.zeros(k), np.zeros((k, 2)), np.zeros((k, 2, 2))
    for i, t in zip(*np.nonzero(mask)):
        count[z[i, t]] += 1
        sy[z[i, t]] += y[i, t]
        syy[z[i, t]] += np.outer(y[i, t], y[i, t])
    for got, ref in zip(st, (count, sy, syy)):
        assert np.all(np.isfinite(np.asarray(got)))
        np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("order,bias", [(1, True), (2, False)])
def test_ar_stats_match_loop(x64, order, bias):
    rng = np.random.default_rng(5)
    k, d = 3, 2
    y, mask, z = ragged_data(rng, t=10, d=d, k=k)
    st = em.ar_stats(y, mask, z, k, order=order, bias=bias)
    x = ref_lags(np.where(mask[..., None], y, 0.0), order, bias)
    usable = ref_ar_mask(mask, order)
    p = x.shape[-1]
    ref = em.ARStats(np.zeros(k), np.zeros((k, p, p)), np.zeros((k, d, p)), np.zeros((k, d, d)))
    for i, t in zip(*np.nonzero(usable)):
        s = z[i, t]
        ref.count[s] += 1
        ref.sum_xx[s] += np.outer(x[i, t], x[i, t])
        ref.sum_yx[s] += np.outer(y[i, t], x[i, t])
        ref.sum_yy[s] += np.outer(y[i, t], y[i, t])
    for got, want in zip(st, ref):
        assert np.all(np.isfinite(np.asarray(got)))
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------------------------
# conjugate posteriors: closed forms and brute force


def test_niw_posterior_matches_murphy_and_zero_stats_give_prior(x64):
    rng = np.random.default_rng(6)
    d, k = 3, 3
    prior = rand_niw(rng, d)
    y = rng.normal(size=(1, 20, d)) + 2.0
    mask = np.ones((1, 20), bool)
    z = np.zeros((1, 20), int)
    z[0, 12:] = 1  # state 2 gets no frames
    post = em.niw_posterior(em.broadcast_prior(prior, k), em.gaussian_stats(y, mask, z, k))
    for s, rows in ((0, y[0, :12]), (1, y[0, 12:])):
        ref = murphy_niw_posterior(*prior, rows)
        for got, want in zip(post, ref):
            np.testing.assert_allclose(np.asarray(got)[s], want, rtol=1e-6, atol=1e-10)
    for got, want in zip(post, prior):
        np.testing.assert_array_equal(np.asarray(got)[2], np.asarray(want))


def test_mniw_posterior_matches_fox_and_zero_stats_give_prior(x64):
    rng = np.random.default_rng(7)
    d, p, n = 2, 3, 25
    prior = rand_mniw(rng, d, p)
    xs = rng.normal(size=(n, p))
    ys = xs @ rng.normal(size=(p, d)) + 0.3 * rng.normal(size=(n, d))
    st = em.ARStats(np.array([n, 0.0]), np.stack([xs.T @ xs, np.zeros((p, p))]),
                    np.stack([ys.T @ xs, np.zeros((d, p))]),
                    np.stack([ys.T @ ys, np.zeros((d, d))]))
    post = em.mniw_posterior(em.broadcast_prior(prior, 2), st)
    m_n, k_n, dof_n, s_n = fox_mniw_posterior(*[np.asarray(f) for f in
                                                (prior.loc, prior.col_precision)],
                                              prior.dof, np.asarray(prior.scale), ys, xs)
    for got, want in zip(post, (m_n, k_n, dof_n, s_n)):
        np.testing.assert_allclose(np.asarray(got)[0], want, rtol=1e-6, atol=1e-10)
    for got, want in zip(post, prior):
        np.testing.assert_array_equal(np.asarray(got)[1], np.asarray(want))


def test_log_probs_match_scipy(x64):
    rng = np.random.default_rng(8)
    d, p = 3, 4
    niw, mniw = rand_niw(rng, d), rand_mniw(rng, d, p)
    cov = rand_spd(rng, d)
    mean = rng.normal(size=d)
    coef = rng.normal(size=(d, p))
    iw = sps.invwishart(df=niw.dof, scale=niw.scale).logpdf(cov)
    want = iw + sps.multivariate_normal(niw.loc, cov / niw.kappa).logpdf(mean)
    got = em.niw_log_prob(em.GaussianParams(mean, cov), niw)
    np.testing.assert_allclose(float(got), want, rtol=1e-6)
    np.testing.assert_allclose(float(em.inv_wishart_log_prob(cov, niw.dof, niw.scale)), iw,
                               rtol=1e-6)
    want = (sps.invwishart(df=mniw.dof, scale=mniw.scale).logpdf(cov)
            + sps.matrix_normal(mniw.loc, cov, np.linalg.inv(mniw.col_precision)).logpdf(coef))
    got = em.mniw_log_prob(em.ARParams(coef, cov), mniw)
    np.testing.assert_allclose(float(got), want, rtol=1e-6)


def test_niw_posterior_density_ratio_is_likelihood_times_prior(x64):
    """log post(theta) - log prior(theta) - log lik(theta) = -log p(data) at every theta."""
    rng = np.random.default_rng(9)
    d, n = 2, 7
    prior = rand_niw(rng, d)
    ys = rng.normal(size=(n, d))
    st = em.gaussian_stats(ys[None], np.ones((1, n), bool), np.zeros((1, n), int), 1)
    post = em.niw_posterior(em.broadcast_prior(prior, 1), st)
    post = em.NIW(*[np.asarray(f)[0] for f in post])
    gaps = []
    for _ in range(6):
        theta = em.GaussianParams(rng.normal(size=d) * 2, rand_spd(rng, d, rng.uniform(0.3, 3)))
        loglik = sps.multivariate_normal(theta.mean, theta.cov).logpdf(ys).sum()
        gaps.append(float(em.niw_log_prob(theta, post)) - float(em.niw_log_prob(theta, prior))
                    - loglik)
    np.testing.assert_allclose(gaps, -murphy_log_marginal(*prior, ys), rtol=1e-8)


def test_mniw_posterior_density_ratio_is_likelihood_times_prior(x64):
    rng = np.random.default_rng(10)
    d, order, n = 2, 1, 12
    prior = rand_mniw(rng, d, d * order + 1)
    y = rng.normal(size=(1, n, d))
    mask = np.ones((1, n), bool)
    st = em.ar_stats(y, mask, np.zeros((1, n), int), 1, order=order, bias=True)
    post = em.mniw_posterior(em.broadcast_prior(prior, 1), st)
    post = em.MNIW(*[np.asarray(f)[0] for f in post])
    gaps = []
    for _ in range(6):
        theta = em.ARParams(rng.normal(size=(d, d + 1)), rand_spd(rng, d, rng.uniform(0.3, 3)))
        loglik = sum(sps.multivariate_normal(theta.coef @ np.append(y[0, t - 1], 1.0),
                                             theta.cov).logpdf(y[0, t]) for t in range(1, n))
        gaps.append(float(em.mniw_log_prob(theta, post)) - float(em.mniw_log_prob(theta, prior))
                    - loglik)
    assert np.ptp(gaps) < 1e-8 * max(1.0, abs(gaps[0]))


# --------------------------------------------------------------------------------------------
# exact draws


def test_inv_wishart_draws_follow_exact_laws(x64):
    """tr(scale Sigma^-1) ~ chi2(dof D) and Sigma_jj ~ InvGamma((dof - D + 1)/2, scale_jj/2)."""
    rng = np.random.default_rng(11)
    d, dof = 3, 4.3  # non-integer dof, barely above D - 1 + 1
    scale = rand_spd(rng, d)
    sig = np.asarray(em.sample_inv_wishart(jax.random.PRNGKey(0), np.full(NUM_DRAWS, dof),
                                           scale))
    assert sig.shape == (NUM_DRAWS, d, d)
    trace = np.einsum("ij,nji->n", scale, np.linalg.inv(sig))
    assert sps.kstest(trace, sps.chi2(dof * d).cdf).pvalue > KS_FLOOR
    a = (dof - d + 1) / 2
    for j in (0, 2):
        ig = sps.invgamma(a, scale=scale[j, j] / 2)
        assert sps.kstest(sig[:, j, j], ig.cdf).pvalue > KS_FLOOR


def test_niw_posterior_draws_match_closed_form_moments(x64):
    rng = np.random.default_rng(12)
    d = 3
    prior = rand_niw(rng, d)
    ys = rng.normal(size=(30, d))
    st = em.gaussian_stats(ys[None], np.ones((1, 30), bool), np.zeros((1, 30), int), 1)
    post = em.NIW(*[np.asarray(f)[0] for f in em.niw_posterior(prior, st)])
    draws = em.sample_niw(jax.random.PRNGKey(1), em.broadcast_prior(post, NUM_DRAWS))
    mean, cov = np.asarray(draws.mean), np.asarray(draws.cov)
    e_cov = post.scale / (post.dof - d - 1)
    assert_within_se(cov, e_cov, "E[Sigma]")
    assert_within_se(mean, post.loc, "E[mu]")
    centred = mean - post.loc
    assert_within_se(centred[:, :, None] * centred[:, None, :], e_cov / post.kappa, "Cov(mu)")
    # Exact conditional law: kappa ||L_Sigma^-1 (mu - loc)||^2 ~ chi2(D).
    w = np.linalg.solve(np.linalg.cholesky(cov), centred[..., None])[..., 0]
    assert sps.kstest(post.kappa * np.sum(w**2, -1), sps.chi2(d).cdf).pvalue > KS_FLOOR


def test_mniw_posterior_draws_match_closed_form_moments(x64):
    rng = np.random.default_rng(13)
    d, p, n = 3, 4, 40
    prior = rand_mniw(rng, d, p)
    xs = rng.normal(size=(n, p))
    ys = xs @ rng.normal(size=(p, d)) + 0.5 * rng.normal(size=(n, d))
    st = em.ARStats(np.array(n * 1.0), xs.T @ xs, ys.T @ xs, ys.T @ ys)
    post = em.MNIW(*[np.asarray(f) for f in em.mniw_posterior(prior, st)])
    draws = em.sample_mniw(jax.random.PRNGKey(2), em.broadcast_prior(post, NUM_DRAWS))
    coef, cov = np.asarray(draws.coef), np.asarray(draws.cov)
    e_cov = post.scale / (post.dof - d - 1)
    assert_within_se(cov, e_cov, "E[Sigma]")
    assert_within_se(coef, post.loc, "E[A]")
    # Cov(A_ij, A_kl) = E[Sigma]_ik inv(K)_jl.
    e = (coef - post.loc).reshape(NUM_DRAWS, -1)
    want = np.einsum("ik,jl->ijkl", e_cov, np.linalg.inv(post.col_precision)).reshape(d * p,
                                                                                        d * p)
    assert_within_se(e[:, :, None] * e[:, None, :], want, "Cov(vec A)")
    # Exact conditional law: ||L_Sigma^-1 (A - M) L_K||_F^2 ~ chi2(D P).
    w = np.linalg.solve(np.linalg.cholesky(cov), coef - post.loc) @ np.linalg.cholesky(
        post.col_precision)
    assert sps.kstest(np.sum(w**2, (-2, -1)), sps.chi2(d * p).cdf).pvalue > KS_FLOOR


def test_prior_sampling_and_default_priors():
    d, k = 3, 5
    niw = em.default_niw(d)
    assert float(niw.dof) == d + 2
    np.testing.assert_allclose(np.asarray(niw.scale) / (float(niw.dof) - d - 1), np.eye(d))
    draws = em.sample_niw(jax.random.PRNGKey(3), em.broadcast_prior(niw, k))
    assert draws.mean.shape == (k, d) and draws.cov.shape == (k, d, d)
    assert draws.mean.dtype == jnp.float32
    assert np.all(np.linalg.eigvalsh(np.asarray(draws.cov)) > 0)
    mniw = em.default_mniw(d, 2, bias=True, lag1_coef=0.5)
    assert mniw.loc.shape == (d, 2 * d + 1)
    np.testing.assert_allclose(np.asarray(mniw.loc)[:, :d], 0.5 * np.eye(d))
    assert np.all(np.asarray(mniw.loc)[:, d:] == 0)
    ar = em.sample_mniw(jax.random.PRNGKey(4), em.broadcast_prior(mniw, k))
    assert ar.coef.shape == (k, d, 2 * d + 1) and ar.cov.shape == (k, d, d)
    # Same key, same numbers; a different key, different numbers.
    again = em.sample_niw(jax.random.PRNGKey(3), em.broadcast_prior(niw, k))
    np.testing.assert_array_equal(np.asarray(draws.cov), np.asarray(again.cov))
    other = em.sample_niw(jax.random.PRNGKey(5), em.broadcast_prior(niw, k))
    assert not np.allclose(np.asarray(draws.cov), np.asarray(other.cov))


def test_prior_draws_match_moments(x64):
    """Prior draws (dof = D + 10 so the fourth moments exist) against E[Sigma], E[mu], Cov(mu)."""
    d = 3  # same draw shapes as the posterior tests: one compile of the gamma sampler
    niw = em.default_niw(d, dof=d + 10.0, kappa=0.5, loc=[1.0, -2.0, 0.5], dtype=jnp.float64)
    draws = em.sample_niw(jax.random.PRNGKey(6), em.broadcast_prior(niw, NUM_DRAWS))
    mean, cov = np.asarray(draws.mean), np.asarray(draws.cov)
    assert_within_se(cov, np.eye(d), "prior E[Sigma]")
    assert_within_se(mean, np.asarray(niw.loc), "prior E[mu]")
    c = mean - np.asarray(niw.loc)
    assert_within_se(c[:, :, None] * c[:, None, :], np.eye(d) / 0.5, "prior Cov(mu)")


def test_wrappers_work_under_jit_and_follow_dtype(x64):
    rng = np.random.default_rng(14)
    y, mask, z = ragged_data(rng, d=2)
    prior = em.broadcast_prior(em.default_niw(2, dtype=jnp.float64), 3)

    @jax.jit
    def sweep(key, y):
        post = em.niw_posterior(prior, em.gaussian_stats(y, mask, z, 3))
        params = em.sample_niw(key, post)
        return em.gaussian_log_likelihood(params, y, mask), em.niw_log_prob(params, post)

    ll, lp = sweep(jax.random.PRNGKey(0), jnp.asarray(y))
    assert ll.dtype == jnp.float64 and lp.shape == (3,) and np.all(np.isfinite(np.asarray(lp)))
    assert np.all(np.asarray(ll)[~mask] == 0.0)


# --------------------------------------------------------------------------------------------
# bad input


def test_bad_inputs_give_clear_errors():
    rng = np.random.default_rng(15)
    y, mask, z = ragged_data(rng, d=2)
    cov = np.stack([np.eye(2)] * 3)
    gp = em.GaussianParams(np.zeros((3, 2)), cov)
    with pytest.raises(ValueError, match=r"y must have shape"):
        em.gaussian_log_likelihood(gp, y[0], mask)
    with pytest.raises(ValueError, match=r"mask must have shape"):
        em.gaussian_log_likelihood(gp, y, mask[:, :-1])
    with pytest.raises(TypeError, match=r"mask must be boolean"):
        em.gaussian_log_likelihood(gp, y, mask.astype(int))
    with pytest.raises(ValueError, match=r"D = 3 dimensions"):
        em.gaussian_log_likelihood(gp, np.zeros((3, 9, 3)), mask)
    with pytest.raises(ValueError, match=r"sequence 0, frame 4"):
        bad = y.copy()
        bad[0, 4, 1] = np.nan
        em.gaussian_log_likelihood(gp, bad, mask)
    with pytest.raises(ValueError, match=r"params.cov\[1\] is not positive definite"):
        em.gaussian_log_likelihood(gp._replace(cov=cov.copy() * np.array([1, -1, 1])[:, None,
                                                                                     None]),
                                   y, mask)
    with pytest.raises(ValueError, match=r"singular"):
        em.gaussian_log_likelihood(gp._replace(cov=np.ones((3, 2, 2))), y, mask)
    with pytest.raises(ValueError, match=r"params.cov\[0\] is not symmetric"):
        em.gaussian_log_likelihood(gp._replace(cov=cov + np.array([[0, 0.5], [0, 0]])), y, mask)
    with pytest.raises(ValueError, match=r"params.cov must have shape"):
        em.gaussian_log_likelihood(gp._replace(cov=cov[:2]), y, mask)
    with pytest.raises(ValueError, match=r"z out of range \[0, 2\)"):
        em.gaussian_stats(y, mask, z, 2)
    with pytest.raises(TypeError, match=r"z must be an integer"):
        em.gaussian_stats(y, mask, z * 1.0, 3)
    niw = em.default_niw(2)
    with pytest.raises(ValueError, match=r"niw.kappa must be > 0"):
        em.sample_niw(jax.random.PRNGKey(0), niw._replace(kappa=0.0))
    with pytest.raises(ValueError, match=r"niw.dof must be > D - 1 = 1"):
        em.sample_niw(jax.random.PRNGKey(0), niw._replace(dof=1.0))
    with pytest.raises(ValueError, match=r"niw.scale is not positive definite"):
        em.sample_niw(jax.random.PRNGKey(0), niw._replace(scale=-np.eye(2)))
    with pytest.raises(ValueError, match=r"dof must be > D - 1"):
        em.sample_inv_wishart(jax.random.PRNGKey(0), 0.5, np.eye(2))
    mniw = em.default_mniw(2, 1)
    with pytest.raises(ValueError, match=r"mniw.col_precision is not positive definite"):
        em.sample_mniw(jax.random.PRNGKey(0), mniw._replace(col_precision=np.zeros((2, 2))))
    with pytest.raises(ValueError, match=r"order must be >= 1"):
        em.ar_mask(mask, 0)
    with pytest.raises(TypeError, match=r"order must be an integer"):
        em.lagged_design(y, 1.5)
    ap = em.ARParams(np.zeros((3, 2, 2)), cov)
    with pytest.raises(ValueError, match=r"P = 2 columns but D \* order \+ bias"):
        em.ar_log_likelihood(ap, y, mask, order=2)
    with pytest.raises(ValueError, match=r"needs T > order"):
        em.ar_stats(y[:, :2], mask[:, :2], z[:, :2], 3, order=2)


@pytest.mark.parametrize("family", ["niw", "mniw", "mniw_bias"])
def test_log_marginal_is_the_candidates_identity(x64, family):
    """log p(Y) = log p(Y | theta) + log p(theta) - log p(theta | Y) at any theta (Besag)."""
    rng = np.random.default_rng(3)
    n, t, d = 2, 30, 3
    y = jnp.asarray(rng.normal(size=(n, t, d)))
    mask = jnp.asarray(rng.uniform(size=(n, t)) > 0.1)
    z = jnp.zeros((n, t), jnp.int32)
    if family == "niw":
        prior = em.broadcast_prior(em.default_niw(d, dof=d + 3.0, kappa=0.3), 1)
        post = em.niw_posterior(prior, em.gaussian_stats(y, mask, z, 1))
        theta = em.GaussianParams(jnp.asarray(rng.normal(size=(1, d))) * 0.3,
                                  jnp.eye(d)[None] * 1.3)
        log_lik = em.gaussian_log_likelihood(theta, y, mask)
        got = em.niw_log_marginal(prior, em.gaussian_stats(y, mask, z, 1))
        log_prior, log_post = em.niw_log_prob(theta, prior), em.niw_log_prob(theta, post)
    else:
        bias = family == "mniw_bias"
        prior = em.broadcast_prior(em.default_mniw(d, 1, bias=bias, dof=d + 3.0,
                                                   col_precision=2.0), 1)
        stats = em.ar_stats(y, mask, z, 1, order=1, bias=bias)
        post = em.mniw_posterior(prior, stats)
        theta = em.ARParams(jnp.asarray(rng.normal(size=(1, d, d + bias))) * 0.2,
                            jnp.eye(d)[None] * 1.2)
        log_lik = em.ar_log_likelihood(theta, y, mask, order=1, bias=bias)
        got = em.mniw_log_marginal(prior, stats)
        log_prior, log_post = em.mniw_log_prob(theta, prior), em.mniw_log_prob(theta, post)
    want = jnp.sum(log_lik) + log_prior - log_post
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-10)


# --------------------------------------------------------------------------------------------
# family objects


@pytest.mark.parametrize("emission", ["gaussian", "ar"])
def test_family_fast_paths_match_the_validated_functions(x64, emission):
    """GaussianFamily / VARFamily run the same cores as the public functions, bit for bit."""
    from models.bphmm import BPHMMConfig

    rng = np.random.default_rng(11)
    n, t, d, k, order = 2, 12, 2, 3, 2
    y = rng.normal(size=(n, t, d))
    mask = rng.random((n, t)) > 0.2
    y[~mask] = np.nan
    y0 = jnp.where(mask[..., None], y, 0.0)  # the fast paths expect NaN-free y
    z = rng.integers(0, k, (n, t))
    fam = BPHMMConfig(emission=emission, ar_order=order, ar_bias=True).emission_family()
    if emission == "gaussian":
        assert fam == em.GaussianFamily()
        prior = em.broadcast_prior(rand_niw(rng, d), k)
        stats = em.gaussian_stats(y, mask, z, k)
        post, sample = em.niw_posterior(prior, stats), em.sample_niw
        log_prob, log_marginal = em.niw_log_prob, em.niw_log_marginal
        usable = mask
    else:
        assert fam == em.VARFamily(order, True)
        np.testing.assert_array_equal(fam.design(y0), em.lagged_design(y, order, bias=True,
                                                                       mask=mask))
        prior = em.broadcast_prior(rand_mniw(rng, d, fam.num_columns(d)), k)
        stats = em.ar_stats(y, mask, z, k, order=order, bias=True)
        post, sample = em.mniw_posterior(prior, stats), em.sample_mniw
        log_prob, log_marginal = em.mniw_log_prob, em.mniw_log_marginal
        usable = em.ar_mask(mask, order)
    assert fam.params_cls is (em.GaussianParams if emission == "gaussian" else em.ARParams)
    np.testing.assert_array_equal(fam.usable(jnp.asarray(mask)), usable)
    for got, want in zip(fam.stats(y0, jnp.asarray(mask), jnp.asarray(z), k), stats):
        np.testing.assert_array_equal(got, want)
    for got, want in zip(fam.posterior(prior, stats), post):
        np.testing.assert_array_equal(got, want)
    key = jax.random.PRNGKey(0)
    params = fam.sample(key, post)
    for got, want in zip(params, sample(key, post)):
        np.testing.assert_array_equal(got, want)
    public_ll = (em.gaussian_log_likelihood(params, y, mask) if emission == "gaussian" else
                 em.ar_log_likelihood(params, y, mask, order=order, bias=True))
    np.testing.assert_array_equal(fam.log_likelihood(params, y0, jnp.asarray(mask)), public_ll)
    np.testing.assert_array_equal(fam.log_prob(params, prior), log_prob(params, prior))
    np.testing.assert_array_equal(fam.log_marginal(prior, post), log_marginal(prior, stats))
    point = fam.point(post)
    np.testing.assert_array_equal(point[0], post.loc)
    np.testing.assert_allclose(point[1], post.scale / (post.dof + d + 1)[:, None, None])


def test_weighted_sums_match_einsum_and_skip_empty_states():
    """sum_t w[t,k] a[t,i] b[t,j] per state, with the GEMM of a state with no weight skipped:
    exact zeros there, the contraction elsewhere, also under vmap (the skip becomes a select)."""
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((2, 50, 3)), jnp.float32)
    b = jnp.asarray(rng.standard_normal((2, 50, 4)), jnp.float32)
    w = jnp.asarray(rng.uniform(size=(2, 50, 3)), jnp.float32).at[..., 1].set(0.0)
    got = weighted_sums(w, a, b)
    want = np.einsum("ntk,nti,ntj->kij", np.asarray(w, np.float64), np.asarray(a, np.float64),
                     np.asarray(b, np.float64))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert np.all(np.asarray(got[1]) == 0.0)
    batched = jax.vmap(lambda w, a, b: weighted_sums(w[None], a[None], b[None]))(w, a, b)
    np.testing.assert_allclose(batched.sum(0), want, rtol=1e-5, atol=1e-5)


def test_label_weighted_sums_are_the_one_hot_weighted_sums():
    """The labelled form gives bit for bit the sums of :func:`weighted_sums` with one-hot
    weights (the families' statistics, and so the chains, do not change): labels outside
    0..K-1 and frames of weight 0 count nowhere, an unused state gets exact zeros; also under
    vmap."""
    rng = np.random.default_rng(1)
    num_states = 5
    a = jnp.asarray(rng.standard_normal((2, 60, 3)), jnp.float32)
    b = jnp.asarray(rng.standard_normal((2, 60, 4)), jnp.float32)
    z = jnp.asarray(rng.choice([0, 1, 3, 4], size=(2, 60)), jnp.int32)  # state 2 unused
    z = z.at[0, :4].set(-1).at[1, -3:].set(num_states)  # out of range
    weight = jnp.asarray(rng.random((2, 60)) < 0.8, jnp.float32)
    weight = weight.at[1].set(jnp.where(z[1] == 4, 0.0, weight[1]))
    weight = weight.at[0].set(jnp.where(z[0] == 4, 0.0, weight[0]))  # state 4: no weight
    one_hot = jax.nn.one_hot(z, num_states, dtype=jnp.float32) * weight[..., None]
    got = label_weighted_sums(z, weight, num_states, [(a, b), (b, b)])
    for sums, (p, q) in zip(got, [(a, b), (b, b)]):
        np.testing.assert_array_equal(np.asarray(sums), np.asarray(weighted_sums(one_hot, p, q)))
        assert np.all(np.asarray(sums[2]) == 0.0) and np.all(np.asarray(sums[4]) == 0.0)
    batched = jax.vmap(lambda z, w, p, q: label_weighted_sums(
        z[None], w[None], num_states, [(p[None], q[None])])[0])(z, weight, a, b)
    np.testing.assert_allclose(batched.sum(0), np.asarray(got[0]), rtol=1e-5, atol=1e-5)
