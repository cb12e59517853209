"""Why split-merge accepts no merges: the numbers quoted in ``benchmarks/bench_exercise.py``.

One chain of ``BPHMMConfig(num_features=30, emission="ar")`` on
``benchmarks.exercise_data.generate(seed)`` (key ``PRNGKey(1000 + seed)``, as
``bench_exercise`` fits), then, at its last draw:

1. each move's tries and accepts over the kept sweeps;
2. for every pair of used states, the change in the collapsed log posterior
   ``log p(F, z | y, hyperparameters)`` from merging them
   (:func:`inference.split_merge.collapsed_pair_log_target`), the best ``--pairs`` printed;
3. for each of those pairs and ``--anchors`` random anchor pairs (one frame of each state),
   ``log q(current split | merged)``: the probability that the sequential allocation
   (:func:`inference.split_merge._allocate`) recreates the current split, with each of its two
   provisional assignments (anchors' neighbourhoods, anchored 2-means launch). A merge's
   Metropolis-Hastings ratio contains this term.

Usage: PYTHONPATH=. python benchmarks/split_merge_diagnosis.py [--seed 0] [--warmup 300]
       [--samples 200] [--pairs 3] [--anchors 5]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.exercise_data import generate
from inference import split_merge as sm
from inference import sweep as sw
from inference.gibbs import fit_bphmm, normalised_hamming
from models.bphmm import BPHMMConfig


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--anchors", type=int, default=5)
    args = parser.parse_args(argv)

    y, mask, z_true = generate(args.seed)
    config = BPHMMConfig(num_features=30, emission="ar")
    fit = fit_bphmm(jax.random.PRNGKey(1000 + args.seed), y, mask, config, args.warmup,
                    args.samples, num_chains=1, progress_bar=False)
    m = np.asarray(mask)
    seg = np.asarray(fit.segmentation)
    counts = np.bincount(seg[m])
    print(f"Hamming {normalised_hamming(np.where(m, z_true, 0), seg, mask):.3f}, states >= 1%: "
          f"{int(np.sum(counts >= 0.01 * m.sum()))}")
    for move in ("birth", "death", "split", "merge"):
        print(f"{move}: {int(np.sum(fit.stats[f'{move}_accepts']))} of "
              f"{int(np.sum(fit.stats[f'{move}_tries']))} accepted")

    s = fit.samples
    f = jnp.asarray(s["features"][0, -1]).astype(bool)
    z = jnp.asarray(s["states"][0, -1]).astype(jnp.int32)
    gamma, kappa, mass = (float(np.ravel(s[n])[-1]) for n in
                          ("transition_concentration", "stickiness", "ibp_mass"))
    fam = sw.EmissionFamily(config)
    data = sw.make_data(fam, *sw.validate_data(y, mask, config))
    prior2 = jax.tree.map(lambda a: jnp.broadcast_to(a[0], (2,) + a.shape[1:]),
                          fam.prior(data, 1))
    num_seq, num_frames = z.shape

    def merged_of(ka, kb):
        return (f.at[:, ka].set(f[:, ka] | f[:, kb]).at[:, kb].set(False),
                jnp.where(z == kb, ka, z))

    @jax.jit
    def gain(ka, kb):
        def target(fc, zc):
            return sm.collapsed_pair_log_target(fc, zc, ka, kb, data, prior2, fam, gamma, kappa,
                                                mass)
        return target(*merged_of(ka, kb)) - target(f, z)

    @jax.jit
    def reverse_log_q(key, a1, a2):
        """log q(current split | merged) for anchors a1 (state ka) and a2 (state kb), with
        each provisional assignment (the two halves of the move's proposal mixture)."""
        flat = z.reshape(-1)
        ka, kb = flat[a1], flat[a2]
        f_m, z_m = merged_of(ka, kb)
        in_s = f_m[:, ka]
        merged = (z_m == ka) & in_s[:, None]
        frames = jnp.arange(num_seq * num_frames)
        anchor_a = (frames == a1).reshape(num_seq, num_frames)
        anchor_b = (frames == a2).reshape(num_seq, num_frames)
        opt_now = jnp.where(f[:, ka] & f[:, kb], 2, jnp.where(f[:, kb], 1, 0)).astype(jnp.int32)
        codes = sm._provisional_codes(data, fam, prior2, merged, anchor_a, anchor_b, config)
        return [sm._allocate(key, data, fam, prior2, merged, in_s, anchor_a, anchor_b, c, True,
                             z == kb, opt_now)[2] for c in codes]

    zn = np.asarray(z)
    used = [k for k in range(config.num_features) if np.any((zn == k) & m)]
    gains = sorted(((float(gain(a, b)), a, b) for i, a in enumerate(used) for b in used[i + 1:]),
                   reverse=True)
    rng = np.random.default_rng(args.seed)
    print(f"{len(used)} states used; best merges, and log q(current split | merged) for "
          f"{args.anchors} random anchor pairs (neighbourhoods / launch):")
    for g, a, b in gains[:args.pairs]:
        in_a, in_b = np.flatnonzero((zn == a) & m), np.flatnonzero((zn == b) & m)
        qs = [reverse_log_q(jax.random.PRNGKey(i), int(rng.choice(in_a)), int(rng.choice(in_b)))
              for i in range(args.anchors)]
        print(f"  {a} + {b} ({in_a.size} + {in_b.size} frames): gain {g:+.1f} nats; log q "
              + ", ".join(f"{float(q1):.1f} / {float(q2):.1f}" for q1, q2 in qs))
    print("next pairs:", ", ".join(f"{a} + {b} {g:+.1f}" for g, a, b in
                                   gains[args.pairs:args.pairs + 3]))


if __name__ == "__main__":
    main()
