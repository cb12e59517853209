"""Exactness and behaviour of inference/hmm.py.

Exactness tests enumerate all K^T paths in float64 (numpy) and compare at 1e-6. The FFBS test
is an exact goodness-of-fit test of whole paths: chi-square over all K^T paths, each at level
1e-3, so with a correct sampler the whole file fails with probability <= 3e-3 over seeds
(Bonferroni over the three chi-square tests); the seeds are fixed, so the outcome is
deterministic.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.special import logsumexp

from inference import hmm
from inference.hmm import ffbs, forward_filter, smoothed_marginals, viterbi

ALPHA_GOF = 1e-3


# ---------------------------------------------------------------------------------------------
# Problem generators and brute force.
# ---------------------------------------------------------------------------------------------


def random_log_probs(rng, shape, sparse=False):
    """Random log-probability rows (last axis); `sparse` puts -inf in some entries."""
    p = rng.dirichlet(np.ones(shape[-1]), size=shape[:-1])
    if sparse and shape[-1] > 1:
        drop = rng.random(p.shape) < 0.35
        # Keep each row's largest entry, so every row stays a distribution.
        np.put_along_axis(drop, np.argmax(p, -1)[..., None], False, axis=-1)
        p = np.where(drop, 0.0, p)
        p = p / p.sum(-1, keepdims=True)
    with np.errstate(divide="ignore"):
        return np.log(p)


def ragged_mask(num_steps):
    """Three sequences: full, trailing padding, interior masked frame (+ trailing padding)."""
    mask = np.ones((3, num_steps), bool)
    mask[1, max(1, num_steps - 2):] = False
    if num_steps >= 3:
        mask[2, 1] = False
    if num_steps >= 4:
        mask[2, -1] = False
    return mask


def make_problem(rng, num_states, num_steps, shared, sparse, mask=None):
    mask = ragged_mask(num_steps) if mask is None else mask
    num_seq = mask.shape[0]
    lead = () if shared else (num_seq,)
    log_init = random_log_probs(rng, lead + (num_states,), sparse)
    log_trans = random_log_probs(rng, lead + (num_states, num_states), sparse)
    log_lik = rng.normal(size=(num_seq, num_steps, num_states)) * 1.5
    log_lik[~mask] = np.nan  # masked frames must be ignored, whatever they hold
    return log_init, log_trans, log_lik, mask


def per_seq(log_init, log_trans, n):
    li = log_init if log_init.ndim == 1 else log_init[n]
    lt = log_trans if log_trans.ndim == 2 else log_trans[n]
    return li, lt


def brute_force(log_init, log_trans, log_lik, mask):
    """Enumerate all K^T paths of one sequence (numpy float64).

    Returns dict with log_marginal, filtered [T,K] (probabilities), smoothed [T,K], the MAP
    path (joint argmax over the extent, best continuation over trailing padding), its extent
    score, and path probabilities [K^T] with the path array [K^T, T].
    """
    num_steps, num_states = log_lik.shape
    paths = np.array(list(itertools.product(range(num_states), repeat=num_steps)))
    ll = np.where(mask[:, None], log_lik, 0.0)
    lik = ll[np.arange(num_steps), paths]  # [P, T]
    trans = log_trans[paths[:, :-1], paths[:, 1:]]  # [P, T-1]
    init = log_init[paths[:, 0]]
    all_trans = trans.sum(1)
    with np.errstate(invalid="ignore"):
        joint = init + lik.sum(1) + all_trans
    log_marginal = logsumexp(joint)
    filtered = np.zeros((num_steps, num_states))
    smoothed = np.zeros((num_steps, num_states))
    for t in range(num_steps):
        # Likelihoods up to t only; the future transitions sum to one over continuations.
        prefix = init + lik[:, : t + 1].sum(1) + all_trans
        for k in range(num_states):
            sel = paths[:, t] == k
            filtered[t, k] = np.exp(logsumexp(prefix[sel]) - logsumexp(prefix))
            smoothed[t, k] = np.exp(logsumexp(joint[sel]) - log_marginal)
    last = int(np.flatnonzero(mask)[-1])
    extent = init + lik.sum(1) + trans[:, :last].sum(1)
    continuation = trans[:, last:].sum(1)
    best = np.flatnonzero(extent == extent.max())
    map_path = paths[best[np.argmax(continuation[best])]]
    return {"log_marginal": log_marginal, "filtered": filtered, "smoothed": smoothed,
            "map_path": map_path, "map_score": extent.max(),
            "path_prob": np.exp(joint - log_marginal), "paths": paths}


def extent_score(log_init, log_trans, log_lik, mask, path):
    """Log joint of `path` over the extent of one sequence (numpy)."""
    last = int(np.flatnonzero(mask)[-1])
    ll = np.where(mask[:, None], log_lik, 0.0)
    s = log_init[path[0]] + ll[np.arange(len(path)), path].sum()
    return s + sum(log_trans[path[t - 1], path[t]] for t in range(1, last + 1))


# ---------------------------------------------------------------------------------------------
# Exactness against enumeration (float64).
# ---------------------------------------------------------------------------------------------

CASES = [(2, 1), (3, 2), (2, 3), (3, 4), (3, 5)]


@pytest.mark.parametrize("num_states,num_steps", CASES)
@pytest.mark.parametrize("shared,sparse", [(True, False), (False, False), (True, True),
                                           (False, True)])
def test_all_routines_match_enumeration(x64, num_states, num_steps, shared, sparse):
    rng = np.random.default_rng([num_states, num_steps, shared, sparse])
    problem = make_problem(rng, num_states, num_steps, shared, sparse)
    log_init, log_trans, log_lik, mask = problem
    args = [jnp.asarray(a) for a in problem]
    log_marg, log_filt = forward_filter(*args)
    smooth = smoothed_marginals(*args)
    z_map = np.asarray(viterbi(*args))
    assert log_marg.dtype == jnp.float64 and z_map.dtype == np.int32
    for n in range(mask.shape[0]):
        li, lt = per_seq(log_init, log_trans, n)
        ref = brute_force(li, lt, log_lik[n], mask[n])
        np.testing.assert_allclose(log_marg[n], ref["log_marginal"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(np.exp(log_filt[n]), ref["filtered"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(smooth[n], ref["smoothed"], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(z_map[n], ref["map_path"], err_msg=f"sequence {n}")
        score = extent_score(li, lt, log_lik[n], mask[n], z_map[n])
        np.testing.assert_allclose(score, ref["map_score"], rtol=0, atol=1e-6)
    assert np.all(np.isfinite(log_marg))
    assert not np.any(np.isnan(log_filt)) and not np.any(np.isnan(smooth))


@pytest.mark.parametrize("shared", [True, False])
def test_frame_log_marginals_are_prefix_marginal_differences(x64, shared):
    """c[n, t] = log p(y_{<=t}) - log p(y_{<t}) by enumeration of every prefix; 0 if masked."""
    rng = np.random.default_rng([7, shared])
    problem = make_problem(rng, 3, 5, shared, sparse=True)
    log_init, log_trans, log_lik, mask = problem
    c = np.asarray(hmm.frame_log_marginals(*[jnp.asarray(a) for a in problem]))
    for n in range(mask.shape[0]):
        li, lt = per_seq(log_init, log_trans, n)
        prefix = [0.0]
        for t in range(1, mask.shape[1] + 1):
            prefix.append(brute_force(li, lt, log_lik[n, :t], mask[n, :t])["log_marginal"]
                          if mask[n, :t].any() else 0.0)
        np.testing.assert_allclose(c[n], np.diff(prefix), rtol=0, atol=1e-6)
        assert np.all(c[n][~mask[n]] == 0.0)


def test_brute_force_viterbi_definition_matters():
    """The padding rule is not vacuous: a joint argmax over padding would pick another path."""
    log_init = np.log([0.5, 0.5])
    log_trans = np.log([[0.5, 0.5], [0.01, 0.99]])
    log_lik = np.array([[[0.2, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    mask = np.array([[True, False, False]])
    z = np.asarray(viterbi(log_init, log_trans, log_lik, mask))
    assert z[0, 0] == 0  # the observed frame prefers state 0; padding must not override it
    joint = [log_init[a] + log_lik[0, 0, a] + log_trans[a, b] + log_trans[b, c]
             for a, b, c in itertools.product(range(2), repeat=3)]
    assert np.argmax(joint) // 4 == 1  # whereas the joint argmax over all frames starts in 1


# ---------------------------------------------------------------------------------------------
# FFBS: exact goodness of fit over whole paths.
# ---------------------------------------------------------------------------------------------


def chi_square_pvalue(paths_drawn, ref):
    """Chi-square test of drawn paths [R, T] against ref's path probabilities."""
    num_states = int(ref["paths"].max()) + 1
    codes = np.ravel_multi_index(paths_drawn.T, (num_states,) * paths_drawn.shape[1])
    ref_codes = np.ravel_multi_index(ref["paths"].T, (num_states,) * ref["paths"].shape[1])
    observed = np.bincount(codes, minlength=len(ref_codes))[ref_codes]
    expected = ref["path_prob"] * len(paths_drawn)
    assert observed[expected == 0].sum() == 0, "drew a path of probability zero"
    # Pool cells with expected count < 5 so the chi-square approximation holds.
    small = expected < 5
    obs = np.append(observed[~small], observed[small].sum())
    exp = np.append(expected[~small], expected[small].sum())
    keep = exp > 0
    return stats.chisquare(obs[keep], exp[keep] * obs.sum() / exp[keep].sum()).pvalue


