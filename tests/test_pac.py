"""PAC bounds, transition counting / estimation and Problem 1 (inference/pac.py)."""

import math

import numpy as np
import pytest

from inference import pac
from inference.pac import (
    PAPER_PRINTED_SAMPLES,
    certified_epsilon,
    confidence_halfwidth,
    count_transitions,
    estimate_transitions,
    plan_samples,
    product_index,
    required_samples,
    split_index,
)

# ------------------------------------------------------------------------- sample sizes


def test_paper_example_numbers():
    # -2 / 0.01^2 ln(0.025) = 73777.589 -> 73778; the paper prints 73777 (erratum).
    assert -2 / 0.01**2 * math.log(0.025) == pytest.approx(73777.589, abs=1e-3)
    assert required_samples(0.01, 0.95) == 73778
    assert required_samples(0.01, 0.95, "paper") == PAPER_PRINTED_SAMPLES + 1
    # Hoeffding: ln(2 / 0.05) / (2 * 0.01^2) = 18444.4 -> 18445.
    assert required_samples(0.01, 0.95, "hoeffding") == 18445


def test_union_and_l1_bounds_by_hand():
    s, p = 6, 180
    row = math.ceil(math.log(2 * s / 0.05) / (2 * 0.01**2))
    model = math.ceil(math.log(2 * s * p / 0.05) / (2 * 0.01**2))
    l1_row = math.ceil(2 / 0.1**2 * math.log((2**s - 2) / 0.05))
    l1_model = math.ceil(2 / 0.1**2 * math.log((2**s - 2) * p / 0.05))
    assert required_samples(0.01, 0.95, "hoeffding_row", num_next_states=s) == row == 27404
    assert (
        required_samples(0.01, 0.95, "hoeffding_model", num_next_states=s, num_pairs=p) == model
    )
    assert required_samples(0.1, 0.95, "l1_row", num_next_states=s) == l1_row
    assert required_samples(0.1, 0.95, "l1_model", num_next_states=s, num_pairs=p) == l1_model
    # a union bound over one entry is the plain bound
    assert required_samples(0.02, 0.9, "hoeffding_model", num_next_states=1, num_pairs=1) == (
        required_samples(0.02, 0.9, "hoeffding")
    )


def test_l1_constant_stable_for_many_states():
    # 2^2000 overflows a float; the log form does not.
    c = pac.bound_constant(0.95, "l1_row", num_next_states=2000)
    assert c == pytest.approx(2 * (2000 * math.log(2) - math.log(0.05)), rel=1e-12)


@pytest.mark.parametrize("bound", pac.BOUNDS)
def test_halfwidth_inverts_required_samples(bound):
    kwargs = {"num_next_states": 7, "num_pairs": 30}
    for alpha in (0.003, 0.01, 0.05, 0.2, 0.5):
        for delta in (0.5, 0.9, 0.95, 0.999):
            n = required_samples(alpha, delta, bound, **kwargs)
            assert confidence_halfwidth(n, delta, bound, **kwargs) <= alpha
            if n > 1:
                assert confidence_halfwidth(n - 1, delta, bound, **kwargs) > alpha


