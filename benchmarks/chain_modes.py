"""Why the testbed's chains disagree (issue 10: R-hat above 1.1 on the pipeline's fit).

Runs the pipeline's BP-HMM fit of the driver testbed (``inference.pipeline.fit_states`` at
the given scale and seed: four chains, default profile, Gaussian emissions on 12-frame
blocks with sequence offsets) and, at each chain's last draw:

1. the collapsed log posterior ``log p(y, F, z | hyperparameters)``
   (:func:`inference.collapsed.collapsed_log_posterior`, every chain at the best chain's
   hyperparameters, so that the numbers compare) and the states each chain uses per sequence
   with the true behaviour each one mostly covers;
2. the best single swap of the swap move (two features exchange their labels in one
   sequence, :func:`inference.split_merge.swap_once`): its change in the collapsed target;
3. the chain relabelled onto the best chain's correspondence: each (sequence, state) of the
   chain takes the label of the best chain's state that holds most of its frames (z itself
   unchanged), and the collapsed log posterior of the result.

Measured (seed 0, default scale, 2026-12-21; the fit of ``make reproduce``, R-hat 1.26 for
num_active_states and 1.64 for obs_log_lik). Chain 1 is best. Chains 0, 2 and 3 score 235,
144 and 91 nats lower. In chains 0 and 2 one state holds console for drivers 0 and 2 and phone
for drivers 1 and 3 (the offsets absorb the postures), and phone or console has a second,
small state elsewhere, so the labels disagree across sequences. No single swap gains more
than 4.4 nats. Relabelled onto chain 1's states at fixed z, the chains score 215, 439 and 109
nats below themselves: the transition frames would have to move too. They sit in the small
states that the relabelling moves, and only a new segmentation moves them. So the modes
differ in several states of several sequences at once, with their frames. The swap and
split-merge moves hold z fixed outside the moved states, and so they do not connect them.
(By hand, relabelling only chain 0's phone and console states in sequences 1 and 3 scores
63 nats below chain 0, for the same reason.)

Tried on the same fit (seed 0, default scale, 2026-12-21; R-hat of num_active_states /
obs_log_lik; chains' mean collapsed log posterior over their last 10 draws,
``BPHMMResult.chain_log_posterior``):

| change (``--set`` / ``--num-warmup``) | R-hat | chains' log posterior |
|---|---|---|
| none (the pipeline's fit) | 1.26 / 1.64 | 20967, 21161, 21012, 20964 |
| ``anneal_sweeps=150 anneal_from=0.01`` | 2.02 / 1.71 | 20917, 21053, 21084, 21149 |
| ``sequence_effects=0.5`` (another model) | 1.89 / 2.19 | 20192, 20112, 20283, 20063 |
| ``--num-warmup 1200`` (4x the warmup) | 1.23 / 1.50 | 21035, 21228, 21039, 21093 |
| ``num_split_merge=8 num_swaps=16`` (4x the tries) | 1.37 / 2.00 | 21242, 21082, 21169, 21035 |
| both (4x the warmup and the tries) | 1.77 / 2.41 | 21242, 21069, 21214, 21042 |

(The annealed warmup tempers the first 150 of the 300 warmup sweeps.) At ``--seed 1``: 3.09 /
1.46 (20083, 20114, 20101, 20058) without annealing, and with it 1.51 for obs_log_lik (20104,
20099, 20077, 20048), each chain's number of active states constant but not the same.
A longer warmup or more tries raise every chain (by ~70 nats at 1200 warmup sweeps), but with
4x the tries the chains settle within 600 sweeps and stay 200 nats apart to 1500: they are
held in different modes, whose states (printed per sequence below) differ in the transient
states of the travel blocks and in which driver's console or phone shares a state with
another behaviour.

Is it the drivers' shared posture (an offset common to all their behaviours, which the model's
offsets of each state must each absorb)? ``--oracle-shift`` subtracts it before the fit, from
the truth: each driver's mean straight-ahead frame moved to the drivers' mean (seed 0, default
scale, 2026-12-23, after that day's rounding changes; R-hat of num_active_states /
obs_log_lik, Hamming of the point segmentation on blocks, chains' mean log posterior):

| fit | R-hat | Hamming | chains' log posterior |
|---|---|---|---|
| none (the pipeline's fit) | 1.24 / 2.26 | 0.108 | 20967, 21161, 21145, 20966 |
| ``--oracle-shift`` (c = 0.2, the pipeline's) | 5.97 / 2.58 | 0.133 | 22233, 22303, 22210, 22086 |
| ``--oracle-shift``, c resampled (see below) | 1.92 / 2.16 | 0.276 | 22237, 22187, 21967, 22118 |
| ``--oracle-shift --set sequence_effects=2.0`` | 3.96 / 2.65 | 0.222 | 21564, 21435, 21607, 21625 |

(c resampled: ``--set resample_sequence_effects=True``.) No: without the posture the chains
still disagree, and a learned c still falls (to 0.04-0.10 in the four chains, measured before
the rounding changes; one state again holds phone, console or mirror for different drivers);
tighter offsets (c = 2) split behaviours by driver instead. What is left of the
drivers' differences is per behaviour (each driver's own targets of the distractions, 6 cm per
coordinate, and turn angles), and the model's offsets ``offset_ik ~ N(0, cov_k / c)`` have the
shape of the within-state covariance, a conjugate choice: the block averages barely move
within a pose in some coordinates that differ between drivers by several of their standard
deviations, so a c that lets the offsets cover the drivers lets them cover the distance
between behaviours in others. The exercise benchmark's learned c (~0.01,
benchmarks/bench_exercise.py) is the same limit. Offsets with a covariance of their own
(``offset_ik ~ N(0, diag(tau^2))``) are not conjugate to the states' covariances. One way
that keeps every collapsed target in its normal-inverse-Wishart form: carry the offsets in the
state and integrate (mean_k, cov_k) out given them (the statistics of the frames less their
offsets are linear in the per-sequence statistics); a move that gives a sequence a state it
did not use then proposes that offset from the frames, with its density in the acceptance
ratio. Not built yet.

Every table before the last was measured with births fitted to runs of frames only (today
``--set birth_similar_weight=0.0``; the default with sequence offsets is now 0.5).

Measured 2026-12-23 (seed 0, default scale, 4 chains; ``--testbed`` changes the data, the
Hamming's part within one block of a true switch printed beside it):

| fit | R-hat | Hamming (near switches) | chains' log posterior |
|---|---|---|---|
| A: no re-splits | 1.24 / 2.26 | 0.108 (0.070) | 20967, 21161, 21145, 20966 |
| B: drivers alike, no re-splits | 3.02 / 2.60 | 0.166 | 21887, 21754, 21816, 21749 |
| C: 0.1 s travel, no re-splits | 1.96 / 1.27 | 0.039 (0.031) | 23093, 23128, 23303, 23236 |
| C, ``num_swaps=100`` | 1.91 / 1.87 | 0.036 (0.031) | 23081, 22989, 23073, 23217 |
| C, ``num_resplits=4`` (*) | 2.13 / 1.33 | 0.038 (0.031) | 23293, 23193, 23305, 23258 |
| the pipeline's fit (2 re-splits) | 1.86 / 2.03 | 0.108 (0.071) | 21174, 21169, 21037, 21168 |

(A: ``--set num_resplits=0``; B: ``--testbed target_offset_std=0.0 --testbed
turn_offset_std=0.0 --testbed one_hand_prob=0.0 --oracle-shift --set num_resplits=0``; C:
``--testbed travel_s=0.1 --set num_resplits=0``, the rows below it with re-splits or swaps as
given.)

Drivers made alike do not join the chains either (each behaviour then gets a second state of
its transition blocks in every sequence). Two thirds of the default fit's Hamming lies at the
switches: the testbed labels the 0.4 s travel with the behaviour entered, which no pose model
can see (``benchmarks/travel_floor.py``: with the truth's Gaussians the block decoder makes
0.083, 0.077 of it there; at ``travel_s=0.1`` 0.027). 100 swap tries leave no swap that gains
more than 5 nats, and the chains stay apart. With re-splits (``BPHMMConfig.num_resplits``)
every chain holds each behaviour as one state shared by all drivers (without them two of the
four hold console for two drivers and phone for the other two in one state; with 4
re-splits (*) at the default travel one chain of four still did): what is left between the
chains is the transient states of the travel blocks, which set num_active_states' R-hat.
(*: a first version of the move, whose proposal was the split's two-part mixture, each split
scored under both parts; the move now uses the 2-means launch alone, at half the cost.)

Re-splits on and off at two seeds (2026-12-24, default scale; R-hat of num_active_states /
num_large_states (states with >= 1% of the blocks) / obs_log_lik; the seed-0 rows without
re-splits are A and C above, whose num_large_states was not printed then)::

    | seed, data         | re-splits | R-hat              | Hamming | chains' log posterior      |
    | 0, default         | 2         | 1.86 / 2.93 / 2.03 | 0.108   | 21174, 21169, 21037, 21168 |
    | 0, default         | 0         | 1.24 / -    / 2.26 | 0.108   | 20967, 21161, 21145, 20966 |
    | 0, travel_s=0.1    | 2         | 1.62 / 2.28 / 1.74 | 0.080   | 23149, 23272, 23267, 23259 |
    | 0, travel_s=0.1    | 0         | 1.96 / -    / 1.27 | 0.039   | 23093, 23128, 23303, 23236 |
    | 1, default         | 2         | 3.93 / 2.49 / 2.30 | 0.112   | 20077, 19814, 20031, 20102 |
    | 1, default         | 0         | 3.09 / 1.15 / 1.46 | 0.110   | 20083, 20114, 20102, 20058 |
    | 1, travel_s=0.1    | 2         | 2.25 / 3.74 / 1.29 | 0.038   | 21760, 21808, 21779, 21739 |
    | 1, travel_s=0.1    | 0         | 1.95 / 2.11 / 1.68 | 0.042   | 21769, 21734, 21612, 21806 |

No setting reaches R-hat 1.1, and re-splits do not help consistently: the chains' mean log
posterior is higher with them in three of the four pairs, lower at seed 1 on the default
data, where one chain stays 290 nats below the others. At seed 0 with 0.1 s of travel the best
chain with re-splits holds driver 3's mirror in the console state (driver 3 has no console),
Hamming 0.080. The travel states each hold more than 1% of the blocks at 0.4 s of travel, so
num_large_states does not leave them out there.

Births from windows of similar frames (``birth_similar_weight``: 0 before, 0.5 now, the
default with sequence offsets; 2026-12-24, the pipeline's two re-splits unless said)::

    | seed, data             | similar | R-hat              | Hamming | chains' log posterior      |
    | 0, default             | 0       | 1.86 / 2.93 / 2.03 | 0.108   | 21174, 21169, 21037, 21168 |
    | 0, default             | 0.5     | 3.55 / 2.99 / 1.34 | 0.109   | 21174, 21169, 21171, 21195 |
    | 1, default             | 0       | 3.93 / 2.49 / 2.30 | 0.112   | 20077, 19814, 20031, 20102 |
    | 1, default             | 0.5     | 4.54 / nan  / 1.73 | 0.113   | 19972, 20061, 20065, 19869 |
    | 0, travel_s=0.1        | 0       | 1.62 / 2.28 / 1.74 | 0.080   | 23149, 23272, 23267, 23259 |
    | 0, travel_s=0.1        | 0.5     | 1.63 / 2.04 / 1.36 | 0.039   | 23149, 23187, 23233, 23216 |
    | 1, travel_s=0.1        | 0       | 2.25 / 3.74 / 1.29 | 0.038   | 21760, 21808, 21779, 21739 |
    | 1, travel_s=0.1        | 0.5     | 2.85 / 7.69 / 1.79 | 0.059   | 21752, 21650, 21557, 21677 |
    | 0, travel_s=0.1, no rs | 0       | 1.96 / 3.67 / 1.27 | 0.039   | 23093, 23128, 23303, 23236 |
    | 0, travel_s=0.1, no rs | 0.5     | 2.66 / 2.78 / 1.42 | 0.034   | 23092, 23173, 23102, 23230 |

(nan: the number of large states never varies, within or between the chains; "no rs": no
re-splits.) With 0.1 s of travel and the pipeline's re-splits, at seed 0 the best chain no
longer holds driver 3's mirror in the console state (Hamming 0.039 against 0.080), but at
seed 1 the chains end lower and the Hamming rises from 0.038 to 0.059. obs_log_lik's R-hat
falls in three of the five pairs, and at seed 0 on the default data the four chains end
within 26 nats of one another (137 before); the number of transient states differs as much
or more between the chains (num_active_states), and the default profile's Hamming is
unchanged. On the testbed the windows are a wash; no setting reaches R-hat 1.1.

More tries a sweep, and births anchored where the state explains the data worst
(2026-12-24, 0.1 s of travel, "0.4 s" the default data; R-hat of num_active_states /
num_large_states / obs_log_lik; "more": ``--set num_split_merge=8 --set num_resplits=8 --set
num_birth_proposals=4``, four times the pipeline's tries of each move)::

    | seed, data    | change         | R-hat              | Hamming | chains' log posterior      |
    | 0             | none           | 1.63 / 2.04 / 1.36 | 0.039   | 23149, 23187, 23233, 23216 |
    | 0             | births x4      | 2.11 / 3.75 / 1.59 | 0.039   | 23263, 23202, 23258, 23279 |
    | 0             | more           | 16.0 / 1.08 / 1.22 | 0.039   | 23295, 23284, 23295, 23249 |
    | 0             | targeted       | 2.38 / 1.57 / 1.73 | 0.039   | 23149, 23202, 23199, 23295 |
    | 0             | more, targeted | 8.12 / 2.58 / 1.68 | 0.037   | 23295, 22603, 23298, 23286 |
    | 0             | 4x the warmup  | 3.60 / 3.38 / 1.18 | 0.039   | 23276, 23286, 23274, 23243 |
    | 1             | none           | 2.85 / 7.69 / 1.79 | 0.059   | 21752, 21650, 21557, 21677 |
    | 1             | re-splits x4   | 2.51 / 2.24 / 1.18 | 0.042   | 21827, 21768, 21791, 21818 |
    | 1             | split-merge x4 | 2.02 / 1.36 / 2.20 | 0.048   | 21668, 21761, 21782, 21640 |
    | 1             | births x4      | 1.99 / 1.10 / 1.32 | 0.042   | 21817, 21820, 21759, 21781 |
    | 1             | more           | 2.12 / 3.00 / 1.58 | 0.038   | 21819, 21813, 21819, 21765 |
    | 2             | none           | 1.37 / 1.57 / 1.11 | 0.049   | 24689, 24667, 24710, 24598 |
    | 2             | more           | 1.24 / 2.28 / 1.33 | 0.052   | 24585, 24654, 24682, 24639 |
    | 0, 0.4 s      | more           | 2.97 / 1.72 / 1.63 | 0.109   | 21170, 21196, 21146, 20999 |
    | 0, 0.4 s      | births x4      | 2.11 / 3.99 / 2.48 | 0.108   | 21130, 21096, 20801, 21024 |
    | 1, 0.4 s      | births x4      | 4.72 / 2.09 / 2.17 | 0.108   | 20077, 20097, 19938, 20116 |

(The default data's rows without the change are in the table above: seed 0 3.55 / 2.99 / 1.34,
0.109, 21174, 21169, 21171, 21195; seed 1 4.54 / nan / 1.73, 0.113, 19972, 20061, 20065, 19869.
"targeted": ``birth_targeted_weight=0.5``, a patch not kept: the anchor of a birth's window of
similar frames drawn half the time from the 5% of the sequence's frames that its active
features explain worst, the anchor's probability under both states in the ratio; the exact
birth/death test passed with it and, with one-frame windows, failed without that factor.) At
0.1 s of travel every extra try raises the chains' mean log posterior at seeds 0 and 1, and at
seed 1 each brings the Hamming from 0.059 to 0.038-0.048; at seed 2 "more" lowers it (by 26
nats) and the Hamming goes from 0.049 to 0.052. At the default 0.4 s "more" leaves the Hamming
at 0.109 and one chain lower (seed 0), and four births a sequence are mixed (seed 1: Hamming
0.113 -> 0.108; seed 0: one chain ends 220-330 nats below the other three). On the exercise
routines four births a sequence add states (``benchmarks/bench_exercise.py``). No setting gives
R-hat <= 1.1 on the state counts: with "more" at seed 0 the six behaviours' states hold the
same blocks in every chain (to a few blocks a sequence), the chains' mean collapsed log
posteriors lie within 46 nats, and three chains end with 10 states and one with 11, the counts
barely moving within a chain (R-hat 16); the small states hold 3 to 44 travel blocks, some of
one or two sequences only. "targeted" did not help at the pipeline's tries, and with "more" one
chain ended 690 nats below the others (driver 3's straight in a state of its own, the shared
straight state holding that driver's turn_left blocks).

Ten times the samples (2026-12-24, 0.1 s of travel, "more", 300 + 2700 sweeps: ``--testbed
travel_s=0.1 --set num_split_merge=8 --set num_resplits=8 --set num_birth_proposals=4
--num-samples 2700``, at seed 0 with ``--single-block 6``; "states": each chain's mean number
of states used over its last 300 draws, printed by the script)::

    | seed | R-hat              | Hamming | chains' log posterior      | states           |
    | 0    | 1.93 / 1.62 / 1.14 | 0.037   | 23298, 23318, 23307, 23308 | 10, 9, 9, 9      |
    | 1    | 2.19 / 1.10 / 1.61 | 0.038   | 21847, 21822, 21839, 21783 | 8.3, 9, 8, 10    |
    | 2    | 1.26 / 1.73 / 1.13 | 0.052   | 24655, 24677, 24690, 24647 | 10, 11, 10, 10.5 |

A chain's number of states does change over 3000 sweeps (seed 0: chains 1 to 3 go from 10 or
11 states to 9 between their draws 1200 and 1800, their log posteriors rising), but the chains end
in different modes at every seed: at seeds 0 and 1 one or two chains keep one or two
transient states more, 20 to 64 nats lower; at seed 2 the chains' log posteriors spread over
43 nats and one chain ends with 11 states (its Hamming, 0.052, is that of "more" over 300 +
300 sweeps; the pipeline's fit makes 0.049 there).
Seed 0's chain 0 (10 states, 86 nats below chain 3 at the last draw) is a local mode of the
collapsed target itself: six passes of single-block reassignments from the exact collapsed
conditional (``--single-block``, :func:`single_block_probe`, every state in use a candidate)
change its log posterior by +1.6 nats and leave its 10 states (the other chains: -0.3 to 0).
What separates the modes is how several sequences' travel blocks are shared out among the
transient states at once (chain 0's three larger ones hold 39, 55 and 31 blocks, chain 1's 35,
44 and 40, spread differently over the sequences): the single-block moves do not join them,
and the sampler's pairwise ones did not in 3000 sweeps. A merge that raises the collapsed
target at fixed labels need not be accepted, either: a split picks the new state's label
among the ``n_free`` unused ones, and the ratio carries ``log n_free`` for it, so with 20 free
labels a merge whose target gain is 1.7 nats leaves a split configuration that, summed over
its labels, is 20 e^-1.7 = 3.7 times as probable (the "gain" of
``benchmarks/split_merge_diagnosis.py`` is the change at fixed labels).

Usage: PYTHONPATH=. python benchmarks/chain_modes.py [--seed 0] [--scale default]
[--num-warmup N] [--num-samples N] [--set FIELD=VALUE ...] [--testbed FIELD=VALUE ...]
[--oracle-shift] [--single-block PASSES]
(--set: any BPHMMConfig field of the fit; --testbed: any TestbedConfig field of the data)
"""

