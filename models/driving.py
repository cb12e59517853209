"""Driver-assistance testbed: a generative stand-in for the paper's OptiTrack / OpenDS data.

A driver on a road of `num_lanes` lanes (lane 0 = leftmost) shows one of six behaviours; three
3-D markers (left hand, right hand, steering wheel; metres, car frame x forward, y left, z up)
are recorded at `frame_rate` Hz. Decisions are made every `epoch_frames` frames (an *epoch*,
0.5 s by default) and the decision-level process over

    S = S_D x S_R x S_E = behaviour x lane x front vehicle,    s = (d * num_lanes + lane) * 2 + f

is exactly Markov by construction: behaviour, lane and front vehicle change only at epoch
boundaries, and

    T[a, s, s'] = P_a(d' | d, f) * 1[lane' = clip(lane + delta(d, d'))] * P(f' | f),

where delta = -1 / +1 when the driver *enters* turn_left / turn_right (clipped at the road
edges) and 0 otherwise. Robot actions (none, advice, warning) shorten distractions (phone,
console, mirror) and damp their onset; "none" is the baseline. `decision_model` returns that truth
(T, R, b0) as float64 numpy arrays; `interaction_log` and `demonstrations` simulate it factor by
factor (separate draws for behaviour and front vehicle), so a chi-square test of simulated counts
against T checks both.

Frames: per behaviour a steady pose (steering angle, hand offsets from their grip on the rim),
shifted by the driver's constant offsets (one driver per sequence or log; see TestbedConfig),
an AR(1) wobble around it (so a behaviour's frames are roughly Gaussian for one driver), i.i.d.
sensor noise, and per-marker dropout runs (NaN in that marker's 3 coordinates; the frame's mask
is False when any marker is missing). When the behaviour changes at an epoch boundary the pose
travels to the new one over `travel_s` seconds (smoothstep); travel frames carry the entered
behaviour's label. `sample_frames` draws i.i.d. frames from a behaviour's steady-state
distribution over the population of drivers (a fresh driver per frame; the stationary law of
the wobble plus noise, no dropouts), so any decoder's confusion matrix can be measured against
the truth: the population-average one a decoder faces with a new driver.

Profiles: `TestbedConfig()` (= `TestbedConfig.profile("default")`) is the realistic testbed,
whose behaviours overlap frame by frame (confusion matrix in the TestbedConfig docstring);
`TestbedConfig.profile("clean")` is the earlier one, whose behaviours separate perfectly.

Randomness: every random function takes a `jax.random` key (an int seed is accepted and read as
`jax.random.PRNGKey(seed)`); the key's data seeds a numpy `SeedSequence` whose spawned children
are the named streams, one per draw (`models.rng.streams`). Same key, same data. The generators
run on the host in numpy float64 (sequential loops and recurrences; this also avoids
recompiling JAX's PRNG for every new shape), so they are not meant to be called under `jit`.
Datasets come back as numpy arrays; floats are cast to JAX's default dtype (float32, or float64
under `jax_enable_x64`).
"""

from __future__ import annotations

import dataclasses
import math
import types
from dataclasses import dataclass
from typing import NamedTuple

import jax
import numpy as np
import scipy.signal

from models.pomdp import POMDP, product_observation, product_state_index, product_state_split
from models.rng import streams

BEHAVIOURS = ("straight", "turn_left", "turn_right", "phone", "console", "mirror")
ACTIONS = ("none", "advice", "warning")
MARKERS = ("left_hand", "right_hand", "wheel")
COORDS = tuple(f"{m}_{c}" for m in MARKERS for c in "xyz")  # the 9 columns of y

STRAIGHT, TURN_LEFT, TURN_RIGHT, PHONE, CONSOLE, MIRROR = range(6)
DISTRACTIONS = (PHONE, CONSOLE, MIRROR)
NONE, ADVICE, WARNING = range(3)
REWARD_CATEGORIES = ("safe", "distracted", "danger")  # rows of TestbedConfig.reward_table

_NUM_POSE = 7  # pose parameters: steering angle, left-hand offset (3), right-hand offset (3)


def _is_prob(x) -> bool:
    return 0.0 <= float(x) <= 1.0


