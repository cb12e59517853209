import jax
import pytest


@pytest.fixture
def x64():
    """Run one test in float64 (`jax.enable_x64` context) without flipping the global flag."""
    with jax.enable_x64(True):
        yield
