"""The paper's 73777-sample example (Sec. IV-C) and a coverage study of its bound.

True row p = [0.02, 0.03, 0.05, 0.08, 0.12, 0.7], alpha = 0.01, delta = 0.95. The paper's
formula `ceil(-2 / alpha^2 ln((1 - delta) / 2))` gives 73778 (the paper prints 73777:
-2 / 0.01^2 ln 0.025 = 73777.589). We draw the paper's 73777 samples once and report the
sample mean, its max abs error and the intervals; then repeat the draw many times (multinomial,
vectorised) and measure how often each interval contains the truth, per entry and for the whole
row at once, against the claimed confidence:
- "paper": alpha from the paper's constant, per entry (4x too many samples: coverage ~ 1);
- "hoeffding": the valid per-entry constant, half-width sqrt(ln(2/(1-delta)) / (2n));
- "hoeffding_row": Hoeffding + union over the 6 entries: the whole row at confidence delta;
- "l1_row": Weissman et al. L1 radius for the whole row (coverage = ||p_hat - p||_1 <= radius);
- "clt": the normal-approximation half-width 1.96 sqrt(p(1-p)/n) (not a guarantee; shows
  what is actually needed).
"""

from __future__ import annotations

import math

import numpy as np

from experiments.common import FIGURES, check_scale, parse_args, save_outputs, use_agg_backend
from inference.pac import PAPER_PRINTED_SAMPLES, confidence_halfwidth, required_samples

OUTPUTS = ("chernoff_73777",)
TRUE_ROW = np.array([0.02, 0.03, 0.05, 0.08, 0.12, 0.7])
ALPHA = 0.01
DELTA = 0.95
# The paper's printed sample mean (one draw of 73777 samples).
PAPER_SAMPLE_MEAN = np.array([0.0203, 0.0299, 0.0510, 0.0789, 0.1177, 0.7023])
REPETITIONS = {"tiny": 100, "default": 4000, "paper": 10_000}
BOUNDS = ("paper", "hoeffding", "hoeffding_row", "l1_row", "clt")


def _halfwidths(n):
    s = len(TRUE_ROW)
    out = {b: float(confidence_halfwidth(n, DELTA, b, num_next_states=s)) for b in BOUNDS[:4]}
    z = 1.959963984540054  # two-sided 95% normal quantile
    out["clt"] = (z * np.sqrt(TRUE_ROW * (1 - TRUE_ROW) / n)).tolist()  # per entry
    return out


def _coverage(errors, halfwidths):
    """errors[reps, S] = p_hat - p -> per-bound per-entry and whole-row coverage."""
    abs_err = np.abs(errors)
    l1 = abs_err.sum(axis=1)
    cov = {}
    for b, half in halfwidths.items():
        half = np.asarray(half)
        if b == "l1_row":
            inside_row = l1 <= half
            cov[b] = {"per_entry": None, "whole_row": float(inside_row.mean())}
            continue
        inside = abs_err <= half
        cov[b] = {
            "per_entry": inside.mean(axis=0).tolist(),
            "per_entry_min": float(inside.mean(axis=0).min()),
            "whole_row": float(inside.all(axis=1).mean()),
        }
    return cov