@dataclass(frozen=True)
class TestbedConfig:
    """Parameters of the testbed (validated on construction; immutable and hashable).

    Timing: `frame_rate` (Hz), `epoch_frames` (frames per decision epoch), `travel_s` (seconds a
    pose change takes; must fit in one epoch). Road: `num_lanes`, `start_lane` (b0's lane; None =
    middle lane). Sensor: `noise_std` (metres, i.i.d. per coordinate), `dropout_rate` (approximate
    fraction of frames a marker is missing), `dropout_mean_length` (mean run length, frames).

    Behaviour process (per epoch): `mean_dwell_s[d]` is behaviour d's mean duration under action
    "none" (stay probability 1 - epoch_s / mean_dwell_s[d]); leaving straight goes to the other
    five with weights `straight_exit_weights`, the turn weights multiplied by `front_turn_factor`
    when a front vehicle is present (overtaking); turns and distractions return to straight.
    Actions: a distraction's leave probability p becomes p + (1 - p) * action_exit_boost[a], and
    the onset probability of each distraction from straight is multiplied by
    1 - action_onset_damping[a] (the removed mass stays straight). Front vehicle: a 2-state chain
    with per-epoch `front_appear` (absent -> present) and `front_leave` (present -> absent).

    Reward: `reward_table[c][a]` with c = 0 safe (no distraction), 1 distracted without a front
    vehicle, 2 distracted with a front vehicle ("danger"), a in ACTIONS. Defaults lie in [-1, 1]
    (Rmax = 1): a warning in danger earns 1, a needless warning costs 0.5.

    Kinematics (metres / radians): wheel hub `hub`, rim radius `rim_radius` (hands grip the rim
    at 9 and 3 o'clock), wheel marker on a spoke at `wheel_marker_radius` (12 o'clock at zero
    steering), steering angle `steer_angle` while turning (positive = left), right-hand targets
    `phone_target` (ear), `console_target`, `mirror_target`; AR(1) wobble with time constant
    `wobble_tau_s` and stationary standard deviations `steer_wobble_std` (rad, lane keeping),
    `turn_wobble_std` (rad, while turning), `hand_wobble_std` (hand on the wheel),
    `away_wobble_std` (right hand off the wheel).

    Drivers: each sequence of `demonstrations` and each `interaction_log` is one driver, whose
    constant offsets of the pose parameters are drawn once (`Demonstrations.offsets`): a posture
    offset with standard deviations `driver_offset_std` (steering angle in rad, then left-hand
    and right-hand x y z in metres) added to every behaviour; the driver's own turn amplitudes
    (`steer_angle` + N(0, turn_offset_std^2), per direction); the driver's own off-wheel
    targets (N(0, target_offset_std^2) per coordinate of each distraction's target); and, with
    probability `one_hand_prob`, a right hand that rests near `rest_target` (same spread)
    instead of gripping the rim while going straight. `sample_frames` draws a fresh driver per
    frame (the population law).

    Why these defaults (the "default" profile; `TestbedConfig.profile("clean")` is the earlier,
    perfectly separable testbed, `PROFILES`):

    - Sensor noise 2 mm per coordinate. Merriaux et al. (2017), "A Study of Vicon System
      Positioning Performance", Sensors 17(7):1591, measure a mean absolute error of 0.15 mm
      for static markers and below 2 mm for moving ones; the upper end is taken for a cabin,
      where few cameras see the hands (OptiTrack's "Quick Start Guide: Precision Capture" calls
      a sub-millimetre residual well tracked).
    - Dropouts: 3% of frames per marker, in runs of 24 frames (0.2 s) on average. We found no
      published per-frame dropout rate for hand markers in a vehicle cabin, so the rate is a
      choice (six times the clean profile's); runs of this length are what gap-filling studies
      treat as routine (Howarth & Callaghan (2010), "Quantitative assessment of the accuracy
      for three interpolation techniques in kinematic analysis of human movement", Computer
      Methods in Biomechanics and Biomedical Engineering: cubic splines suit gaps below 200 ms).
      Dropped frames are masked as missing data, never decoded.
    - Travel 0.4 s (48 of an epoch's 60 frames; it must end inside the 0.5 s epoch): the
      keystroke-level model's homing time, moving a hand between keyboard and mouse, is
      H = 0.4 s (Card, Moran & Newell (1980), "The keystroke-level model for user performance
      time with interactive systems", Communications of the ACM 23(7):396-410); a reach from
      the rim to the phone, the console or the mirror is a movement of the same kind.
    - Wobble time constant 0.5 s, the testbed's original value (the clean profile's 0.1 s was
      chosen only because an older sampler failed at 0.5 s).
    - Turns: 0.25 rad (14 deg) of steering, per-driver spread 0.08 rad, wobble 0.1 rad while
      turning. Lane changes use small steering angles: 3111 simulated-highway lane changes of
      51 drivers began at a mean steering-wheel angle of 2.5 deg (Schmidt, Beggiato, Hoffmann &
      Krems (2014), "A mathematical model for predicting lane changes using the steering wheel
      angle", Journal of Safety Research 49:85-90), far below the clean profile's 0.6 rad
      (34 deg). The amplitude is no fixed motor program (drivers steer less at higher speed,
      and the wheel passes back through zero mid-manoeuvre: van Winsum, de Waard & Brookhuis
      (1999), "Lane change manoeuvres and safety margins", Transportation Research Part F
      2(3):139-149), hence the turning wobble; the per-driver spread is a third of the
      amplitude, the coefficient of variation of naturalistic lane-change durations
      (6.28 +- 2.0 s over 7192 single lane changes; Olsen, Lee & Wierwille (2002), "Analysis of
      distribution, frequency, and duration of naturalistic lane changes", Proceedings of the
      Human Factors and Ergonomics Society 46th Annual Meeting). Lane keeping keeps its
      0.02 rad (1.1 deg), below the 2.5 deg at which a lane change starts.
    - Hands: drivers do not all grip at 9 and 3 o'clock. Observed on the road, they most often
      had one hand on the upper half of the wheel (Walton & Thomas (2005), "Naturalistic
      observations of driver hand positions", Transportation Research Part F 8(3):229-238); in
      a simulator, grips ranged over high-, medium- and low-control positions and changed with
      workload (De Waard, Van den Bold & Lewis-Evans (2010), "Driver hand position on the
      steering wheel while merging into motorway traffic", Transportation Research Part F
      13(2):129-140). A grip 15 deg away from 9-and-3 on the 0.19 m rim moves the hand by
      0.19 sin(15 deg) = 0.05 m: the grip offsets are 0.05 m in the wheel's plane (y, z) and
      0.02 m in depth (x), and 30% of drivers rest the right hand (thigh, gear lever) while
      going straight, taking the wheel with both hands to turn.
    - Off-wheel targets: 0.06 m per coordinate and driver, the standard deviation of a point
      uniform over a 0.2 m patch (the console's controls, the mirror's edge, where a phone is
      held), with a 0.02 m wobble while there.

    The result, measured with the oracle Gaussian ML decoder (one Gaussian per behaviour fitted
    to 50000 `sample_frames` draws with true labels, `inference.observation.ml_decode` applied
    to 50000 fresh draws per behaviour; binomial standard errors <= 0.0014), rows = true
    behaviour, columns = decoded, both in BEHAVIOURS order:

        straight    0.896  0.041  0.042  0.000  0.020  0.000
        turn_left   0.042  0.945  0.012  0.000  0.001  0.000
        turn_right  0.040  0.013  0.947  0.000  0.000  0.000
        phone       0.000  0.000  0.000  1.000  0.000  0.000
        console     0.045  0.000  0.001  0.000  0.954  0.000
        mirror      0.004  0.000  0.000  0.000  0.000  0.996

    The clean profile gives the identity (to three decimals). The confusions are physical:
    turns with a small or momentarily zero steering angle look like straight driving, a resting
    right hand looks like one on the console; a hand at the ear or at the mirror is far from
    every other pose. This is the paper's ML rule with Gaussians fitted to the true labels; a
    decoder learned from the unlabelled demonstrations of a few drivers can be expected to do
    worse on a new driver.
    """

    __test__ = False  # not a pytest test class despite its name

    frame_rate: int = 120
    epoch_frames: int = 60
    num_lanes: int = 5
    start_lane: int | None = None
    noise_std: float = 0.002
    dropout_rate: float = 0.03
    dropout_mean_length: float = 24.0
    travel_s: float = 0.4
    mean_dwell_s: tuple = (3.0, 2.5, 2.5, 4.0, 3.0, 2.5)
    straight_exit_weights: tuple = (1.0, 1.0, 1.0, 1.0, 1.0)
    front_turn_factor: float = 2.0
    action_exit_boost: tuple = (0.0, 0.3, 0.6)
    action_onset_damping: tuple = (0.0, 0.3, 0.6)
    front_appear: float = 0.1
    front_leave: float = 0.15
    reward_table: tuple = ((0.0, -0.1, -0.5), (-0.2, 0.3, 0.2), (-1.0, 0.5, 1.0))
    hub: tuple = (0.45, 0.0, 0.70)
    rim_radius: float = 0.19
    wheel_marker_radius: float = 0.15
    steer_angle: float = 0.25
    phone_target: tuple = (0.02, -0.10, 1.02)
    console_target: tuple = (0.45, -0.36, 0.48)
    mirror_target: tuple = (0.60, -0.28, 1.12)
    wobble_tau_s: float = 0.5
    steer_wobble_std: float = 0.02
    turn_wobble_std: float = 0.1
    hand_wobble_std: float = 0.004
    away_wobble_std: float = 0.02
    driver_offset_std: tuple = (0.0, 0.02, 0.05, 0.05, 0.02, 0.05, 0.05)
    turn_offset_std: float = 0.08
    target_offset_std: float = 0.06
    one_hand_prob: float = 0.3
    rest_target: tuple = (0.20, -0.25, 0.47)

    def __post_init__(self):
        def fail(name, why):
            raise ValueError(f"TestbedConfig.{name}: {why} (got {getattr(self, name)!r})")

        # Sequences become tuples, so the config stays hashable and immutable.
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, (list, tuple, np.ndarray)):
                value = tuple(tuple(v) if isinstance(v, (list, tuple, np.ndarray)) else v
                              for v in value)
                object.__setattr__(self, f.name, value)

        for name in ("frame_rate", "epoch_frames", "num_lanes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                fail(name, "must be a positive integer")
        if self.start_lane is not None and not 0 <= self.start_lane < self.num_lanes:
            fail("start_lane", f"must be None or in 0..{self.num_lanes - 1}")
        for name in ("noise_std", "dropout_rate", "steer_wobble_std", "turn_wobble_std",
                     "hand_wobble_std", "away_wobble_std", "front_turn_factor"):
            if not float(getattr(self, name)) >= 0.0:
                fail(name, "must be >= 0")
        for name in ("rim_radius", "wheel_marker_radius", "wobble_tau_s", "travel_s"):
            if not float(getattr(self, name)) > 0.0:
                fail(name, "must be > 0")
        # The driver fields (CONTRIBUTING.md, "Validation": TypeError for a wrong type,
        # ValueError naming the field and the first bad entry for a wrong value).
        def number(name, value, index=None):
            label = name if index is None else f"{name}[{index}]"
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float,
                                                                             np.number)):
                raise TypeError(f"TestbedConfig.{label} must be a number, got {value!r} "
                                f"({type(value).__name__})")
            if not math.isfinite(value):
                fail(name, "must be finite" if index is None
                     else f"entry [{index}] = {value!r} must be finite")
            return float(value)

        for name in ("turn_offset_std", "target_offset_std"):
            if not number(name, getattr(self, name)) >= 0.0:
                fail(name, "must be >= 0")
        if not 0.0 <= number("one_hand_prob", self.one_hand_prob) <= 1.0:
            fail("one_hand_prob", "must be a probability in [0, 1]")
        for name, n, what in (("driver_offset_std", _NUM_POSE, "steering angle, left-hand "
                               "x y z, right-hand x y z"), ("rest_target", 3, "x y z")):
            values = getattr(self, name)
            if not isinstance(values, tuple):
                raise TypeError(f"TestbedConfig.{name} must be a sequence of {n} numbers "
                                f"({what}), got {values!r} ({type(values).__name__})")
            if len(values) != n:
                fail(name, f"must have {n} entries ({what})")
            for i, value in enumerate(values):
                if number(name, value, i) < 0.0 and name == "driver_offset_std":
                    fail(name, f"entry [{i}] = {value!r} must be >= 0")
        if not self.dropout_mean_length >= 1.0:
            fail("dropout_mean_length", "must be >= 1 frame")
        if not self.dropout_rate / self.dropout_mean_length < 1.0:
            fail("dropout_rate", "dropout_rate / dropout_mean_length must be < 1")
        if self.travel_frames >= self.epoch_frames:
            fail("travel_s", f"travel must end inside one epoch ({self.epoch_frames} frames)")
        for name, n in (("mean_dwell_s", len(BEHAVIOURS)), ("straight_exit_weights", 5),
                        ("action_exit_boost", len(ACTIONS)),
                        ("action_onset_damping", len(ACTIONS)), ("hub", 3),
                        ("phone_target", 3), ("console_target", 3), ("mirror_target", 3)):
            if len(getattr(self, name)) != n:
                fail(name, f"must have {n} entries")
        if any(not float(m) > self.epoch_s for m in self.mean_dwell_s):
            fail("mean_dwell_s", f"every mean dwell must exceed one epoch ({self.epoch_s} s)")
        weights = np.asarray(self.straight_exit_weights, dtype=float)
        with_front = weights * np.r_[[self.front_turn_factor] * 2, [1.0] * 3]
        if (weights < 0).any() or weights.sum() <= 0 or with_front.sum() <= 0:
            fail("straight_exit_weights", "must be >= 0 with a positive sum, also after the "
                 "front_turn_factor")
        for name in ("action_exit_boost", "action_onset_damping", "front_appear", "front_leave"):
            values = getattr(self, name)
            if not all(_is_prob(v) for v in np.atleast_1d(values)):
                fail(name, "must be probabilities in [0, 1]")
        if self.front_appear + self.front_leave <= 0:
            fail("front_appear", "front_appear + front_leave must be > 0")
        try:
            table = np.asarray(self.reward_table, dtype=float)
        except ValueError:
            fail("reward_table", "must be a finite 3 x 3 table (safe/distracted/danger x action)")
        if table.shape != (len(REWARD_CATEGORIES), len(ACTIONS)) or not np.isfinite(table).all():
            fail("reward_table", "must be a finite 3 x 3 table (safe/distracted/danger x action)")

    @property
    def epoch_s(self) -> float:
        """Length of a decision epoch in seconds."""
        return self.epoch_frames / self.frame_rate

    @property
    def travel_frames(self) -> int:
        """Frames a pose change takes (at least one)."""
        return max(1, round(self.travel_s * self.frame_rate))

    @property
    def num_states(self) -> int:
        """Size of the product space: behaviours x lanes x front vehicle."""
        return len(BEHAVIOURS) * self.num_lanes * 2

    @property
    def middle_lane(self) -> int:
        """The lane a drive starts in."""
        return self.num_lanes // 2 if self.start_lane is None else self.start_lane

    def replace(self, **changes) -> TestbedConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def profile(cls, name: str = "default", **changes) -> TestbedConfig:
        """The named profile of `PROFILES` ("default": realistic drivers and sensor, the same
        as `TestbedConfig()`; "clean": the earlier, perfectly separable testbed), with optional
        further field changes."""
        if not isinstance(name, str):
            raise TypeError(f"profile name must be a str, got {name!r} ({type(name).__name__})")
        if name not in PROFILES:
            raise ValueError(f"profile name must be one of {tuple(PROFILES)}, got {name!r}")
        return cls(**{**PROFILES[name], **changes})


