"""The point-based solver's belief set and bounds (inference/planning/point_based.py)."""

import itertools

import jax
import numpy as np
import pytest

from inference.planning import (
    evaluate_controller,
    evaluate_graph,
    evaluate_policy,
    fast_informed_bound,
    optimal_policy,
    optimal_value,
    random_perturbation,
)
from inference.planning.point_based import DEDUP_TOL, reachable_states
from models import driving
from models.pomdp import POMDP
from tests.problems import random_pomdp, tiger


def _sparse_pomdp(rng, S=6, A=2, O=2):
    """A random POMDP whose transitions and b0 have zeros, so some states are unreachable."""
    T = rng.dirichlet(np.ones(S), (A, S)) * (rng.random((A, S, S)) < 0.3)
    T[:, np.arange(S), np.arange(S)] += 0.1  # every row keeps some mass
    T /= T.sum(axis=-1, keepdims=True)
    b0 = np.zeros(S)
    b0[:2] = [0.3, 0.7]
    return POMDP(T=T, E=rng.dirichlet(np.ones(O), S), R=rng.normal(size=(S, A)), b0=b0)


def _reachable_by_sequences(m, H):
    """States with positive probability at some stage 1..H under some action sequence."""
    found = set(np.flatnonzero(m.b0 > 0))
    for t in range(1, H):
        for seq in itertools.product(range(m.num_actions), repeat=t):
            b = m.b0
            for a in seq:
                b = b @ m.T[a]
            found |= set(np.flatnonzero(b > 0))
    return sorted(found)


def _driver(C):
    return driving.decision_pomdp(C)


NOISY_C = np.full((6, 6), 0.04) + 0.76 * np.eye(6)  # 0.8 on the diagonal, rows sum to 1


@pytest.mark.parametrize("H", [2, 3, 4])
def test_belief_set_holds_reachable_corners_without_duplicates(H, x64):
    m = _sparse_pomdp(np.random.default_rng(H))
    want = _reachable_by_sequences(m, H)
    assert reachable_states(m, H).tolist() == want
    for search in (False, True):
        plan = optimal_policy(m, H, "point_based", num_beliefs=16, search=search)
        B = plan.info["beliefs"]
        for s in want:  # the corners of b0's support are among them
            assert np.abs(B - np.eye(m.num_states)[s]).sum(axis=1).min() < DEDUP_TOL, s
        dist = np.abs(B[:, None] - B[None]).sum(axis=-1)
        assert dist[np.triu_indices(B.shape[0], 1)].min() >= DEDUP_TOL
        assert plan.info["num_beliefs"] == B.shape[0]


@pytest.mark.parametrize("convention", ["observe_first", "act_first"])
def test_search_bounds_bracket_the_exact_optimum(convention, x64):
    """lower <= exact optimum (alpha-vector DP) <= upper <= fast informed bound, on Tiger and
    random instances; the lower bound is the exact value of the returned plan (as a tree, a
    controller and a policy graph)."""
    rng = np.random.default_rng(12)
    problems = [(tiger(), 5, 1.0), (tiger(), 4, 0.95)]
    problems += [(random_pomdp(rng, 4, 3, 2, i % 2 == 1), 4, 0.9 + 0.05 * i) for i in range(3)]
    problems += [(random_pomdp(np.random.default_rng(6), 5, 3, 3, True), 4, 0.9)]
    for m, H, discount in problems:
        exact = optimal_value(m, H, discount, convention=convention)
        plan = optimal_policy(m, H, "point_based", discount=discount, convention=convention,
                              num_beliefs=16, key=jax.random.PRNGKey(3))
        tol = 1e-9 * max(1.0, abs(exact))
        assert plan.value <= exact + tol <= plan.upper + 2 * tol, (plan.value, exact, plan.upper)
        assert plan.upper <= plan.info["fast_informed_bound"] + tol
        assert fast_informed_bound(m, H, discount=discount, convention=convention) >= exact - tol
        v = float(evaluate_policy(m, plan.tree, discount=discount, convention=convention))
        assert abs(v - plan.value) < 1e-9 * max(1.0, abs(v))
        assert abs(evaluate_controller(m, plan.policy, discount=discount) - plan.value) < 1e-9
        assert abs(evaluate_graph(m, plan.policy, discount=discount) - plan.value) < 1e-9


def test_search_is_deterministic_for_a_key():
    m = _driver(NOISY_C)
    plans = [optimal_policy(m, 3, "point_based", num_beliefs=32, key=5) for _ in range(2)]
    assert plans[0].value == plans[1].value and plans[0].upper == plans[1].upper
    np.testing.assert_array_equal(plans[0].info["beliefs"], plans[1].info["beliefs"])


