import itertools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog

from inference.planning import fast_informed_bound, optimal_policy, robust
from inference.planning.robust import (
    PolicyGraph,
    complete_branches,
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


# ---------------------------------------------------------------------------------------------
# Float64 with outward rounding
# ---------------------------------------------------------------------------------------------
def random_graph(rng, A, O, H, width=3):
    """A random observe-first policy graph with `width` nodes per stage."""
    return PolicyGraph(rng.integers(0, width, size=O),
                       tuple(rng.integers(0, A, size=width) for _ in range(H)),
                       tuple(rng.integers(0, width, size=(width, O)) for _ in range(H - 1)))


def mdp_value(T, R, b0, H):
    """Fully observed MDP's optimal H-step value at b0, numpy float64."""
    V = R.max(axis=1)
    for _ in range(H - 1):
        V = (R + np.einsum("ast,t->sa", T, V)).max(axis=1)
    return float(b0 @ V)


@pytest.mark.parametrize("x64_inputs", [True, False])
def test_robust_value_is_float64_and_rounded_outward(x64_inputs):
    """Point sets: the bracket is the exact value to float64 accuracy, and strictly around it
    (lower decreased, upper increased), whatever the global x64 flag and the inputs' dtype."""
    rng = np.random.default_rng(21)
    S, A, O, H = 6, 3, 4, 6
    T, E, R, b0 = random_model(rng, S, A, O)
    R = 7.0 * R
    dtype = np.float64 if x64_inputs else np.float32
    T, E, R, b0 = (np.asarray(x, dtype) for x in (T, E, R, b0))
    for seed in range(3):
        graph = random_graph(np.random.default_rng(seed), A, O, H)
        exact = policy_graph_value(graph, T, E, R, b0)  # float64 numpy on the same numbers
        with jax.enable_x64(x64_inputs):
            lower = robust_policy_value(graph, T, T, E, E, R, b0)
            upper = robust_policy_value(graph, T, T, E, E, R, b0, maximise=True)
        assert lower < exact < upper
        assert exact - lower < 1e-10 and upper - exact < 1e-10
        assert upper - lower < 1e-12 * H * np.abs(R).max() * (S + O) * H


def test_optimistic_bound_is_float64_and_rounded_up():
    rng = np.random.default_rng(22)
    T, _, R, b0 = random_model(rng, 8, 3, 2)
    R = 5.0 * R
    exact = mdp_value(T, R, b0, 7)
    with jax.enable_x64(False):
        bound = optimistic_value_bound(T.astype(np.float32), T.astype(np.float32), R, b0, 7)
    exact32 = mdp_value(T.astype(np.float32).astype(np.float64), R, b0, 7)
    assert exact32 < bound < exact32 + 1e-10
    assert abs(exact - exact32) < 1e-5  # the float32 cast of T only
    assert exact < optimistic_value_bound(T, T, R, b0, 7) < exact + 1e-10


# ---------------------------------------------------------------------------------------------
# Branch completion
# ---------------------------------------------------------------------------------------------
def sparse_model(rng, S, A, O, support_t=2, support_e=1):
    """A learned model with zeros (as count estimates have): few successors, few observations."""
    T = np.zeros((A, S, S))
    for a, s in itertools.product(range(A), range(S)):
        cols = rng.choice(S, size=support_t, replace=False)
        T[a, s, cols] = random_stochastic(rng, support_t)
    E = np.zeros((S, O))
    for s in range(S):
        cols = rng.choice(O, size=support_e, replace=False)
        E[s, cols] = random_stochastic(rng, support_e)
    b0 = np.zeros(S)
    b0[rng.choice(S, size=max(1, S // 2), replace=False)] = 1.0
    return T, E, rng.uniform(-1, 1, size=(S, A)), b0 / b0.sum()


def boxes(T, E, alpha, beta):
    return (np.clip(T - alpha, 0, 1), np.clip(T + alpha, 0, 1),
            np.clip(E - beta, 0, 1), np.clip(E + beta, 0, 1))


def random_vertex(rng, lo, hi):
    """A random vertex of {lo <= x <= hi, sum x = 1} per row: the greedy fill in random order."""
    x = lo.copy()
    for idx in np.ndindex(lo.shape[:-1]):
        rest = 1.0 - x[idx].sum()
        for i in rng.permutation(lo.shape[-1]):
            add = min(rest, hi[idx][i] - lo[idx][i])
            x[idx + (i,)] += add
            rest -= add
    return x


def models_in_set(rng, T_lo, T_hi, E_lo, E_hi, n):
    """Vertices of the sets and random mixtures of two vertices."""
    for i in range(n):
        T2, E2 = random_vertex(rng, T_lo, T_hi), random_vertex(rng, E_lo, E_hi)
        if i % 2:
            lam = rng.uniform()
            T2 = lam * T2 + (1 - lam) * random_vertex(rng, T_lo, T_hi)
            E2 = lam * E2 + (1 - lam) * random_vertex(rng, E_lo, E_hi)
        yield T2, E2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_completed_branches_keep_the_model_value_and_raise_the_lower_value(seed):
    rng = np.random.default_rng(100 + seed)
    S, A, O, H = 4, 2, 3, 3
    T, E, R, b0 = sparse_model(rng, S, A, O)
    sets = boxes(T, E, 0.1, 0.05)
    plan = optimal_policy(POMDP(T=T, E=E, R=R, b0=b0), H, "point_based", num_beliefs=16)
    graph = policy_graph_from_alpha_policy(plan.policy)
    completed = complete_branches(graph, *sets, R, b0, model=(T, E))
    assert [len(a) for a in completed.actions] == [len(a) for a in graph.actions]
    for a, b in zip(completed.actions, graph.actions):
        np.testing.assert_array_equal(a, b)
    # (a) same value on the learned model; (b) robust lower value at least the original's.
    np.testing.assert_allclose(policy_graph_value(completed, T, E, R, b0),
                               policy_graph_value(graph, T, E, R, b0), atol=1e-10)
    lower = robust_policy_value(completed, *sets, R, b0)
    assert lower >= robust_policy_value(graph, *sets, R, b0)
    # (d) the bracket still holds on models inside the sets.
    upper = robust_policy_value(completed, *sets, R, b0, maximise=True)
    for T2, E2 in models_in_set(rng, *sets, 30):
        assert lower <= policy_graph_value(completed, T2, E2, R, b0) <= upper


def test_completion_rewires_an_unreached_branch_away_from_a_bad_node():
    """Learned model: state 0 stays put and always shows o0, so o1 is never seen; the graph
    sends o1 to node 0 (action 0, reward -1 in state 1). In the sets the state may move to 1,
    where o1 is seen: node 1 (action 1) is then the robust choice."""
    T = np.array([[[1.0, 0.0], [0.0, 1.0]]] * 2)
    E = np.eye(2)
    R = np.array([[1.0, 0.0], [-1.0, 1.0]])
    b0 = np.array([1.0, 0.0])
    graph = PolicyGraph(np.array([0, 0]), (np.array([0]), np.array([0, 1])),
                        (np.array([[0, 0]]),))
    sets = boxes(T, E, 0.2, 0.05)
    completed = complete_branches(graph, *sets, R, b0, model=(T, E))
    np.testing.assert_array_equal(completed.successors[0], [[0, 1]])
    np.testing.assert_array_equal(completed.start, graph.start)
    assert policy_graph_value(completed, T, E, R, b0) == policy_graph_value(graph, T, E, R, b0)
    before = robust_policy_value(graph, *sets, R, b0)
    after = robust_policy_value(completed, *sets, R, b0)
    assert after > before + 0.1
    rng = np.random.default_rng(0)
    upper = robust_policy_value(completed, *sets, R, b0, maximise=True)
    for T2, E2 in models_in_set(rng, *sets, 20):
        assert after <= policy_graph_value(completed, T2, E2, R, b0) <= upper


def test_completion_rejects_a_wrong_model():
    rng = np.random.default_rng(0)
    T, E, R, b0 = random_model(rng)
    graph = policy_graph_from_tree((np.zeros(2, int), np.zeros((2, 2), int)))
    with pytest.raises(ValueError, match="model must be"):
        complete_branches(graph, T, T, E, E, R, b0, model=(T[0], E))


# ---------------------------------------------------------------------------------------------
# The robust fast informed bound
# ---------------------------------------------------------------------------------------------
@pytest.fixture(params=["enumerated", "split"])
def fib_path(request, monkeypatch):
    """Run a test on both robust FIB backups (the split one by forbidding the enumeration)."""
    if request.param == "split":
        monkeypatch.setattr(robust, "_MAX_ASSIGNMENTS", 0)
        robust._optimistic_jit.clear_cache()
    yield request.param
    robust._optimistic_jit.clear_cache()


def test_fib_bound_on_point_sets_is_the_fast_informed_bound(fib_path):
    rng = np.random.default_rng(31)
    for S, A, O, H in [(3, 2, 2, 3), (5, 3, 3, 4), (6, 2, 4, 5)]:
        T, E, R, b0 = random_model(rng, S, A, O)
        fib = fast_informed_bound(POMDP(T=T, E=E, R=R, b0=b0), H)
        bound = optimistic_value_bound(T, T, R, b0, H, E_lo=E, E_hi=E)
        assert fib <= bound < fib + 1e-10


@pytest.mark.parametrize("S, H", [(2, 2), (2, 3), (3, 2), (3, 3)])
def test_fib_bound_dominates_the_optimum_of_models_in_the_set(fib_path, S, H):
    rng = np.random.default_rng(40 + 10 * S + H)
    A, O = 2, 2
    for _ in range(2):
        T, E, R, b0 = random_model(rng, S, A, O)
        sets = boxes(T, E, 0.1, 0.1)
        bound = optimistic_value_bound(sets[0], sets[1], R, b0, H, E_lo=sets[2], E_hi=sets[3])
        for T2, E2 in models_in_set(rng, *sets, 6):
            best = optimal_policy(POMDP(T=T2, E=E2, R=R, b0=b0), H, "exact").value
            assert best <= bound


def test_fib_bound_is_below_the_mdp_bound_and_tighter_when_enumerated():
    rng = np.random.default_rng(50)
    strict = 0
    for _ in range(10):
        T, E, R, b0 = random_model(rng, 4, 2, 3)
        sets = boxes(T, E, 0.05, 0.05)
        mdp = optimistic_value_bound(sets[0], sets[1], R, b0, 4)
        enumerated = optimistic_value_bound(sets[0], sets[1], R, b0, 4, E_lo=sets[2],
                                            E_hi=sets[3])
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(robust, "_MAX_ASSIGNMENTS", 0)
            robust._optimistic_jit.clear_cache()
            split = optimistic_value_bound(sets[0], sets[1], R, b0, 4, E_lo=sets[2],
                                           E_hi=sets[3])
        robust._optimistic_jit.clear_cache()
        assert enumerated <= split + 1e-12
        strict += enumerated < mdp - 1e-6
    assert strict >= 5


def test_fib_bound_needs_both_ends():
    rng = np.random.default_rng(0)
    T, E, R, b0 = random_model(rng)
    with pytest.raises(ValueError, match="both"):
        optimistic_value_bound(T, T, R, b0, 2, E_lo=E)