# Field overrides of each named profile (TestbedConfig.profile); "default" is the dataclass's
# own defaults. "clean" is the testbed as it was before the realistic profile (same seed, same
# numbers): no driver offsets, both hands always on the wheel, 0.6 rad turns, a fast 0.1 s
# wobble, 0.05 s travel, 3 mm noise and 0.5% dropouts; its six behaviours separate frame by
# frame, so its frame-level confusion matrix is the identity (TestbedConfig docstring).
PROFILES = types.MappingProxyType({
    "default": types.MappingProxyType({}),
    "clean": types.MappingProxyType({
        "noise_std": 0.003, "dropout_rate": 0.005, "dropout_mean_length": 12.0,
        "travel_s": 0.05, "steer_angle": 0.6, "wobble_tau_s": 0.1, "steer_wobble_std": 0.02,
        "turn_wobble_std": 0.02, "hand_wobble_std": 0.004, "away_wobble_std": 0.012,
        "driver_offset_std": (0.0,) * _NUM_POSE, "turn_offset_std": 0.0,
        "target_offset_std": 0.0, "one_hand_prob": 0.0}),
})

DEFAULT_CONFIG = TestbedConfig()


# --------------------------------------------------------------------------- decision level


class DecisionModel(NamedTuple):
    """Exact decision-level truth. T[a, s, s'] = P(s' | s, a) [A, S, S]; R[s, a] [S, A]; b0 [S]."""

    T: np.ndarray
    R: np.ndarray
    b0: np.ndarray
    state_names: tuple
    action_names: tuple