def replicate(log_init, log_trans, log_lik, mask, groups, reps):
    """Stack `reps` copies of each sequence in `groups` (independent draws via N)."""
    idx = np.repeat(groups, reps)
    li = log_init if log_init.ndim == 1 else log_init[idx]
    lt = log_trans if log_trans.ndim == 2 else log_trans[idx]
    return li, lt, log_lik[idx], mask[idx]


@pytest.mark.parametrize("shared,seed", [(True, 0), (False, 1)])
def test_ffbs_draws_paths_with_posterior_probabilities(x64, shared, seed):
    rng = np.random.default_rng(100 + seed)
    num_states, num_steps, reps = 3, 4, 10000
    mask = np.array([[True, True, True, True], [True, False, True, False]])
    problem = make_problem(rng, num_states, num_steps, shared, sparse=not shared, mask=mask)
    groups = np.array([0, 1]) if not shared else np.array([1])  # 1: interior + trailing mask
    args = replicate(*problem, groups, reps)
    z = np.asarray(ffbs(jax.random.PRNGKey(seed), *[jnp.asarray(a) for a in args]))
    assert z.dtype == np.int32 and z.shape == (len(groups) * reps, num_steps)
    for g, n in enumerate(groups):
        li, lt = per_seq(problem[0], problem[1], n)
        ref = brute_force(li, lt, problem[2][n], mask[n])
        pvalue = chi_square_pvalue(z[g * reps:(g + 1) * reps], ref)
        assert pvalue > ALPHA_GOF, f"sequence {n}: chi-square p = {pvalue:.2e}"


