"""The project's modules form no import circle, lazy imports (inside functions) included, and
nothing outside experiments/ imports experiments.pipeline (CONTRIBUTING.md, layers)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("models", "inference", "experiments", "benchmarks")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _imports(path: Path, name: str, known: set) -> set:
    """Every project module `path` imports anywhere in its body (a `from a import b` counts as
    a.b when that is a module, else as a)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1]
                                + ([base] if base else []))
            for alias in node.names:
                full = f"{base}.{alias.name}"
                out.add(full if full in known else base)
    return {m for m in out if m in known and m != name}


def _graph() -> dict:
    mods = _modules()
    known = set(mods)
    return {name: _imports(path, name, known) for name, path in mods.items()}


def _cycle(graph: dict):
    """One import circle of `graph` as a list of modules, or None."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        state[node] = "done"
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_no_import_circle():
    circle = _cycle(_graph())
    assert circle is None, "import circle: " + " -> ".join(circle)


def test_the_cycle_finder_finds_a_planted_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}
    assert _cycle(graph) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_lazy_imports_are_read(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("def f():\n    from inference import sweep\n    import models.bphmm\n")
    assert _imports(path, "m", {"inference", "inference.sweep", "models.bphmm"}) == {
        "inference.sweep", "models.bphmm"}


def test_only_experiments_import_the_testbed_script():
    graph = _graph()
    users = sorted(name for name, deps in graph.items()
                   if "experiments.pipeline" in deps and not name.startswith("experiments."))
    assert users == []
    tests = [p.name for p in sorted((ROOT / "tests").glob("test_*.py"))
             if "experiments.pipeline" in _imports(p, "tests." + p.stem, set(graph))
             or "experiments" in _imports(p, "tests." + p.stem, set(graph))
             and "import pipeline" in p.read_text()]
    # Tests of the testbed run and its command line only.
    assert set(tests) <= {"test_experiments.py", "test_pipeline_data.py",
                          "test_pipeline_blocks.py"}, tests


def test_library_does_not_import_scripts():
    graph = _graph()
    bad = {name: sorted(d for d in deps if d.split(".")[0] in ("experiments", "benchmarks"))
           for name, deps in graph.items() if name.split(".")[0] in ("models", "inference")}
    assert {k: v for k, v in bad.items() if v} == {}


def test_models_do_not_import_inference():
    graph = _graph()
    bad = {name: sorted(d for d in deps if not d.startswith("models"))
           for name, deps in graph.items() if name.startswith("models")}
    assert {k: v for k, v in bad.items() if v} == {}
