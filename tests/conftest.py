import os
import tempfile

import jax
import pytest

# A persistent compilation cache shared by the whole run (and the subprocesses some tests
# start): fits with the same config and data shapes compile the sweep once (tens of seconds on
# a 2-core CPU). Keyed by JAX on the program and jaxlib version, so it never changes a result.
_CACHE = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                               os.path.join(tempfile.gettempdir(), "pomdp-hrc-jax-cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


@pytest.fixture
def x64():
    """Run one test in float64 (`jax.enable_x64` context) without flipping the global flag."""
    with jax.enable_x64(True):
        yield
