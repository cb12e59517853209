"""models.pomdp: validation, product space, Cassandra format."""

import dataclasses

import numpy as np
import pytest

from models.pomdp import (
    from_cassandra,
    product_observation,
    product_space_names,
    product_state_index,
    product_state_split,
    to_cassandra,
)
from tests.problems import random_pomdp, tiger


def test_properties():
    m = tiger()
    assert (m.num_states, m.num_actions, m.num_obs) == (2, 3, 2)
    assert m.reward_max == 100.0
    assert m.observation_tensor().shape == (3, 2, 2)
    np.testing.assert_array_equal(m.first_observation_matrix(), m.E[0])


@pytest.mark.parametrize(
    "change, message",
    [
        ({"T": np.ones((3, 2, 3)) / 3}, "T must have shape"),
        ({"R": np.zeros((3, 2))}, "R must have shape"),
        ({"b0": [1.0]}, "b0 must have shape"),
        ({"E": np.ones((2, 2, 2)) / 2}, "E must have shape"),
        ({"T": np.stack([np.eye(2), [[0.5, 0.6], [0.5, 0.5]], np.eye(2)])},
         r"T rows must sum to one .* row a=1, s=0 sums to 1.1"),
        ({"b0": [0.7, 0.7]}, "b0 rows must sum to one"),
        ({"E": np.stack([np.eye(2), [[1.2, -0.2], [0, 1]], np.eye(2)])},
         r"E has a negative probability at E\[1, 0, 1\]"),
        ({"R": np.array([[np.nan, 0, 0], [0, 0, 0]])}, "R has a non-finite entry at R"),
        ({"state_names": ("a",)}, "state_names must have 2 entries"),
        ({"action_names": ("a", "a", "b")}, "action_names must be distinct"),
        ({"first_obs_action": 3}, "first_obs_action"),
    ],
)
def test_invalid_rejected(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(tiger(), **change)


def test_product_space():
    num_d, num_lanes, num_env = 3, 5, 2
    d, lane, env = np.meshgrid(np.arange(num_d), np.arange(num_lanes), np.arange(num_env),
                               indexing="ij")
    s = product_state_index(d, lane, env, num_lanes, num_env)
    np.testing.assert_array_equal(s.ravel(), np.arange(num_d * num_lanes * num_env))
    back = product_state_split(s, num_lanes, num_env)
    for x, y in zip(back, (d, lane, env)):
        np.testing.assert_array_equal(x, y)
    names = product_space_names(["straight", "left", "phone"], num_lanes, ["free", "front"])
    assert names[product_state_index(2, 3, 1, num_lanes, num_env)] == "phone|lane3|front"
    E_D = np.random.default_rng(0).dirichlet(np.ones(4), 3)  # 3 behaviours, 4 decoded symbols
    E = product_observation(E_D, num_lanes, num_env)
    assert E.shape == (30, 40)
    np.testing.assert_allclose(E.sum(axis=1), 1.0)
    for dd, ll, ee in [(0, 0, 0), (2, 4, 1), (1, 2, 0)]:
        s = product_state_index(dd, ll, ee, num_lanes, num_env)
        for od in range(4):
            o = product_state_index(od, ll, ee, num_lanes, num_env)
            assert E[s, o] == E_D[dd, od]
        assert np.isclose(E[s].sum(), 1.0)


@pytest.mark.parametrize("action_obs", [False, True])
def test_cassandra_round_trip(action_obs):
    rng = np.random.default_rng(1)
    m = random_pomdp(rng, S=4, A=3, O=2, action_obs=action_obs)
    m = dataclasses.replace(m, state_names=("s0", "s1", "s2", "s3"),
                            action_names=("up", "down", "stay"))
    text = to_cassandra(m, discount=0.9)
    back, discount = from_cassandra(text)
    assert discount == 0.9
    assert back.state_names == m.state_names and back.action_names == m.action_names
    assert back.obs_names is None
    for f in ("T", "E", "b0"):
        np.testing.assert_array_equal(getattr(back, f), getattr(m, f))
    np.testing.assert_allclose(back.R, m.R, rtol=0, atol=1e-12)
    cost, _ = from_cassandra(to_cassandra(m, values="cost"))
    np.testing.assert_allclose(cost.R, m.R, atol=1e-12)


TIGER_TEXT = """
# The tiger problem, written with wildcards the way pomdp-solve's examples do
discount: 0.95
values: reward
states: tiger-left tiger-right
actions: listen open-left open-right
observations: tiger-left tiger-right
start: uniform

T: listen
identity
T: open-left
uniform
T: open-right : * : * 0.3   # overwritten by the next line (later lines win)
T: open-right
uniform

O: listen
0.85 0.15
0.15 0.85
O: open-left : * : * 0.5
O: open-right
uniform

R: listen : * : * : * -1
R: open-left : tiger-left : * : * -100
R: open-left : tiger-right : * : * 10
R: open-right : tiger-left : * : * 10
R: open-right : tiger-right : * : * -100
"""


def test_cassandra_tiger_with_wildcards():
    m, discount = from_cassandra(TIGER_TEXT)
    ref = tiger()
    assert discount == 0.95
    assert m.state_names == ref.state_names and m.action_names == ref.action_names
    for f in ("T", "E", "R", "b0"):
        np.testing.assert_array_equal(getattr(m, f), getattr(ref, f))


def test_cassandra_reward_reduction_and_other_forms():
    text = """
    discount: 1
    values: cost
    states: 2
    actions: a b
    observations: 3
    start: 0.25 0.75
    T: * : 0
    0.5 0.5
    T: * : 1 : 1 1.0
    T: b : 1
    reset
    O: * : 0 : 2 1.0
    O: * : 1
    0.2 0.3 0.5
    R: * : * : * : * 1
    R: a : 0 : 1 : 2 10
    R: b : 1 : 0
    1 2 3
    R: a : 1
    4 4 4
    5 5 5
    """
    m, _ = from_cassandra(text)
    np.testing.assert_allclose(m.T[1, 1], [0.25, 0.75])  # reset = start distribution
    np.testing.assert_allclose(m.T[0, 1], [0.0, 1.0])
    # cost: R = -E[r]; R[0, a] = -(0.5 * 1 + 0.5 * (0.2 + 0.3 + 0.5 * 10))
    assert np.isclose(m.R[0, 0], -(0.5 * 1 + 0.5 * (0.2 * 1 + 0.3 * 1 + 0.5 * 10)))
    assert np.isclose(m.R[1, 0], -5.0)  # T(1|1,a) = 1, r = 5 for s' = 1
    assert np.isclose(m.R[1, 1], -(0.25 * 3 + 0.75 * 1))  # s' = 0 w.p. 0.25, then o = 2
    with pytest.raises(ValueError, match="unknown action"):
        from_cassandra(text.replace("T: b : 1", "T: c : 1"))
    with pytest.raises(ValueError, match="T rows must sum to one"):
        from_cassandra(text.replace("T: * : 1 : 1 1.0", ""))