def state_index(behaviour, lane, front, config: TestbedConfig = DEFAULT_CONFIG):
    """Product index s = (behaviour * num_lanes + lane) * 2 + front (works on arrays)."""
    return product_state_index(behaviour, lane, front, config.num_lanes, 2)


def split_state(s, config: TestbedConfig = DEFAULT_CONFIG):
    """Inverse of `state_index`: s -> (behaviour, lane, front)."""
    return product_state_split(s, config.num_lanes, 2)


def state_names(config: TestbedConfig = DEFAULT_CONFIG) -> tuple:
    """Names `behaviour|laneL|front|clear` of the product states, in index order."""
    return tuple(f"{d}|lane{lane}|{'front' if f else 'clear'}"
                 for d in BEHAVIOURS for lane in range(config.num_lanes) for f in (0, 1))


def behaviour_transitions(config: TestbedConfig = DEFAULT_CONFIG) -> np.ndarray:
    """P_a(d' | d, front) as float64 [A, 2, D, D] (index [a, front, d, d'])."""
    nb, na = len(BEHAVIOURS), len(ACTIONS)
    stay = 1.0 - config.epoch_s / np.asarray(config.mean_dwell_s, dtype=np.float64)
    P = np.zeros((na, 2, nb, nb))
    for a in range(na):
        for f in (0, 1):
            weights = np.asarray(config.straight_exit_weights, dtype=np.float64).copy()
            if f:
                weights[:2] *= config.front_turn_factor  # turns come first in BEHAVIOURS[1:]
            exits = (1.0 - stay[STRAIGHT]) * weights / weights.sum()
            damped = exits.copy()
            damped[2:] *= 1.0 - config.action_onset_damping[a]  # distractions are [2:]
            P[a, f, STRAIGHT, 1:] = damped
            P[a, f, STRAIGHT, STRAIGHT] = 1.0 - damped.sum()
            for d in (TURN_LEFT, TURN_RIGHT):
                P[a, f, d, d] = stay[d]
                P[a, f, d, STRAIGHT] = 1.0 - stay[d]
            for d in DISTRACTIONS:
                leave = 1.0 - stay[d]
                leave = leave + (1.0 - leave) * config.action_exit_boost[a]
                P[a, f, d, d] = 1.0 - leave
                P[a, f, d, STRAIGHT] = leave
    return P


def lane_shift(config: TestbedConfig = DEFAULT_CONFIG) -> np.ndarray:
    """delta(d, d') [D, D] int: -1 on entering turn_left, +1 on entering turn_right, else 0."""
    nb = len(BEHAVIOURS)
    delta = np.zeros((nb, nb), dtype=np.int32)
    for d in range(nb):
        if d != TURN_LEFT:
            delta[d, TURN_LEFT] = -1
        if d != TURN_RIGHT:
            delta[d, TURN_RIGHT] = 1
    return delta


def front_transitions(config: TestbedConfig = DEFAULT_CONFIG) -> np.ndarray:
    """P(f' | f) [2, 2] float64 (index [f, f'])."""
    p, q = config.front_appear, config.front_leave
    return np.array([[1.0 - p, p], [q, 1.0 - q]])