from __future__ import annotations

import argparse
import ast

import jax
import jax.numpy as jnp
import numpy as np

from inference import split_merge as sm
from inference import sweep as sw
from inference.segmentation import normalised_hamming


def relabel_onto(z, f, z_ref, mask):
    """z and f with each (sequence, state) relabelled to the reference state that holds most
    of its frames (states of one sequence that map to one reference state are merged)."""
    z_new, f_new = np.array(z), np.zeros_like(f)
    for i in range(z.shape[0]):
        for k in np.unique(z[i][mask[i]]):
            here = (z[i] == k) & mask[i]
            target = np.bincount(z_ref[i][here]).argmax()
            z_new[i][z[i] == k] = target
            f_new[i, target] = True
    return z_new, f_new


def errors_near_switches(truth, seg, mask, radius=1):
    """(Hamming, its part from blocks within `radius` blocks of a change of the true behaviour,
    the share of blocks that lie there), after the one-to-one matching of normalised_hamming."""
    from scipy.optimize import linear_sum_assignment

    truth, seg, mask = np.asarray(truth), np.asarray(seg), np.asarray(mask, bool)
    near = np.zeros_like(mask)
    change = np.zeros_like(mask)
    change[:, 1:] = (truth[:, 1:] != truth[:, :-1]) & mask[:, 1:] & mask[:, :-1]
    for shift in range(-radius, radius + 1):  # a change at t: blocks t - 1 - radius .. t + radius
        near |= np.roll(change, shift, axis=1) | np.roll(change, shift - 1, axis=1)
    near &= mask
    conf = np.zeros((truth.max() + 1, seg.max() + 1))
    np.add.at(conf, (truth[mask], seg[mask]), 1)
    rows, cols = linear_sum_assignment(-conf)
    partner = dict(zip(cols, rows))
    wrong = mask & (np.vectorize(lambda k: partner.get(k, -1))(seg) != truth)
    total = mask.sum()
    return wrong.sum() / total, (wrong & near).sum() / total, near.sum() / total


