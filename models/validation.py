"""Argument checks shared by every public function.

The rule (CONTRIBUTING.md, "Validation"):

- a wrong *type* (a float where an int is needed, an int mask where a bool one is, a config of
  the wrong class) raises `TypeError`; a wrong *value* (out of range, wrong shape, not finite,
  not normalised) raises `ValueError`;
- every message names the argument and, for arrays, the first offending index
  (`"E has a negative probability at E[1, 0, 1] = -0.2"`, `"y is not finite at an observed
  frame: sequence 2, frame 41"`);
- checks run in thin Python wrappers outside `jit`. Shape checks always run; value checks run
  only on concrete inputs (`is_concrete`), so a public function can still be traced, and the
  jitted cores assume valid input.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

__all__ = [
    "check_finite",
    "check_int",
    "check_probability",
    "check_shape",
    "check_stochastic",
    "concrete_value",
    "first_index",
    "format_index",
    "is_concrete",
]


def is_concrete(*arrays) -> bool:
    """True unless a leaf of `arrays` (any pytrees) is a jax tracer (inside `jit`, `vmap`...)."""
    return not any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(arrays))


def concrete_value(x) -> np.ndarray | None:
    """`x` as a numpy array, or None while tracing (value checks are then skipped)."""
    return np.asarray(x) if is_concrete(x) else None


def format_index(name: str, index: Sequence[int]) -> str:
    """`name[i, j]` (or `name` for a scalar)."""
    index = tuple(int(i) for i in index)
    return f"{name}[{', '.join(str(i) for i in index)}]" if index else name


def first_index(bad: np.ndarray) -> tuple[int, ...]:
    """Index of the first True entry of a boolean array (row-major order)."""
    return tuple(int(i) for i in np.argwhere(np.asarray(bad))[0])


def check_int(name: str, value, minimum: int | None = None, maximum: int | None = None) -> int:
    """`value` as a Python int; TypeError unless an integer (bools refused), else ValueError."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {value}")
    return int(value)


def check_probability(name: str, value, *, open_interval: bool = False) -> float:
    """A number in [0, 1] (or (0, 1)); TypeError for non-numbers."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise TypeError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    value = float(value)
    inside = 0.0 < value < 1.0 if open_interval else 0.0 <= value <= 1.0
    if not inside:
        interval = "(0, 1)" if open_interval else "[0, 1]"
        raise ValueError(f"{name} must lie in {interval}, got {value}")
    return value


def check_shape(name: str, x, shape: Sequence[int | None], letters: str = "") -> None:
    """`x.shape == shape`, where None matches any size; `letters` ("N T D") names the axes."""
    got = tuple(np.shape(x))
    want = tuple(shape)
    if len(got) != len(want) or any(w is not None and g != w for g, w in zip(got, want)):
        shown = ", ".join("?" if w is None else str(w) for w in want)
        label = f"[{letters}] = " if letters else ""
        raise ValueError(f"{name} must have shape {label}({shown}), got {got}")


def check_finite(name: str, x, axis_names: Sequence[str] = ()) -> None:
    """Every entry finite (concrete inputs only); the message names the first bad entry."""
    v = concrete_value(x)
    if v is None:
        return
    bad = ~np.isfinite(v)
    if bad.any():
        idx = first_index(bad)
        where = "".join(f" ({a} {i})" for a, i in zip(axis_names, idx))
        raise ValueError(f"{name} has a non-finite entry at {format_index(name, idx)} = "
                         f"{v[idx]}{where}; {int(bad.sum())} such entries")


def check_stochastic(name: str, x, axis_names: Sequence[str] = (), tol: float = 1e-6) -> None:
    """Nonnegative, finite, last axis summing to one (concrete inputs only)."""
    v = concrete_value(x)
    if v is None:
        return
    check_finite(name, v)
    if np.any(v < 0):
        idx = first_index(v < 0)
        raise ValueError(f"{name} has a negative probability at {format_index(name, idx)} = "
                         f"{v[idx]}")
    sums = v.sum(axis=-1)
    bad = np.abs(sums - 1.0) > tol
    if np.any(bad):
        idx = first_index(bad)
        where = (", ".join(f"{a}={i}" for a, i in zip(axis_names, idx)) if axis_names
                 else format_index(name, idx))
        raise ValueError(f"{name} rows must sum to one (tolerance {tol:g}): row {where} sums "
                         f"to {float(sums[idx]):.12g}")