def reward_category(behaviour, front):
    """0 safe, 1 distracted without a front vehicle, 2 distracted with one (arrays welcome)."""
    distracted = behaviour >= PHONE
    return distracted * (1 + front)


def decision_model(config: TestbedConfig = DEFAULT_CONFIG) -> DecisionModel:
    """The exact decision-level process as float64 numpy arrays.

    T[a, s, s'] = P_a(d'|d,f) 1[lane' = clip(lane + delta(d,d'))] P(f'|f)  [A, S, S];
    R[s, a] = reward_table[category(s)][a]  [S, A];
    b0: straight, `config.middle_lane`, front vehicle at its stationary probability
    front_appear / (front_appear + front_leave)  [S].
    """
    nb, nl, na, ns = len(BEHAVIOURS), config.num_lanes, len(ACTIONS), config.num_states
    P_beh = behaviour_transitions(config)
    delta = lane_shift(config)
    P_front = front_transitions(config)
    T = np.zeros((na, ns, ns))
    for d in range(nb):
        for lane in range(nl):
            for f in (0, 1):
                s = state_index(d, lane, f, config)
                for d2 in range(nb):
                    lane2 = min(max(lane + delta[d, d2], 0), nl - 1)
                    for f2 in (0, 1):
                        s2 = state_index(d2, lane2, f2, config)
                        T[:, s, s2] += P_beh[:, f, d, d2] * P_front[f, f2]
    d_all, _, f_all = split_state(np.arange(ns), config)
    R = np.asarray(config.reward_table, dtype=np.float64)[reward_category(d_all, f_all)]
    b0 = np.zeros(ns)
    p_front = config.front_appear / (config.front_appear + config.front_leave)
    b0[state_index(STRAIGHT, config.middle_lane, 0, config)] = 1.0 - p_front
    b0[state_index(STRAIGHT, config.middle_lane, 1, config)] = p_front
    return DecisionModel(T=T, R=R, b0=b0, state_names=state_names(config), action_names=ACTIONS)


def environment_factor(config: TestbedConfig = DEFAULT_CONFIG) -> np.ndarray:
    """The robot/environment part of T that the designer knows: `K[s, d', x']` [S, D, X].

    `P(lane', front' | s = (d, lane, f), d') = 1[lane' = clip(lane + delta(d, d'))] P(f' | f)`
    with `x' = lane' * 2 + front'`, so that `T[a, s, (d', x')] = P_a(d' | s) K[s, d', x']`
    (`inference.certificate.factored_transition_confidence_set` estimates only the first
    factor).
    """
    nb, nl, ns = len(BEHAVIOURS), config.num_lanes, config.num_states
    delta = lane_shift(config)
    P_front = front_transitions(config)
    K = np.zeros((ns, nb, nl * 2))
    d, lane, f = split_state(np.arange(ns), config)
    for d2 in range(nb):
        lane2 = np.clip(lane + delta[d, d2], 0, nl - 1)
        for f2 in (0, 1):
            K[np.arange(ns), d2, lane2 * 2 + f2] = P_front[f, f2]
    return K


def decision_pomdp(confusion, config: TestbedConfig = DEFAULT_CONFIG) -> POMDP:
    """The true decision model as a POMDP whose behaviour is observed through `confusion`.

    `confusion[b, j]` = P(observed behaviour j | true behaviour b) (e.g. a decoder's confusion
    matrix measured on true frames); lane and front vehicle are observed exactly.
    """
    dm = decision_model(config)
    E = product_observation(np.asarray(confusion, np.float64), config.num_lanes, 2)
    return POMDP(T=dm.T, E=E, R=dm.R, b0=dm.b0)


# --------------------------------------------------------------------------- helpers


def _float_dtype():
    """JAX's default float: float32, or float64 under jax_enable_x64 (context manager too)."""
    return jax.dtypes.canonicalize_dtype(np.float64)


def _policy_array(policy, config: TestbedConfig, default_uniform: bool) -> np.ndarray:
    """Validated [S, A] float64 action probabilities from None / [A] / [S, A]."""
    ns, na = config.num_states, len(ACTIONS)
    if policy is None:
        row = np.full(na, 1.0 / na) if default_uniform else np.eye(na)[NONE]
        return np.tile(row, (ns, 1))
    p = np.asarray(policy, dtype=np.float64)
    if p.shape == (na,):
        p = np.tile(p, (ns, 1))
    if p.shape != (ns, na):
        raise ValueError(f"policy must have shape ({na},) or ({ns}, {na}), got {p.shape}")
    if not np.isfinite(p).all() or (p < 0).any():
        raise ValueError("policy must hold finite, non-negative probabilities")
    bad = np.flatnonzero(np.abs(p.sum(axis=1) - 1.0) > 1e-6)
    if bad.size:
        raise ValueError(f"policy rows must sum to 1; row (state) {bad[0]} sums to "
                         f"{p[bad[0]].sum():.6g}")
    return p


def _cdf(p: np.ndarray) -> np.ndarray:
    """Row-wise CDF with the last entry exactly 1, so u in [0, 1) never falls off the end and a
    zero-probability outcome is never drawn (searchsorted side='right')."""
    c = np.cumsum(p, axis=-1)
    return c / c[..., -1:]


# --------------------------------------------------------------------------- simulation core
# The generators run on the host in numpy (float64), seeded from the JAX key: they are cheap
# sequential loops and recurrences, and this avoids recompiling JAX's PRNG for every new shape.


def _simulate_epochs(rng: np.random.Generator, s0: int, policy: np.ndarray, num_epochs: int,
                     config: TestbedConfig):
    """Factor-wise simulation of one run: states [num_epochs + 1], actions [num_epochs].

    Per epoch: a ~ policy[s]; d' ~ P_a(. | d, f); lane' = clip(lane + delta(d, d')); f' ~ P(. | f).
    """
    cdf_policy = _cdf(policy)
    cdf_beh = _cdf(behaviour_transitions(config))
    delta = lane_shift(config)
    p_front = front_transitions(config)[:, 1]
    u = rng.random((num_epochs, 3))  # action, behaviour, front
    states = np.empty(num_epochs + 1, dtype=np.int32)
    actions = np.empty(num_epochs, dtype=np.int32)
    states[0] = s = int(s0)
    top = config.num_lanes - 1
    for k in range(num_epochs):
        d, lane, f = split_state(s, config)
        a = int(np.searchsorted(cdf_policy[s], u[k, 0], side="right"))
        d2 = int(np.searchsorted(cdf_beh[a, f, d], u[k, 1], side="right"))
        lane2 = min(max(lane + int(delta[d, d2]), 0), top)
        f2 = int(u[k, 2] < p_front[f])
        s = state_index(d2, lane2, f2, config)
        actions[k], states[k + 1] = a, s
    return states, actions


