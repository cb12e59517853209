"""The README's "use a fitted model" block runs as written, in a fresh Python process (as a
user would run it), from an empty working directory."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"


def _block(heading: str) -> str:
    text = README.read_text()
    section = text[text.index(heading):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_use_a_fitted_model_section_runs(tmp_path):
    checks = """
assert decoded.states.shape == (1, 1500) and decoded.states.max() < fit.num_states
assert np.allclose(decoded.marginals.sum(-1), 1.0, atol=1e-4)
print("README OK")
"""
    script = tmp_path / "readme_block.py"
    script.write_text(_block("### Use a fitted model") + checks)
    out = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                         text=True, timeout=900, check=False,
                         env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert out.returncode == 0 and "README OK" in out.stdout, out.stderr[-3000:]
    assert (tmp_path / "fit.nc").exists()
