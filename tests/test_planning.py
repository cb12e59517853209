"""inference.planning: exact values, solvers, bounds, beliefs and rollouts."""

import dataclasses
import math
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from inference.planning import (
    belief_update,
    enumerate_policies,
    evaluate_graph,
    evaluate_policies,
    evaluate_policy,
    evaluate_policy_bruteforce,
    exact_alpha_sets,
    num_policies,
    optimal_policy,
    optimal_value,
    policy_graph_from_alpha_policy,
    policy_graph_from_tree,
    rollout,
)
from models.pomdp import POMDP
from models.rng import streams
from tests.problems import random_pomdp, tiger


# ---------------------------------------------------------------------------------------------
# Independent reference: brute-force belief-tree recursion in exact rational arithmetic
# ---------------------------------------------------------------------------------------------
def _tiger_fractions():
    h, l = Fraction(1, 2), Fraction(85, 100)
    T = [[[1, 0], [0, 1]], [[h, h], [h, h]], [[h, h], [h, h]]]
    E = [[[l, 1 - l], [1 - l, l]], [[h, h], [h, h]], [[h, h], [h, h]]]
    R = [[-1, -100, 10], [-1, 10, -100]]
    return T, E, R, (h, h)


def _act_first_value(T, E, R, b, k, gamma, memo):
    """V_k(b) = max_a [ b.R_a + gamma sum_o P(o|b,a) V_{k-1}(b^{a,o}) ], exact Fractions."""
    if k == 0:
        return Fraction(0)
    if (b, k) in memo:
        return memo[b, k]
    S, A, O = len(b), len(R[0]), len(E[0][0])
    best = None
    for a in range(A):
        val = sum(b[s] * R[s][a] for s in range(S))
        for o in range(O):
            unnorm = [sum(b[s] * T[a][s][t] for s in range(S)) * E[a][t][o] for t in range(S)]
            p = sum(unnorm)
            if p > 0:
                nb = tuple(x / p for x in unnorm)
                val += gamma * p * _act_first_value(T, E, R, nb, k - 1, gamma, memo)
        best = val if best is None else max(best, val)
    memo[b, k] = best
    return best


@pytest.mark.parametrize("discount", [Fraction(1), Fraction(19, 20)])
def test_tiger_exact_values(discount, x64):
    T, E, R, b0 = _tiger_fractions()
    m = tiger()
    memo = {}
    for H in range(1, 6):
        ref = _act_first_value(T, E, R, b0, H, discount, memo)
        got = optimal_value(m, H, float(discount), convention="act_first", method="exact")
        assert abs(got - float(ref)) < 1e-9 * max(1.0, abs(float(ref))), (H, got, ref)
        # observe-first: o1 ~ E[listen](.|s1) before the first action
        ref_of = Fraction(0)
        for o in range(2):
            unnorm = tuple(b0[s] * E[0][s][o] for s in range(2))
            p = sum(unnorm)
            ref_of += p * _act_first_value(T, E, R, tuple(x / p for x in unnorm), H, discount,
                                           memo)
        got_of = optimal_value(m, H, float(discount), convention="observe_first")
        assert abs(got_of - float(ref_of)) < 1e-9 * max(1.0, abs(float(ref_of))), H
    if discount == 1:  # pomdp-solve's well-known undiscounted horizon-2 tiger value
        assert math.isclose(float(_act_first_value(T, E, R, b0, 2, discount, memo)), -2.0)


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("convention", ["observe_first", "act_first"])
@pytest.mark.parametrize("action_obs", [False, True])
def test_evaluate_matches_bruteforce(convention, action_obs, x64):
    rng = np.random.default_rng(2)
    m = random_pomdp(rng, S=3, A=3, O=2, action_obs=action_obs)
    m = dataclasses.replace(m, first_obs_action=1)
    for H, discount in [(1, 1.0), (2, 0.9), (3, 1.0), (4, 0.8)]:
        shapes = [(2,) * (t + (convention == "observe_first")) for t in range(H)]
        acts = tuple(rng.integers(0, 3, size=sh) for sh in shapes)
        fast = float(evaluate_policy(m, acts, discount=discount, convention=convention))
        slow = evaluate_policy_bruteforce(m, acts, discount=discount, convention=convention)
        assert abs(fast - slow) < 1e-9, (H, fast, slow)


def test_evaluate_validates_trees():
    m = tiger()
    with pytest.raises(ValueError, match=r"acts\[1\] must have shape"):
        evaluate_policy(m, (np.zeros(2, int), np.zeros(2, int)))
    with pytest.raises(ValueError, match="outside"):
        evaluate_policy(m, (np.full(2, 3),))
    with pytest.raises(TypeError, match="integers"):  # a wrong dtype is a type error
        evaluate_policy(m, (np.zeros(2),))
    with pytest.raises(TypeError, match="tuple of integer arrays"):
        evaluate_policy(m, np.zeros(2, int))