def _pose_tables(config: TestbedConfig):
    """Steady pose parameters P [D, 7] and wobble standard deviations W [D, 7] per behaviour.

    Pose parameters: steering angle (rad, + = left), left-hand offset (3) and right-hand offset
    (3) from their grips on the rim at 9 and 3 o'clock.
    """
    nb = len(BEHAVIOURS)
    P = np.zeros((nb, _NUM_POSE))
    W = np.zeros((nb, _NUM_POSE))
    P[TURN_LEFT, 0] = config.steer_angle
    P[TURN_RIGHT, 0] = -config.steer_angle
    rim_right = np.asarray(config.hub) + config.rim_radius * np.array([0.0, -1.0, 0.0])
    targets = {PHONE: config.phone_target, CONSOLE: config.console_target,
               MIRROR: config.mirror_target}
    W[:, 0] = config.steer_wobble_std
    W[[TURN_LEFT, TURN_RIGHT], 0] = config.turn_wobble_std
    W[:, 1:] = config.hand_wobble_std
    for d, target in targets.items():
        P[d, 4:7] = np.asarray(target) - rim_right
        W[d, 4:7] = config.away_wobble_std
    return P, W


def _driver_offsets(rng: np.random.Generator, config: TestbedConfig, size: int) -> np.ndarray:
    """`size` drivers' constant pose offsets [size, D, 7] float64 (D = 6 behaviours).

    Per driver: a posture offset N(0, diag(driver_offset_std^2)) added to every behaviour's
    pose (how the driver sits and grips the rim), plus the driver's own turn amplitudes (one
    N(0, turn_offset_std^2) per turn direction, added to |steer_angle|), the driver's own
    off-wheel right-hand targets (N(0, target_offset_std^2) per coordinate and distraction) and,
    with probability one_hand_prob, a right hand resting at rest_target + N(0,
    target_offset_std^2) per coordinate while going straight (an offset from the 3 o'clock grip,
    so the resting hand still follows the lane-keeping wobble of the wheel, by ~4 mm). All the
    draws come from `rng` in this order, so a profile with zero spreads gives zero offsets.
    """
    nb = len(BEHAVIOURS)
    shared = rng.standard_normal((size, _NUM_POSE)) * np.asarray(config.driver_offset_std)
    turn = rng.standard_normal((size, 2)) * config.turn_offset_std
    target = rng.standard_normal((size, len(DISTRACTIONS), 3)) * config.target_offset_std
    offsets = np.repeat(shared[:, None, :], nb, axis=1)
    offsets[:, TURN_LEFT, 0] += turn[:, 0]
    offsets[:, TURN_RIGHT, 0] -= turn[:, 1]
    offsets[:, list(DISTRACTIONS), 4:7] += target
    # One-handed drivers rest the right hand (thigh, gear lever) while going straight.
    one_hand = rng.random(size) < config.one_hand_prob
    rest = rng.standard_normal((size, 3)) * config.target_offset_std
    rim_right = np.asarray(config.hub) + config.rim_radius * np.array([0.0, -1.0, 0.0])
    offsets[one_hand, STRAIGHT, 4:7] += (np.asarray(config.rest_target) - rim_right
                                         + rest[one_hand])
    return offsets


def _markers(pose: np.ndarray, config: TestbedConfig) -> np.ndarray:
    """Pose parameters [..., 7] -> marker coordinates [..., 9] (lh, rh, wheel).

    The wheel turns in the plane x = hub_x; angle 0 is 12 o'clock, positive to the left (+y).
    Hands on the wheel follow its rotation; their offsets move them off it.
    """
    hub = np.asarray(config.hub, dtype=np.float64)
    theta = pose[..., 0]

    def rim(angle, radius):
        return hub + radius * np.stack([np.zeros_like(angle), np.sin(angle), np.cos(angle)], -1)

    lh = rim(theta + math.pi / 2, config.rim_radius) + pose[..., 1:4]
    rh = rim(theta - math.pi / 2, config.rim_radius) + pose[..., 4:7]
    wheel = rim(theta, config.wheel_marker_radius)
    return np.concatenate([lh, rh, wheel], axis=-1)


def steady_pose(config: TestbedConfig = DEFAULT_CONFIG) -> np.ndarray:
    """Noise- and wobble-free marker positions of each behaviour [6, 9] float64 (metres)."""
    return _markers(_pose_tables(config)[0], config)


def _render(rng: np.random.Generator, behaviour_epochs: np.ndarray, num_frames: int,
            config: TestbedConfig, offsets: np.ndarray):
    """Frames of one run (one driver, pose offsets [6, 7]) whose epoch k shows
    behaviour_epochs[k]: y [F, 9] float64 (NaN at dropouts), missing [F, 3] bool (per marker)."""
    P, W = _pose_tables(config)
    P = P + offsets
    t = np.arange(num_frames)
    epoch, offset = t // config.epoch_frames, t % config.epoch_frames
    cur = behaviour_epochs[epoch]
    prev = behaviour_epochs[np.maximum(epoch - 1, 0)]
    # Smoothstep travel from the previous epoch's steady pose; the identity when nothing changes.
    u = np.minimum((offset + 1) / config.travel_frames, 1.0)
    s = (u * u * (3.0 - 2.0 * u))[:, None]
    mean = P[prev] + s * (P[cur] - P[prev])
    scale = W[prev] + s * (W[cur] - W[prev])

    # Unit AR(1) wobble z[t] = phi z[t-1] + sqrt(1 - phi^2) e[t], started stationary.
    phi = math.exp(-1.0 / (config.wobble_tau_s * config.frame_rate))
    e = rng.standard_normal((num_frames, _NUM_POSE))
    e[1:] *= math.sqrt(1.0 - phi * phi)
    z = scipy.signal.lfilter([1.0], [1.0, -phi], e, axis=0)
    y = _markers(mean + scale * z, config)
    y += config.noise_std * rng.standard_normal(y.shape)

    # Dropout runs per marker: a run starting at t0 with length l covers t0 .. t0 + l - 1;
    # starts ~ Bernoulli(rate / mean_length), lengths ~ Geometric(1 / mean_length) on 1, 2, ...
    nm = len(MARKERS)
    starts = rng.random((num_frames, nm)) < config.dropout_rate / config.dropout_mean_length
    lengths = rng.geometric(1.0 / config.dropout_mean_length, (num_frames, nm))
    ends = np.where(starts, t[:, None] + lengths, 0)
    missing = t[:, None] < np.maximum.accumulate(ends, axis=0)
    y[np.repeat(missing, 3, axis=1)] = np.nan
    return y, missing


