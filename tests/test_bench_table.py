"""The benchmark table of docs/benchmarks.md is generated from benchmarks/results/*.json
(benchmarks/readme_table.py): fake result files on a temporary copy of the page."""

import json
import shutil
from pathlib import Path

import pytest

from benchmarks import common, readme_table
from benchmarks.readme_table import END, EXPECTED, START, ResultsError

ROOT = Path(__file__).resolve().parent.parent


def _fake_result(name, quick=False, **row_overrides):
    ours = 0.25 if name != "bench_observation" else 0.12
    row = common.row(
        f"{name} figure", [common.measure("Gaussian", ours, "s")],
        [common.baseline("baseline A", 1.5, "s", ours),
         common.baseline("pyhsmm AR(1)", 0.26, "s", ours, high=0.38, quoted=True)],
        target="<= 0.13 s", met=ours <= 0.13)
    row.update(row_overrides)
    return {"schema": common.SCHEMA, "name": name, "command": f"python -m benchmarks.{name}",
            "quick": quick, "created": "2026-01-01T00:00:00+00:00",
            "machine": {"cpu_count": 2, "load_average": [1.0, 1.5, 2.0]}, "rows": [row],
            "raw": {}}


@pytest.fixture
def fake(tmp_path):
    """A temporary copy of the benchmarks page (docs/benchmarks.md) and a results directory
    with one fake file per benchmark."""
    readme = tmp_path / "benchmarks.md"
    shutil.copy(ROOT / "docs" / "benchmarks.md", readme)
    results = tmp_path / "results"
    results.mkdir()
    for name in EXPECTED:
        (results / f"{name}.json").write_text(json.dumps(_fake_result(name)))
    return readme, results


def _split(text):
    before, rest = text.split(START + "\n", 1)
    section, after = rest.split(END, 1)
    return before, section, after


def test_section_is_replaced_and_nothing_else(fake):
    readme, results = fake
    original = readme.read_text()
    assert readme_table.update_readme(readme, results) is True
    new = readme.read_text()
    before, section, after = _split(new)
    old_before, old_section, old_after = _split(original)
    assert (before, after) == (old_before, old_after)
    assert section != old_section
    lines = section.splitlines()
    table = [line for line in lines if line.startswith("| ") and not line.startswith("| figure |")]
    assert len(table) == len(EXPECTED)
    first = table[0]
    assert first.startswith("| bench_hmm figure | Gaussian 0.25 s | baseline A 1.50 s; "
                            "pyhsmm AR(1) 0.26-0.38 s (quoted, not measured here) | "
                            "6.00x; 1.04-1.52x | <= 0.13 s | **no** |")
    obs = next(line for line in table if line.startswith("| bench_observation figure"))
    assert obs.endswith("| **yes** |")
    for name in EXPECTED:
        assert f"`benchmarks/results/{name}.json`: `python -m benchmarks.{name}`" in section
    # idempotent, and --check agrees
    assert readme_table.update_readme(readme, results) is False
    assert readme_table.main(["--readme", str(readme), "--results-dir", str(results),
                              "--check"]) == 0


@pytest.mark.parametrize("problem, match", [
    ("missing", r"bench_planning\.json: missing; run `python -m benchmarks\.bench_planning`"),
    ("not json", r"bench_planning\.json: not valid JSON"),
    ("no rows", r"bench_planning\.json: needs a non-empty list 'rows'"),
    ("bad value", r"bench_planning\.json: rows\[0\]\.ours\[0\] needs a finite number 'value'"),
    ("bad met", r"bench_planning\.json: rows\[0\] needs a string 'target' and a boolean 'met'"),
    ("wrong name", r"bench_planning\.json: name must be 'bench_planning'"),
    ("quick", r"bench_planning\.json: written by a --quick run"),
])
def test_bad_results_name_the_file_and_leave_the_readme(fake, problem, match):
    readme, results = fake
    original = readme.read_text()
    path = results / "bench_planning.json"
    data = _fake_result("bench_planning")
    if problem == "missing":
        path.unlink()
    elif problem == "not json":
        path.write_text("{\"schema\": 1,")
    else:
        if problem == "no rows":
            data["rows"] = []
        elif problem == "bad value":
            data["rows"][0]["ours"][0]["value"] = "fast"
        elif problem == "bad met":
            data["rows"][0]["met"] = None
        elif problem == "wrong name":
            data["name"] = "bench_other"
        elif problem == "quick":
            data["quick"] = True
        path.write_text(json.dumps(data))
    with pytest.raises(ResultsError, match=match):
        readme_table.update_readme(readme, results)
    assert readme.read_text() == original
    assert readme_table.main(["--readme", str(readme), "--results-dir", str(results)]) == 1
    assert readme.read_text() == original
    if problem == "quick":  # accepted when asked for
        assert readme_table.update_readme(readme, results, allow_quick=True)


def test_readme_markers_are_checked(fake, tmp_path):
    readme, results = fake
    readme.write_text(readme.read_text().replace(END, ""))
    with pytest.raises(ResultsError, match=r"benchmarks\.md: needs exactly one"):
        readme_table.update_readme(readme, results)


def test_every_benchmark_script_has_its_result_file():
    # make bench runs benchmarks/bench_*.py; each one's results are expected by the table,
    # and the committed README table is the one the committed results give.
    scripts = {p.stem for p in (ROOT / "benchmarks").glob("bench_*.py")}
    assert {name.split("_")[0] + "_" + name.split("_")[1] for name in EXPECTED} == scripts
    assert readme_table.main(["--check"]) == 0