def run(*, scale: str = "default", seed: int = 0, out_dir=FIGURES) -> dict:
    check_scale(scale)
    reps = REPETITIONS[scale]
    rng = np.random.default_rng(seed)  # host-side multinomial draws: exact and fast
    n = PAPER_PRINTED_SAMPLES
    s = len(TRUE_ROW)
    formula_exact = -2.0 / ALPHA**2 * math.log((1 - DELTA) / 2)
    samples_needed = {
        "paper": required_samples(ALPHA, DELTA, "paper"),
        "hoeffding": required_samples(ALPHA, DELTA, "hoeffding"),
        "hoeffding_row": required_samples(ALPHA, DELTA, "hoeffding_row", num_next_states=s),
    }

    one = rng.multinomial(n, TRUE_ROW) / n
    halfwidths = _halfwidths(n)
    errors = rng.multinomial(n, TRUE_ROW, size=reps) / n - TRUE_ROW
    coverage = _coverage(errors, halfwidths)
    max_err = np.abs(errors).max(axis=1)
    # alpha = 0.01 with only Hoeffding's 18445 samples: the claim still holds per entry.
    n_h = samples_needed["hoeffding"]
    inside_h = np.abs(rng.multinomial(n_h, TRUE_ROW, size=reps) / n_h - TRUE_ROW) <= ALPHA

    data = {
        "true_row": TRUE_ROW,
        "alpha": ALPHA,
        "delta": DELTA,
        "num_samples": n,
        "paper_samples": PAPER_PRINTED_SAMPLES,
        "formula_samples": samples_needed["paper"],
        "formula_exact": formula_exact,
        "erratum": "the paper prints 73777; ceil(-2/0.01^2 ln 0.025) = ceil(73777.589) = 73778",
        "hoeffding_samples": samples_needed["hoeffding"],
        "hoeffding_row_samples": samples_needed["hoeffding_row"],
        "l1_row_samples_at_radius_0.02": required_samples(0.02, DELTA, "l1_row",
                                                          num_next_states=s),
        "sample_mean": one,
        "max_abs_error": float(np.abs(one - TRUE_ROW).max()),
        "all_within_alpha": bool(np.all(np.abs(one - TRUE_ROW) <= ALPHA)),
        "paper_sample_mean": PAPER_SAMPLE_MEAN,
        "paper_max_abs_error": float(np.abs(PAPER_SAMPLE_MEAN - TRUE_ROW).max()),
        "interval_lower": np.clip(TRUE_ROW - ALPHA, 0, 1),
        "interval_upper": np.clip(TRUE_ROW + ALPHA, 0, 1),
        "halfwidths_at_num_samples": halfwidths,
        "paper_halfwidth_exceeds_alpha_at_73777": halfwidths["paper"] > ALPHA,
        "repetitions": reps,
        "coverage": coverage,
        "coverage_alpha_at_hoeffding_samples": {
            "num_samples": n_h,
            "per_entry": inside_h.mean(axis=0),
            "per_entry_min": float(inside_h.mean(axis=0).min()),
            "whole_row": float(inside_h.all(axis=1).mean()),
        },
        "coverage_stderr": math.sqrt(DELTA * (1 - DELTA) / reps),
        "nominal_confidence": DELTA,
        "empirical_max_abs_error_quantile_0.95": float(np.quantile(max_err, DELTA)),
        "empirical_abs_error_quantile_0.95_per_entry": np.quantile(
            np.abs(errors), DELTA, axis=0
        ),
        "scale": scale,
        "seed": seed,
    }
    return save_outputs(out_dir, "chernoff_73777", data, _plot(data))


def _plot(data):
    use_agg_backend()
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.5))
    x = np.arange(len(TRUE_ROW))
    ax0.bar(x - 0.2, TRUE_ROW, 0.4, label="true row", color="0.7")
    half = data["halfwidths_at_num_samples"]
    ax0.errorbar(x + 0.2, data["sample_mean"], yerr=ALPHA, fmt="o", color="C0", capsize=6,
                 label=f"sample mean (n={data['num_samples']}) +- alpha={ALPHA} (paper)")
    ax0.errorbar(x + 0.3, data["sample_mean"], yerr=half["hoeffding"], fmt="none", color="C2",
                 capsize=4, label=f"+- Hoeffding {half['hoeffding']:.4f}")
    ax0.plot(x + 0.1, data["paper_sample_mean"], "x", color="C3", label="paper's sample mean")
    ax0.set_xticks(x, [f"s'{i + 1}" for i in x])
    ax0.set_yscale("log")
    ax0.set_ylabel("T(s' | z1, a)")
    ax0.set_title(
        f"formula: {data['formula_samples']} samples (exact {data['formula_exact']:.3f}); "
        f"paper prints {data['paper_samples']}\nHoeffding needs {data['hoeffding_samples']}, "
        f"union over the row {data['hoeffding_row_samples']}",
        fontsize=9,
    )
    ax0.legend(fontsize=7, loc="upper left")

    names = list(data["coverage"])
    per_entry = [data["coverage"][b].get("per_entry_min") for b in names]
    whole = [data["coverage"][b]["whole_row"] for b in names]
    xb = np.arange(len(names))
    ax1.bar(xb - 0.2, [np.nan if v is None else v for v in per_entry], 0.4,
            label="per entry (worst entry)")
    ax1.bar(xb + 0.2, whole, 0.4, label="whole row at once")
    ax1.axhline(DELTA, color="k", ls="--", lw=1, label=f"claimed confidence {DELTA}")
    se = data["coverage_stderr"]
    ax1.axhspan(DELTA - 2 * se, DELTA + 2 * se, color="k", alpha=0.08)
    ax1.set_xticks(xb, [f"{b}\n+-{np.max(half[b]):.4f}" for b in names], fontsize=8)
    ax1.set_ylim(min(0.5, np.nanmin([v for v in per_entry if v is not None] + whole)) - 0.02,
                 1.01)
    ax1.set_ylabel("empirical coverage")
    ax1.set_title(f"coverage over {data['repetitions']} draws of n = {data['num_samples']}",
                  fontsize=9)
    ax1.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return fig


def main(argv=None):
    args = parse_args(__doc__.splitlines()[0], argv)
    out = run(scale=args.scale, seed=args.seed, out_dir=args.out_dir)
    print(f"formula {out['formula_samples']} (paper {out['paper_samples']}), "
          f"hoeffding {out['hoeffding_samples']}, max abs error {out['max_abs_error']:.4f}")
    for b, c in out["coverage"].items():
        print(f"  {b:14s} per-entry min {c.get('per_entry_min')}  whole row {c['whole_row']:.4f}")


if __name__ == "__main__":
    main()
