"""Theorems 1 and 2 of the paper checked against exact values of every policy tree.

Theorem 1: if |T - Tbar| <= alpha = eps / (H^2 |S| Rmax) entrywise, then |V^f_M - V^f_Mbar| <= eps
for every policy f. Theorem 2: with alpha = eps / (2 H^2 |S| Rmax), the policy f optimal for Mbar
loses at most eps on M against the optimal policy g of M.

The simulation lemma gives the tighter, valid bound used here as the reference
(observe-first convention, |R| <= Rmax, H steps hence H - 1 transitions):

    |V^f_M - V^f_Mbar| <= Rmax * H (H - 1) / 2 * max_{s,a} ||T(.|s,a) - Tbar(.|s,a)||_1.

Derivation: replace the transitions one step at a time (hybrid models h_i); swapping step i's
kernel changes the value by E[sum_s' dT(s'|s_i,a_i) W(s')], where W, the expected reward of
the remaining H - i steps, lies in [-(H - i) Rmax, (H - i) Rmax]; since sum_s' dT = 0 this is
at most ||dT||_1 * span(W) / 2 <= ||dT||_1 (H - i) Rmax; summing i = 1..H-1 gives H(H-1)/2.
With ||dT||_1 <= |S| alpha the bound is eps (H - 1) / (2 H) < eps / 2, so Theorem 1 holds with at
least a factor 2 to spare; Theorem 2 follows with loss <= |dV^f| + |dV^g| <= 2 * that bound.
(The paper's proof writes an equality where only <= holds; the constant is fine.)

"Every policy tree": an observe-first tree is one act-first tree per first observation, and
its value is the sum over o1 of the subtree values weighted by b0 * E1[:, o1], so the maximum
of |dV| over all A^(O (O^H - 1)/(O - 1)) observe-first trees is obtained exactly from the
A^((O^H - 1)/(O - 1)) act-first trees (vectorised), one maximisation per o1.

The instances, alpha boxes, projection and the simulation-lemma bound live in
`inference.planning.bounds`; this script only computes and plots.

Adversarial search: projected gradient ascent (optax Adam; jax.grad through the exact
backward recursion) on the gap inside {|Tbar - T| <= alpha} intersected with the simplex,
and for Theorem 2 on a Boltzmann-smoothed loss with annealed temperature.
"""

from __future__ import annotations

import math
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import optax

from experiments.common import FIGURES, check_scale, parse_args, save_outputs, use_agg_backend
from inference.planning import (
    alpha_box,
    enumerate_policies,
    num_policies,
    project_box_simplex,
    random_perturbation,
    random_pomdp,
    simulation_bound,
    tree_alphas,
)
from models.pomdp import POMDP

OUTPUTS = ("theorem1", "theorem2")
EPS = 0.5
MAX_TREES = 40_000  # act-first trees per instance (exact enumeration stays cheap)

SETTINGS = {
    "tiny": {"configs": [(2, 2, 2, 1), (2, 2, 2, 2), (3, 2, 2, 3)], "instances": 1, "steps": 25},
    "default": {"configs": None, "instances": 2, "steps": 80},
    "paper": {"configs": None, "instances": 6, "steps": 200},
}


def _grid():
    out = []
    for H in (1, 2, 3, 4):
        for S in (2, 3, 4):
            for A in (2, 3):
                for O in (2, 3):
                    if num_policies(A, O, H, convention="act_first") <= MAX_TREES:
                        out.append((S, A, O, H))
    return out


# ---------------------------------------------------------------------------------------------
# Exact quantities over every tree (pure, jitted)
# ---------------------------------------------------------------------------------------------
@jax.jit
def _values(T, E, R, b0, trees):
    """`v[P, O]`: weighted value of every act-first subtree after each first observation, so an
    observe-first tree picking subtree p_o after o has value `sum_o v[p_o, o]` (2-D E)."""
    E3 = jnp.broadcast_to(E, (T.shape[0],) + E.shape)
    return tree_alphas(T, E3, R, trees) @ (b0[:, None] * E)


def subtree_values(pomdp: POMDP, trees, T=None):
    """`v[P, O]` for `pomdp` (with its transitions replaced by `T` when given)."""
    T = jnp.asarray(pomdp.T) if T is None else T
    return _values(T, jnp.asarray(pomdp.E), jnp.asarray(pomdp.R), jnp.asarray(pomdp.b0),
                   tuple(jnp.asarray(a) for a in trees))