def single_block_probe(f, z, mask, score, hyper, passes, rng, small=0.05, reach=2):
    """Is a chain's draw stable under single-block moves with every continuous variable
    integrated out? ``passes`` passes over the blocks of the states holding less than
    ``small`` of the blocks and the ``reach`` blocks either side of each: each block in turn
    takes a state drawn from its conditional under the collapsed posterior ``score`` (exact,
    one evaluation per candidate) among every state in use, its sequence's feature switched
    on, and the feature it left switched off if no block of that sequence uses it any more.
    A probe of the draw's neighbourhood (the blocks visited depend on z), not a kernel.
    Returns (f, z) after the passes."""
    f, z = np.array(f, bool), np.array(z, np.int32)

    @jax.jit
    def candidates_score(f, z, i, t, cands):
        def one(k):
            z_k = z.at[i, t].set(k)
            f_k = f.at[i, k].set(True)
            return score(f_k.at[i, z[i, t]].set(jnp.any(z_k[i] == z[i, t])), z_k, *hyper)
        return jax.vmap(one)(cands)

    for _ in range(passes):
        sizes = np.bincount(z[mask], minlength=f.shape[1])
        near = (sizes[z] < small * mask.sum()) & mask
        sites = near.copy()
        for shift in range(1, reach + 1):  # the blocks either side, within the sequence
            sites[:, shift:] |= near[:, :-shift]
            sites[:, :-shift] |= near[:, shift:]
        for i, t in zip(*np.nonzero(sites & mask)):
            cands = np.flatnonzero(np.bincount(z[mask], minlength=f.shape[1]) > 0)
            logp = np.asarray(candidates_score(jnp.asarray(f), jnp.asarray(z), i, t,
                                               jnp.asarray(cands, jnp.int32)))
            p = np.exp(logp - logp.max())
            k, old = cands[rng.choice(len(cands), p=p / p.sum())], z[i, t]
            z[i, t] = k
            f[i, k], f[i, old] = True, np.any(z[i] == old)
    return f, z


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scale", default="default")
    parser.add_argument("--num-warmup", type=int, default=None)
    parser.add_argument("--num-samples", type=int, default=None)
    parser.add_argument("--single-block", type=int, default=0, metavar="PASSES",
                        help="probe each chain's last draw with PASSES passes of single-block "
                             "reassignments from the collapsed conditional (see the docstring)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a BPHMMConfig field of the fit (Python literal), repeatable")
    parser.add_argument("--testbed", action="append", default=[], metavar="FIELD=VALUE",
                        help="a TestbedConfig field of the data (Python literal), repeatable")
    parser.add_argument("--oracle-shift", action="store_true",
                        help="subtract each driver's posture (from the truth) before the fit")
    args = parser.parse_args(argv)

    from inference import pipeline
    from models import driving
    from models.recordings import standardise

    s = pipeline.scale_settings(args.scale)
    if args.num_warmup is not None:
        s["num_warmup"] = args.num_warmup
    if args.num_samples is not None:
        s["num_samples"] = args.num_samples
    def fields(items, flag):
        out = {}
        for item in items:
            field, sep, value = item.partition("=")
            if not sep:
                parser.error(f"{flag} expects FIELD=VALUE, got {item!r}")
            out[field] = ast.literal_eval(value)
        return out

    s["sampler"] = fields(args.set, "--set")
    config = driving.TestbedConfig(**fields(args.testbed, "--testbed"))
    k_demo, k_fit = jax.random.split(jax.random.PRNGKey(args.seed), 8)[:2]
    demos = driving.demonstrations(k_demo, config, s["num_sequences"], s["num_frames"])
    y, _ = standardise(demos.y, demos.mask)
    y = np.where(demos.mask[..., None], y, 0.0)
    if args.oracle_shift:  # each driver's mean straight-ahead frame moved to the drivers' mean
        straight = (np.asarray(demos.behaviour) == driving.STRAIGHT) & demos.mask
        posture = np.stack([y[i][straight[i]].mean(0) for i in range(y.shape[0])])
        y = np.where(demos.mask[..., None], y - (posture - posture.mean(0))[:, None], 0.0)
    fit, bp_config, *_ = pipeline.fit_states(k_fit, y, demos.mask, s, config.epoch_frames)
    block = s["block_frames"]
    mask = np.asarray(fit.mask)
    truth = np.asarray(demos.behaviour)[:, ::block][:, :mask.shape[1]]
    print("diagnostics:", fit.diagnostics["rhat"])
    print(f"Hamming of the point segmentation (blocks): "
          f"{normalised_hamming(truth, np.asarray(fit.segmentation), mask):.3f}")
    ham, ham_near, share_near = errors_near_switches(truth, np.asarray(fit.segmentation), mask)
    print(f"  of which {ham_near:.3f} from the blocks within one block of a true switch "
          f"({share_near:.3f} of all blocks), {ham - ham_near:.3f} from the rest")
    print("chains' mean collapsed log posterior (last 10 draws):",
          np.round(fit.chain_log_posterior().mean(1), 1))
    draws = np.asarray(fit.samples["states"])  # [chains, draws, N, T]
    used = np.array([[len(np.unique(d[mask])) for d in chain] for chain in draws])
    print("states used, each chain's mean over each 300 draws:",
          [[round(float(part.mean()), 2) for part in np.array_split(row, max(1, row.size // 300))]
           for row in used])

    fam = sw.EmissionFamily(bp_config)
    data = sw.make_data(fam, jnp.asarray(fit.data), jnp.asarray(mask))
    prior = fam.prior(data, bp_config.num_features)
    prior2 = jax.tree.map(lambda a: a[:2], prior)
    last = {k: np.asarray(v[:, -1]) for k, v in fit.samples.items()}
    num_chains = last["states"].shape[0]

    def hypers(c):
        return tuple(float(last[n][c]) if n in last else float(getattr(bp_config, n))
                     for n in ("transition_concentration", "stickiness", "ibp_mass"))

    @jax.jit
    def score(f, z, g, k, m):
        return sum(sw.collapsed_log_posterior(f, z, data, fam, prior, g, k, m))

    @jax.jit
    def swap_gain(f, z, i, ka, kb, g, k, m):
        zi = z[i]
        z_new = z.at[i].set(jnp.where(zi == ka, kb, jnp.where(zi == kb, ka, zi)))
        f_new = f.at[i, ka].set(f[i, kb]).at[i, kb].set(f[i, ka])

        def target(fc, zc):
            return sm.collapsed_pair_log_target(fc, zc, ka, kb, data, prior2, fam, g, k, m)

        return target(f_new, z_new) - target(f, z)

    def as_jax(f, z):
        return jnp.asarray(f).astype(bool), jnp.asarray(z).astype(jnp.int32)

    lp0 = [float(score(*as_jax(last["features"][c], last["states"][c]), *hypers(c)))
           for c in range(num_chains)]
    best = int(np.argmax(lp0))
    h = hypers(best)
    lp = [float(score(*as_jax(last["features"][c], last["states"][c]), *h))
          for c in range(num_chains)]
    for c in range(num_chains):
        f, z = last["features"][c].astype(bool), last["states"][c]
        print(f"chain {c}: log posterior {lp[c]:.1f} ({lp[c] - lp[best]:+.1f} against chain "
              f"{best}); states per sequence with the behaviour each mostly covers:")
        for k in np.unique(z[mask]):
            per = [int(np.sum((z[i] == k) & mask[i])) for i in range(z.shape[0])]
            top = [driving.BEHAVIOURS[np.bincount(truth[i][(z[i] == k) & mask[i]]).argmax()]
                   if per[i] else "-" for i in range(z.shape[0])]
            print(f"  {k:2d}: {per} {top}")
        used = np.flatnonzero(f.any(0))
        others = [(i, a, b) for i in range(f.shape[0]) for a in used for b in used
                  if a < b and (f[i, a] or f[i, b])]
        gains = [float(swap_gain(*as_jax(f, z), i, a, b, *h)) for i, a, b in others]
        j = int(np.argmax(gains))
        print(f"  best single swap: sequence {others[j][0]}, features {others[j][1]} <-> "
              f"{others[j][2]}: {gains[j]:+.1f} nats")
        if c != best:
            z_r, f_r = relabel_onto(z, f, last["states"][best], mask)
            lp_r = float(score(*as_jax(f_r, z_r), *h))
            print(f"  relabelled onto chain {best}'s states at fixed z: {lp_r:.1f} "
                  f"({lp_r - lp[c]:+.1f} against this chain, {lp_r - lp[best]:+.1f} against "
                  f"chain {best})")
        if args.single_block:
            f_p, z_p = single_block_probe(f, z, mask, score, h, args.single_block,
                                          np.random.default_rng(args.seed))
            lp_p = float(score(*as_jax(f_p, z_p), *h))
            sizes = np.bincount(z_p[mask])
            print(f"  after {args.single_block} passes of single-block reassignments: "
                  f"{lp_p:.1f} ({lp_p - lp[c]:+.1f}), {int(np.sum(sizes > 0))} states used")


if __name__ == "__main__":
    main()
