"""The shared argument checks: TypeError for wrong types, ValueError naming the index."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from models.validation import (
    check_finite,
    check_int,
    check_probability,
    check_shape,
    check_stochastic,
    is_concrete,
)


@pytest.mark.parametrize("value", [1.0, True, "3", None, np.float32(2)])
def test_check_int_refuses_non_integers_with_type_error(value):
    with pytest.raises(TypeError, match="horizon must be an integer"):
        check_int("horizon", value, 1)


def test_check_int_range_is_a_value_error():
    assert check_int("n", np.int64(3), 1, 3) == 3
    with pytest.raises(ValueError, match="n must be >= 1, got 0"):
        check_int("n", 0, 1)
    with pytest.raises(ValueError, match="n must be <= 3, got 4"):
        check_int("n", 4, 1, 3)


def test_check_probability():
    assert check_probability("delta", 0.95, open_interval=True) == 0.95
    with pytest.raises(ValueError, match=r"delta must lie in \(0, 1\), got 1.0"):
        check_probability("delta", 1.0, open_interval=True)
    with pytest.raises(TypeError, match="delta must be a number"):
        check_probability("delta", "0.9")


def test_messages_name_the_first_bad_index():
    x = np.zeros((2, 3, 4))
    x[1, 2, 3] = np.nan
    with pytest.raises(ValueError, match=r"non-finite entry at y\[1, 2, 3\] = nan \(sequence 1\)"):
        check_finite("y", x, ("sequence",))
    p = np.full((2, 2, 2), 0.5)
    p[1, 0] = [1.2, -0.2]
    with pytest.raises(ValueError, match=r"negative probability at T\[1, 0, 1\]"):
        check_stochastic("T", p)
    p[1, 0] = [0.5, 0.6]
    with pytest.raises(ValueError, match="row a=1, s=0 sums to 1.1"):
        check_stochastic("T", p, ("a", "s"))
    with pytest.raises(ValueError, match=r"mask must have shape \[N T\] = \(2, \?\), got \(3, 4\)"):
        check_shape("mask", np.zeros((3, 4)), (2, None), "N T")


def test_value_checks_are_skipped_while_tracing():
    @jax.jit
    def f(x):
        assert not is_concrete(x)
        check_finite("x", x)  # a tracer: no value check, no error
        return x + 1

    assert is_concrete(jnp.ones(2), np.ones(2))
    np.testing.assert_array_equal(f(jnp.full(2, jnp.nan)), jnp.full(2, jnp.nan))