def sample_frames(key, behaviour, num_frames: int, config: TestbedConfig = DEFAULT_CONFIG,
                  *, offsets=None) -> np.ndarray:
    """I.i.d. frames y [num_frames, 9] from `behaviour`'s steady-state frame distribution.

    `behaviour` is an index into BEHAVIOURS or its name. This is the stationary law of what the
    sensor shows while a driver is settled in that behaviour (wobble + noise, no dropouts, no
    travel), for measuring any decoder's confusion matrix. Driver offsets enter as a population
    law: every frame comes from a fresh driver (offsets drawn per frame, `_driver_offsets`), so
    the confusion matrix measured on these frames is the population average that a decoder
    faces with a new driver, not that of any one driver. In the "clean" profile the offsets
    are zero and this is the old per-behaviour law, number for number. With `offsets` ([6, 7],
    e.g. `InteractionLog.offsets`) every frame is that driver's: its own confusion matrix.
    """
    if isinstance(behaviour, str):
        if behaviour not in BEHAVIOURS:
            raise ValueError(f"behaviour must be one of {BEHAVIOURS}, got {behaviour!r}")
        behaviour = BEHAVIOURS.index(behaviour)
    behaviour = int(behaviour)
    if not 0 <= behaviour < len(BEHAVIOURS):
        raise ValueError(f"behaviour index must be in 0..{len(BEHAVIOURS) - 1}, got {behaviour}")
    num_frames = int(num_frames)
    if num_frames < 0:
        raise ValueError(f"num_frames must be >= 0, got {num_frames}")
    rng = streams(key, ("wobble", "noise", "offsets"))
    P, W = _pose_tables(config)
    z = rng["wobble"].standard_normal((num_frames, _NUM_POSE))
    if offsets is None:
        offsets = _driver_offsets(rng["offsets"], config, num_frames)[:, behaviour]
    else:
        offsets = np.asarray(offsets, np.float64)[behaviour]
    y = _markers(P[behaviour] + offsets + W[behaviour] * z, config)
    y += config.noise_std * rng["noise"].standard_normal(y.shape)
    return y.astype(_float_dtype())


# --------------------------------------------------------------------------- datasets


class Demonstrations(NamedTuple):
    """Demonstration set: N sequences of T frames, ground truth included (numpy arrays).

    y [N, T, 9] (NaN at dropouts), mask [N, T] (False where any marker is missing),
    behaviour / lane / front / action [N, T] int32 per frame (the frame's epoch values; travel
    frames carry the entered behaviour), epoch_states [N, K] (product index per epoch,
    K = ceil(T / epoch_frames)), epoch_actions [N, K] (action taken in epoch k; the transition
    k -> k + 1 for k < K - 1), missing [N, T, 3] (per-marker dropout indicator), offsets
    [N, 6, 7] float64 (sequence i's driver: the constant offsets of the pose parameters of each
    behaviour, steering angle and hand offsets; zero in the "clean" profile).
    """

    y: np.ndarray
    mask: np.ndarray
    behaviour: np.ndarray
    lane: np.ndarray
    front: np.ndarray
    action: np.ndarray
    epoch_states: np.ndarray
    epoch_actions: np.ndarray
    missing: np.ndarray
    offsets: np.ndarray


class InteractionLog(NamedTuple):
    """Logged interaction over E decision epochs (numpy arrays).

    states [E + 1] (product index; transitions states[k] -> states[k + 1] under actions[k]),
    behaviour / lane / front [E + 1], actions [E], frames [E + 1, epoch_frames, 9] (the frames of
    each epoch, one continuous recording cut into epochs; NaN at dropouts) and mask
    [E + 1, epoch_frames]; frames and mask are None when `with_frames=False`. offsets [6, 7]
    float64: the logged driver's constant pose offsets (one driver per log, as in
    `Demonstrations.offsets`).
    """

    states: np.ndarray
    behaviour: np.ndarray
    lane: np.ndarray
    front: np.ndarray
    actions: np.ndarray
    frames: np.ndarray | None
    mask: np.ndarray | None
    offsets: np.ndarray


def _sample_initial(rng: np.random.Generator, config: TestbedConfig, size=None):
    return np.searchsorted(_cdf(decision_model(config).b0), rng.random(size), side="right")


