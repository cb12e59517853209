"""The README runs as written: every python block in a fresh Python process (as a user would
run it) from an empty working directory, every shell command names a real target or module,
every page it points to exists, and it stays short."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
TEXT = README.read_text()
PYTHON_BLOCKS = re.findall(r"```python\n(.*?)```", TEXT, re.S)
SHELL_BLOCKS = re.findall(r"```sh\n(.*?)```", TEXT, re.S)
# What each block must leave behind, checked after it runs (the blocks print, users read).
CHECKS = {
    "fit_bphmm": """
assert decoded.states.shape == (1, 250) and decoded.states.max() <= fit.num_states
assert np.allclose(decoded.marginals.sum(-1), 1.0, atol=1e-4)
assert set(persistent.summary) >= {"H_P", "K_P", "jaccard", "co_assignment_agreement"}
""",
    "learn_pomdp": """
assert pomdp.num_states == report["pomdp"]["num_states"] > 0
assert report["V_f_learned_model"] <= report["V_learned_model_upper"] + 1e-9
""",
}


def test_readme_is_short_and_has_its_blocks():
    assert len(TEXT.splitlines()) <= 250
    assert len(PYTHON_BLOCKS) == len(CHECKS)
    for block, name in zip(PYTHON_BLOCKS, CHECKS):
        assert name in block, name


# The learn_pomdp block takes about 3 minutes of a worker (the pipeline at scale "tiny", which
# the default tier also runs in tests/test_experiments.py and tests/test_pipeline_data.py):
# it runs in the slow tier, the fit_bphmm block in both.
@pytest.mark.parametrize("index", [pytest.param(i, marks=pytest.mark.slow)
                                   if name == "learn_pomdp" else i
                                   for i, name in enumerate(CHECKS)])
def test_python_block_runs(index, tmp_path):
    name = list(CHECKS)[index]
    script = tmp_path / "readme_block.py"
    script.write_text(PYTHON_BLOCKS[index] + CHECKS[name] + 'print("README OK")\n')
    out = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                         text=True, timeout=900, check=False,
                         env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert out.returncode == 0 and "README OK" in out.stdout, out.stderr[-3000:]


def test_shell_commands_name_real_targets():
    targets = set(re.findall(r"^([a-z-]+):", (REPO / "Makefile").read_text(), re.M))
    for block in SHELL_BLOCKS:
        for line in block.splitlines():
            command = line.split("#")[0].split()
            assert command[0] == "make" and command[1] in targets, line


def test_pages_it_points_to_exist():
    for path in set(re.findall(r"`((?:docs|figures|inference|models|experiments|benchmarks|"
                               r"tests)/[\w./-]+)`", TEXT)) | {"CONTRIBUTING.md"}:
        if "<" not in path:
            assert (REPO / path).exists(), path
