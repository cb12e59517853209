"""Planning benchmarks: exact DP on Tiger (H = 1..10), the point-based backups on a fixed
belief set (`search=False`: simulated beliefs and the corners) on a random 60-state,
60-observation, 3-action POMDP (H = 5, 10, 20; with the former bound-guided search, before
HSVI's local updates, H = 5 with 128 seed beliefs took 12 minutes on the shared 2-core CPU and
stopped at a 5.9% gap), and the point-based solver's old settings (random belief set,
`search=False`) against the search (HSVI with per-depth levels) on the testbed's true driver
model (H = 8; behaviour observed through an identity and a noisy confusion matrix) and on the
60-state grid `grid_pomdp` (H = 10; `max_beliefs` caps each depth's set). On the shared
2-core CPU (loaded), 128 seed beliefs: the grid closes to a 1.00% gap in about 33 s (742
trials; the former search: 5.30% after 55 s with 1024 beliefs), the noisy driver model to
0.99% in about 40 s (the former search: 0.88% in 46 s).

Prints seconds, alpha-vector counts and the gap between the point-based bounds; the baseline
measured in the same run is the fast informed bound alone (its time and its gap), so the
ratios say what the sawtooth refinement and the point-based lower bound buy.

    python -m benchmarks.bench_planning [--quick]

The README's rows go to `benchmarks/results/bench_planning.json` (`benchmarks/readme_table.py`).
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from benchmarks import common
from inference.planning import fast_informed_bound, grid_pomdp, optimal_policy
from models import driving
from models.pomdp import POMDP, tiger


def driver_like(seed: int = 0, S: int = 60, A: int = 3, O: int = 60) -> POMDP:
    """Random sparse-ish instance: Dirichlet(0.1) transitions, observations peaked on the true
    state (like the driver POMDP, whose lane and environment are observed exactly)."""
    rng = np.random.default_rng(seed)
    T = rng.dirichlet(np.full(S, 0.1), (A, S))
    E = 0.6 * np.eye(S, O) + 0.4 * rng.dirichlet(np.full(O, 0.2), S)
    R = rng.uniform(-1.0, 1.0, (S, A))
    return POMDP(T=T, E=E / E.sum(axis=1, keepdims=True), R=R, b0=np.full(S, 1.0 / S))


GAP_TOL = 0.01  # the bound-guided search's target: relative gap <= 1%


def bench_tiger(max_h: int):
    m = tiger()
    print("exact DP on Tiger (act_first, discount 0.95): H, seconds, value, |Gamma_H|")
    out = []
    for H in range(1, max_h + 1):
        t = time.perf_counter()
        plan = optimal_policy(m, H, "exact", discount=0.95, convention="act_first")
        dt = time.perf_counter() - t
        print(f"  H={H:2d}  {dt:7.3f} s  V={plan.value:10.6f}  alphas={plan.info['num_alpha'][-1]}")
        out.append({"H": H, "seconds": dt, "value": float(plan.value),
                    "alphas": int(plan.info["num_alpha"][-1])})
    return out


def bench_point_based(horizons, num_beliefs: int):
    m = driver_like()
    print(f"point-based on a random {m.num_states}-state, {m.num_obs}-observation, "
          f"{m.num_actions}-action POMDP (observe_first, undiscounted, {num_beliefs} beliefs, "
          "search=False)")
    out = []
    for H in horizons:
        t = time.perf_counter()
        fib = fast_informed_bound(m, H)
        t_fib = time.perf_counter() - t
        t = time.perf_counter()
        plan = optimal_policy(m, H, "point_based", num_beliefs=num_beliefs,
                              key=jax.random.PRNGKey(0), search=False)
        dt = time.perf_counter() - t
        gap, gap_fib = plan.upper - plan.value, fib - plan.value
        print(f"  H={H:2d}  {dt:7.2f} s  lower={plan.value:9.4f}  upper={plan.upper:9.4f}  "
              f"gap={gap:.4f} ({100 * gap / max(abs(plan.upper), 1e-12):.2f}%)  "
              f"baseline FIB {t_fib:.2f} s gap={gap_fib:.4f}  gap ratio={gap / gap_fib:.3f}")
        out.append({"H": H, "seconds": dt, "lower": float(plan.value),
                    "upper": float(plan.upper), "gap": float(gap),
                    "rel_gap": float(gap / max(abs(plan.upper), 1e-12)),
                    "fib_seconds": t_fib, "fib_gap": float(gap_fib),
                    "fib_rel_gap": float(gap_fib / max(abs(plan.upper), 1e-12))})
    return out


def driver_model(C) -> POMDP:
    """The testbed's true decision model with behaviour observations through confusion C."""
    cfg = driving.DEFAULT_CONFIG
    return driving.decision_pomdp(C, cfg)


