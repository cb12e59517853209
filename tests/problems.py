"""Shared builders of test problems (no test module imports another test module).

six_state_data: six well-separated behaviours, shared and unique across three sequences
(Gaussian or VAR(1) emissions); tiny_data / TINY: a two-sequence problem with padding and a
dropout, for fast sampler tests; tiger / random_pomdp: POMDP instances.
"""

from __future__ import annotations

import numpy as np

from models.bphmm import BPHMMConfig
from models.pomdp import POMDP, tiger  # noqa: F401  (re-exported for the tests)

# Which of the six behaviours each sequence uses: some shared by all, some unique.
USAGE = [(0, 1, 2, 3), (0, 1, 4), (0, 2, 5)]
AR_COEF = np.array([0.2, -0.3, 0.5, 0.0, -0.5, 0.3])


def six_state_data(emission, seed=0, num_frames=360, seg=30, dim=3):
    """Six well-separated states; returns standardised y [3, T, D], true z, and the means."""
    rng = np.random.default_rng(seed)
    means = np.array([[4, 0, 0], [-4, 0, 0], [0, 4, 0], [0, -4, 0], [0, 0, 4], [0, 0, -4]],
                     float)[:, :dim]
    z = np.zeros((len(USAGE), num_frames), int)
    y = np.zeros((len(USAGE), num_frames, dim))
    for i, states in enumerate(USAGE):
        # Every state of the sequence appears; the rest of the order is random.
        seq = list(states) + list(rng.choice(states, num_frames // seg - len(states)))
        rng.shuffle(seq)
        z[i] = np.repeat(seq, seg)[:num_frames]
        if emission == "gaussian":
            y[i] = means[z[i]] + 0.5 * rng.standard_normal((num_frames, dim))
        else:  # VAR(1) with state-specific dynamics and fixed point m_z
            prev = means[z[i, 0]]
            for t in range(num_frames):
                a = AR_COEF[z[i, t]]
                prev = a * prev + (1 - a) * means[z[i, t]] + 0.5 * rng.standard_normal(dim)
                y[i, t] = prev
    y = (y - y.mean((0, 1))) / y.std((0, 1))
    return y.astype(np.float32), z


TINY = BPHMMConfig(num_features=4, birth_window=5)


def tiny_data():
    y, z = six_state_data("gaussian", seed=3, num_frames=40, seg=10)
    mask = np.ones(y.shape[:2], bool)
    mask[1, 35:] = False  # trailing padding
    mask[0, 12] = False  # an interior dropout
    y[0, 12] = np.nan
    return y[:2], mask[:2]


def random_pomdp(rng, S=3, A=2, O=2, action_obs=False):
    T = rng.dirichlet(np.ones(S), (A, S))
    E = rng.dirichlet(np.ones(O), (A, S) if action_obs else (S,))
    return POMDP(T=T, E=E, R=rng.normal(size=(S, A)), b0=rng.dirichlet(np.ones(S)))
