"""Each Gibbs block of inference/sweep.py against its analytic conditional (tiny models)."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from inference import collapsed
from inference import sweep as g

P_FLOOR = 1e-4  # p-value floor of the goodness-of-fit tests


def brute_marginal(f, eta, ll):
    """log sum over all state paths restricted to the active features (numpy, float64)."""
    num_frames, num_feat = ll.shape
    active = np.flatnonzero(f)
    if active.size == 0:
        return -np.inf
    w = eta * f[None, :]
    trans = w / w.sum(1, keepdims=True)
    total = 0.0
    for path in itertools.product(active, repeat=num_frames):
        p = 1.0 / active.size * np.exp(ll[0, path[0]])
        for t in range(1, num_frames):
            p *= trans[path[t - 1], path[t]] * np.exp(ll[t, path[t]])
        total += p
    return np.log(total)


def tiny_problem(seed, num_seq=2, num_frames=5, num_feat=3):
    rng = np.random.default_rng(seed)
    eta = rng.gamma(1.0 + 3.0 * np.eye(num_feat), size=(num_seq, num_feat, num_feat))
    ll = rng.normal(0.0, 1.5, size=(num_frames, num_seq, num_feat))
    ll[2] = 0.0  # a masked / unusable frame
    omega = rng.uniform(0.2, 0.8, num_feat)
    return eta, ll, omega


@pytest.mark.parametrize("widths", [None, (2,), (1, 2)])
def test_marginal_matches_enumeration(x64, monkeypatch, widths):
    """widths (2,): the forward passes over each sequence's active features alone (the
    compact path) when no sequence has more than 2, else over all 3; (1, 2): also over 1 slot
    when no sequence has more than 1 (every path runs below)."""
    if widths is not None:
        monkeypatch.setattr(g, "COMPACT_WIDTHS", widths)
    eta, ll, _ = tiny_problem(0)
    configs = [np.array(c, bool) for c in itertools.product([0, 1], repeat=3)]
    for c1, c2 in zip(configs, configs[::-1]):
        f = np.stack([c1, c2])
        got = np.asarray(g.marginal(jnp.asarray(f), jnp.asarray(eta), jnp.asarray(ll)))
        want = [brute_marginal(f[i], eta[i], ll[:, i]) for i in range(2)]
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_compact_state_draws_are_the_all_feature_draws(x64, monkeypatch):
    """FFBS over each sequence's active features (mapped back to their labels) draws the same
    paths from the same uniforms as FFBS over all L, whichever path runs."""
    monkeypatch.setattr(g, "COMPACT_WIDTHS", (2,))
    eta, ll, _ = tiny_problem(5, num_seq=3, num_frames=12, num_feat=4)
    usable = np.ones((3, 12), bool)
    usable[1, 4] = False
    keys = jax.random.split(jax.random.PRNGKey(8), 200)
    for f in ([[1, 0, 1, 0], [0, 1, 0, 0], [0, 0, 1, 1]],  # every sequence fits: compact
              [[1, 1, 1, 0], [0, 1, 0, 0], [1, 0, 0, 1]]):  # sequence 0 does not: all L
        f = jnp.asarray(f, bool)

        def draws(compact, f=f):
            return jax.vmap(lambda k: g.sample_states(
                k, f, jnp.asarray(eta), jnp.asarray(ll), jnp.asarray(usable),
                compact=compact))(keys)

        z, z_ref = np.asarray(draws(True)), np.asarray(draws(False))
        np.testing.assert_array_equal(z, z_ref)
        assert np.all(np.take_along_axis(np.asarray(f)[None], z, axis=-1)), "inactive state"
        assert len(np.unique(z[:, 0])) > 1  # the draws vary


def exact_sweep_distribution(f0, eta, ll, omega, mh_below=0.0, bonus=None):
    """P(f' | f0) of one sequential sweep over k (one sequence), by enumeration: exact Gibbs
    for omega_k >= mh_below, else MH with proposal Bernoulli(omega_k). ``bonus`` [L]: the
    log weight of f_k = 1 besides omega and the likelihood (prior / pseudo-prior of the
    offsets, update_features' log_on_ratio)."""
    num_feat = f0.size
    bonus = np.zeros(num_feat) if bonus is None else bonus
    probs = {}
    for final in itertools.product([0, 1], repeat=num_feat):
        p = 1.0
        cur = f0.copy()
        for k in range(num_feat):
            on, off = cur.copy(), cur.copy()
            on[k], off[k] = True, False
            l_on, l_off = brute_marginal(on, eta, ll), brute_marginal(off, eta, ll)
            if omega[k] >= mh_below:
                w_on = omega[k] * np.exp(l_on + bonus[k])
                w_off = (1 - omega[k]) * np.exp(l_off) if np.isfinite(l_off) else 0.0
                p_on = w_on / (w_on + w_off)
            elif cur[k]:  # stays on if on is proposed, or off is proposed and refused
                p_on = omega[k] + (1 - omega[k]) * (
                    1 - min(1.0, np.exp(l_off - l_on - bonus[k])))
            else:
                p_on = omega[k] * min(1.0, np.exp(l_on - l_off + bonus[k]))
            p *= p_on if final[k] else 1 - p_on
            cur[k] = bool(final[k])
        probs[final] = p
    return probs


def chi_square_pvalue(counts, probs):
    counts, probs = np.asarray(counts, float), np.asarray(probs, float)
    keep = probs > 0
    assert counts[~keep].sum() == 0, "a configuration of zero probability was drawn"
    expected = probs[keep] * counts.sum()
    return stats.chisquare(counts[keep], expected).pvalue


@pytest.mark.parametrize("mh_below, width, with_ratio", [
    (0.0, None, False), (0.5, None, False), (0.0, 2, False), (0.0, None, True),
    (0.5, None, True)])
def test_feature_sweep_matches_sequential_conditionals(x64, monkeypatch, mh_below, width,
                                                       with_ratio):
    """mh_below = 0: Gibbs for every feature; 0.5: omega = (0.3, 0.7, 0.05), so features 0 and
    2 take the MH kernel (feature 2's proposal changes nothing in most draws). width 2: the
    compact forward passes whenever they fit (sequence 0 starts with 2 features of 3).
    with_ratio: a log weight of each f_ik = 1 besides the likelihood, as sequence offsets'
    prior / pseudo-prior give it (both kernels)."""
    if width is not None:
        monkeypatch.setattr(g, "COMPACT_WIDTHS", (width,))
    eta, ll, omega = tiny_problem(1)
    if mh_below:
        omega = np.array([0.3, 0.7, 0.05])
    f0 = np.array([[True, False, True], [False, True, False]])
    cur = g.marginal(jnp.asarray(f0), jnp.asarray(eta), jnp.asarray(ll))
    bonus = (np.random.default_rng(5).normal(0.0, 1.5, f0.shape) if with_ratio
             else np.zeros(f0.shape))
    num_draws = 4000
    keys = jax.random.split(jax.random.PRNGKey(3), num_draws)

    def run(skip):
        return jax.jit(jax.vmap(lambda k: g.update_features(
            k, jnp.asarray(f0), cur, jnp.asarray(omega), jnp.asarray(eta), jnp.asarray(ll),
            mh_below, log_on_ratio=jnp.asarray(bonus), skip=skip)))(keys)

    f_new, cur_new, flips, nans = run(True)
    assert not np.asarray(nans).any()
    # Skipping the forward passes that no proposal needs changes no draw.
    f_ref, cur_ref, _, _ = run(False)
    np.testing.assert_array_equal(np.asarray(f_new), np.asarray(f_ref))
    np.testing.assert_allclose(np.asarray(cur_new), np.asarray(cur_ref), rtol=1e-12)
    f_new = np.asarray(f_new)
    # The cached marginal follows the accepted configuration.
    i = 7
    np.testing.assert_allclose(
        np.asarray(cur_new[i]),
        np.asarray(g.marginal(jnp.asarray(f_new[i]), jnp.asarray(eta), jnp.asarray(ll))),
        rtol=1e-10)
    assert f_new.any(-1).all(), "a sequence lost all its features"
    np.testing.assert_array_equal(np.asarray(flips), np.sum(f_new != f0[None], axis=(1, 2)))
    for seq in range(2):
        probs = exact_sweep_distribution(f0[seq], eta[seq], ll[:, seq], omega, mh_below,
                                         bonus[seq])
        cells = list(probs)
        counts = [np.sum(np.all(f_new[:, seq] == np.array(c, bool), -1)) for c in cells]
        assert chi_square_pvalue(counts, [probs[c] for c in cells]) > P_FLOOR


def test_feature_step_reads_only_the_columns_it_is_given():
    """The sweep's likelihood cache lacks the unused features' columns (NaN there,
    sweep.log_lik_columns); step 1 gets those that unused_features_scored names for its key.
    Feature 3 is unused and takes the MH kernel with a proposal in most draws: step 1 on that
    partial cache must give exactly the draws it gives on the full one, and the test must see
    keys with and without a proposal (else it would not tell)."""
    eta, ll, _ = tiny_problem(4, num_feat=4)
    omega = np.array([0.3, 0.7, 0.05, 0.4])
    mh_below = 0.5
    f0 = np.array([[True, False, True, False], [False, True, False, False]])
    used = f0.any(0)
    cur = g.marginal(jnp.asarray(f0), jnp.asarray(eta), jnp.asarray(ll))
    keys = jax.random.split(jax.random.PRNGKey(5), 500)

    def step(key, cache):
        return g.update_features(key, jnp.asarray(f0), cur, jnp.asarray(omega),
                                 jnp.asarray(eta), cache, mh_below)

    def partial_cache(key):
        extra = g.unused_features_scored(key, jnp.asarray(f0), jnp.asarray(omega), mh_below,
                                         jnp.asarray(ll).dtype)
        cache = jnp.where(jnp.asarray(used) | extra, jnp.asarray(ll), jnp.nan)
        return step(key, cache), extra

    (f_p, cur_p, flips_p, nans), extra = jax.jit(jax.vmap(partial_cache))(keys)
    f_full, cur_full, flips_full, _ = jax.jit(jax.vmap(lambda k: step(k, jnp.asarray(ll))))(keys)
    assert not np.asarray(nans).any(), "step 1 read a NaN column of the partial cache"
    extra = np.asarray(extra)
    assert not extra[:, :3].any() and 0.2 < extra[:, 3].mean() < 0.8
    np.testing.assert_array_equal(np.asarray(f_p), np.asarray(f_full))
    np.testing.assert_array_equal(np.asarray(cur_p), np.asarray(cur_full))
    np.testing.assert_array_equal(np.asarray(flips_p), np.asarray(flips_full))
    assert np.asarray(f_p)[:, :, 3].any(), "feature 3 was never switched on: nothing tested"
    # The guard: a NaN in a column that step 1 reads (feature 0's, in sequence 0's Gibbs
    # score of feature 1) is counted, so fit_bphmm fails instead of refusing the flip.
    broken = jnp.asarray(ll).at[:, :, 0].set(jnp.nan)
    nans = jax.jit(jax.vmap(lambda k: step(k, broken)))(keys[:20])[3]
    assert np.all(np.asarray(nans) > 0)


@pytest.mark.parametrize("emission,offsets", [("gaussian", None), ("gaussian", 0.5),
                                              ("ar", None), ("ar", 0.5)])
def test_log_lik_columns_are_the_all_feature_columns(emission, offsets):
    """The wanted features' columns, gathered into 2 slots, are bit for bit the columns of
    the all-L computation; the others are NaN. With more wanted features than slots, every
    column is computed."""
    from models.bphmm import BPHMMConfig

    config = BPHMMConfig(num_features=5, emission=emission, ar_bias=emission == "ar",
                         sequence_effects=offsets)
    fam = g.EmissionFamily(config)
    rng = np.random.default_rng(0)
    y = jnp.asarray(rng.normal(size=(3, 40, 2)), jnp.float32)
    mask = jnp.asarray(rng.uniform(size=(3, 40)) > 0.1)
    data = g.make_data(fam, y, mask)
    params = fam.sample(jax.random.PRNGKey(1), fam.prior(data, 5))
    if offsets is not None:
        params = g.OffsetParams(params, jnp.asarray(rng.normal(size=(3, 5, 2)), jnp.float32),
                                jnp.float32(offsets))
    full = np.asarray(jnp.swapaxes(fam.state_log_likelihood(params, data.y, data.mask), 0, 1))
    wanted = np.array([False, True, False, False, True])
    got = np.asarray(jax.jit(lambda w: g.log_lik_columns(fam, params, w, data, (2,)))(wanted))
    np.testing.assert_array_equal(got[..., wanted], full[..., wanted])
    assert np.isnan(got[..., ~wanted]).all()
    wanted[2] = True  # 3 > 2 slots: all L
    got = np.asarray(jax.jit(lambda w: g.log_lik_columns(fam, params, w, data, (2,)))(wanted))
    np.testing.assert_array_equal(got, full)


def test_eta_update_moments():
    num_seq, num_feat, num_frames = 2, 4, 30
    rng = np.random.default_rng(2)
    f = np.array([[1, 1, 0, 1], [0, 1, 1, 0]], bool)
    z = np.stack([rng.choice(np.flatnonzero(f[i]), num_frames) for i in range(num_seq)])
    extent = np.ones((num_seq, num_frames), bool)
    extent[1, 20:] = False  # trailing padding adds no counts
    gamma, kappa = 0.7, 3.0
    num_draws = 4000
    keys = jax.random.split(jax.random.PRNGKey(5), num_draws)
    eta = np.asarray(jax.jit(jax.vmap(lambda k: g.update_eta(
        k, jnp.asarray(z), jnp.asarray(f), jnp.asarray(extent), gamma, kappa)))(keys))
    a = gamma + kappa * np.eye(num_feat)
    for i in range(num_seq):
        counts = np.zeros((num_feat, num_feat))
        last = 30 if i == 0 else 20
        for t in range(1, last):
            counts[z[i, t - 1], z[i, t]] += 1
        act = np.flatnonzero(f[i])
        for j in range(num_feat):
            if j in act:
                alpha = a[j, act] + counts[j, act]
                block = eta[:, i, j, act]
                pi = block / block.sum(-1, keepdims=True)
                mean_pi = alpha / alpha.sum()
                var_pi = mean_pi * (1 - mean_pi) / (alpha.sum() + 1)
                zscore = (pi.mean(0) - mean_pi) / np.sqrt(var_pi / num_draws)
                assert np.all(np.abs(zscore) < 4.5), zscore
                scale = block.sum(-1)  # Gamma(sum of prior shapes, 1): mean = var = shape
                shape = a[j, act].sum()
                assert abs(scale.mean() - shape) < 4.5 * np.sqrt(shape / num_draws)
                others = np.setdiff1d(np.arange(num_feat), act)
            else:
                others = np.arange(num_feat)
            for k in others:  # prior Gamma(a_jk, 1) outside the active block
                x = eta[:, i, j, k]
                assert stats.kstest(x, stats.gamma(a[j, k]).cdf).pvalue > P_FLOOR


def test_omega_update_is_beta():
    f = jnp.asarray(np.array([[1, 0, 1], [1, 0, 0], [1, 1, 0]], bool))
    mass = 1.5
    keys = jax.random.split(jax.random.PRNGKey(7), 5000)
    omega = np.asarray(jax.jit(jax.vmap(lambda k: g.update_omega(k, f, mass)))(keys))
    m = np.array([3, 1, 1])
    for k in range(3):
        dist = stats.beta(mass / 3 + m[k], 1 + 3 - m[k])
        assert stats.kstest(omega[:, k], dist.cdf).pvalue > P_FLOOR


def test_ibp_mass_conjugate_matches_grid(x64):
    omega = jnp.asarray([0.9, 0.01, 0.3, 1e-4])
    prior = (2.0, 1.0)
    shape, rate = g.ibp_mass_posterior(omega, prior)
    grid = np.linspace(1e-4, 40, 400001)
    log_post = stats.gamma(prior[0], scale=1 / prior[1]).logpdf(grid) + np.sum(
        stats.beta(grid[:, None] / 4, 1).logpdf(np.asarray(omega)[None]), axis=1)
    w = np.exp(log_post - log_post.max())
    w /= w.sum()
    np.testing.assert_allclose(np.sum(w * grid), float(shape / rate), rtol=1e-4)


@pytest.mark.parametrize("which", ["stickiness", "transition_concentration"])
def test_hyper_mh_leaves_grid_conditional_invariant(which):
    """mh_log_scale on the collapsed (Dirichlet-multinomial) target of step 5."""
    rng = np.random.default_rng(11)
    num_feat = 3
    gamma0, kappa0 = 1.2, 4.0
    f = jnp.asarray([[True, True, True], [True, False, True]])
    z = jnp.asarray(np.stack([np.repeat(rng.choice([0, 2], 6), 4), np.repeat([0, 2, 0], 8)]))
    counts = collapsed.transition_counts(z, jnp.ones(z.shape, bool), num_feat, jnp.float32)
    prior = (1.0, 0.2) if which == "stickiness" else (1.5, 1.0)

    def log_target(x):
        args = (gamma0, x) if which == "stickiness" else (x, kappa0)
        return jnp.sum(collapsed.transition_log_marginal(counts, f, *args))

    grid = np.linspace(1e-3, 60.0 if which == "stickiness" else 15.0, 20001)
    lt = np.asarray(jax.vmap(log_target)(jnp.asarray(grid, jnp.float32)), float)
    lt = lt + stats.gamma(prior[0], scale=1 / prior[1]).logpdf(grid)
    cdf = np.cumsum(np.exp(lt - lt.max()))
    cdf /= cdf[-1]
    num = 20000
    x0 = np.interp(rng.uniform(size=num), cdf, grid)  # exact draws (inverse CDF on the grid)
    keys = jax.random.split(jax.random.PRNGKey(13), num)
    step = jax.jit(jax.vmap(lambda k, x: g.mh_log_scale(k, x, log_target, prior, 0.5)))
    x1, acc = step(keys, jnp.asarray(x0, jnp.float32))
    x1, _ = step(jax.random.split(jax.random.PRNGKey(14), num), x1)
    assert 0.2 < float(np.mean(acc)) < 0.98
    edges = np.interp(np.linspace(0, 1, 21), cdf, grid)
    edges[0], edges[-1] = -np.inf, np.inf
    counts_hist, _ = np.histogram(np.asarray(x1), edges)
    assert stats.chisquare(counts_hist).pvalue > P_FLOOR


def test_transition_counts_respect_extent():
    z = jnp.asarray([[0, 0, 1, 1, 2], [2, 1, 1, 0, 0]])
    extent = jnp.asarray([[True] * 5, [True, True, True, False, False]])
    n = np.asarray(collapsed.transition_counts(z, extent, 3, jnp.float32))
    assert n[0].sum() == 4 and n[0, 0, 0] == 1 and n[0, 0, 1] == 1 and n[0, 1, 2] == 1
    assert n[1].sum() == 2 and n[1, 2, 1] == 1 and n[1, 1, 1] == 1