def bench_search(num_beliefs: int, grid_max_beliefs: int):
    noisy = np.full((6, 6), 0.04) + 0.76 * np.eye(6)  # 0.8 on the diagonal
    problems = [("driver, C = I", driver_model(np.eye(6)), 8, {}),
                ("driver, C 0.8 diag", driver_model(noisy), 8, {}),
                ("grid 6 x 10", grid_pomdp(), 10, {"max_beliefs": grid_max_beliefs})]
    print(f"point-based, old settings (random belief set) vs bound-guided search "
          f"({num_beliefs} seed beliefs, gap_tol 0.01)")
    print(f"  {'problem':20s} {'H':>2s}  {'solver':6s} {'lower':>8s} {'upper':>8s} "
          f"{'rel gap':>8s} {'beliefs':>7s} {'seconds':>8s}")
    out = []
    for name, m, H, kw in problems:
        for label, opts in (("old", {"search": False}), ("search", kw)):
            t = time.perf_counter()
            plan = optimal_policy(m, H, "point_based", num_beliefs=num_beliefs, key=0, **opts)
            dt = time.perf_counter() - t
            gap = (plan.upper - plan.value) / max(abs(plan.upper), 1e-12)
            print(f"  {name:20s} {H:2d}  {label:6s} {plan.value:8.4f} {plan.upper:8.4f} "
                  f"{100 * gap:7.2f}% {plan.info['num_beliefs']:7d} {dt:8.2f}")
            out.append({"problem": name, "H": H, "solver": label, "lower": float(plan.value),
                        "upper": float(plan.upper), "rel_gap": float(gap),
                        "beliefs": int(plan.info["num_beliefs"]), "seconds": dt,
                        "max_beliefs": kw.get("max_beliefs")})
    return out


def table_rows(tiger_runs, pb_runs, num_beliefs, search_runs):
    """The README's planning rows."""
    last = tiger_runs[-1]
    rows = [common.row(f"exact DP, Tiger, H = {last['H']} (`benchmarks/bench_planning.py`)",
                       [common.measure("", last["seconds"], "s"),
                        common.measure("", last["alphas"], "alpha vectors")])]
    horizons = "/".join(str(r["H"]) for r in pb_runs)
    rows.append(common.row(
        f"point-based backups, fixed belief set (`search=False`, {num_beliefs} beliefs), random "
        f"60 states x 60 observations, H = {horizons}",
        [m for r in pb_runs for m in (
            common.measure(f"H = {r['H']}:", r["seconds"], "s"),
            common.measure("gap", 100 * r["rel_gap"], "%"))],
        [common.baseline(f"fast informed bound alone, H = {r['H']}: gap",
                         100 * r["fib_rel_gap"], "%", 100 * r["rel_gap"]) for r in pb_runs]))
    for problem in dict.fromkeys(r["problem"] for r in search_runs):
        get = {r["solver"]: r for r in search_runs if r["problem"] == problem}
        new, old = get["search"], get["old"]
        rows.append(common.row(
            f"point-based with bound-guided search, {problem}, H = {new['H']}",
            [common.measure("gap", 100 * new["rel_gap"], "%"),
             common.measure("", new["beliefs"], "beliefs"),
             common.measure("", new["seconds"], "s")],
            [common.baseline("`search=False` (random beliefs + corners): gap",
                             100 * old["rel_gap"], "%", 100 * new["rel_gap"]),
             common.baseline("", old["seconds"], "s", None)],
            target=f"relative gap <= {100 * GAP_TOL:g}%",
            met=new["rel_gap"] <= GAP_TOL + 1e-12))
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_arguments(parser)
    args = parser.parse_args(argv)
    quick = args.quick
    tiger_runs = bench_tiger(6 if quick else 10)
    num_beliefs = 128 if quick else 256
    pb_runs = bench_point_based((5,) if quick else (5, 10, 20), num_beliefs)
    search_runs = bench_search(128, 512 if quick else 2048)
    common.write_result("bench_planning", table_rows(tiger_runs, pb_runs, num_beliefs,
                                                     search_runs),
                        quick=quick, cmd=common.command("benchmarks.bench_planning", argv),
                        raw={"tiger": tiger_runs, "point_based": pb_runs,
                             "search": search_runs}, out_dir=args.results_dir)


if __name__ == "__main__":
    main()
