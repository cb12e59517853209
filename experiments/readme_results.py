"""Rewrite the README's results table from the figures' JSON (run by `make reproduce`).

    python -m experiments.readme_results [--figures figures/] [--readme README.md]

The table lies between `<!-- results:start -->` and `<!-- results:end -->`; nothing else in
the README changes. Every number comes from `pipeline.json`, `mcmc_diagnostics.json` and
`certificate_coverage.json` of one run, so the table cannot drift from the figures.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from experiments.common import FIGURES, write_text

START, END = "<!-- results:start -->", "<!-- results:end -->"
SOURCES = ("pipeline", "mcmc_diagnostics", "certificate_coverage")


def _load(figures: Path) -> dict:
    out = {}
    for name in SOURCES:
        path = Path(figures) / f"{name}.json"
        if not path.exists():
            raise FileNotFoundError(f"{path}: missing; run `make reproduce` first")
        try:
            out[name] = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from None
    return out


def _interval(lo, hi, digits=3) -> str:
    return f"[{float(lo):.{digits}f}, {float(hi):.{digits}f}]"


def _rhat(value) -> str:
    # JSON writes nan / inf as strings; above 99 every chain sits at its own value.
    value = float(value)
    return "> 99 (chains stuck apart)" if value > 99 else f"{value:.2f}"


def table(data: dict) -> str:
    """The markdown table (one row per quantity) from the loaded JSONs."""
    p, diag, cov = data["pipeline"], data["mcmc_diagnostics"], data["certificate_coverage"]
    cert, naive, fact = p["certificate"], p["naive_certificate"], p["factored"]["certificate"]
    checks = p.get("truth_checks", {})
    E = p["observation"]["E_learned"]
    C = p["observation"]["E_measured_on_truth"]
    rhat = diag["rhat"]
    rows = [
        ("BP-HMM states / persistent (S_D) / true behaviours",
         f"{p['bphmm_num_states']} / **{p['learned_num_states']}** / {p['true_num_states']}"),
        ("normalised Hamming distance to the true behaviours (one to one)",
         f"**{p['hamming']:.3f}**"),
        ("frames whose state's label is wrong (transient states count as wrong)",
         f"{p['hamming_after_labels']:.3f}"),
        (f"R-hat over {diag['num_chains']} chains: num_active_states / num_large_states (>= 1% "
         "of frames) / obs_log_lik",
         f"{_rhat(rhat['num_active_states'])} / {_rhat(rhat.get('num_large_states', 'nan'))} / "
         f"{_rhat(rhat['obs_log_lik'])}"),
        ("epoch decoding accuracy (log)", f"{p['epoch_decode_accuracy']:.4f}"),
        ("E learned: smallest diagonal entry, largest off-diagonal",
         f"{min(E[i][i] for i in range(len(E))):.3f}, "
         f"{max(E[i][j] for i in range(len(E)) for j in range(len(E)) if i != j):.3f}"),
        ("E on true frames (the truth): smallest diagonal entry",
         f"{min(C[i][i] for i in range(len(C))):.3f}"),
        ("V^f on the learned model (point-based upper bound)",
         f"{p['V_f_learned_model']:.3f} ({p['V_learned_model_upper']:.3f})"),
        ("V^f on the true model", f"**{p['V_f_true']:.3f}**"),
        ("V^g on the true model (point-based bounds)",
         _interval(p["V_g_true_lower"], p["V_g_true_upper"], 4)),
        ("loss V^g - V^f (upper)", f"{p['loss_upper']:.3f}"),
        (f"certificate for V^f at confidence {cert['confidence']:.2f}, without the truth",
         f"**{_interval(cert['value_lower'], cert['value_upper'])}** (contains V^f: "
         f"{checks.get('V_f_inside_certificate')})"),
        ("certified loss bound", f"{cert['loss_bound']:.3f}"),
        ("the same with factored counts (known lane and front dynamics)",
         f"{_interval(fact['value_lower'], fact['value_upper'])}, loss bound "
         f"{fact['loss_bound']:.3f}"),
        ("naive certificate (decoded states taken as true)",
         f"{_interval(naive['value_lower'], naive['value_upper'])}"),
        ("decoder error bound from calibration (largest per behaviour)",
         f"{cert['decoder_error_upper']:.4f}"),
        ("paper's certificate (Theorem 2 inverted)",
         f"eps = {float(p['certified_epsilon_paper_theorem2']):.4g}"),
    ]
    for size in cov["sizes"]:
        summ = cov["results"][str(size)]["summary"]
        s, n = summ["sound"], summ["naive"]
        rows.append((f"coverage study, {size} logged epochs, {summ['repetitions']} repetitions: "
                     f"sound / naive coverage (stated {cov['stated_confidence']}); "
                     f"their sets holding the true T and E",
                     f"{s['coverage']:.3f} {_interval(*s['coverage_interval'])} / "
                     f"{n['coverage']:.3f} {_interval(*n['coverage_interval'])}; sound "
                     f"{s['T_inside_set']:.2f}, {s['E_inside_set']:.2f}, naive "
                     f"{n['T_inside_set']:.2f}, {n['E_inside_set']:.2f}"))
    lines = ["| quantity | value |", "|---|---|"]
    lines += [f"| {name} | {value} |" for name, value in rows]
    return "\n".join(lines)


def rewrite(readme: Path, figures: Path = FIGURES) -> Path:
    """Replace the README's results section by the table of `figures`' JSON (atomically)."""
    readme = Path(readme)
    text = readme.read_text()
    if text.count(START) != 1 or text.count(END) != 1 or text.index(START) > text.index(END):
        raise ValueError(f"{readme}: needs exactly one {START} ... {END} pair, in that order")
    head, rest = text.split(START)
    _, tail = rest.split(END)
    return write_text(readme, f"{head}{START}\n{table(_load(figures))}\n{END}{tail}")


def main(argv=None):
    root = Path(__file__).resolve().parent.parent
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--figures", type=Path, default=FIGURES)
    parser.add_argument("--readme", type=Path, default=root / "README.md")
    args = parser.parse_args(argv)
    print(f"rewrote the results table of {rewrite(args.readme, args.figures)}")


if __name__ == "__main__":
    main()
