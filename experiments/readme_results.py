"""Rewrite the README's headline table and docs/results.md's full results table from the
figures' JSON (run by `make reproduce`).

    python -m experiments.readme_results [--figures figures/]

A page's tables lie between `<!-- headline:start -->` and `<!-- headline:end -->` (the
README's few rows) and between `<!-- results:start -->` and `<!-- results:end -->` (every
row); nothing else changes. Every number comes from `pipeline.json`, `mcmc_diagnostics.json`
and `certificate_coverage.json` of one run, so the tables cannot drift from the figures.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from experiments.common import FIGURES, write_text

START, END = "<!-- results:start -->", "<!-- results:end -->"
HEADLINE_START, HEADLINE_END = "<!-- headline:start -->", "<!-- headline:end -->"
ROOT = Path(__file__).resolve().parent.parent
PAGES = (ROOT / "README.md", ROOT / "docs" / "results.md")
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
        ("E on the session driver's frames (the truth): smallest diagonal entry",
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
        ("the same without the declared structure (joint counts)",
         _interval(p["certificate_unstructured"]["value_lower"],
                   p["certificate_unstructured"]["value_upper"])),
        ("a policy planned on the declared structure's estimate: its certificate",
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
                     f"their sets holding the true T and E; median width and loss bound",
                     f"{s['coverage']:.3f} {_interval(*s['coverage_interval'])} / "
                     f"{n['coverage']:.3f} {_interval(*n['coverage_interval'])}; sound "
                     f"{s['T_inside_set']:.2f}, {s['E_inside_set']:.2f}, naive "
                     f"{n['T_inside_set']:.2f}, {n['E_inside_set']:.2f}; sound "
                     f"{s['median_width']:.2f}, {s['median_loss_bound']:.2f}, naive "
                     f"{n['median_width']:.2f}, {n['median_loss_bound']:.2f}"))
    lines = ["| quantity | value |", "|---|---|"]
    lines += [f"| {name} | {value} |" for name, value in rows]
    return "\n".join(lines)


def headline(data: dict) -> str:
    """The README's few rows: what was learned, the plan's value against the optimum, and what
    the certificate says without the truth."""
    p = data["pipeline"]
    cert = p["certificate"]
    rows = [
        ("human states learned / true behaviours",
         f"{p['learned_num_states']} / {p['true_num_states']} (Hamming {p['hamming']:.3f})"),
        ("value of the planned policy on the true model, V^f", f"**{p['V_f_true']:.3f}**"),
        ("value of the optimal policy, V^g (planner's bounds)",
         _interval(p["V_g_true_lower"], p["V_g_true_upper"])),
        (f"certificate for V^f at confidence {cert['confidence']:.2f}, without the truth",
         f"{_interval(cert['value_lower'], cert['value_upper'])}; loss bound "
         f"{cert['loss_bound']:.2f} (true loss {p['loss_upper']:.3f})"),
        ("paper's Theorem 2 inverted at the same log",
         f"eps = {float(p['certified_epsilon_paper_theorem2']):.4g}"),
    ]
    lines = ["| quantity | value |", "|---|---|"]
    lines += [f"| {name} | {value} |" for name, value in rows]
    return "\n".join(lines)


def _replace(text: str, start: str, end: str, body: str, path: Path) -> str:
    if text.count(start) != 1 or text.count(end) != 1 or text.index(start) > text.index(end):
        raise ValueError(f"{path}: needs exactly one {start} ... {end} pair, in that order")
    head, rest = text.split(start)
    _, tail = rest.split(end)
    return f"{head}{start}\n{body}\n{end}{tail}"


def rewrite(page: Path, figures: Path = FIGURES) -> Path:
    """Replace the tables of `page` (its headline and / or full results table) by those of
    `figures`' JSON (atomically)."""
    page = Path(page)
    text = page.read_text()
    marks = [(HEADLINE_START, HEADLINE_END, headline), (START, END, table)]
    present = [m for m in marks if m[0] in text or m[1] in text]
    if not present:
        raise ValueError(f"{page}: needs exactly one {START} ... {END} pair (or "
                         f"{HEADLINE_START} ... {HEADLINE_END}), in that order")
    data = _load(figures)
    for start, end, render in present:
        text = _replace(text, start, end, render(data), page)
    return write_text(page, text)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--figures", type=Path, default=FIGURES)
    parser.add_argument("--pages", type=Path, nargs="+", default=list(PAGES))
    args = parser.parse_args(argv)
    for page in args.pages:
        print(f"rewrote the results tables of {rewrite(page, args.figures)}")


if __name__ == "__main__":
    main()