def test_evaluate_gradient_matches_finite_differences(x64):
    rng = np.random.default_rng(3)
    m = random_pomdp(rng, S=3, A=2, O=2)
    acts = tuple(rng.integers(0, 2, size=(2,) * (t + 1)) for t in range(3))

    def f(T):
        return evaluate_policy(dataclasses.replace(m, T=T), acts)

    T = jnp.asarray(m.T)
    g = jax.grad(f)(T)
    direction = jnp.asarray(rng.normal(size=T.shape))
    h = 1e-6
    fd = (f(T + h * direction) - f(T - h * direction)) / (2 * h)
    assert abs(float(jnp.sum(g * direction)) - float(fd)) < 1e-7


@pytest.mark.parametrize("convention", ["observe_first", "act_first"])
def test_enumeration_counts(convention):
    for A, O, H in [(2, 2, 1), (2, 2, 2), (3, 2, 2), (2, 3, 2), (2, 2, 3), (3, 1, 3)]:
        trees = enumerate_policies(A, O, H, convention=convention)
        nodes = (O**H - 1) // (O - 1) if O > 1 else H
        if convention == "observe_first":
            nodes *= O
        assert num_policies(A, O, H, convention=convention) == A**nodes
        assert trees[0].shape[0] == A**nodes
        flat = np.concatenate([a.reshape(a.shape[0], -1) for a in trees], axis=1)
        assert np.unique(flat, axis=0).shape[0] == A**nodes  # all distinct
    with pytest.raises(ValueError, match="max_policies"):
        enumerate_policies(3, 3, 3, convention=convention)


# ---------------------------------------------------------------------------------------------
# Solvers
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("convention", ["observe_first", "act_first"])
def test_enumerate_equals_exact(convention, x64):
    rng = np.random.default_rng(4)
    for S, A, O, H, discount, action_obs in [(2, 2, 2, 2, 1.0, False), (3, 2, 2, 3, 0.9, True),
                                             (3, 3, 2, 2, 1.0, True), (2, 2, 3, 2, 0.95, False)]:
        m = random_pomdp(rng, S, A, O, action_obs)
        if convention == "observe_first" and num_policies(A, O, H) > 2**16:
            H = 2
        enum = optimal_policy(m, H, "enumerate", discount=discount, convention=convention)
        exact = optimal_policy(m, H, "exact", discount=discount, convention=convention)
        assert abs(enum.value - exact.value) < 1e-9
        # the returned exact policy achieves its value
        v = float(evaluate_policy(m, exact.tree, discount=discount, convention=convention))
        assert abs(v - exact.value) < 1e-9
        assert exact.act([0] * (H if convention == "observe_first" else H - 1)) \
            == exact.policy.act([0] * (H if convention == "observe_first" else H - 1))


def test_pruning_never_changes_the_value(x64):
    rng = np.random.default_rng(5)
    beliefs = rng.dirichlet(np.ones(3), 200)
    for trial in range(3):
        m = random_pomdp(rng, S=3, A=2, O=2, action_obs=trial % 2 == 1)
        surfaces = {}
        for method in ("none", "pointwise", "lp"):
            sets = exact_alpha_sets(m, 3, discount=0.9, prune_method=method)
            surfaces[method] = [(V @ beliefs.T).max(axis=0) for V, _, _ in sets]
            sizes = [V.shape[0] for V, _, _ in sets]
            surfaces[method + "_sizes"] = sizes
        for k in range(3):
            np.testing.assert_allclose(surfaces["lp"][k], surfaces["none"][k], atol=1e-10)
            np.testing.assert_allclose(surfaces["pointwise"][k], surfaces["none"][k], atol=1e-10)
        assert surfaces["lp_sizes"][-1] <= surfaces["pointwise_sizes"][-1]
        assert surfaces["none_sizes"][-1] == 2 * 8**2  # A * |Gamma_2|^O, no pruning


def test_point_based_key_fixes_the_plan(x64):
    """Same key (or int seed), same plan; the default is seed 0; another key may differ."""
    m = random_pomdp(np.random.default_rng(3), S=4, A=3, O=2)
    kw = {"num_beliefs": 32, "convention": "act_first", "discount": 0.9}
    plans = [optimal_policy(m, 3, "point_based", key=k, **kw)
             for k in (jax.random.PRNGKey(0), 0, None, jax.random.PRNGKey(1))]
    # one plan per belief point, so the stored vectors show the belief set
    same = [np.array_equal(p.policy.alphas[0], plans[0].policy.alphas[0]) for p in plans]
    assert same == [True, True, True, False]
    assert len({p.upper for p in plans[:3]}) == 1
    assert optimal_policy(m, 3, "point_based", **kw).upper == plans[0].upper


def test_belief_set_and_expansion_draw_from_different_streams():
    """The point-based solver's two host-side draws never share a numpy seed."""
    rng = streams(jax.random.PRNGKey(4), ("beliefs", "expansion"))
    assert rng["beliefs"].random(4).tolist() != rng["expansion"].random(4).tolist()
    again = streams(jax.random.PRNGKey(4), ("beliefs", "expansion"))["beliefs"].random(4)
    alone = streams(jax.random.PRNGKey(4), ("beliefs",))["beliefs"].random(4)
    assert again.tolist() == alone.tolist()