def test_halfwidth_vectorised_and_zero_is_inf():
    w = np.array([[0, 1], [100, 73778]])
    half = confidence_halfwidth(w, 0.95)
    assert half.shape == (2, 2)
    assert np.isinf(half[0, 0])
    np.testing.assert_allclose(half[1, 0], math.sqrt(-2 * math.log(0.025) / 100))
    assert half[1, 1] <= 0.01
    # 73777 (the paper's printed count) is just short of alpha = 0.01
    assert confidence_halfwidth(PAPER_PRINTED_SAMPLES, 0.95) > 0.01


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: required_samples(0.0, 0.95), "alpha"),
        (lambda: required_samples(1.0, 0.95), "alpha"),
        (lambda: required_samples(0.01, 1.0), "delta"),
        (lambda: required_samples(0.01, 0.0), "delta"),
        (lambda: required_samples(0.01, -0.5), "delta"),
        (lambda: required_samples(0.01, 0.95, "nope"), "bound"),
        (lambda: required_samples(0.01, 0.95, "hoeffding_row"), "num_next_states"),
        (lambda: required_samples(0.01, 0.95, "hoeffding_model", num_next_states=3), "num_pairs"),
        (lambda: required_samples(0.1, 0.95, "l1_row", num_next_states=1), "num_next_states"),
        (lambda: confidence_halfwidth([-1, 3], 0.95), "non-negative"),
        (lambda: confidence_halfwidth([1.5], 0.95), "integers"),
    ],
)
def test_bad_bound_inputs(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# ---------------------------------------------------------------------------- counting


def test_count_transitions_by_hand_with_mask():
    states = np.array([[0, 1, 1, 2, 0], [2, 2, 0, 7, 99]])
    actions = np.array([[0, 1, 1, 0, 5], [1, 1, 0, 0, 0]])
    # seq 1: frame 3 masked (dropout, an arbitrary fill value 7), frame 4 padding (99).
    mask = np.array([[True] * 5, [True, True, True, False, False]])
    counts = np.asarray(count_transitions(states, actions, 3, 2, mask))
    expected = np.zeros((2, 3, 3), int)
    expected[0, 0, 1] += 1  # seq 0: 0 -a0-> 1
    expected[1, 1, 1] += 1  #        1 -a1-> 1
    expected[1, 1, 2] += 1  #        1 -a1-> 2
    expected[0, 2, 0] += 1  #        2 -a0-> 0
    expected[1, 2, 2] += 1  # seq 1: 2 -a1-> 2
    expected[1, 2, 0] += 1  #        2 -a1-> 0; 0 -> 7 and 7 -> 99 touch masked frames
    np.testing.assert_array_equal(counts, expected)
    # actions of length T-1 and a single 1-D sequence give sequence 0's counts
    seq0 = expected.copy()
    seq0[1, 2, 2] -= 1
    seq0[1, 2, 0] -= 1
    np.testing.assert_array_equal(np.asarray(count_transitions(states[:1], actions[:1, :4], 3, 2)),
                                  seq0)
    np.testing.assert_array_equal(np.asarray(count_transitions(states[0], actions[0], 3, 2)), seq0)


def test_count_transitions_interior_gap_breaks_chain():
    states = np.array([[0, 1, 0, 1]])
    actions = np.zeros((1, 4), int)
    mask = np.array([[True, False, True, True]])
    counts = np.asarray(count_transitions(states, actions, 2, 1, mask))
    assert counts.sum() == 1 and counts[0, 0, 1] == 1


@pytest.mark.parametrize(
    "states, actions, mask, error, match",
    [
        (np.array([[0, 3]]), np.array([[0, 0]]), None, ValueError,
         r"states\[0, 1\] = 3.*sequence 0, step 1"),
        (np.array([[0, 1], [1, 0]]), np.array([[0, 0], [2, 0]]), None, ValueError,
         r"actions\[1, 0\] = 2.*sequence 1, step 0"),
        (np.array([[0, 1]]), np.array([[0, 0, 0]]), None, ValueError, "actions must have shape"),
        (np.array([[0, 1]]), np.array([[0, 0]]), np.array([[1, 1]]), TypeError,
         "mask must be bool"),
        (np.array([[0.0, 1.0]]), np.array([[0, 0]]), None, TypeError, "states must be integers"),
    ],
)
def test_count_transitions_errors(states, actions, mask, error, match):
    with pytest.raises(error, match=match):
        count_transitions(states, actions, 3, 2, mask)


def test_out_of_range_values_at_masked_frames_are_ignored():
    states = np.array([[0, 1, -1]])
    counts = count_transitions(states, np.array([[0, 9, 9]]), 2, 1, np.array([[1, 1, 0]], bool))
    assert int(np.asarray(counts).sum()) == 1


def test_product_index_roundtrip():
    human, lane, env = np.meshgrid(np.arange(6), np.arange(5), np.arange(2), indexing="ij")
    s = product_index(human, lane, env, 5, 2)
    np.testing.assert_array_equal(np.sort(s.ravel()), np.arange(60))
    assert product_index(1, 2, 1, 5, 2) == (1 * 5 + 2) * 2 + 1
    back = split_index(s, 5, 2)
    for got, want in zip(back, (human, lane, env)):
        np.testing.assert_array_equal(got, want)


# --------------------------------------------------------------------------- estimation


def test_estimate_transitions_reports_unvisited():
    counts = np.zeros((2, 3, 3), int)
    counts[0, 0] = [1, 3, 0]
    counts[1, 2] = [0, 0, 5]
    est = estimate_transitions(counts)
    np.testing.assert_allclose(est.T_hat[0, 0], [0.25, 0.75, 0.0])
    np.testing.assert_allclose(est.T_hat[1, 2], [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(est.visits, [[4, 0, 0], [0, 0, 5]])
    np.testing.assert_array_equal(est.unvisited, [[False, True, True], [True, True, False]])
    assert np.all(np.isnan(est.T_hat[est.unvisited]))
    assert not np.any(np.isnan(est.T_hat[~est.unvisited]))


def test_estimate_transitions_with_prior_is_opt_in():
    counts = np.zeros((1, 2, 2), int)
    counts[0, 0] = [3, 1]
    est = estimate_transitions(counts, prior=1.0)
    np.testing.assert_allclose(est.T_hat[0, 0], [4 / 6, 2 / 6])
    np.testing.assert_allclose(est.T_hat[0, 1], [0.5, 0.5])
    np.testing.assert_array_equal(est.unvisited, [[False, True]])


@pytest.mark.parametrize(
    "counts, kwargs, match",
    [
        (-np.ones((1, 2, 2), int), {}, "non-negative"),
        (np.full((1, 2, 2), 0.5), {}, "integers"),
        (np.ones((2, 3)), {}, "shape"),
        (np.ones((1, 2, 3), int), {}, "shape"),
        (np.ones((1, 2, 2), int), {"prior": -1.0}, "prior"),
        (np.ones((1, 2, 2), int), {"prior": np.ones(3)}, "broadcast"),
    ],
)
def test_estimate_transitions_errors(counts, kwargs, match):
    with pytest.raises(ValueError, match=match):
        estimate_transitions(counts, **kwargs)


# ---------------------------------------------------------------------------- Problem 1


def test_plan_samples_by_hand():
    # S = 2 states, A = 1 action, H = 2, Rmax = 1, epsilon = 0.8, delta = 0.9
    counts = np.array([[[100, 0], [10, 20]]])
    plan = plan_samples(counts, 2, 1.0, 0.9, 0.8)
    alpha = 0.8 / (2 * 2**2 * 2 * 1.0)  # 0.05
    assert plan.alpha == pytest.approx(alpha)
    paper = math.ceil(-2 / alpha**2 * math.log(0.05))
    hoeff = math.ceil(math.log(2 / 0.1) / (2 * alpha**2))
    model = math.ceil(math.log(2 * 2 * 2 / 0.1) / (2 * alpha**2))
    assert plan.required["paper"] == paper
    assert plan.required["hoeffding"] == hoeff
    assert plan.required["hoeffding_model"] == model
    np.testing.assert_array_equal(plan.missing["paper"], [[paper - 100, paper - 30]])
    assert plan.total_missing["hoeffding"] == 2 * hoeff - 130
    # simulation lemma: loss <= Rmax H (H-1) max L1 => radius 0.8 / 2 = 0.4
    assert plan.l1_radius == pytest.approx(0.4)
    l1 = math.ceil(2 / 0.4**2 * math.log((2**2 - 2) * 2 / 0.1))
    assert plan.required["l1_model"] == l1
    assert plan.required["l1_model"] < plan.required["hoeffding_model"]
    assert set(plan.statements) == set(pac.BOUNDS)


def test_plan_and_certify_are_consistent():
    rng = np.random.default_rng(0)
    counts = rng.integers(0, 5, size=(2, 4, 4))
    plan = plan_samples(counts, 3, 2.0, 0.95, 0.3)
    for bound in pac.BOUNDS:
        topped_up = counts.copy()
        topped_up[..., 0] += plan.missing[bound]
        cert = certified_epsilon(topped_up, 3, 2.0, 0.95, bound=bound)
        assert cert.epsilon[bound] <= 0.3 * (1 + 1e-12)
        short = topped_up.copy()
        a, s = np.unravel_index(np.argmin(topped_up.sum(-1)), topped_up.shape[:2])
        short[a, s, 0] -= 1  # one sample fewer at the least visited pair
        if short[a, s].sum() < plan.required[bound]:
            assert certified_epsilon(short, 3, 2.0, 0.95, bound=bound).epsilon[bound] > 0.3


def test_certified_epsilon_by_hand_and_unvisited():
    counts = np.array([[[400, 0], [50, 50]]])
    cert = certified_epsilon(counts, 2, 1.0, 0.95, bound=("hoeffding", "l1_model"))
    alpha = math.sqrt(math.log(2 / 0.05) / (2 * 100))
    assert cert.worst["hoeffding"] == pytest.approx(alpha)
    assert cert.worst_pair["hoeffding"] == (0, 1)
    assert cert.epsilon["hoeffding"] == pytest.approx(2 * 4 * 2 * alpha)
    radius = math.sqrt(2 / 100 * math.log(2 * 2 / 0.05))
    assert cert.epsilon["l1_model"] == pytest.approx(2 * 1 * radius)
    counts[0, 1] = 0
    assert math.isinf(certified_epsilon(counts, 2, 1.0, 0.95).epsilon["paper"])


@pytest.mark.parametrize(
    "args, match",
    [
        ((np.ones((1, 2, 2), int), 0, 1.0, 0.95, 0.1), "horizon"),
        ((np.ones((1, 2, 2), int), 2, 0.0, 0.95, 0.1), "reward_max"),
        ((np.ones((1, 2, 2), int), 2, 1.0, 1.5, 0.1), "delta"),
        ((np.ones((1, 2, 2), int), 2, 1.0, 0.95, -0.1), "epsilon"),
        ((-np.ones((1, 2, 2), int), 2, 1.0, 0.95, 0.1), "non-negative"),
        ((np.ones((2, 2), int), 2, 1.0, 0.95, 0.1), "shape"),
    ],
)
def test_problem1_errors(args, match):
    with pytest.raises(ValueError, match=match):
        plan_samples(*args)


@pytest.mark.slow
def test_hoeffding_row_coverage_holds():
    """Union-bound intervals must cover a whole row with frequency >= delta (statistically)."""
    rng = np.random.default_rng(1)
    p = np.array([0.02, 0.03, 0.05, 0.08, 0.12, 0.7])
    n, reps, delta = 2000, 20000, 0.9
    half = confidence_halfwidth(n, delta, "hoeffding_row", num_next_states=6)
    err = np.abs(rng.multinomial(n, p, size=reps) / n - p)
    covered = np.mean(np.all(err <= half, axis=1))
    assert covered >= delta - 4 * math.sqrt(delta * (1 - delta) / reps)


def test_chernoff_experiment_tiny(tmp_path):
    from experiments import chernoff_73777

    out = chernoff_73777.run(scale="tiny", seed=0, out_dir=tmp_path)
    assert out["formula_samples"] == 73778 and out["paper_samples"] == 73777
    assert out["hoeffding_samples"] == 18445 and out["num_samples"] == 73777
    assert out["max_abs_error"] < 0.01
    assert set(out["coverage"]) >= {"paper", "hoeffding", "hoeffding_row"}
    assert (tmp_path / "chernoff_73777.png").exists()
    assert (tmp_path / "chernoff_73777.json").exists()


def test_transition_confidence_set_joint_coverage_and_tightness():
    from inference.pac import transition_confidence_set

    rng = np.random.default_rng(0)
    A, S, delta, reps = 2, 5, 0.9, 400
    T = rng.dirichlet(np.full(S, 0.3), size=(A, S))
    T[0, 0] = np.eye(S)[0]  # a deterministic row: entries exactly 0 and 1
    visits = rng.integers(0, 200, size=(A, S))
    visits[1, 2] = 0  # an unvisited row
    covered = {"clopper-pearson": 0, "hoeffding": 0}
    for _ in range(reps):
        counts = np.stack([[rng.multinomial(visits[a, s], T[a, s]) for s in range(S)]
                           for a in range(A)])
        for method in covered:
            box = transition_confidence_set(counts, delta, method=method)
            covered[method] += bool(np.all((box.lower <= T) & (T <= box.upper)))
    for method, hits in covered.items():
        # Bonferroni is conservative: joint coverage must reach delta (binomial 4-sigma slack).
        assert hits / reps >= delta - 4 * np.sqrt(delta * (1 - delta) / reps), method
    cp = transition_confidence_set(counts, delta)
    hf = transition_confidence_set(counts, delta, method="hoeffding")
    assert np.all(cp.lower[1, 2] == 0) and np.all(cp.upper[1, 2] == 1)
    visited = visits > 0
    # Near 0 the exact interval is much narrower than Hoeffding's.
    zero = (counts == 0) & visited[..., None]
    assert np.all((cp.upper - cp.lower)[zero] < (hf.upper - hf.lower)[zero])
    with pytest.raises(ValueError, match="delta"):
        transition_confidence_set(counts, 1.5)