def test_ffbs_goodness_of_fit_has_power(x64):
    """The chi-square test rejects samplers that are only slightly wrong."""
    rng = np.random.default_rng(7)
    mask = np.ones((1, 4), bool)
    log_init, log_trans, log_lik, _ = make_problem(rng, 3, 4, True, False, mask=mask)
    ref = brute_force(log_init, log_trans, log_lik[0], mask[0])
    reps = 10000
    args = replicate(log_init, log_trans, log_lik, mask, np.array([0]), reps)
    # Transposed transitions: a plausible indexing bug.
    bad_args = (args[0], args[1].T, args[2], args[3])
    z_bad = np.asarray(hmm._ffbs_core(jax.random.PRNGKey(3), *map(jnp.asarray, bad_args)))
    assert chi_square_pvalue(z_bad, ref) < ALPHA_GOF
    # Independent draws from the smoothed marginals: right marginals, wrong joint.
    u = rng.random((reps, 4, 1))
    z_ind = np.minimum((u > np.cumsum(ref["smoothed"], -1)[None]).sum(-1), 2)
    assert chi_square_pvalue(z_ind, ref) < ALPHA_GOF


def test_ffbs_same_key_same_draws_and_different_keys_differ():
    rng = np.random.default_rng(3)
    args = [jnp.asarray(a, jnp.float32) if a.dtype != bool else jnp.asarray(a)
            for a in make_problem(rng, 4, 30, True, False)]
    z1 = ffbs(jax.random.PRNGKey(0), *args)
    z2 = ffbs(jax.random.PRNGKey(0), *args)
    z3 = ffbs(jax.random.PRNGKey(1), *args)
    np.testing.assert_array_equal(z1, z2)
    assert np.any(np.asarray(z1) != np.asarray(z3))


