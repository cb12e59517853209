import itertools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog

from inference.planning import optimal_policy
from inference.planning.robust import (
    PolicyGraph,
    interval_extreme,
    optimistic_value_bound,
    policy_graph_from_alpha_policy,
    policy_graph_from_tree,
    policy_graph_value,
    robust_policy_value,
)
from models.pomdp import POMDP


@pytest.fixture(autouse=True)
def _float64(x64):
    """This module's checks are exact."""


def random_stochastic(rng, *shape):
    x = rng.gamma(1.0, size=shape)
    return x / x.sum(-1, keepdims=True)


def random_model(rng, S=3, A=2, O=2):
    return (
        random_stochastic(rng, A, S, S),
        random_stochastic(rng, S, O),
        rng.uniform(-1, 1, size=(S, A)),
        random_stochastic(rng, S),
    )


def brute_force_tree_value(acts, T, E, R, b0):
    """Sum over every state-observation sequence (paper's observe-then-act convention)."""
    H = len(acts)
    S, O = E.shape
    total = 0.0
    for states in itertools.product(range(S), repeat=H):
        for obs in itertools.product(range(O), repeat=H):
            p = b0[states[0]]
            reward = 0.0
            for t in range(H):
                p *= E[states[t], obs[t]]
                a = acts[t][obs[: t + 1]]
                reward += R[states[t], a]
                if t + 1 < H:
                    p *= T[a, states[t], states[t + 1]]
            total += p * reward
    return total


def all_trees(A, O, H):
    shapes = [(O,) * (t + 1) for t in range(H)]
    sizes = [int(np.prod(s)) for s in shapes]
    for flat in itertools.product(range(A), repeat=sum(sizes)):
        out, i = [], 0
        for shape, size in zip(shapes, sizes):
            out.append(np.array(flat[i : i + size]).reshape(shape))
            i += size
        yield tuple(out)


def test_interval_extreme_matches_linear_programming():
    rng = np.random.default_rng(0)
    for _ in range(40):
        n = rng.integers(2, 7)
        centre = random_stochastic(rng, n)
        width = rng.uniform(0, 0.3, size=n)
        lo, hi = np.clip(centre - width, 0, 1), np.clip(centre + width, 0, 1)
        v = rng.normal(size=n)
        for maximise in (False, True):
            sign = -1.0 if maximise else 1.0
            res = linprog(sign * v, A_eq=np.ones((1, n)), b_eq=[1.0], bounds=list(zip(lo, hi)))
            got = float(interval_extreme(lo, hi, v, maximise=maximise))
            np.testing.assert_allclose(got, sign * res.fun, atol=1e-9)


@pytest.mark.parametrize("H", [1, 2, 3])
def test_graph_value_of_a_tree_matches_brute_force(H):
    rng = np.random.default_rng(H)
    T, E, R, b0 = random_model(rng, S=3, A=2, O=2)
    for _ in range(5):
        acts = tuple(rng.integers(0, 2, size=(2,) * (t + 1)) for t in range(H))
        graph = policy_graph_from_tree(acts)
        np.testing.assert_allclose(
            policy_graph_value(graph, T, E, R, b0), brute_force_tree_value(acts, T, E, R, b0),
            atol=1e-10,
        )


def test_robust_bounds_bracket_every_model_in_the_set():
    rng = np.random.default_rng(7)
    S, A, O, H = 3, 2, 2, 3
    T, E, R, b0 = random_model(rng, S, A, O)
    alpha, beta = 0.05, 0.03
    T_lo, T_hi = np.clip(T - alpha, 0, 1), np.clip(T + alpha, 0, 1)
    E_lo, E_hi = np.clip(E - beta, 0, 1), np.clip(E + beta, 0, 1)
    acts = tuple(rng.integers(0, A, size=(O,) * (t + 1)) for t in range(H))
    graph = policy_graph_from_tree(acts)
    lower = robust_policy_value(graph, T_lo, T_hi, E_lo, E_hi, R, b0)
    upper = robust_policy_value(graph, T_lo, T_hi, E_lo, E_hi, R, b0, maximise=True)
    assert lower < policy_graph_value(graph, T, E, R, b0) < upper
    # Models drawn inside the boxes (mix of the centre and a random stochastic matrix).
    for _ in range(50):
        lam_t = min(1.0, alpha / 1.0) * rng.uniform()
        lam_e = min(1.0, beta / 1.0) * rng.uniform()
        T2 = (1 - lam_t) * T + lam_t * random_stochastic(rng, A, S, S)
        E2 = (1 - lam_e) * E + lam_e * random_stochastic(rng, S, O)
        assert np.all(T2 >= T_lo - 1e-12) and np.all(T2 <= T_hi + 1e-12)
        value = policy_graph_value(graph, T2, E2, R, b0)
        assert lower - 1e-10 <= value <= upper + 1e-10


