"""Shared plumbing for experiment scripts: atomic outputs, scales, argparse.

Every experiment module exposes

    OUTPUTS: tuple[str, ...]    # names written as figures/<name>.png and figures/<name>.json
    def run(*, scale="default", seed=0, out_dir=FIGURES) -> dict
                                # computes, plots, writes, returns the numbers
    def main(argv=None)         # argparse wrapper: --scale, --seed, --out-dir

`scale` is one of SCALES: "tiny" (seconds, used by the test suite), "default" (what
`make reproduce` runs on a 2-core CPU) and "paper" (the paper's full sizes).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FIGURES = ROOT / "figures"
SCALES = ("tiny", "default", "paper")


def _to_jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v) for v in obj]
    if isinstance(obj, (np.ndarray,)) or hasattr(obj, "__array__") and not np.isscalar(obj):
        return _to_jsonable(np.asarray(obj).tolist())
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        value = float(obj)
        # JSON has no inf/nan: write them as strings so nothing is silently dropped.
        return value if np.isfinite(value) else str(value)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _atomic_write(path: Path, write: Callable[[str], None]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_json(path: Path, data: dict) -> Path:
    """Write `data` as indented JSON atomically (temp file + rename)."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            json.dump(_to_jsonable(data), fh, indent=2, sort_keys=False)
            fh.write("\n")

    return _atomic_write(path, write)


def write_text(path: Path, text: str) -> Path:
    """Write `text` to `path` atomically (temp file + rename)."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            fh.write(text)

    return _atomic_write(path, write)


def save_figure(fig, path: Path, **kwargs) -> Path:
    """Save a matplotlib figure atomically and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    kwargs.setdefault("dpi", 120)
    kwargs.setdefault("bbox_inches", "tight")
    fmt = path.suffix.lstrip(".") or "png"
    try:
        return _atomic_write(path, lambda tmp: fig.savefig(tmp, format=fmt, **kwargs))
    finally:
        plt.close(fig)


def save_outputs(out_dir: Path, name: str, data: dict, fig=None) -> dict:
    """Write figures/<name>.json (and .png when `fig` is given); return `data`."""
    out_dir = Path(out_dir)
    if fig is not None:
        save_figure(fig, out_dir / f"{name}.png")
    write_json(out_dir / f"{name}.json", data)
    return data


def check_scale(scale: str) -> str:
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {SCALES}, got {scale!r}")
    return scale


def parse_args(description: str, argv=None, extra=None) -> argparse.Namespace:
    """The experiments' one command line: --scale, --seed, --out-dir, plus what `extra(parser)`
    adds for one script."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--scale", choices=SCALES, default="default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out-dir", type=Path, default=FIGURES)
    if extra is not None:
        extra(parser)
    args = parser.parse_args(argv)
    use_compilation_cache()
    return args


def compilation_cache_dir(environ=os.environ) -> str:
    """The folder of jax's persistent compilation cache for this run: the user's
    ``JAX_COMPILATION_CACHE_DIR`` (which jax also reads itself) or ``.jax-cache/``."""
    return environ.get("JAX_COMPILATION_CACHE_DIR") or str(ROOT / ".jax-cache")


def use_compilation_cache() -> None:
    """Keep compiled programs between runs of the experiments' command lines (a rerun of the
    pipeline compiles its sampler again otherwise: 230 s against 165 s with the cache)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", compilation_cache_dir())


def use_agg_backend() -> None:
    """Plot without a display (CI, headless servers)."""
    import matplotlib

    matplotlib.use("Agg")
