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

import os
import sys
from pathlib import Path

import jax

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
