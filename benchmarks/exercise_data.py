"""Generated exercise routines: a stand-in for the motion-capture benchmark of BP-AR-HMM papers.

The standard real-data test of BP-AR-HMM samplers (Fox, Hughes, Sudderth, Jordan, "Joint
modeling of multiple time series via the beta process with application to motion capture
segmentation", Annals of Applied Statistics 2014; Hughes, Fox, Sudderth, NIPS 2012) is six
recordings of two people doing exercise routines (jumping jacks, arm circles, side twists,
squats, knee raises, toe touches, ...), 12 joint angles at 120 Hz, block-averaged over 12
frames, fit with VAR(1) emissions; 12 behaviours, each recording showing some of them. That
data is not shipped here, so :func:`generate` draws recordings with the same structure and the
properties that make it hard:

* **Behaviours are periodic movements**, not levels: exercise ``k`` moves a few joints (3-6 of
  the 12) around its posture ``m_k`` at its own frequency (0.4-1.5 Hz, a second harmonic at a
  quarter of the amplitude); the joints it moves and their phases are its own. Exercises come
  in similar pairs (two variants of toe touches: the same joints, close postures, different
  phases or frequencies), so some pairs are close.
* **People differ**: sequence ``i`` belongs to person ``i % 2``; each person has their own
  posture offset (0.3 of a joint's spread), amplitude (x 0.8-1.25 per exercise) and tempo
  (x 0.85-1.15 per exercise and recording).
* **Repetitions are not identical**: the phase drifts as a random walk (0.5 rad per sqrt(s))
  and the amplitude varies from cycle to cycle (10% sd, smooth).
* **Transitions take time**: 0.5-1.5 s of smooth blending between two exercises (labelled
  with the exercise that follows, as an annotator who marks onsets would).
* **Sensor noise**: white noise of 0.05 of a joint's spread per 120 Hz frame, plus a slow
  drift (an AR(1) with a 5 s time constant, 0.1 of the spread).
* **Sharing is uneven**: of the ``num_behaviours`` exercises, each recording does a random
  subset of 4-8 (every exercise in at least one recording), each for 5-15 s at a time: the
  subset once in random order, then 0-3 more bouts (no exercise twice in a row).

After :func:`models.recordings.block_average`-style averaging over ``block`` frames (12: 10 Hz,
as in the papers) every dimension is standardised. Everything is a deterministic function of
``seed``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["generate"]

RATE_HZ = 120.0


def _exercises(rng, k, dim):
    """Per exercise: posture [k, D], amplitudes [k, D], phases [k, D], frequency [k]."""
    posture = np.zeros((k, dim))
    amp = np.zeros((k, dim))
    phase = np.zeros((k, dim))
    freq = np.zeros(k)
    for j in range(k):
        if j % 2 == 1 and rng.uniform() < 0.5:  # a variant of the previous exercise
            posture[j] = posture[j - 1] + 0.4 * rng.standard_normal(dim)
            amp[j] = amp[j - 1] * rng.uniform(0.7, 1.3, dim)
            phase[j] = phase[j - 1] + rng.uniform(0.5, 2.5) * rng.choice([-1, 1], dim)
            freq[j] = freq[j - 1] * rng.uniform(0.7, 1.4)
            continue
        posture[j] = rng.standard_normal(dim)
        moving = rng.choice(dim, int(rng.integers(3, 7)), replace=False)
        amp[j, moving] = rng.uniform(0.5, 2.0, moving.size)
        phase[j] = rng.uniform(0, 2 * np.pi, dim)
        freq[j] = rng.uniform(0.4, 1.5)
    return posture, amp, phase, freq


def _routine(rng, behaviours, num_extra):
    """Every exercise of the set once in random order, then ``num_extra`` more bouts."""
    bouts = [int(b) for b in rng.permutation(behaviours)]
    while len(bouts) < len(behaviours) + num_extra:
        bouts.append(int(rng.choice([b for b in behaviours if b != bouts[-1]])))
    return bouts


def _smooth_noise(rng, n, tau_frames, sd):
    """AR(1) noise with time constant ``tau_frames`` and stationary sd ``sd``, [n]."""
    a = np.exp(-1.0 / tau_frames)
    e = rng.standard_normal(n) * sd * np.sqrt(1 - a * a)
    out = np.empty(n)
    out[0] = sd * rng.standard_normal()
    for t in range(1, n):
        out[t] = a * out[t - 1] + e[t]
    return out


def _recording(rng, bouts, ex, person, dim):
    posture, amp, phase, freq = ex
    offset, amp_scale = person
    frames, labels = [], []
    prev_end = None
    for b in bouts:
        n = int(rng.uniform(5, 15) * RATE_HZ)
        tempo = freq[b] * rng.uniform(0.85, 1.15)
        t = np.arange(n) / RATE_HZ
        drift = np.cumsum(rng.standard_normal(n)) * 0.5 / np.sqrt(RATE_HZ)
        theta = 2 * np.pi * tempo * t + drift + rng.uniform(0, 2 * np.pi)
        cycle_amp = 1 + _smooth_noise(rng, n, RATE_HZ / tempo, 0.1)
        a = amp[b] * amp_scale[b]
        x = (posture[b] + offset
             + cycle_amp[:, None] * a * (np.sin(theta[:, None] + phase[b])
                                         + 0.25 * np.sin(2 * theta[:, None] + 2 * phase[b])))
        if prev_end is not None:  # blend from where the last bout ended
            m = min(int(rng.uniform(0.5, 1.5) * RATE_HZ), n)
            w = 0.5 - 0.5 * np.cos(np.pi * np.arange(m) / m)
            x[:m] = (1 - w[:, None]) * prev_end + w[:, None] * x[:m]
        prev_end = x[-1]
        frames.append(x)
        labels.append(np.full(n, b))
    x = np.concatenate(frames)
    x += 0.05 * rng.standard_normal(x.shape)
    x += np.stack([_smooth_noise(rng, len(x), 5 * RATE_HZ, 0.1) for _ in range(dim)], axis=1)
    return x, np.concatenate(labels)


def generate(seed: int, *, num_seq: int = 6, num_behaviours: int = 12, dim: int = 12,
             block: int = 12, person_offset: float = 0.3, return_info: bool = False):
    """Exercise routines (see the module docstring), block-averaged and standardised.

    ``person_offset``: the sd of each person's posture offset (0.0: people differ only in
    amplitude and tempo, the control that shows what the offsets cost a model without them).

    Returns: y float32 [N, T, D], mask bool [N, T] (False past a recording's end), z_true int
    [N, T] (-1 past the end; a block's label is its most frequent frame label); with
    ``return_info`` also {"per_sequence" (exercise sets), "lengths"}.
    """
    rng = np.random.default_rng([seed, 12])
    ex = _exercises(rng, num_behaviours, dim)
    people = [(person_offset * rng.standard_normal(dim), rng.uniform(0.8, 1.25, num_behaviours))
              for _ in range(2)]
    while True:  # every exercise in some recording
        sets = [rng.choice(num_behaviours, int(rng.integers(4, 9)), replace=False)
                for _ in range(num_seq)]
        if len(set(np.concatenate(sets))) == num_behaviours:
            break
    ys, zs = [], []
    for i in range(num_seq):
        bouts = _routine(rng, list(sets[i]), int(rng.integers(0, 4)))
        x, lab = _recording(rng, bouts, ex, people[i % 2], dim)
        nb = len(x) // block
        ys.append(x[:nb * block].reshape(nb, block, dim).mean(1))
        zs.append(np.array([np.bincount(lab[j * block:(j + 1) * block]).argmax()
                            for j in range(nb)]))
    lengths = [len(v) for v in ys]
    t_max = max(lengths)
    y = np.zeros((num_seq, t_max, dim))
    z = np.full((num_seq, t_max), -1)
    mask = np.zeros((num_seq, t_max), bool)
    for i, (v, lab) in enumerate(zip(ys, zs)):
        y[i, :len(v)], z[i, :len(v)], mask[i, :len(v)] = v, lab, True
    mean, sd = y[mask].mean(0), y[mask].std(0)
    y = np.where(mask[..., None], (y - mean) / sd, 0.0)
    out = (y.astype(np.float32), mask, z)
    if not return_info:
        return out
    return out + ({"per_sequence": [sorted(map(int, s)) for s in sets], "lengths": lengths},)