# ---------------------------------------------------------------------------------------------
# Padding, long sequences, precision, zero probabilities.
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("num_steps", [2, 4])
def test_trailing_padding_changes_nothing(x64, shared, num_steps):
    """Results at observed frames equal those of the unpadded sequences (padding holds garbage).

    Shapes match the enumeration tests (N = 3, K = 3, T in {2, 4, 5}) so jit caches are reused.
    """
    rng = np.random.default_rng([11, num_steps, shared])
    num_states, padded_steps = 3, 5
    log_init, log_trans, log_lik, mask = make_problem(rng, num_states, num_steps, shared, True)
    log_lik = rng.normal(size=log_lik.shape)
    mask[:] = True
    mask[2, 1:num_steps - 1] = False  # interior missing frames (T = 4)
    pad = padded_steps - num_steps
    padded_lik = np.concatenate([log_lik, rng.normal(size=(3, pad, num_states)) * 50], axis=1)
    padded_lik[:, num_steps::2] = np.nan
    padded_mask = np.concatenate([mask, np.zeros((3, pad), bool)], axis=1)
    base = (log_init, log_trans, log_lik, mask)
    padded = (log_init, log_trans, padded_lik, padded_mask)
    lm, lf = forward_filter(*base)
    lm_p, lf_p = forward_filter(*padded)
    np.testing.assert_allclose(lm_p, lm, rtol=0, atol=1e-10)
    np.testing.assert_allclose(lf_p[:, :num_steps], lf, rtol=0, atol=1e-10)
    np.testing.assert_allclose(smoothed_marginals(*padded)[:, :num_steps],
                               smoothed_marginals(*base), rtol=0, atol=1e-10)
    np.testing.assert_array_equal(viterbi(*padded)[:, :num_steps], viterbi(*base))
    # FFBS: the padded draw is a valid path (no zero-probability transition into the padding).
    z = np.asarray(ffbs(jax.random.PRNGKey(0), *padded))
    for n in range(3):
        _, lt = per_seq(log_init, log_trans, n)
        assert np.all(np.isfinite(lt[z[n, :-1], z[n, 1:]]))


def _chain_problem(num_steps, dtype):
    """A sticky 3-state chain with a forbidden transition, for the long-sequence tests."""
    rng = np.random.default_rng(5)
    trans = np.array([[0.98, 0.02, 0.0], [0.01, 0.98, 0.01], [0.0, 0.03, 0.97]])
    with np.errstate(divide="ignore"):
        log_trans = np.log(trans)
    log_init = np.log(np.full(3, 1 / 3))
    log_lik = (rng.normal(size=(2, num_steps, 3)) * 2.0).astype(np.float32)
    mask = np.ones((2, num_steps), bool)
    mask[1, num_steps // 2: num_steps // 2 + 1000] = False
    mask[1, -5000:] = False
    return tuple(jnp.asarray(a, dtype) for a in (log_init, log_trans, log_lik)) + (
        jnp.asarray(mask),)


def test_million_frames_finite_and_float32_accurate(x64):
    num_steps = 10**6
    args64 = _chain_problem(num_steps, jnp.float64)
    lm64, _ = forward_filter(*args64)
    with jax.enable_x64(False):
        args = _chain_problem(num_steps, jnp.float32)
        lm, lf = forward_filter(*args)
        assert lm.dtype == jnp.float32
        assert np.all(np.isfinite(lm)) and not np.any(np.isnan(lf))
        assert np.all(np.abs(lm) > 1e5)  # a real million-frame likelihood, not a reset value
        np.testing.assert_allclose(lm, lm64, rtol=1e-5)
        log_trans = np.asarray(args[1])
        for z in (ffbs(jax.random.PRNGKey(0), *args), viterbi(*args)):
            z = np.asarray(z)
            assert z.min() >= 0 and z.max() < 3
            assert np.all(np.isfinite(log_trans[z[:, :-1], z[:, 1:]])), "forbidden transition"
        p = np.asarray(smoothed_marginals(*args))
        assert np.all(np.isfinite(p))
        np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-5)