def _gap(v, vbar):
    d = vbar - v
    return jnp.maximum(d.max(axis=0).sum(), (-d).max(axis=0).sum())


def _loss(v, vbar):
    f = jnp.argmax(vbar, axis=0)
    return v.max(axis=0).sum() - jnp.take_along_axis(v, f[None], axis=0).sum()


def max_gap(v, vbar) -> float:
    """max over all observe-first trees f of |V^f_M - V^f_Mbar|."""
    return float(_gap(v, vbar))


def optimality_loss(v, vbar) -> float:
    """V^g_M - V^f_M, f optimal for Mbar, g optimal for M (exact, over all trees)."""
    return float(_loss(v, vbar))


MODES = {"gap+": 0, "gap-": 1, "loss": 2}


@partial(jax.jit, static_argnames=("steps",))
def _ascent(T, E, R, b0, trees, v, alpha, X0, scale, mode, steps):
    """Projected Adam ascent inside the alpha box; returns (best tracked value, its Tbar).

    mode (traced, so one compilation serves all three) 0 / 1: maximise
    sum_o max_p +-(vbar - v), which is exactly the gap for that sign; 2: maximise the
    Boltzmann-averaged regret at an annealed temperature, tracking the exact optimality loss.
    """
    lo, hi = alpha_box(T, alpha)
    opt = optax.adam(alpha / 4)
    regret = v.max(axis=0)[None] - v
    sign = jnp.where(mode == 0, 1.0, -1.0)

    def objective(X, i):
        vbar = _values(X, E, R, b0, trees)
        temp = scale * 0.3 * (1e-3 / 0.3) ** (i / max(steps - 1, 1))
        soft = (jax.nn.softmax(vbar / temp, axis=0) * regret).sum()
        return jnp.where(mode == 2, soft, (sign * (vbar - v)).max(axis=0).sum())

    def track(X):
        vbar = _values(X, E, R, b0, trees)
        return jnp.where(mode == 2, _loss(v, vbar), _gap(v, vbar))

    def step(carry, i):
        X, state, best, best_X = carry
        g = jax.grad(objective)(X, i)
        updates, state = opt.update(-g, state)  # ascent
        X = project_box_simplex(optax.apply_updates(X, updates), lo, hi)
        val = track(X)
        better = val > best
        return (X, state, jnp.where(better, val, best), jnp.where(better, X, best_X)), None

    init = (X0, opt.init(X0), track(X0), X0)
    (_, _, best, best_X), _ = jax.lax.scan(step, init, jnp.arange(steps))
    return best, best_X


def _args(pomdp: POMDP, trees):
    return (jnp.asarray(pomdp.T), jnp.asarray(pomdp.E), jnp.asarray(pomdp.R),
            jnp.asarray(pomdp.b0), tuple(jnp.asarray(a) for a in trees))


def adversarial_gap(pomdp: POMDP, trees, v, alpha, key, steps):
    """Largest |dV| found by projected gradient ascent, both signs; returns (gap, Tbar)."""
    args = _args(pomdp, trees)
    best, best_X = -1.0, args[0]
    for mode, k in zip(("gap+", "gap-"), jax.random.split(key, 2)):
        start = random_perturbation(k, args[0], alpha, "sign")
        val, X = _ascent(*args, v, alpha, start, 1.0, MODES[mode], steps)
        if float(val) > best:
            best, best_X = float(val), X
    return best, best_X


def adversarial_loss(pomdp: POMDP, trees, v, alpha, key, steps, scale):
    """Largest Theorem 2 loss found: ascent on the Boltzmann-averaged loss, temperature
    annealed geometrically from 0.3 * scale to 1e-3 * scale."""
    args = _args(pomdp, trees)
    start = random_perturbation(key, args[0], alpha, "sign")
    val, X = _ascent(*args, v, alpha, start, scale, MODES["loss"], steps)
    return float(val), X


# ---------------------------------------------------------------------------------------------
# The experiment
# ---------------------------------------------------------------------------------------------
def _ratio(x, bound, floor=1e-12):
    """x / bound; below `floor` both are rounding noise (e.g. a perturbation the projection
    undid), reported as 0 unless x alone is above it."""
    if bound > floor:
        return x / bound
    return 0.0 if x <= floor else math.inf