@pytest.mark.parametrize("convention", ["observe_first", "act_first"])
def test_policy_graph_is_the_common_form(convention, x64):
    """Trees and AlphaPolicies convert to one PolicyGraph with the same value and actions."""
    m = random_pomdp(np.random.default_rng(9), S=3, A=2, O=2, action_obs=True)
    plan = optimal_policy(m, 3, "exact", convention=convention, discount=0.9)
    from_tree = policy_graph_from_tree(plan.tree, convention=convention)
    from_alpha = policy_graph_from_alpha_policy(plan.policy)
    assert from_tree.convention == from_alpha.convention == convention
    for graph in (from_tree, from_alpha, plan.graph):
        assert abs(evaluate_graph(m, graph, discount=0.9) - plan.value) < 1e-9
        np.testing.assert_array_equal(graph.to_tree()[-1], plan.tree[-1])
    history = (1, 0, 1) if convention == "observe_first" else (1, 0)
    assert from_tree.act(history) == from_alpha.act(history) == plan.act(history)


def test_optimal_policy_validates():
    m = tiger()
    with pytest.raises(ValueError, match="method"):
        optimal_policy(m, 2, "magic")
    with pytest.raises(ValueError, match="convention"):
        optimal_policy(m, 2, convention="sideways")
    with pytest.raises(ValueError, match="horizon"):
        optimal_policy(m, 0)


# ---------------------------------------------------------------------------------------------
# Beliefs and rollouts
# ---------------------------------------------------------------------------------------------
def test_belief_update(x64):
    m = tiger()
    b = belief_update(m, m.b0, 0, 0)
    np.testing.assert_allclose(b, [0.85, 0.15])
    b = belief_update(m, b, 0, 0)
    np.testing.assert_allclose(b, [0.85**2, 0.15**2] / np.sum([0.85**2, 0.15**2]))
    np.testing.assert_allclose(belief_update(m, b, 1, 1), [0.5, 0.5])  # opening resets
    np.testing.assert_allclose(belief_update(m, m.b0, None, 1), [0.15, 0.85])
    sure = POMDP(T=np.stack([np.eye(2)] * 3), E=np.eye(2), R=m.R, b0=[1.0, 0.0])
    with pytest.raises(ValueError, match="probability 0"):
        belief_update(sure, sure.b0, 0, 1)


def test_rollout_matches_exact_value_on_true_model(x64):
    """Plan on a perturbed model, roll out on the true one: z-test against the exact value."""
    rng = np.random.default_rng(7)
    true = random_pomdp(rng, S=3, A=2, O=2, action_obs=True)
    noisy_T = 0.8 * true.T + 0.2 * rng.dirichlet(np.ones(3), (2, 3))
    model = dataclasses.replace(true, T=noisy_T)
    plan = optimal_policy(model, 4, "exact")
    exact = float(evaluate_policy(true, plan.tree))
    n = 20000
    for policy in (plan, plan.tree, plan.policy):
        res = rollout(jax.random.PRNGKey(0), true, policy, 4, n)
        assert res.returns.shape == (n,)
        assert abs(res.mean - exact) < 4.5 * res.stderr, (res.mean, exact, res.stderr)
    # a supplied observation model: always observing 0 equals the tree's all-zero branch
    res = rollout(jax.random.PRNGKey(1), true, plan.tree, 1, n,
                  observe=lambda k, s: jnp.zeros_like(s))
    want = float(np.asarray(true.b0) @ np.asarray(true.R)[:, plan.tree[0][0]])
    assert abs(res.mean - want) < 4.5 * res.stderr + 1e-12
    same = rollout(jax.random.PRNGKey(0), true, plan.tree, 4, n)
    assert same.mean == rollout(jax.random.PRNGKey(0), true, plan.tree, 4, n).mean
    with pytest.raises(ValueError, match="exceeds"):
        rollout(jax.random.PRNGKey(0), true, plan.tree, 5, 10)


def test_evaluate_policies_batched(x64):
    rng = np.random.default_rng(8)
    m = random_pomdp(rng, S=2, A=2, O=2, action_obs=True)
    trees = enumerate_policies(2, 2, 2)
    vals = np.asarray(evaluate_policies(m, trees, discount=0.9, chunk_size=7))
    for i in rng.choice(vals.size, 5, replace=False):
        tree = tuple(a[i] for a in trees)
        assert abs(vals[i] - float(evaluate_policy(m, tree, discount=0.9))) < 1e-12


def test_policy_tree_figure(tmp_path):
    from experiments import fig_policy_tree

    out = fig_policy_tree.run(scale="tiny", out_dir=tmp_path)
    assert (tmp_path / "policy_tree.png").exists() and (tmp_path / "policy_tree.json").exists()
    assert abs(out["value"] - out["value_by_enumeration"]) < 1e-4
    assert abs(out["value"] - out["value_recomputed"]) < 1e-4