@pytest.mark.parametrize("noisy", [False, True])
def test_driver_gap_and_lower_bound_beat_other_plans(noisy):
    """True driver model (H = 5 here; H = 8 is in benchmarks/bench_planning.py): the gap
    closes below 1% and the lower bound is at least the true value of the random-belief-set
    plan and of a plan made on a perturbed model."""
    H = 5
    m = _driver(NOISY_C if noisy else np.eye(6))
    plan = optimal_policy(m, H, "point_based", num_beliefs=64)
    assert (plan.upper - plan.value) / abs(plan.upper) < 0.01
    old = optimal_policy(m, H, "point_based", num_beliefs=128, search=False)
    T_bar = np.asarray(random_perturbation(jax.random.PRNGKey(2), m.T, 0.05, "uniform"))
    other = optimal_policy(POMDP(T=T_bar, E=m.E, R=m.R, b0=m.b0), H, "point_based",
                           num_beliefs=64, gap_tol=0.05)  # dense T_bar: a looser tolerance
    tol = 1e-6
    assert plan.value >= evaluate_graph(m, old.policy) - tol
    assert plan.value >= evaluate_graph(m, other.policy) - tol
    assert evaluate_graph(m, other.policy) <= plan.upper + tol


def test_bad_sizes_and_grid_cells_are_refused():
    from inference.planning import grid_pomdp

    with pytest.raises(TypeError, match="horizon must be an integer"):
        optimal_policy(tiger(), 2.0)
    with pytest.raises(ValueError, match="rounds must be >= 1"):
        optimal_policy(tiger(), 2, "point_based", search=False, rounds=0)
    with pytest.raises(ValueError, match=r"goal = \(1, 10\) is outside the 6 x 10 grid"):
        grid_pomdp(goal=(1, 10))
    with pytest.raises(ValueError, match="also a penalty cell"):
        grid_pomdp(goal=(1, 3))


@pytest.mark.parametrize("case", range(3))
def test_hsvi_trials_and_refreshes_keep_the_bounds(case, x64):
    """With a gap target the seed cannot meet, the search runs its trials (local updates) and
    refreshes (backups merged into every level) and still brackets the exact optimum."""
    m, H, discount = [(tiger(), 5, 1.0),
                      (random_pomdp(np.random.default_rng(6), 5, 3, 3, True), 5, 0.95),
                      (random_pomdp(np.random.default_rng(7), 6, 2, 3, False), 6, 1.0)][case]
    exact = optimal_value(m, H, discount)
    plan = optimal_policy(m, H, "point_based", discount=discount, num_beliefs=4, gap_tol=1e-9,
                          search_rounds=3)
    assert plan.info["trials"] > 0 and plan.info["refreshes"]
    tol = 1e-9 * max(1.0, abs(exact))
    assert plan.value <= exact + tol <= plan.upper + 2 * tol, (plan.value, exact, plan.upper)
    assert abs(evaluate_graph(m, plan.policy, discount=discount) - plan.value) < 1e-9
    assert plan.info["num_beliefs"] == plan.info["beliefs"].shape[0]


def test_sparse_and_dense_sawtooth_points_agree(x64):
    """The level's kernels (points by their support, and dense ones) give the sawtooth of all
    its points, capped by the fast informed bound."""
    from inference.planning.bounds import _sawtooth
    from inference.planning.point_based import _Level

    rng = np.random.default_rng(0)
    S, A = 12, 3
    Q = rng.uniform(1.0, 2.0, (S, A))
    level = _Level(Q, 2)
    level.add_plan(rng.normal(size=S), 0, np.zeros(2, np.int64))
    points, values = [], []
    for size in (2, 3, 4, 8, 12, 3, 9):  # S // 3 = 4: the first three are kept sparse
        b = np.zeros(S)
        b[rng.choice(S, size, replace=False)] = rng.dirichlet(np.ones(size))
        u = 0.5 * float(b @ Q.max(axis=1))
        assert level.add_point(b, u) is not None
        points.append(b)
        values.append(u)
    assert [g.m for g in level.groups] == [4, 3]
    X = rng.random((5, S)) * (rng.random((5, S)) < 0.7)
    X[0] = points[1]  # at a point: its value
    want = np.minimum(_sawtooth(X, np.array(points), np.array(values), level.c, np),
                      (X @ Q).max(axis=1))
    np.testing.assert_allclose(level.values(X)[0], want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(level.values(X[:1])[0][0], values[1], rtol=1e-12)
    np.testing.assert_allclose([level.upper_np(x) for x in X], want, rtol=1e-12, atol=1e-12)