def check_instance(key, S, A, O, H, *, eps=EPS, steps=80):
    """All numbers for one random instance (float64): Theorem 1 and Theorem 2 rows."""
    k_m, k_u, k_s, k_a1, k_2u, k_2s, k_a2 = jax.random.split(key, 7)
    m = random_pomdp(k_m, S, A, O)
    rmax = m.reward_max
    trees = enumerate_policies(A, O, H, convention="act_first")
    T = jnp.asarray(m.T)
    v = subtree_values(m, trees)
    base = {"S": S, "A": A, "O": O, "H": H, "reward_max": rmax,
            "num_act_first_trees": int(trees[0].shape[0]),
                "num_observe_first_trees": num_policies(A, O, H)}

    alpha1 = eps / (H**2 * S * rmax)
    rows1 = []
    for kind, k in (("uniform", k_u), ("sign", k_s)):
        Tbar = random_perturbation(k, T, alpha1, kind)
        gap = max_gap(v, subtree_values(m, trees, Tbar))
        rows1.append({"kind": kind, "gap": gap, "sim_bound": simulation_bound(T, Tbar, H, rmax)})
    gap, Tbar = adversarial_gap(m, trees, v, alpha1, k_a1, steps)
    rows1.append({"kind": "adversarial", "gap": gap,
                  "sim_bound": simulation_bound(T, Tbar, H, rmax)})
    for r in rows1:
        r.update(base, alpha=alpha1, eps=eps, ratio_eps=r["gap"] / eps,
                 ratio_sim=_ratio(r["gap"], r["sim_bound"]),
                 max_abs_dT=float(jnp.abs(T - Tbar).max()) if r["kind"] == "adversarial"
                 else None)

    alpha2 = eps / (2 * H**2 * S * rmax)
    rows2 = []
    for kind, k in (("uniform", k_2u), ("sign", k_2s)):
        Tbar = random_perturbation(k, T, alpha2, kind)
        loss = optimality_loss(v, subtree_values(m, trees, Tbar))
        rows2.append({"kind": kind, "loss": loss,
                      "sim_bound": 2 * simulation_bound(T, Tbar, H, rmax)})
    scale = max(rmax * H * (H - 1) / 2 * S * alpha2, 1e-12)
    loss, Tbar = adversarial_loss(m, trees, v, alpha2, k_a2, steps, scale)
    rows2.append({"kind": "adversarial", "loss": loss,
                      "sim_bound": 2 * simulation_bound(T, Tbar, H, rmax)})
    for r in rows2:
        r.update(base, alpha=alpha2, eps=eps, ratio_eps=r["loss"] / eps,
                 ratio_sim=_ratio(r["loss"], r["sim_bound"]))
    box = float(jnp.abs(T - Tbar).max())
    if box > alpha2 * (1 + 1e-9) + 1e-15:
        raise RuntimeError(f"adversarial Tbar left the alpha box: {box} > {alpha2}")
    return rows1, rows2


def _summary(rows, value_key, rule, bound_note):
    tol = 1e-12
    viol_eps = sum(r[value_key] > r["eps"] + tol for r in rows)
    viol_sim = sum(r[value_key] > r["sim_bound"] * (1 + 1e-9) + tol for r in rows)
    finite = [r["ratio_sim"] for r in rows if math.isfinite(r["ratio_sim"])]
    by_kind = {}
    for kind in sorted({r["kind"] for r in rows}):
        sub = [r for r in rows if r["kind"] == kind]
        by_kind[kind] = {
            "count": len(sub), "max_ratio": max(r["ratio_sim"] for r in sub),
            "max_ratio_eps": max(r["ratio_eps"] for r in sub),
            "max_value": max(r[value_key] for r in sub)}
    return {
        "eps": rows[0]["eps"], "alpha_rule": rule, "bound": bound_note,
        "instances": len({(r["S"], r["A"], r["O"], r["H"], r["seed"]) for r in rows}),
        "perturbations": len(rows),
        "violations": int(viol_eps + viol_sim),
        "violations_by_bound": {"paper_eps": int(viol_eps), "simulation_lemma": int(viol_sim)},
        "max_ratio": max(finite) if finite else 0.0,
        "max_ratio_eps": max(r["ratio_eps"] for r in rows),
        "min_slack_eps": min(r["eps"] - r[value_key] for r in rows),
        "by_kind": by_kind,
        "details": rows,
    }


