"""Rewrite the benchmark table of docs/benchmarks.md from the benchmarks' result files.

    python -m benchmarks.readme_table [--readme docs/benchmarks.md]
                                      [--results-dir benchmarks/results] [--allow-quick] [--check]

`make bench` runs every `benchmarks/bench_*.py`, each of which writes
`benchmarks/results/<name>.json` (`benchmarks/common.py` documents the format), then this
script. It replaces everything between the page's `<!-- bench:start -->` and
`<!-- bench:end -->` lines (and nothing else) with one table row per result row: the figure,
our number, the baselines measured in the same run (or quoted, and then marked so), the ratios
baseline / ours, the target and whether it is met, followed by the command and date of each
result file. A missing or invalid result file, or one from a `--quick` run (unless
`--allow-quick`), is an error naming the file; the page is then left as it was. `--check`
writes nothing and fails when the page's table is not what the results give.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from benchmarks.common import RESULTS, SCHEMA
from experiments.common import write_text

README = Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md"  # the page
START = "<!-- bench:start -->"
END = "<!-- bench:end -->"

# The result files of `make bench`, in table order, and the command that writes each.
EXPECTED = {
    "bench_hmm": "python -m benchmarks.bench_hmm",
    "bench_bphmm_speed": "python -m benchmarks.bench_bphmm --mode speed",
    "bench_bphmm_scale": "python -m benchmarks.bench_bphmm --mode scale",
    "bench_bphmm_mixing": "python -m benchmarks.bench_bphmm --mode mixing",
    "bench_sweep": "python -m benchmarks.bench_sweep",
    "bench_observation": "python -m benchmarks.bench_observation",
    "bench_planning": "python -m benchmarks.bench_planning",
    "bench_exercise": "python -m benchmarks.bench_exercise",
    "bench_compile": "python -m benchmarks.bench_compile",
}


class ResultsError(ValueError):
    """A result file is missing, unreadable or not in the expected format."""


def _fail(path, message):
    raise ResultsError(f"{path}: {message}")


def _finite(v):
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def _check_measure(path, where, m, *, is_baseline):
    if not isinstance(m, dict):
        _fail(path, f"{where} must be an object, got {m!r}")
    for key in ("label", "unit"):
        if not isinstance(m.get(key), str):
            _fail(path, f"{where} needs a string {key!r}")
    if "text" in m and not isinstance(m["text"], str):
        _fail(path, f"{where}: 'text' must be a string")
    if not (_finite(m.get("value")) or m.get("value") is None and "text" in m):
        _fail(path, f"{where} needs a finite number 'value' (or null with a 'text'), "
                    f"got {m.get('value')!r}")
    if "high" in m and not _finite(m["high"]):
        _fail(path, f"{where}: 'high' must be a finite number, got {m['high']!r}")
    if is_baseline:
        if "ratio" not in m or not (m["ratio"] is None or _finite(m["ratio"])):
            _fail(path, f"{where} needs a 'ratio', a finite number or null, "
                        f"got {m.get('ratio')!r}")
        if "ratio_high" in m and not _finite(m["ratio_high"]):
            _fail(path, f"{where}: 'ratio_high' must be a finite number")
        if not isinstance(m.get("quoted"), bool):
            _fail(path, f"{where} needs a boolean 'quoted'")


def load_result(path: Path, name: str, *, allow_quick: bool = False) -> dict:
    """Read and check one result file; ResultsError (naming the file) if it is not usable."""
    path = Path(path)
    if not path.is_file():
        cmd = EXPECTED.get(name, f"the benchmark that writes {name}.json")
        raise ResultsError(f"{path}: missing; run `{cmd}` (or `make bench`) to write it")
    try:
        result = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ResultsError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(result, dict):
        _fail(path, "must hold a JSON object")
    if result.get("schema") != SCHEMA:
        _fail(path, f"schema must be {SCHEMA}, got {result.get('schema')!r}")
    if result.get("name") != name:
        _fail(path, f"name must be {name!r}, got {result.get('name')!r}")
    for key in ("command", "created"):
        if not isinstance(result.get(key), str):
            _fail(path, f"needs a string {key!r}")
    if not isinstance(result.get("quick"), bool):
        _fail(path, "needs a boolean 'quick'")
    if result["quick"] and not allow_quick:
        _fail(path, f"written by a --quick run ({result['command']}); rerun without --quick "
                    "or pass --allow-quick")
    rows = result.get("rows")
    if not isinstance(rows, list) or not rows:
        _fail(path, "needs a non-empty list 'rows'")
    for i, r in enumerate(rows):
        where = f"rows[{i}]"
        if not isinstance(r, dict):
            _fail(path, f"{where} must be an object")
        if not isinstance(r.get("figure"), str) or not r["figure"]:
            _fail(path, f"{where} needs a non-empty string 'figure'")
        if not isinstance(r.get("ours"), list) or not r["ours"]:
            _fail(path, f"{where} needs a non-empty list 'ours'")
        if not isinstance(r.get("baselines"), list):
            _fail(path, f"{where} needs a list 'baselines'")
        for j, m in enumerate(r["ours"]):
            _check_measure(path, f"{where}.ours[{j}]", m, is_baseline=False)
        for j, m in enumerate(r["baselines"]):
            _check_measure(path, f"{where}.baselines[{j}]", m, is_baseline=True)
        target, met = r.get("target"), r.get("met")
        if not (target is None and met is None
                or isinstance(target, str) and isinstance(met, bool)):
            _fail(path, f"{where} needs a string 'target' and a boolean 'met' (or both null)")
        if not isinstance(r.get("note", ""), str):
            _fail(path, f"{where}: 'note' must be a string")
    return result


def _num(v: float) -> str:
    """About three significant digits; whole numbers as integers."""
    if float(v).is_integer() and abs(v) < 1e7:
        return str(int(v))
    a = abs(v)
    if a >= 100:
        return f"{v:.0f}"
    if a >= 10:
        return f"{v:.1f}"
    if a >= 1:
        return f"{v:.2f}"
    return f"{v:.3g}"


def _measure(m: dict) -> str:
    value = m["text"] if "text" in m else (
        _num(m["value"]) + (f"-{_num(m['high'])}" if "high" in m else ""))
    text = " ".join(s for s in (m["label"], value, m["unit"]) if s)
    return text + (" (quoted, not measured here)" if m.get("quoted") else "")


def _ratio(m: dict) -> str:
    def r(v):
        return f"{v:.2f}" if v < 10 else f"{v:.1f}"

    if m["ratio"] is None:
        return "-"
    return r(m["ratio"]) + (f"-{r(m['ratio_high'])}" if "ratio_high" in m else "") + "x"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def render(results: list[dict]) -> str:
    """The lines between the markers (a Markdown table and where its numbers come from)."""
    lines = [
        "<!-- generated by `python -m benchmarks.readme_table` from benchmarks/results/*.json "
        "(`make bench`); do not edit by hand -->",
        "",
        "| figure | ours | baseline(s), same run unless quoted | ratio baseline / ours, in "
        "the baselines' order | target | met |",
        "|---|---|---|---|---|---|",
    ]
    for result in results:
        for r in result["rows"]:
            figure = r["figure"] + (f" ({r['note']})" if r.get("note") else "")
            met = "-" if r["met"] is None else ("**yes**" if r["met"] else "**no**")
            cells = [figure, "; ".join(_measure(m) for m in r["ours"]),
                     "; ".join(_measure(m) for m in r["baselines"]) or "-",
                     ("; ".join(_ratio(m) for m in r["baselines"])
                      if any(m["ratio"] is not None for m in r["baselines"]) else "-"),
                     r["target"] or "-", met]
            lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    lines += ["", "Result files (command, time in UTC, load average at the start):", ""]
    for result in results:
        load = result.get("machine", {}).get("load_average")
        load = f", load {' / '.join(f'{v:.1f}' for v in load)}" if load else ""
        cpus = result.get("machine", {}).get("cpu_count")
        cpus = f", {cpus} CPUs" if cpus else ""
        lines.append(f"- `benchmarks/results/{result['name']}.json`: `{result['command']}`, "
                     f"{result['created']}{cpus}{load}")
    return "\n".join(lines)


def replace_section(text: str, section: str, readme: Path) -> str:
    """`text` with the lines between the markers replaced by `section`."""
    lines = text.split("\n")
    starts = [i for i, line in enumerate(lines) if line.strip() == START]
    ends = [i for i, line in enumerate(lines) if line.strip() == END]
    if len(starts) != 1 or len(ends) != 1 or ends[0] < starts[0]:
        raise ResultsError(f"{readme}: needs exactly one {START} line followed by one {END} "
                           f"line (found {len(starts)} and {len(ends)})")
    return "\n".join(lines[:starts[0] + 1] + section.split("\n") + lines[ends[0]:])


def load_results(results_dir: Path = RESULTS, names=None, *, allow_quick: bool = False):
    """Every expected result file, checked, in table order."""
    names = list(EXPECTED) if names is None else list(names)
    return [load_result(Path(results_dir) / f"{n}.json", n, allow_quick=allow_quick)
            for n in names]


def update_readme(readme: Path = README, results_dir: Path = RESULTS, names=None, *,
                  allow_quick: bool = False, check: bool = False) -> bool:
    """Rewrite the README's table (atomically); returns whether it changed. With `check`,
    write nothing and raise ResultsError if it would change."""
    readme = Path(readme)
    results = load_results(results_dir, names, allow_quick=allow_quick)
    text = readme.read_text()
    new = replace_section(text, render(results), readme)
    if new == text:
        return False
    if check:
        raise ResultsError(f"{readme}: the benchmark table is not the one {results_dir} gives; "
                           "run `python -m benchmarks.readme_table`")
    write_text(readme, new)
    return True


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", type=Path, default=README)
    parser.add_argument("--results-dir", type=Path, default=RESULTS)
    parser.add_argument("--allow-quick", action="store_true",
                        help="accept results of --quick runs")
    parser.add_argument("--check", action="store_true",
                        help="write nothing; fail if the README's table is out of date")
    args = parser.parse_args(argv)
    try:
        changed = update_readme(args.readme, args.results_dir, allow_quick=args.allow_quick,
                                check=args.check)
    except ResultsError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"{args.readme}: benchmark table {'rewritten' if changed else 'already up to date'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
