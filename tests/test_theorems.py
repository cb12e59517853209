"""Theorems 1 and 2 on random instances, against exact values of every policy tree."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import theorem_bounds as tb
from inference.planning import (
    alpha_box,
    enumerate_policies,
    evaluate_policies,
    evaluate_policy,
    optimal_policy,
    project_box_simplex,
    random_perturbation,
    random_pomdp,
)


@pytest.fixture
def instance(x64):
    m = random_pomdp(jax.random.PRNGKey(3), 3, 2, 2)
    return m, enumerate_policies(2, 2, 3, convention="act_first")


def test_projection_is_feasible_and_idempotent(x64):
    key = jax.random.PRNGKey(0)
    T = random_pomdp(key, 4, 3, 2).T
    alpha = 0.05
    for kind in ("uniform", "sign"):
        X = random_perturbation(jax.random.PRNGKey(1), jnp.asarray(T), alpha, kind)
        assert float(jnp.abs(X - T).max()) <= alpha + 1e-12
        assert float(X.min()) >= 0.0
        np.testing.assert_allclose(X.sum(axis=-1), 1.0, atol=1e-12)
        lo, hi = alpha_box(jnp.asarray(T), alpha)
        np.testing.assert_allclose(project_box_simplex(X, lo, hi), X, atol=1e-12)


def test_every_tree_decomposition_matches_full_enumeration(instance):
    """max |dV| and the Theorem 2 loss from the decomposition equal brute force over all
    observe-first trees (horizon 2, 64 trees)."""
    m, _ = instance
    sub = enumerate_policies(2, 2, 2, convention="act_first")
    Tbar = random_perturbation(jax.random.PRNGKey(5), jnp.asarray(m.T), 0.1, "sign")
    mbar = type(m)(T=np.asarray(Tbar), E=m.E, R=m.R, b0=m.b0)
    v, vbar = tb.subtree_values(m, sub), tb.subtree_values(m, sub, Tbar)
    full = enumerate_policies(2, 2, 2)
    V, Vbar = (np.asarray(evaluate_policies(x, full)) for x in (m, mbar))
    assert abs(tb.max_gap(v, vbar) - np.abs(V - Vbar).max()) < 1e-12
    loss_full = V.max() - V[np.argmax(Vbar)]
    assert abs(tb.optimality_loss(v, vbar) - loss_full) < 1e-12
    # and the loss agrees with the exact DP solver
    f = optimal_policy(mbar, 2, "exact")
    g = optimal_policy(m, 2, "exact")
    assert abs(g.value - float(evaluate_policy(m, f.tree)) - loss_full) < 1e-9


def test_theorems_hold_on_random_instances(x64):
    """Random and adversarial perturbations at the theorems' alpha never exceed eps or the
    simulation-lemma bound (this can fail: a wrong constant or evaluation would show)."""
    rows1, rows2 = [], []
    for i, cfg in enumerate([(2, 2, 2, 1), (3, 2, 2, 2), (2, 2, 3, 2), (3, 2, 2, 3)]):
        r1, r2 = tb.check_instance(jax.random.PRNGKey(10 + i), *cfg, steps=20)
        rows1 += r1
        rows2 += r2
    for r in rows1:
        assert r["gap"] <= r["eps"]
        assert r["gap"] <= r["sim_bound"] * (1 + 1e-9) + 1e-12, r
        assert r["sim_bound"] <= r["eps"] * (r["H"] - 1) / (2 * r["H"]) + 1e-12
    for r in rows2:
        assert 0.0 <= r["loss"] <= r["eps"]
        assert r["loss"] <= r["sim_bound"] * (1 + 1e-9) + 1e-12, r
    h1 = [r for r in rows1 if r["H"] == 1]
    assert all(r["gap"] < 1e-12 for r in h1)  # one step: no transition, no gap
    for r in rows1:
        if r["kind"] == "adversarial":  # the search stays inside the alpha box
            assert r["max_abs_dT"] <= r["alpha"] * (1 + 1e-9)


def test_run_tiny_writes_outputs(tmp_path, monkeypatch):
    monkeypatch.setitem(tb.SETTINGS, "tiny",
                        {"configs": [(2, 2, 2, 2)], "instances": 1, "steps": 5})
    out = tb.run(scale="tiny", seed=0, out_dir=tmp_path)
    for name in tb.OUTPUTS:
        assert (tmp_path / f"{name}.png").exists() and (tmp_path / f"{name}.json").exists()
        for key in ("instances", "violations", "max_ratio", "details"):
            assert key in out[name]
        assert out[name]["violations"] == 0