def test_float32_agrees_with_float64(x64):
    rng = np.random.default_rng(21)
    mask = np.ones((3, 300), bool)
    mask[1, 250:] = False
    mask[2, 100:120] = False
    problem = make_problem(rng, 5, 300, False, True, mask=mask)
    args64 = [jnp.asarray(a) for a in problem]
    lm64, lf64 = forward_filter(*args64)
    sm64 = smoothed_marginals(*args64)
    z64 = viterbi(*args64)
    with jax.enable_x64(False):
        args32 = [jnp.asarray(a) for a in problem]  # float64 numpy -> float32 jax
        assert args32[2].dtype == jnp.float32
        lm32, lf32 = forward_filter(*args32)
        sm32 = smoothed_marginals(*args32)
        z32 = np.asarray(viterbi(*args32))
    assert lm32.dtype == jnp.float32 and sm32.dtype == jnp.float32
    np.testing.assert_allclose(lm32, lm64, rtol=1e-5)
    np.testing.assert_allclose(np.exp(lf32), np.exp(lf64), atol=1e-4)
    np.testing.assert_allclose(sm32, sm64, atol=1e-4)
    # Paths may differ at near-ties; their scores may not.
    for n in range(3):
        li, lt = per_seq(problem[0], problem[1], n)
        s32 = extent_score(li, lt, problem[2][n], mask[n], z32[n])
        s64 = extent_score(li, lt, problem[2][n], mask[n], np.asarray(z64[n]))
        assert s32 >= s64 - 1e-3


def test_impossible_frame_gives_minus_inf_not_nan(x64):
    """An observed frame impossible under every reachable state: -inf marginal, no NaN."""
    log_init = np.array([0.0, -np.inf])
    log_trans = np.array([[0.0, -np.inf], [np.log(0.5), np.log(0.5)]])
    log_lik = np.array([[[0.0, 0.0], [-np.inf, 0.0], [0.0, 0.0]]])
    mask = np.ones((1, 3), bool)
    lm, lf = forward_filter(log_init, log_trans, log_lik, mask)
    assert lm[0] == -np.inf and not np.any(np.isnan(lf))
    for out in (viterbi(log_init, log_trans, log_lik, mask),
                ffbs(jax.random.PRNGKey(0), log_init, log_trans, log_lik, mask),
                smoothed_marginals(log_init, log_trans, log_lik, mask)):
        assert not np.any(np.isnan(np.asarray(out, float)))


# ---------------------------------------------------------------------------------------------
# Use inside jit; validation errors.
# ---------------------------------------------------------------------------------------------


def test_public_functions_work_under_jit_and_loops():
    rng = np.random.default_rng(2)
    args = [jnp.asarray(a) for a in make_problem(rng, 3, 10, True, False)]
    lm, _ = forward_filter(*args)

    @jax.jit
    def loop(log_init, log_trans, log_lik, mask):
        def body(i, acc):
            return acc + forward_filter(log_init, log_trans, log_lik + 0.0 * i, mask)[0]
        return jax.lax.fori_loop(0, 3, body, jnp.zeros_like(lm))

    np.testing.assert_allclose(loop(*args), 3 * lm, rtol=1e-5)
    z = jax.jit(ffbs)(jax.random.PRNGKey(0), *args)
    np.testing.assert_array_equal(z, ffbs(jax.random.PRNGKey(0), *args))


def _good(num_seq=2, num_steps=5, num_states=3):
    rng = np.random.default_rng(0)
    log_init = random_log_probs(rng, (num_states,)).astype(np.float32)
    log_trans = random_log_probs(rng, (num_states, num_states)).astype(np.float32)
    log_lik = rng.normal(size=(num_seq, num_steps, num_states)).astype(np.float32)
    return log_init, log_trans, log_lik, np.ones((num_seq, num_steps), bool)