def test_optimistic_bound_dominates_the_optimal_value():
    rng = np.random.default_rng(3)
    S, A, O, H = 2, 2, 2, 3
    T, E, R, b0 = random_model(rng, S, A, O)
    best = max(brute_force_tree_value(acts, T, E, R, b0) for acts in all_trees(A, O, H))
    alpha = 0.05
    bound = optimistic_value_bound(np.clip(T - alpha, 0, 1), np.clip(T + alpha, 0, 1), R, b0, H)
    exact_mdp = optimistic_value_bound(T, T, R, b0, H)
    assert best <= exact_mdp + 1e-10 <= bound + 1e-10


def test_bad_graph_is_rejected():
    rng = np.random.default_rng(0)
    T, E, R, b0 = random_model(rng)
    graph = PolicyGraph(np.array([0, 0]), (np.array([0]), np.array([5])), (np.zeros((1, 2), int),))
    with pytest.raises(ValueError, match="actions\\[1\\]"):
        policy_graph_value(graph, T, E, R, b0)
    with pytest.raises(ValueError, match="empty"):
        robust_policy_value(policy_graph_from_tree((np.zeros(2, int),)), T * 0, T * 0, E, E, R, b0)


@pytest.mark.parametrize("method", ["exact", "point_based"])
def test_planner_policy_graph_has_the_planner_value(method):
    """The AlphaPolicy -> PolicyGraph conversion keeps the plan: same exact value."""
    rng = np.random.default_rng(11)
    T, E, R, b0 = random_model(rng, S=3, A=2, O=2)
    pomdp = POMDP(T=T, E=E, R=R, b0=b0)
    plan = optimal_policy(pomdp, 3, method, num_beliefs=16)
    graph = policy_graph_from_alpha_policy(plan.policy)
    np.testing.assert_allclose(policy_graph_value(graph, T, E, R, b0), plan.value, atol=1e-9)


def test_robust_value_runs_under_jit():
    """The core is traceable: jit over the interval sets (and the graph) gives the same value."""
    rng = np.random.default_rng(5)
    T, E, R, b0 = random_model(rng, S=3, A=2, O=2)
    graph = policy_graph_from_tree(tuple(rng.integers(0, 2, size=(2,) * (t + 1)) for t in range(3)))
    args = (np.clip(T - 0.05, 0, 1), np.clip(T + 0.05, 0, 1), np.clip(E - 0.02, 0, 1),
            np.clip(E + 0.02, 0, 1), R, b0)
    jitted = jax.jit(robust_policy_value, static_argnames="maximise")
    for maximise in (False, True):
        want = robust_policy_value(graph, *args, maximise=maximise)
        np.testing.assert_allclose(float(jitted(graph, *args, maximise=maximise)), want,
                                   atol=1e-12)
    grad = jax.grad(lambda lo: robust_policy_value(graph, lo, *args[1:]))(jnp.asarray(args[0]))
    assert grad.shape == T.shape and np.all(np.isfinite(grad))


def test_interval_errors_name_the_entry():
    rng = np.random.default_rng(0)
    T, E, R, b0 = random_model(rng, S=4, A=3, O=2)
    graph = policy_graph_from_tree((np.zeros(2, int),))
    T_lo = T.copy()
    T_lo[2, 1, 3] += 0.5
    with pytest.raises(ValueError, match=re.escape("T_lo[2, 1, 3] > T_hi[2, 1, 3]")):
        robust_policy_value(graph, T_lo, T, E, E, R, b0)
    E_hi = E.copy()
    E_hi[3] = 0.1
    with pytest.raises(ValueError, match=re.escape("empty at row E[3, :]")):
        robust_policy_value(graph, T, T, E * 0, E_hi, R, b0)
