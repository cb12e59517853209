"""The README's "use a fitted model" block runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parent.parent / "README.md"


def _block(heading: str) -> str:
    text = README.read_text()
    section = text[text.index(heading):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_use_a_fitted_model_section_runs(tmp_path, monkeypatch, recwarn):
    code = _block("### Use a fitted model")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
    assert (tmp_path / "fit.nc").exists()
    decoded, fit = namespace["decoded"], namespace["fit"]
    assert decoded.states.shape == (1, 1500)
    assert decoded.states.max() < fit.num_states
    np.testing.assert_allclose(decoded.marginals.sum(-1), 1.0, atol=1e-4)
