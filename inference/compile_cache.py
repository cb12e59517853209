r"""jax's persistent compilation cache for library users: a fit's compiled sweep is kept on disk,
so a second process (or a second fit whose programs match) does not compile it again.

On by default in a per-user cache folder, the platform's convention:

- Linux and other Unix: ``$XDG_CACHE_HOME/pomdp-hrc/jax`` (default ``~/.cache/pomdp-hrc/jax``);
- macOS: ``~/Library/Caches/pomdp-hrc/jax``;
- Windows: ``%LOCALAPPDATA%\pomdp-hrc\Cache\jax``.

``POMDP_HRC_CACHE_DIR`` moves it (a folder) or switches it off (``0``, ``off``, ``false`` or
empty), and so does ``fit_bphmm(..., compilation_cache=...)`` (True, False or a folder), which
wins over the variable. A folder the user gave jax itself (``JAX_COMPILATION_CACHE_DIR``, or
``jax.config.update("jax_compilation_cache_dir", ...)``) is left as it is. A folder that cannot
be created leaves the cache off; a read-only one is read, and jax's warnings about entries it
cannot write there are silenced (:func:`cache_writes_fail`). The cache is trusted code: do not
point it at a folder others can write (jax's documentation says why).
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import jax
import numpy as np

# The sampler's programs (the jits of inference.gibbs) compile with XLA:CPU's loop emitters
# instead of its newer fusion emitters when the data are small, where compiling dominates a
# fit. Measured against the previous main in one session (docs/usage.md): on the 1 x 2000 x 3
# fit of benchmarks/bench_compile.py the cold fit 78 s instead of 87 s and half the peak
# memory (818 against 1652 MB), the sweep as fast; at 4 x 14000 x 9 the sweep 4% (Gaussian)
# and 15% (VAR(1)) slower, so larger data keep the default emitters. An option this jaxlib
# does not know raises at compile time.
SMALL_DATA_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
SMALL_DATA_FRAMES = 16384  # N x T at most


def compiler_options(y) -> dict:
    """XLA compiler options of the sampler's programs for observations y [N, T, ...] (an array
    or anything with a shape): the small-data options up to SMALL_DATA_FRAMES frames N x T."""
    num_frames = int(np.prod(np.shape(y)[:2]))
    return dict(SMALL_DATA_OPTIONS) if num_frames <= SMALL_DATA_FRAMES else {}


def jit(fun, data_of, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)`` compiled with :func:`compiler_options` of the
    observations ``data_of(*args)`` when called at the top level. Called inside another trace (a
    user's jit, vmap or pmap, numpyro's "parallel" and "vectorized" chains, shard_map), where
    jax refuses compiler options on a nested jit, it is the plain jit, and the outer program's
    options apply (jax's defaults for numpyro's own pmap and vmap)."""
    nested = jax.jit(fun, **jit_kwargs)
    by_options = {(): nested}

    @functools.wraps(fun)
    def call(*args):
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(args)):
            return nested(*args)
        options = compiler_options(data_of(*args))
        key = tuple(sorted(options.items()))
        if key not in by_options:
            by_options[key] = jax.jit(fun, compiler_options=options, **jit_kwargs)
        return by_options[key](*args)

    return call


ENV = "POMDP_HRC_CACHE_DIR"
_OFF = ("", "0", "off", "false", "no")
_ours: str | None = None  # the folder this module gave jax, if any


def default_cache_dir() -> Path:
    """The platform's per-user cache folder for this project's compiled programs."""
    if sys.platform == "win32":
        base = Path(os.environ.get("LOCALAPPDATA", Path.home() / "AppData" / "Local"))
        return base / "pomdp-hrc" / "Cache" / "jax"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "pomdp-hrc" / "jax"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pomdp-hrc" / "jax"


def resolve(setting=True) -> Path | None:
    """The folder `setting` asks for: True (the variable, else the default), False (none) or a
    folder."""
    if setting is False or setting is None:
        return None
    if setting is True:
        value = os.environ.get(ENV)
        if value is None:
            return default_cache_dir()
        return None if value.strip().lower() in _OFF else Path(value).expanduser()
    return Path(setting).expanduser()


def use_compilation_cache(setting=True) -> str | None:
    """Point jax's persistent cache at the folder `setting` asks for (:func:`resolve`) and
    return the folder in use, or None when the cache is off. A folder set by the user for jax
    itself wins over this module's."""
    from jax.experimental.compilation_cache import compilation_cache as cc

    global _ours
    current = jax.config.jax_compilation_cache_dir
    if current and current != _ours:
        return current  # the user's own choice
    path = resolve(setting)
    if path is not None:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError:
            path = None if not path.is_dir() else path
    wanted = None if path is None else str(path)
    if wanted != current:
        jax.config.update("jax_compilation_cache_dir", wanted)
        cc.reset_cache()  # jax reads the folder again at its next compilation
        _ours = wanted
    return wanted


def cache_writes_fail(folder: str | None) -> bool:
    """Whether jax cannot write entries into `folder` (a read-only cache)."""
    return folder is not None and not os.access(folder, os.W_OK)