ROUTINES = {
    "forward_filter": forward_filter,
    "ffbs": lambda *a: ffbs(jax.random.PRNGKey(0), *a),
    "viterbi": viterbi,
    "smoothed_marginals": smoothed_marginals,
}


def _bad_inputs():
    li, lt, ll, m = _good()
    nan_lik = ll.copy()
    nan_lik[1, 2, 0] = np.nan
    inf_lik = ll.copy()
    inf_lik[0, 3, 2] = np.inf
    empty = m.copy()
    empty[1] = False
    bad_init = li + 0.1
    bad_trans = lt.copy()
    bad_trans[2] += 0.05
    bad_trans_n = np.stack([lt, lt])
    bad_trans_n[1, 0, 1] = np.log(np.exp(lt[0, 1]) + 0.01)
    bad_init_n = np.stack([li, np.log(np.exp(li) * 2)])
    return {
        "log_lik 2-D": ((li, lt, ll[0], m), ValueError, r"log_lik must have shape \[N, T, K\]"),
        "mask shape": ((li, lt, ll, m[:, :-1]), ValueError, r"mask must have shape \[N, T\]"),
        "mask dtype": ((li, lt, ll, m.astype(np.int32)), TypeError, "mask must be boolean"),
        "log_init shape": ((li[:2], lt, ll, m), ValueError, r"log_init must have shape \[K\]"),
        "log_trans shape": ((li, lt[:, :2], ll, m), ValueError, r"log_trans must have shape"),
        "log_trans N": ((li, np.stack([lt] * 3), ll, m), ValueError, r"\[N, K, K\]"),
        "int log_lik": ((li, lt, ll.astype(np.int32), m), TypeError, "log_lik must be a floating"),
        "empty row": ((li, lt, ll, empty), ValueError, "mask row 1 is all False"),
        "nan lik": ((li, lt, nan_lik, m), ValueError, r"sequence 1, frame 2"),
        "inf lik": ((li, lt, inf_lik, m), ValueError, r"log_lik\[0, 3, 2\] is inf"),
        "init norm": ((bad_init, lt, ll, m), ValueError, "log_init is not normalised"),
        "init norm N": ((bad_init_n, lt, ll, m), ValueError, r"log_init\[1\] is not normalised"),
        "trans row": ((li, bad_trans, ll, m), ValueError, r"log_trans\[2\] is not normalised"),
        "trans row N": ((li, bad_trans_n, ll, m), ValueError,
                        r"log_trans\[1, 0\] is not normalised"),
        "nan init": ((np.array([np.nan, 0, -np.inf], np.float32), lt, ll, m), ValueError,
                     r"log_init\[0\] is nan"),
    }


@pytest.mark.parametrize("case", list(_bad_inputs()))
@pytest.mark.parametrize("routine", list(ROUTINES))
def test_bad_input_gives_clear_error(routine, case):
    args, exc, match = _bad_inputs()[case]
    with pytest.raises(exc, match=match):
        ROUTINES[routine](*args)


def test_masked_garbage_and_float32_normalisation_are_accepted():
    li, lt, ll, m = _good(num_states=20)
    rng = np.random.default_rng(1)
    # Rows normalised in float32 (softmax of wide logits) must pass the normalisation check.
    lt = np.asarray(jax.nn.log_softmax(jnp.asarray(rng.normal(size=(20, 20)) * 5, jnp.float32)))
    m = m.copy()
    m[0, 1:3] = False
    ll = ll.copy()
    ll[0, 1] = np.nan
    ll[0, 2] = np.inf
    lm, lf = forward_filter(li, lt, ll, m)
    assert np.all(np.isfinite(lm)) and np.all(np.isfinite(lf))


def test_value_checks_are_skipped_under_jit():
    """Under jit the inputs are tracers: no host round trip, no value error."""
    li, lt, ll, m = _good()
    m = m.copy()
    m[1] = False
    lm, _ = jax.jit(forward_filter)(li, lt, ll, m)
    np.testing.assert_allclose(lm[1], 0.0, atol=1e-6)  # nothing observed: probability one
