"""ML decoding and the Monte Carlo observation matrix (inference/observation.py)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from inference.observation import (
    MISSING,
    binomial_interval,
    gaussian_log_likelihoods,
    ml_decode,
    ml_decode_ar,
    observation_matrix,
    observation_matrix_ar,
)
from models.emissions import ARParams, lagged_design


def _two_gaussians(d=1.0, sigma=1.0):
    return jnp.array([[0.0], [d]]), jnp.full((2, 1, 1), sigma**2)


def _random_params(rng, num_states, dim):
    means = rng.normal(size=(num_states, dim)) * 1.5
    a = rng.normal(size=(num_states, dim, dim))
    covs = a @ a.transpose(0, 2, 1) / dim + 0.3 * np.eye(dim)
    return means, covs


# ----------------------------------------------------------------------------- decoding


def test_log_likelihoods_match_scipy():
    rng = np.random.default_rng(0)
    means, covs = _random_params(rng, 4, 3)
    y = rng.normal(size=(5, 7, 3)) * 2
    with jax.enable_x64(True):
        got = np.asarray(gaussian_log_likelihoods(jnp.asarray(y), jnp.asarray(means),
                                                  jnp.asarray(covs)))
        decoded = np.asarray(ml_decode(y, means, covs))
    want = np.stack(
        [stats.multivariate_normal(means[k], covs[k]).logpdf(y) for k in range(4)], axis=-1
    )
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(decoded, np.argmax(want, axis=-1))
    assert decoded.shape == (5, 7)


def test_ml_rule_is_not_nearest_mean():
    # A narrow state at 3 and a wide one at 0: y = 1.6 is nearer 3, but far more likely under 0.
    means = jnp.array([[0.0], [3.0]])
    covs = jnp.array([[[1.0]], [[0.01]]])
    y = jnp.array([[1.6], [2.95], [-4.0]])
    nearest = np.argmin(np.abs(np.asarray(y) - np.asarray(means).T), axis=1)
    np.testing.assert_array_equal(nearest, [1, 1, 0])
    np.testing.assert_array_equal(np.asarray(ml_decode(y, means, covs)), [0, 1, 0])


def test_frames_that_are_not_finite_decode_to_missing_not_to_a_state():
    means = jnp.array([[0.0, 0.0], [3.0, 3.0]])
    covs = jnp.broadcast_to(jnp.eye(2), (2, 2, 2))
    y = jnp.array([[0.1, 0.0], [jnp.nan, 3.0], [3.0, jnp.inf], [2.9, 3.1]])
    np.testing.assert_array_equal(np.asarray(ml_decode(y, means, covs)), [0, MISSING, MISSING, 1])
    coef = jnp.concatenate([jnp.zeros((2, 2, 2)), means[..., None]], -1)  # intercepts only
    lags = jnp.array([[[0.0, 0.0]], [[0.0, 0.0]], [[jnp.nan, 0.0]], [[0.0, 0.0]]])
    y = y.at[2].set(jnp.array([3.0, 3.0]))
    got = ml_decode_ar(y, lags, ARParams(coef, covs), bias=True)
    np.testing.assert_array_equal(np.asarray(got), [0, MISSING, MISSING, 1])
    assert MISSING == -1


@pytest.mark.parametrize("bias", [False, True])
def test_ar_decode_reduces_to_gaussian_given_lags(bias):
    """The coef[K, D, P] layout of models.emissions: lag-major blocks A_j, intercept last."""
    rng = np.random.default_rng(1)
    num_states, order, dim = 3, 2, 2
    blocks = rng.normal(size=(num_states, order, dim, dim)) * 0.5  # blocks[k, j-1] = A_{j,k}
    offsets = rng.normal(size=(num_states, dim)) if bias else np.zeros((num_states, dim))
    coef = np.concatenate([blocks[:, j] for j in range(order)]
                          + ([offsets[..., None]] if bias else []), axis=-1)
    _, covs = _random_params(rng, num_states, dim)
    lags = rng.normal(size=(order, dim))  # lags[j-1] = y_{t-j}
    y = rng.normal(size=(50, dim)) * 2
    means = np.stack([sum(blocks[k, j] @ lags[j] for j in range(order)) + offsets[k]
                      for k in range(num_states)])
    # The same lags as a row of the sampler's design, at frame t = order.
    seq = np.concatenate([lags[::-1], np.zeros((1, dim))])[None]
    x = np.asarray(lagged_design(seq, order, bias=bias))[0, order]
    np.testing.assert_allclose(coef @ x, means, rtol=1e-6, atol=1e-6)
    with jax.enable_x64(True):
        got = ml_decode_ar(y, np.broadcast_to(lags, (50, order, dim)), ARParams(coef, covs),
                           bias=bias)
        want = ml_decode(y, means, covs)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


# --------------------------------------------------------------------- Monte Carlo matrix


@pytest.mark.parametrize("d, sigma", [(1.0, 1.0), (2.0, 0.5)])
def test_two_gaussians_closed_form(d, sigma):
    means, covs = _two_gaussians(d, sigma)
    n = 200_000
    res = observation_matrix(jax.random.PRNGKey(0), means, covs, n)
    err = stats.norm.cdf(-d / (2 * sigma))
    truth = np.array([[1 - err, err], [err, 1 - err]])
    se = math.sqrt(err * (1 - err) / n)
    assert np.max(np.abs(np.asarray(res.probs) - truth)) < 4.5 * se
    np.testing.assert_allclose(np.asarray(res.stderr), se, rtol=0.05)
    np.testing.assert_array_equal(np.asarray(res.counts).sum(axis=1), [n, n])
    assert np.all(np.asarray(res.lower) <= np.asarray(res.probs))
    assert np.all(np.asarray(res.simultaneous_lower) <= np.asarray(res.lower))
    assert np.all(np.asarray(res.simultaneous_upper) >= np.asarray(res.upper))


def test_multivariate_matches_direct_decoding():
    # Same 6-state, 4-D model: the chunked matmul path vs sampling + ml_decode, chi-square.
    rng = np.random.default_rng(2)
    means, covs = _random_params(rng, 6, 4)
    n = 40_000
    res = observation_matrix(jax.random.PRNGKey(1), means, covs, n, chunk_size=7001)
    keys = jax.random.split(jax.random.PRNGKey(2), 6)
    for i in range(6):
        y = jax.random.multivariate_normal(keys[i], jnp.asarray(means[i]), jnp.asarray(covs[i]),
                                           (n,))
        ref = np.bincount(np.asarray(ml_decode(y, means, covs)), minlength=6)
        table = np.stack([np.asarray(res.counts[i]), ref])
        table = table[:, table.sum(axis=0) > 0]
        if table.shape[1] > 1:
            assert stats.chi2_contingency(table)[1] > 1e-4


def test_deterministic_and_chunk_tail_handled():
    means, covs = _two_gaussians()
    key = jax.random.PRNGKey(3)
    a = observation_matrix(key, means, covs, 10_007, chunk_size=1000)
    b = observation_matrix(key, means, covs, 10_007, chunk_size=1000)
    np.testing.assert_array_equal(np.asarray(a.counts), np.asarray(b.counts))
    np.testing.assert_array_equal(np.asarray(a.counts).sum(axis=1), [10_007, 10_007])
    c = observation_matrix(jax.random.PRNGKey(4), means, covs, 10_007, chunk_size=1000)
    assert not np.array_equal(np.asarray(a.counts), np.asarray(c.counts))
    assert observation_matrix(key, means, covs, 1).num_samples == 1


def test_stderr_agrees_with_spread_over_keys():
    means, covs = _two_gaussians(1.0, 1.0)
    n, reps = 4000, 60
    err = stats.norm.cdf(-0.5)
    runs = [observation_matrix(jax.random.PRNGKey(10 + r), means, covs, n) for r in range(reps)]
    p = np.array([float(r.probs[0, 1]) for r in runs])
    reported = np.mean([float(r.stderr[0, 1]) for r in runs])
    np.testing.assert_allclose(reported, math.sqrt(err * (1 - err) / n), rtol=0.02)
    # (reps - 1) s^2 / sigma^2 ~ chi2(reps - 1) under the binomial model
    statistic = (reps - 1) * np.var(p, ddof=1) / reported**2
    pval = 2 * min(stats.chi2.cdf(statistic, reps - 1), stats.chi2.sf(statistic, reps - 1))
    assert pval > 1e-3


@pytest.mark.parametrize("method", ["wilson", "clopper-pearson"])
def test_interval_coverage(method):
    # Binomial draws of the exact decoding error: coverage of the per-entry interval.
    rng = np.random.default_rng(5)
    p, n, reps = stats.norm.cdf(-0.5), 300, 4000
    k = rng.binomial(n, p, size=reps)
    lower, upper = binomial_interval(k, n, 0.95, method)
    coverage = np.mean((lower <= p) & (p <= upper))
    tol = 4 * math.sqrt(0.95 * 0.05 / reps)
    assert coverage >= 0.95 - tol
    if method == "wilson":
        assert coverage <= 0.95 + tol


def test_interval_coverage_through_observation_matrix():
    means, covs = _two_gaussians(1.0, 1.0)
    err = stats.norm.cdf(-0.5)
    reps = 100
    covered = 0
    for r in range(reps):
        res = observation_matrix(jax.random.PRNGKey(100 + r), means, covs, 500,
                                 method="clopper-pearson")
        covered += int(res.lower[0, 1] <= err <= res.upper[0, 1])
    # P(covered >= 88 of 100) is > 0.999 when the coverage is >= 0.95
    assert covered >= 88


def test_float64_mode():
    with jax.enable_x64(True):
        means, covs = _two_gaussians()
        res = observation_matrix(jax.random.PRNGKey(0), means.astype(jnp.float64),
                                 covs.astype(jnp.float64), 50_000)
        assert res.probs.dtype == jnp.float64
        err = stats.norm.cdf(-0.5)
        assert abs(float(res.probs[0, 1]) - err) < 4.5 * math.sqrt(err * (1 - err) / 50_000)


def test_ar_matrix_closed_form():
    # y_t = d * y_{t-1} + e for state 1, 0 * y_{t-1} + e for state 0, lags fixed at 1:
    # predicted means 0 and d, so the error rate is Phi(-d / (2 sigma)).
    d, sigma, n = 1.0, 1.0, 100_000
    params = ARParams(np.array([[[0.0]], [[d]]]), np.full((2, 1, 1), sigma**2))
    lags = [np.ones((3, 1, 1)), np.ones((5, 1, 1))]
    res = observation_matrix_ar(jax.random.PRNGKey(7), lags, params, n)
    err = stats.norm.cdf(-d / (2 * sigma))
    assert np.max(np.abs(np.asarray(res.probs) - [[1 - err, err], [err, 1 - err]])) < (
        4.5 * math.sqrt(err * (1 - err) / n)
    )


def test_ar_matrix_mixes_over_lag_pool():
    # Lags at 0 (state means coincide: decode by variance) or 1 (means 0 and 1), half each.
    params = ARParams(np.array([[[0.0]], [[1.0]]]), np.ones((2, 1, 1)))
    pool = np.array([[[0.0]], [[1.0]]])
    n = 100_000
    res = observation_matrix_ar(jax.random.PRNGKey(8), [pool, pool], params, n)
    # at lag 0 both likelihoods are equal: ties go to state 0
    want = 0.5 * np.array([[1.0, 0.0], [1.0, 0.0]]) + 0.5 * np.array(
        [[stats.norm.cdf(0.5), stats.norm.cdf(-0.5)], [stats.norm.cdf(-0.5), stats.norm.cdf(0.5)]]
    )
    assert np.max(np.abs(np.asarray(res.probs) - want)) < 4.5 * 0.5 / math.sqrt(n)


# --------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "means, covs, match",
    [
        (np.zeros((2, 2)), np.stack([np.eye(2), [[1.0, 2.0], [2.0, 1.0]]]),
         r"covs\[1\] \(state 1\) is not positive definite"),
        (np.zeros((2, 2)), np.stack([[[1.0, 1.0], [1.0, 1.0]], np.eye(2)]),
         r"covs\[0\] \(state 0\) is (numerically singular|not positive definite)"),
        (np.zeros((2, 2)), np.stack([np.eye(2), [[1.0, 0.5], [0.0, 1.0]]]), "not symmetric"),
        (np.zeros((2, 2)), np.stack([np.eye(3)] * 2), r"covs must have shape"),
        (np.zeros(2), np.eye(2)[None], r"means must have shape"),
        (np.array([[0.0, np.nan]]), np.eye(2)[None], r"means\[0\]"),
    ],
)
def test_bad_parameters(means, covs, match):
    with pytest.raises(ValueError, match=match):
        observation_matrix(jax.random.PRNGKey(0), means, covs, 10)
    with pytest.raises(ValueError, match=match):
        ml_decode(np.zeros((3, means.shape[-1])), means, covs)


@pytest.mark.parametrize(
    "kwargs, err, match",
    [
        ({"num_samples": 0}, ValueError, "num_samples"),
        ({"num_samples": 2.5}, TypeError, "num_samples"),
        ({"confidence": 1.0}, ValueError, "confidence"),
        ({"method": "wald"}, ValueError, "method"),
        ({"simultaneous": "all"}, ValueError, "simultaneous"),
        ({"chunk_size": 0}, ValueError, "chunk_size"),
    ],
)
def test_bad_options(kwargs, err, match):
    means, covs = _two_gaussians()
    with pytest.raises(err, match=match):
        observation_matrix(jax.random.PRNGKey(0), means, covs, **{"num_samples": 10, **kwargs})


def test_bad_frames_and_lags():
    means, covs = _two_gaussians()
    with pytest.raises(ValueError, match="y must have shape"):
        ml_decode(np.zeros((4, 3)), means, covs)
    params = ARParams(np.zeros((2, 1, 1)), covs)
    with pytest.raises(ValueError, match="lags must have shape"):
        ml_decode_ar(np.zeros((4, 1)), np.zeros((4, 2, 1)), params)
    with pytest.raises(ValueError, match="P = 1 columns"):
        ml_decode_ar(np.zeros((4, 1)), np.zeros((4, 1, 1)), params, bias=True)
    with pytest.raises(ValueError, match=r"lags\[1\] \(state 1\)"):
        observation_matrix_ar(jax.random.PRNGKey(0), [np.ones((2, 1, 1)), np.ones((0, 1, 1))],
                              params, 10)
    with pytest.raises(ValueError, match="non-finite"):
        observation_matrix_ar(jax.random.PRNGKey(0), [np.ones((2, 1, 1)),
                                                      np.full((2, 1, 1), np.nan)], params, 10)


def test_observation_experiment_tiny(tmp_path):
    from experiments import fig_observation

    out = fig_observation.run(scale="tiny", seed=0, out_dir=tmp_path)
    probs = np.asarray(out["probs"])
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, rtol=1e-5)
    assert probs.shape == (6, 6) and "noisy_sensor" in out
    assert (tmp_path / "observation.png").exists() and (tmp_path / "observation.json").exists()
    # user-supplied parameters go through unchanged
    means, covs = _two_gaussians()
    user = fig_observation.run(scale="tiny", out_dir=tmp_path, means=means, covs=covs)
    assert np.asarray(user["probs"]).shape == (2, 2)
