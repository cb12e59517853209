"""Host (numpy) randomness from a JAX key: named, independent streams (CONTRIBUTING.md, "Keys").

The key's data seeds a numpy `SeedSequence` whose spawned children are the streams, one per
named draw, so the same key gives the same numbers and no two draws share a stream.
"""

from __future__ import annotations

import jax
import numpy as np


def root_seed(key) -> np.random.SeedSequence:
    """A numpy SeedSequence from a JAX key (or an int seed, read as jax.random.PRNGKey(seed))."""
    if isinstance(key, (bool, np.bool_)):
        raise TypeError(f"key must be a jax.random key or an int seed, got {key!r}")
    if isinstance(key, (int, np.integer)):
        key = jax.random.PRNGKey(int(key))
    try:
        words = np.asarray(jax.random.key_data(key)).ravel()
    except Exception as err:
        raise TypeError(f"key must be a jax.random key or an int seed, got {key!r}") from err
    return np.random.SeedSequence([int(w) for w in words.astype(np.uint32)])


def streams(key, names) -> dict:
    """Independent numpy Generators, one per named draw, derived from `key` (same key, same
    numbers). `names` fixes the order of the spawned children."""
    children = root_seed(key).spawn(len(names))
    return {name: np.random.default_rng(child) for name, child in zip(names, children)}