def _plot(summary, value_key, title, bound_label):
    import matplotlib.pyplot as plt

    rows = summary["details"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    ax = axes[0]
    for kind, marker in (("uniform", "o"), ("sign", "s"), ("adversarial", "x")):
        sub = [r for r in rows if r["kind"] == kind and r["sim_bound"] > 1e-12]
        ax.scatter([r["sim_bound"] for r in sub], [max(r[value_key], 1e-12) for r in sub],
                   marker=marker, label=kind, alpha=0.7)
    lims = [min([r["sim_bound"] for r in rows if r["sim_bound"] > 1e-12] or [1e-6]), summary["eps"]]
    ax.plot(lims, lims, "k--", lw=1, label="= bound")
    ax.axhline(summary["eps"], color="r", lw=1, label=f"eps = {summary['eps']}")
    ax.set(xscale="log", yscale="log", xlabel=bound_label, ylabel=value_key,
           title=f"{title}: exact {value_key} vs bound")
    ax.legend(fontsize=8)
    ax = axes[1]
    for kind in ("uniform", "sign", "adversarial"):
        vals = [r["ratio_sim"] for r in rows if r["kind"] == kind and r["sim_bound"] > 1e-12]
        if vals:
            ax.hist(vals, bins=20, range=(0, 1), alpha=0.5, label=kind)
    ax.set(xlabel=f"{value_key} / ({bound_label})", ylabel="count",
           title=f"violations: {summary['violations']}, max ratio {summary['max_ratio']:.3f}, "
                 f"max {value_key}/eps {summary['max_ratio_eps']:.3f}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def run(*, scale: str = "default", seed: int = 0, out_dir: Path = FIGURES) -> dict:
    check_scale(scale)
    use_agg_backend()
    cfg = SETTINGS[scale]
    configs = cfg["configs"] or _grid()
    start = time.perf_counter()
    rows1, rows2 = [], []
    with jax.enable_x64(True):
        key = jax.random.PRNGKey(seed)
        for ci, (S, A, O, H) in enumerate(configs):
            for i in range(cfg["instances"]):
                k = jax.random.fold_in(jax.random.fold_in(key, ci), i)
                r1, r2 = check_instance(k, S, A, O, H, steps=cfg["steps"])
                for r in r1 + r2:
                    r["seed"] = i
                rows1 += r1
                rows2 += r2
    s1 = _summary(rows1, "gap", "alpha = eps / (H^2 |S| Rmax)",
                  "simulation lemma: Rmax H(H-1)/2 max ||dT||_1 (valid; <= eps (H-1)/(2H))")
    s2 = _summary(rows2, "loss", "alpha = eps / (2 H^2 |S| Rmax)",
                  "2 x simulation lemma: Rmax H(H-1) max ||dT||_1")
    elapsed = time.perf_counter() - start
    for s in (s1, s2):
        s.update(scale=scale, seed=seed, seconds=elapsed, convention="observe_first",
                 every_tree="max over all observe-first trees, exact (per-first-observation "
                            "decomposition over enumerated act-first subtrees)")
    save_outputs(out_dir, "theorem1", s1,
                 _plot(s1, "gap", "Theorem 1", "Rmax H(H-1)/2 max|dT|_1"))
    save_outputs(out_dir, "theorem2", s2,
                 _plot(s2, "loss", "Theorem 2", "Rmax H(H-1) max|dT|_1"))
    return {"theorem1": s1, "theorem2": s2}


def main(argv=None):
    args = parse_args(__doc__.splitlines()[0], argv)
    out = run(scale=args.scale, seed=args.seed, out_dir=args.out_dir)
    for name, s in out.items():
        print(f"{name}: instances={s['instances']} perturbations={s['perturbations']} "
              f"violations={s['violations']} max_ratio={s['max_ratio']:.4f} "
              f"max_ratio_eps={s['max_ratio_eps']:.4f} ({s['seconds']:.1f} s)")


if __name__ == "__main__":
    main()