def demonstrations(key, config: TestbedConfig = DEFAULT_CONFIG, num_sequences: int = 4,
                   num_frames: int = 14000, *, policy=None) -> Demonstrations:
    """Paper-like demonstrations: `num_sequences` experiments of `num_frames` frames each.

    Each sequence starts from s ~ b0 and runs the decision process; actions are "none" unless
    `policy` ([A] or [S, A] action probabilities, drawn each epoch) says otherwise. Each sequence
    is one driver: its pose offsets (`Demonstrations.offsets`) are drawn once and stay constant
    over the whole sequence.
    """
    num_sequences, num_frames = int(num_sequences), int(num_frames)
    if num_sequences < 1 or num_frames < 1:
        raise ValueError(f"num_sequences and num_frames must be >= 1, got {num_sequences}, "
                         f"{num_frames}")
    policy = _policy_array(policy, config, default_uniform=False)
    num_epochs = -(-num_frames // config.epoch_frames)
    names = ["initial"] + [f"{kind}{i}" for i in range(num_sequences)
                           for kind in ("epochs", "frames")] + ["offsets"]
    rng = streams(key, names)
    s0 = _sample_initial(rng["initial"], config, num_sequences)
    offsets = _driver_offsets(rng["offsets"], config, num_sequences)
    states, actions, ys, missing = [], [], [], []
    for i in range(num_sequences):
        # num_epochs transitions; keep the K = num_epochs states that have frames.
        st, act = _simulate_epochs(rng[f"epochs{i}"], s0[i], policy, num_epochs, config)
        y, miss = _render(rng[f"frames{i}"], st[:num_epochs] // (2 * config.num_lanes),
                          num_frames, config, offsets[i])
        states.append(st[:num_epochs])
        actions.append(act)
        ys.append(y)
        missing.append(miss)
    states, actions, missing = np.stack(states), np.stack(actions), np.stack(missing)
    behaviour, lane, front = split_state(states, config)
    epoch = np.arange(num_frames) // config.epoch_frames

    def per_frame(x):
        return x[:, epoch].astype(np.int32)

    return Demonstrations(
        y=np.stack(ys).astype(_float_dtype()), mask=~missing.any(axis=-1),
        behaviour=per_frame(behaviour), lane=per_frame(lane), front=per_frame(front),
        action=per_frame(actions), epoch_states=states, epoch_actions=actions, missing=missing,
        offsets=offsets)


def interaction_log(key, config: TestbedConfig = DEFAULT_CONFIG, num_epochs: int = 2000,
                    policy=None, *, with_frames: bool = True, initial_state=None,
                    ) -> InteractionLog:
    """Logged interaction: `num_epochs` transitions under an exploration policy.

    policy: None (actions uniform at random each epoch), an [A] or an [S, A] probability array.
    initial_state: None (s ~ b0) or a product state index. with_frames=False skips the frames.
    The log is one driver: its pose offsets (`InteractionLog.offsets`) are drawn once.
    """
    num_epochs = int(num_epochs)
    if num_epochs < 0:
        raise ValueError(f"num_epochs must be >= 0, got {num_epochs}")
    policy = _policy_array(policy, config, default_uniform=True)
    rng = streams(key, ("initial", "epochs", "frames", "offsets"))
    if initial_state is None:
        s0 = int(_sample_initial(rng["initial"], config))
    else:
        s0 = int(initial_state)
        if not 0 <= s0 < config.num_states:
            raise ValueError(f"initial_state must be in 0..{config.num_states - 1}, "
                             f"got {initial_state}")
    states, actions = _simulate_epochs(rng["epochs"], s0, policy, num_epochs, config)
    behaviour, lane, front = (x.astype(np.int32) for x in split_state(states, config))
    offsets = _driver_offsets(rng["offsets"], config, 1)[0]
    frames = mask = None
    if with_frames:
        y, missing = _render(rng["frames"], behaviour, (num_epochs + 1) * config.epoch_frames,
                             config, offsets)
        shape = (num_epochs + 1, config.epoch_frames)
        frames = y.reshape(*shape, len(COORDS)).astype(_float_dtype())
        mask = ~missing.any(axis=-1).reshape(shape)
    return InteractionLog(states=states, behaviour=behaviour, lane=lane, front=front,
                          actions=actions, frames=frames, mask=mask, offsets=offsets)


class CalibrationSession(NamedTuple):
    """A scripted, annotated calibration session of one driver (numpy arrays).

    behaviour [E] int32 (the pose the driver was asked to hold in each epoch), switch [E] bool
    (the epoch's behaviour differs from the previous epoch's: its frames begin with travel),
    frames [E, epoch_frames, 9] (one continuous recording cut into epochs; NaN at dropouts),
    mask [E, epoch_frames].
    """

    behaviour: np.ndarray
    switch: np.ndarray
    frames: np.ndarray
    mask: np.ndarray


def calibration_script(rng: np.random.Generator, per_stratum: int, *, lead_in: int = 0,
                       num_behaviours: int = len(BEHAVIOURS)) -> np.ndarray:
    """A behaviour per epoch such that every (behaviour, switch) stratum has >= per_stratum
    epochs after the first `lead_in` epochs.

    Each epoch stays with probability 1/2, else switches to another behaviour uniformly at
    random; epochs are added until the rarest stratum is full. The predecessors of a switch are
    uniform over the other behaviours, whatever the log's transition law is.
    """
    per_stratum, lead_in = int(per_stratum), int(lead_in)
    if per_stratum < 1 or lead_in < 0:
        raise ValueError(f"per_stratum must be >= 1 and lead_in >= 0, got {per_stratum}, "
                         f"{lead_in}")
    counts = np.zeros((num_behaviours, 2), np.int64)  # [behaviour, switch] after the lead-in
    out = [int(rng.integers(num_behaviours))]  # a start, not returned
    while len(out) <= lead_in or counts.min() < per_stratum:
        prev = out[-1]
        nxt = prev if rng.random() < 0.5 else int(
            (prev + rng.integers(1, num_behaviours)) % num_behaviours)
        out.append(nxt)
        index = len(out) - 2  # in the returned script
        if index >= lead_in:  # the script's first epoch is held (no travel before it)
            counts[nxt, int(nxt != prev and index > 0)] += 1
    return np.asarray(out[1:], np.int32)


def calibration_session(key, offsets, per_stratum: int = 500,
                        config: TestbedConfig = DEFAULT_CONFIG, *,
                        lead_in: int = 0) -> CalibrationSession:
    """The driver with pose `offsets` ([6, 7], e.g. `InteractionLog.offsets`) performs a
    scripted sequence of behaviours (`calibration_script`): >= `per_stratum` epochs of each
    behaviour entered by a switch and as many held, after `lead_in` epochs (e.g. for adapting
    a decoder to the driver)."""
    rng = streams(key, ("script", "frames"))
    behaviour = calibration_script(rng["script"], per_stratum, lead_in=lead_in)
    y, missing = _render(rng["frames"], behaviour, behaviour.size * config.epoch_frames, config,
                         np.asarray(offsets, np.float64))
    shape = (behaviour.size, config.epoch_frames)
    switch = np.r_[False, behaviour[1:] != behaviour[:-1]]
    return CalibrationSession(behaviour=behaviour, switch=switch,
                              frames=y.reshape(*shape, len(COORDS)).astype(_float_dtype()),
                              mask=~missing.any(axis=-1).reshape(shape))
