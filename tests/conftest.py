import gc

import jax
import pytest


@pytest.fixture
def x64():
    """Run one test in float64 (`jax.enable_x64` context) without flipping the global flag."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop every compiled executable after each test module.

    Each XLA:CPU executable holds its own memory mappings, and jax's caches keep them all
    alive, so one process running the whole suite grows past the kernel's limit
    (vm.max_map_count, 65530 by default) and the next compilation segfaults inside LLVM.
    """
    yield
    jax.clear_caches()
    gc.collect()
