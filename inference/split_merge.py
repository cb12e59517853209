"""Split-merge moves for the BP-(AR-)HMM by sequential allocation (Hughes, Fox, Sudderth 2012).

Target: ``p(F, z | y, ibp_mass, gamma, kappa)`` with every continuous variable integrated out
(``z`` at every frame, trailing padding included, as the chain generates it):
the feature weights (Beta-Bernoulli, :func:`inference.collapsed.feature_log_marginal`), the
transition weights (Dirichlet-multinomial, :func:`inference.collapsed.transition_log_marginal`) and
the emission parameters (conjugate marginal likelihood). The move reads no transition weight,
emission parameter or feature weight, so step 6 of the sweep, which draws all of them from
their conditionals given the new ``(F, z)``, completes it into an exact Gibbs step.

One try:

1. Two anchor frames. The first from an even mixture of the uniform law on usable frames and
   "a used state uniformly, then one of its frames" (small states get proposed); the second,
   given the first, from an even mixture of the uniform law, one that favours frames whose
   data look like the first's (merges of look-alike states), the uniform law on the first
   anchor's state (splits) and "a partner state by how much pooling it with the first
   anchor's state raises the emission marginal likelihood, then one of its frames" (the
   merges the data favour: without it a merge of two small states, e.g. the transient states
   of two sequences, is proposed about once in a thousand tries). Both laws depend on the
   state, so the anchors' probability under both configurations enters the ratio.
2. ``ka = z(anchor 1)``. If ``z(anchor 2) == ka``, propose a **split** of ``ka``: anchor 2's part
   gets a label ``kb`` drawn uniformly from the ``n_free`` features that no sequence uses.
   Otherwise propose the **merge** of ``kb = z(anchor 2)`` into ``ka`` (``f_.ka <- f_.ka or
   f_.kb``, ``f_.kb <- 0``, ``z = kb -> ka``): deterministic.
3. The split proposal (:func:`_allocate`) acts on the merged configuration, which both
   directions share. The frames of ``ka`` (all sequences using it) get a provisional
   assignment: either the merged frames near each anchor only, or that seed refined by a few
   anchored 2-means iterations (plug-in emissions refitted to the hard assignment, anchors
   fixed to their halves); the proposal is an even mixture of the two. The sequences are then
   visited in a random order, and each sequence's part is drawn given the sequences already
   allocated plus the provisional assignment of those not yet visited: its pair of features
   ``(f_ika, f_ikb)`` in {(1, 0), (0, 1), (1, 1)} with weights proportional to the collapsed
   predictive of its frames (emission parameters, and with sequence offsets its own offsets,
   integrated out) all in a, all in b, or split as the 2-means launch splits them, each times
   that path's probability under a two-state sticky chain (stay probability from the mean
   run length of the provisional assignment); for (1, 1) its states at the merged frames by
   forward filtering, backward sampling of that chain with plug-in emissions (with offsets,
   at the sequence's own offsets), anchors clamped. With ``config.split_merge_max_runs`` >
   0 (default 0, off), a third allocation joins the mixture (weights 1/3 each) whenever the
   merged state has at most that many runs (maximal stretches of its frames in one
   sequence): whole runs, or runs cut once, allocated by their collapsed predictive
   (:func:`_allocate_runs`). It can recreate a behaviour split into bouts: on smooth VAR
   data the plug-in emissions of the other two give such a split log q of -200 to -20000,
   so merges that raise the target by +54 nats were never accepted; the run allocation gives
   it about -10 (``benchmarks/split_merge_diagnosis.py``). Every choice has an exact probability, so
   ``q(split | merged)`` is exact in both directions (a merge evaluates the probability that
   the split proposal would recreate the current state). On long sequences the two
   frame-level allocations run on a compact view (:func:`_compact_view`): each sequence's
   merged frames and the ``max(order, 1)`` frames before each (a VAR frame's lags; the frame
   before a run keeps two runs apart), padded to the least of a few widths
   (:func:`compact_frame_widths`) that holds them, chosen by ``lax.switch``. Every frame
   keeps its lags, runs and backward-pass uniform, so the view draws the same split with the
   same ``q`` up to the order of floating-point sums (tested against the whole sequences);
   a state that covers a fraction of the frames costs about that fraction.
4. Metropolis-Hastings: ``log r(split) = log p(split) - log p(merged) + log P(anchors | split)
   - log P(anchors | merged) - log q(split | merged) + log n_free(merged)``, and the merge
   ratio is its inverse.

Re-splits (``config.num_resplits`` tries after the split-merge tries, :func:`resplit_once`):
anchors drawn the same way; when they lie in two states, the frames of both are pooled and
split again by the sequential allocation from the anchored 2-means launch, the current
split's ``q`` being the reverse proposal (Jain & Neal's restricted merge-split, 2004). A
split or a merge alone cannot repair two states that each hold a behaviour in some
sequences and another behaviour, or transition frames, in others (the pooled state is worse
than either; each half needs frames of the other): the re-split moves frames both ways in
one step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.special import logsumexp

from inference.collapsed import feature_log_marginal, transition_counts, transition_log_marginal

__all__ = ["collapsed_pair_log_target", "resplit_once", "split_merge", "split_merge_once",
           "swap_once", "swaps"]


def _tree_sum0(tree):
    return jax.tree.map(lambda a: jnp.sum(a, 0), tree)


def _categorical(key, logits):
    """``jax.random.categorical(key, logits)`` for 1-D logits, the same draw (the same Gumbel
    noise, the first maximal index) by a max and a masked min: XLA:CPU fuses the noise into
    the argmax's two-operand reduce, a scalar loop (2.0 -> 0.85 ms over 56 000 frames)."""
    noisy = jax.random.gumbel(key, logits.shape, logits.dtype) + logits
    index = jnp.arange(noisy.size, dtype=jnp.int32)
    return jnp.min(jnp.where(noisy == jnp.max(noisy), index, noisy.size))


def _pair_code(z, ka, kb):
    """0 where z == ka, 1 where z == kb, 2 elsewhere: out of range of the two states'
    statistics, so those frames get no weight and no third state's sums are computed."""
    return jnp.where(z == ka, 0, jnp.where(z == kb, 1, 2)).astype(jnp.int32)


def collapsed_pair_log_target(f, z, ka, kb, data, prior2, fam, gamma, kappa, ibp_mass, *,
                              stats=None):
    """The terms of ``log p(F, z | y, hyperparameters)`` that a move on features ka and kb
    can change: their feature patterns, every sequence's transitions, and their frames'
    marginal likelihood (the other features' frames are left alone by the move).
    ``stats``: the two states' :func:`_partner_stats` under z (``[2, ...]``, with sequence
    offsets ``[N, 2, ...]``), when the caller has them; else one pass over the frames."""
    num_seq, num_feat = f.shape
    dtype = prior2.dof.dtype
    # Transitions over every frame, trailing padding included: the move relabels the states
    # there too, and they are draws of the same chain (FFBS imputes them so), not free values.
    counts = transition_counts(z, jnp.ones_like(data.extent), num_feat, dtype)
    trans = jnp.sum(transition_log_marginal(counts, f, gamma, kappa))
    m = jnp.sum(f[:, jnp.stack([ka, kb])], 0)
    feat = jnp.sum(feature_log_marginal(m, num_seq, ibp_mass, num_feat))
    if stats is None:
        stats, log_norm = fam.state_stats(data.y, data.mask, _pair_code(z, ka, kb), 2)
    elif fam.concentration is not None:
        stats, log_norm = fam.family.offset_stats(stats, fam.concentration)
    else:
        log_norm = None
    emis = jnp.sum(fam.log_marginal(prior2, fam.posterior(prior2, stats)))
    if log_norm is not None:  # sequence offsets integrated out
        emis = emis + jnp.sum(log_norm)
    return trans + feat + emis


def _path_log_prior(x, merged, rho):
    """log probability of part x [T] (True = b) under the two-state sticky chain on the merged
    frames (stay probability rho; each run of merged frames starts from (1/2, 1/2))."""
    xi = x.astype(jnp.int32)
    prev = jnp.concatenate([jnp.zeros(1, jnp.int32), xi[:-1]])
    start = merged & jnp.concatenate([jnp.ones(1, bool), ~merged[:-1]])
    step = jnp.where(start, jnp.log(0.5), jnp.where(prev == xi, jnp.log(rho), jnp.log1p(-rho)))
    return jnp.sum(jnp.where(merged, step, 0.0))


def _pair_chain(e, merged, rho):
    """Two-state sticky chain on the merged frames of one sequence, filtered in log-odds.

    e [T, 2]: log emission weights (0 where no likelihood, -inf where clamped); merged [T]
    bool. Runs of merged frames start from (1/2, 1/2); frames outside them are ignored.
    Returns (filtered log-odds log p(b) - log p(a) [T], log Z, path log joint function, run
    ends, log stay odds log(rho / (1 - rho))).

    Two states need one number per frame: the scan carries the log-odds alone (one small
    fused step per frame instead of 2 x 2 logsumexps), and the normalisers are computed from
    the predictive log-odds afterwards, over all frames at once.
    """
    start = merged & jnp.concatenate([jnp.ones(1, bool), ~merged[:-1]])
    end = merged & jnp.concatenate([~merged[1:], jnp.ones(1, bool)])
    diff = e[:, 1] - e[:, 0]  # +-inf at a clamped frame

    def predict(r):
        # log-odds after one step of the chain: sign(r) * h(|r|), written with exp(-|r|) so
        # that r = +-inf (a clamped frame) gives +-log(rho / (1 - rho)), not inf - inf.
        decay = jnp.exp(-jnp.abs(r))
        return jnp.sign(r) * (jnp.log(rho + (1 - rho) * decay) - jnp.log(1 - rho + rho * decay))

    def fwd(prev, inp):
        d_t, s_t, m_t = inp
        pred = jnp.where(s_t, 0.0, predict(prev))
        return jnp.where(m_t, pred + d_t, prev), pred

    _, pred = lax.scan(fwd, jnp.zeros((), e.dtype), (diff, start, merged))
    log_pred = jnp.stack([jax.nn.log_sigmoid(-pred), jax.nn.log_sigmoid(pred)], -1)
    log_z = jnp.sum(jnp.where(merged, logsumexp(log_pred + e, axis=-1), 0.0))

    def path_log_joint(x):
        emit = jnp.take_along_axis(e, x.astype(jnp.int32)[:, None], axis=1)[:, 0]
        return _path_log_prior(x, merged, rho) + jnp.sum(jnp.where(merged, emit, 0.0))

    return pred + diff, log_z, path_log_joint, end, jnp.log(rho) - jnp.log1p(-rho)


def _allocate_sequence(key, emission, merged, rho, log_w, evaluate, x_given, opt_given,
                       frames=None):
    """Option (0: a only, 1: b only, 2: both; log weights ``log_w`` [3]) and part x [T]
    (True = b) of one sequence, with the log probability of the choice; in evaluate mode, of
    the given choice. Under option 2 the part is drawn by forward filtering, backward sampling
    of the two-state chain with emission weights ``emission()`` [T, 2]; the other options
    need neither those weights nor the two passes over the frames (most sequences of most
    tries), so they run only under option 2. ``frames`` (compact views): (each frame's index
    in the sequence [T], the sequence's length), so that every frame gets the uniform it
    gets on the whole sequence, and the view draws the same part."""
    k_opt, k_path = jax.random.split(key)
    opt = jnp.where(evaluate, opt_given,
                    jax.random.categorical(k_opt, log_w).astype(jnp.int32))

    def both(_):
        e = emission()
        log_odds, log_z, path_log_joint, end, stay = _pair_chain(e, merged, rho)

        def draw():
            # x_t = 1 with probability sigmoid(filtered log-odds + the step to x_{t+1}'s log
            # odds), i.e. when logit(u_t) is below it; logit(u) over all frames at once.
            if frames is None:
                u = jax.random.uniform(k_path, merged.shape, dtype=e.dtype)
            else:
                index, length = frames
                u = jax.random.uniform(k_path, (length + 1,), dtype=e.dtype)[index]
            logit_u = jnp.log(u) - jnp.log1p(-u)

            def bwd(nxt, inp):
                r_t, m_t, lu_t, end_t = inp
                x_t = m_t & (lu_t < r_t + jnp.where(end_t, 0.0, jnp.where(nxt, stay, -stay)))
                return x_t, x_t

            return lax.scan(bwd, jnp.zeros((), bool), (log_odds, merged, logit_u, end),
                            reverse=True)[1]

        # Evaluating needs only log Z, not the backward pass (a second pass over the frames).
        if isinstance(evaluate, bool):
            path = x_given if evaluate else draw()
        else:
            path = lax.cond(evaluate, lambda: x_given, draw)
        path = path & merged
        return path, path_log_joint(path) - log_z

    def single(_):
        path = jnp.where(evaluate, x_given, opt == 1) & merged
        return path, jnp.zeros((), log_w.dtype)

    path, log_q_path = lax.cond(opt == 2, both, single, None)
    return path, opt, log_w[opt] - logsumexp(log_w) + log_q_path


def _run_stay_probability(merged, codes):
    """Stay probability of the proposal's two-state chain: 1 - 1 / (mean run length of the
    provisional codes over the merged frames), in [0.5, 0.9999]. The anchors-only codes give
    the runs of the merged state (sticky); the 2-means codes are as scattered as the data's
    two halves are (a split into a core and its tail frames stays reachable)."""
    num_seq = merged.shape[0]
    prev_merged = jnp.concatenate([jnp.zeros((num_seq, 1), bool), merged[:, :-1]], axis=1)
    prev_code = jnp.concatenate([jnp.full((num_seq, 1), -1, codes.dtype), codes[:, :-1]], 1)
    starts = merged & (~prev_merged | (codes != prev_code))
    mean_run = jnp.sum(merged) / jnp.maximum(jnp.sum(starts), 1)
    return jnp.clip(1.0 - 1.0 / jnp.maximum(mean_run, 1.0), 0.5, 0.9999)


def _half_stats(fam, y, mask, code, num=2):
    """Per-sequence statistics ``[N, num, ...]`` of the two halves (code 0 / 1; 2 = neither,
    out of range: no weight; ``num=1``: of code 0 alone): the family's plain ones, or with
    sequence offsets its per-sequence ones."""
    if fam.concentration is None:
        return jax.vmap(lambda y, m, c: fam.stats(y[None], m[None], c[None], num))(
            y, mask, code)
    return fam.family.sequence_stats(y, mask, code, num)


def _halves_from_whole(fam, y, mask, code, whole):
    """:func:`_half_stats` of a code that gives every merged frame a half (0 or 1), from the
    first half's statistics and those of all the merged frames (``whole``,
    :func:`_whole_stats`): the second half is their difference, which halves the passes over
    the frames (rounding aside, the same sums)."""
    first = _half_stats(fam, y, mask, code, num=1)  # code 1: no weight
    return jax.tree.map(lambda a, w: jnp.concatenate([a, w - a], axis=1), first, whole)


def _pool(fam, seq):
    """Per-sequence statistics -> (statistics of the shared parameters, log normaliser):
    their sums, or with sequence offsets the pooled ones with the offsets integrated out."""
    if fam.concentration is None:
        return _tree_sum0(seq), 0.0
    return fam.family.offset_stats(seq, fam.concentration)


def _half_params(fam, prior2, seq):
    """Plug-in parameters of the two halves given per-sequence statistics."""
    return fam.point(fam.posterior(prior2, _pool(fam, seq)[0]))


def _half_log_likelihood(fam, params, own, shared, y, mask):
    """``[n, T, 2]`` plug-in log-likelihoods of n sequences' frames under the two halves.

    With sequence offsets each sequence is scored at offsets of its own: where it has frames
    of both halves (``own``, ``[n, 2, ...]``), each half's conditional mean given them; else
    one offset for both halves, ``shared`` ``[n, 1, D]`` (:func:`_shared_offsets`), so the
    halves still differ as their shared parameters do (two behaviours at one driver's posture).
    At the shared parameters alone a sequence at its own posture would be scored at another
    sequence's, and every frame would pick the nearer half by hundreds of nats."""
    if fam.concentration is None:
        return fam.log_likelihood(params, y, mask)
    both = jnp.all(own.count > 0, axis=-1)  # [n]
    offsets = jnp.where(both[:, None, None],
                        fam.family.offset_mean(params, own, fam.concentration), shared)
    return fam.family.offset_log_likelihood(params, offsets, y, mask)


def _shared_offsets(fam, prior2, whole):
    """``[N, 1, D]`` each sequence's offset of the merged state: its conditional mean given all
    the sequence's merged frames (``whole``) at the merged state's plug-in parameters; None
    without sequence offsets."""
    if fam.concentration is None:
        return None
    merged_params = _half_params(fam, jax.tree.map(lambda a: a[:1], prior2), whole)
    return fam.family.offset_mean(merged_params, whole, fam.concentration)


def _half_log_marginals(fam, prior2, seq):
    """``[2]`` emission log marginal likelihoods of the two halves given per-sequence
    statistics (with sequence offsets, the offsets integrated out, as in the target)."""
    pooled, log_norm = _pool(fam, seq)
    return fam.log_marginal(prior2, fam.posterior(prior2, pooled)) + log_norm


def _whole_stats(fam, data, merged):
    """Per-sequence statistics ``[N, 1, ...]`` of all merged frames."""
    code = jnp.where(merged, 0, 1).astype(jnp.int32)
    return _half_stats(fam, data.y, data.mask, code, num=1)


def _provisional_codes(data, fam, prior2, merged, anchor_a, anchor_b, config, *, shared=None,
                       whole=None, time=None, with_stats=False):
    """Two provisional assignments of the merged frames (0 = a, 1 = b, 2 = not merged):
    the anchors' neighbourhoods alone, and the anchored 2-means launch seeded by them
    (``shared``: :func:`_shared_offsets`, ``whole``: :func:`_whole_stats`, when the caller
    has them; ``time`` [N, T]: each frame's index in its sequence, when the frames are a
    compact view, :func:`_compact_view`).
    ``with_stats``: also their :func:`_half_stats`, which the launch computes anyway."""
    anchors = jnp.where(anchor_a, 0, jnp.where(anchor_b, 1, 2)).astype(jnp.int32)
    # Merged frames near each anchor (same sequence, within split_merge_anchor_window frames):
    # one frame alone cannot fit a VAR.
    h = config.split_merge_anchor_window
    if time is None:
        time = jnp.broadcast_to(jnp.arange(merged.shape[1]), merged.shape)

    def around(anchor):
        t_anchor = jnp.sum(jnp.where(anchor, time, 0))
        return jnp.any(anchor, axis=1, keepdims=True) & (jnp.abs(time - t_anchor) <= h)

    near_a, near_b = around(anchor_a), around(anchor_b)
    seeds = jnp.where(anchor_a | (near_a & merged & ~near_b), 0,
                      jnp.where(anchor_b | (near_b & merged & ~near_a), 1, 2)).astype(jnp.int32)
    if whole is None:
        whole = _whole_stats(fam, data, merged)
    if shared is None:
        shared = _shared_offsets(fam, prior2, whole)

    def launch(carry, _):
        code, seq = carry
        ll = _half_log_likelihood(fam, _half_params(fam, prior2, seq), seq, shared, data.y,
                                  data.mask)
        new = jnp.where(ll[..., 1] > ll[..., 0], 1, 0)
        code = jnp.where(merged, jnp.where(anchors < 2, anchors, new), 2).astype(jnp.int32)
        return (code, _halves_from_whole(fam, data.y, data.mask, code, whole)), None

    seed_stats = _half_stats(fam, data.y, data.mask, seeds)
    (launched, launch_stats), _ = lax.scan(launch, (seeds, seed_stats), None,
                                           length=config.split_merge_launch_iters)
    if with_stats:
        return seeds, launched, seed_stats, launch_stats
    return seeds, launched


def _allocate(key, data, fam, prior2, merged, in_s, anchor_a, anchor_b, codes, launched,
              evaluate, x_given, opt_given, *, inputs=None, frames=None):
    """Sequential allocation of the merged frames (module docstring, step 3).

    merged [N, T]: frames of the feature to split; anchor_a / anchor_b [N, T] one-hot; codes
    [N, T]: the provisional assignment that stands in for the sequences not yet visited (and,
    with sequence offsets, sets the visited sequence's own offsets); launched [N, T]: the
    anchored 2-means assignment, whose part of each sequence represents option "both";
    inputs: (:func:`_half_stats` of codes and of launched, :func:`_whole_stats`,
    :func:`_shared_offsets`) when the caller has them; frames: on a compact view
    (:func:`_compact_view`), its index [N, T] of each frame in its sequence and the
    sequences' length.
    Returns (x [N, T] True = second half, opt [N], log q, the per-sequence statistics
    ``[N, 2, ...]`` of x's two halves, :func:`_half_stats`).
    """
    num_seq, num_frames = merged.shape
    dtype = prior2.dof.dtype
    k_order, k_seq = jax.random.split(key)
    rho = _run_stay_probability(merged, jnp.where(codes == 1, 1, 0)).astype(dtype)
    if inputs is None:
        whole = _whole_stats(fam, data, merged)
        inputs = (_half_stats(fam, data.y, data.mask, codes),
                  _half_stats(fam, data.y, data.mask, launched), whole,
                  _shared_offsets(fam, prior2, whole))
    provisional, represent, whole, shared = inputs
    order = jax.random.permutation(k_order, num_seq)
    keys = jax.random.split(k_seq, num_seq)

    def row(tree, s):
        return jax.tree.map(lambda a: a[s][None], tree)

    def visit(carry, inp):
        allocated, done, log_q = carry
        s, key_s = inp
        current = jax.tree.map(
            lambda a, p: jnp.where(done.reshape((-1,) + (1,) * (a.ndim - 1)), a, p),
            allocated, provisional)
        y_s, mask_s, merged_s, whole_s = data.y[s][None], data.mask[s][None], merged[s], row(
            whole, s)
        def emission():  # [T, 2]
            ll = _half_log_likelihood(fam, _half_params(fam, prior2, current),
                                      row(provisional, s),
                                      None if shared is None else shared[s][None], y_s, mask_s)[0]
            e = jnp.where((data.usable[s] & merged_s)[:, None], ll, 0.0)
            e = e.at[:, 1].set(jnp.where(anchor_a[s], -jnp.inf, e[:, 1]))
            return e.at[:, 0].set(jnp.where(anchor_b[s], -jnp.inf, e[:, 0]))

        # The options' weights: each one's chain probability times the collapsed predictive
        # of the sequence's frames given the other sequences' (their parameters and, with
        # offsets, this sequence's offsets integrated out), option "both" represented by its
        # 2-means part. Plug-in likelihoods here would favour "both" by hundreds of nats in
        # any sequence with some structure inside one behaviour (two fitted halves always
        # beat one), and a merge whose reverse needs one half would never be accepted.
        base = jax.tree.map(lambda a: a.at[s].set(0.0), current)
        base_lm = jnp.sum(_half_log_marginals(fam, prior2, base))

        def predictive(part):  # part: [1, 2, ...] this sequence's statistics of each half
            with_s = jax.tree.map(lambda a, p: a.at[s].set(p[0]), base, part)
            return jnp.sum(_half_log_marginals(fam, prior2, with_s)) - base_lm

        none = jax.tree.map(jnp.zeros_like, whole_s)
        x_rep = merged_s & (launched[s] == 1)
        log_w = jnp.stack([
            jnp.where(jnp.any(anchor_b[s]), -jnp.inf, predictive(
                jax.tree.map(lambda w, o: jnp.concatenate([w, o], 1), whole_s, none))
                + _path_log_prior(jnp.zeros_like(merged_s), merged_s, rho)),
            jnp.where(jnp.any(anchor_a[s]), -jnp.inf, predictive(
                jax.tree.map(lambda w, o: jnp.concatenate([o, w], 1), whole_s, none))
                + _path_log_prior(jnp.ones_like(merged_s), merged_s, rho)),
            predictive(row(represent, s)) + _path_log_prior(x_rep, merged_s, rho)])
        x_s, opt_s, lq = _allocate_sequence(
            key_s, emission, merged_s, rho, log_w, evaluate, x_given[s], opt_given[s],
            None if frames is None else (frames[0][s], frames[1]))
        code = jnp.where(merged_s, x_s.astype(jnp.int32), 2)
        stats_s = _halves_from_whole(fam, y_s, mask_s, code[None], whole_s)
        allocated = jax.tree.map(lambda a, b: a.at[s].set(b[0]), allocated, stats_s)
        return (allocated, done.at[s].set(True),
                log_q + jnp.where(in_s[s], lq, 0.0)), (x_s, opt_s)

    zero_stats = jax.tree.map(jnp.zeros_like, provisional)
    (allocated, _, log_q), (xs, opts) = lax.scan(
        visit, (zero_stats, jnp.zeros(num_seq, bool), jnp.zeros((), dtype)), (order, keys))
    x = jnp.zeros((num_seq, num_frames), bool).at[order].set(xs)
    opt = jnp.zeros(num_seq, jnp.int32).at[order].set(opts)
    return x, opt, log_q, allocated


# The run allocation's constants: the probability that a run (of two frames or more) is cut
# in two, and that a sequence with frames of one half only also switches on the other half's
# feature (unused; the current state may have one, and the reverse must recreate it).
_RUN_CUT = 0.1
_RUN_EXTRA_FEATURE = 0.1


def _segment_stats(fam, data, segment, num, chunk=4096):
    """Statistics ``[num, ...]`` of the frames of each segment (``segment`` [N, T]; ``num``
    or more: no segment), in the form :func:`_half_stats` gives one sequence's: each frame's
    own (from a window of its AR lags), summed by a scatter in chunks of frames, so the cost
    does not grow with ``num`` as the one-hot sums of the families' ``stats`` do."""
    order = getattr(fam.family, "order", 0)
    num_seq, num_frames, dim = data.y.shape
    pad_y = jnp.pad(data.y, ((0, 0), (order, 0), (0, 0)))
    pad_m = jnp.pad(data.mask, ((0, 0), (order, 0)))
    win_y = jnp.stack([pad_y[:, j:j + num_frames] for j in range(order + 1)], 2)
    win_m = jnp.stack([pad_m[:, j:j + num_frames] for j in range(order + 1)], 2)
    total = num_seq * num_frames
    size = min(chunk, total)
    count = -(-total // size)
    extra = count * size - total

    def pad(a, value):
        a = a.reshape((total,) + a.shape[2:])
        return jnp.pad(a, ((0, extra),) + ((0, 0),) * (a.ndim - 1),
                       constant_values=value).reshape((count, size) + a.shape[1:])

    # The window's last frame is the frame itself (code 0); its lags only feed its design.
    code = jnp.full((size, order + 1), 2, jnp.int32).at[:, order].set(0)

    def one(inp):
        y_c, m_c, s_c = inp
        own = jax.tree.map(lambda a: a[:, 0], _half_stats(fam, y_c, m_c, code, num=1))
        return jax.tree.map(lambda a: jax.ops.segment_sum(a, s_c, num_segments=num), own)

    sums = lax.map(one, (pad(win_y, 0.0), pad(win_m, False), pad(segment, num)))
    return _tree_sum0(sums)


def _merged_runs(merged, max_runs):
    """Runs of merged frames (maximal stretches within one sequence): ``[N, T]`` each frame's
    run index in reading order (``max_runs`` where not merged or past the cap) and the
    number of runs."""
    prev = jnp.concatenate([jnp.zeros_like(merged[:, :1]), merged[:, :-1]], axis=1)
    start = merged & ~prev
    run = (jnp.cumsum(start.reshape(-1)) - 1).reshape(merged.shape)
    return jnp.where(merged & (run < max_runs), run, max_runs).astype(jnp.int32), jnp.sum(start)


def _run_parts(kind, cut, code, pos):
    """Frames in the second half given each run's kind (0: all a, 1: all b, 2: a then b, 3:
    b then a, the first ``cut`` frames being the first part)."""
    k, c = kind[code], cut[code]
    return (k == 1) | ((k == 2) & (pos >= c)) | ((k == 3) & (pos < c))


def _allocate_runs(key, data, fam, prior2, merged, in_s, anchor_a, anchor_b, max_runs,
                   evaluate, x_given, opt_given, *, order_key=None):
    """Sequential allocation of the runs of merged frames (module docstring, step 3).

    Runs (maximal stretches of merged frames in one sequence) are the data items of Dahl's
    (2003) sequentially allocated split: the anchors' runs first, then the others in a random
    order, each given wholly to one half with probability proportional to the collapsed
    predictive of its frames given the runs already allocated (emission parameters, and with
    sequence offsets the offsets, integrated out), or, with probability ``_RUN_CUT``, cut in
    two at a uniform point, one part to each half (cut runs do not inform later ones). A
    behaviour split into bouts, or a bout whose end is another state, is recreated with
    probability near 2^-(runs) times 1 / (20 x run length) per cut, where the frame-level
    allocation's plug-in emissions make it e^-(hundreds) or less on smooth VAR data. An
    anchor's run keeps the anchor in its half; two anchors in one run are cut apart. Then
    each sequence's pair of features: (1, 1) where it has frames of both halves, else the
    half it has, or both with probability ``_RUN_EXTRA_FEATURE``.

    Returns (x [N, T] True = second half, opt [N], log q, eligible): ``eligible`` is False
    when there are more than ``max_runs`` runs, a function of the merged state alone, which
    both directions share. In evaluate mode, log q of (x_given, opt_given): -inf when they
    change halves twice or more within a run. log q is conditional on the visiting order,
    drawn from ``order_key`` (default: from ``key``); a draw and its evaluation share it.
    """
    dtype = prior2.dof.dtype
    k_order, k_kind, k_cut, k_opt, k_visit = jax.random.split(key, 5)
    k_order = k_order if order_key is None else order_key
    code, num_runs = _merged_runs(merged, max_runs)
    eligible = num_runs <= max_runs
    flat = code.reshape(-1)
    index = jnp.arange(flat.size, dtype=jnp.int32)
    slots = max_runs + 1  # the last slot collects the frames of no run

    def per_run(values, op=jax.ops.segment_sum):
        return op(values, flat, num_segments=slots)[:max_runs]

    first = per_run(index, jax.ops.segment_min)
    length = per_run(jnp.ones_like(flat))
    pos = (index - jnp.concatenate([first, jnp.zeros(1, first.dtype)])[flat]).reshape(code.shape)
    run_a = jnp.sum(jnp.where(anchor_a, code, 0))
    run_b = jnp.sum(jnp.where(anchor_b, code, 0))
    pos_a, pos_b = jnp.sum(jnp.where(anchor_a, pos, 0)), jnp.sum(jnp.where(anchor_b, pos, 0))

    # The given part's kind and cut in every run.
    xg = (x_given & merged).reshape(-1)
    num_b = per_run(xg.astype(jnp.int32))
    prev_x = jnp.concatenate([jnp.zeros(1, bool), xg[:-1]])
    changes = per_run(((pos.reshape(-1) > 0) & (xg != prev_x)).astype(jnp.int32))
    b_first = per_run((xg & (pos.reshape(-1) == 0)).astype(jnp.int32)) > 0
    given_kind = jnp.where(num_b == 0, 0, jnp.where(num_b == length, 1,
                                                    jnp.where(b_first, 3, 2)))
    given_cut = jnp.where(b_first, num_b, length - num_b)
    given_ok = (jnp.all(changes <= 1) & ~jnp.any(x_given & anchor_a)
                & jnp.any(x_given & anchor_b))

    # Drawn cuts (uniform; each run's own) and the log probability of each run's cut.
    u_cut = jax.random.uniform(k_cut, (max_runs,), dtype)
    cut_any = 1 + jnp.floor(u_cut * jnp.maximum(length - 1, 1)).astype(jnp.int32)
    positions = jnp.maximum(length - 1, 1).astype(dtype)  # where a run can be cut
    log_cut = jnp.log(jnp.asarray(_RUN_CUT, dtype)) - jnp.log(positions)
    log_whole = jnp.where(length >= 2, jnp.log1p(-jnp.asarray(_RUN_CUT, dtype)), 0.0)
    # A non-anchor run's kinds 2 and 3 (cut, either half first) each; the position is apart.
    log_cut_kind = jnp.where(length >= 2, jnp.log(jnp.asarray(_RUN_CUT / 2, dtype)), -jnp.inf)

    # The anchors' runs: an anchor's part stays in its half.
    same = run_a == run_b
    lo, hi = jnp.minimum(pos_a, pos_b), jnp.maximum(pos_a, pos_b)
    cut_same = lo + 1 + jnp.floor(u_cut[run_a] * (hi - lo)).astype(jnp.int32)
    kind_same = jnp.where(pos_a < pos_b, 2, 3)  # the earlier anchor's half first
    u_kind = jax.random.uniform(k_kind, (max_runs,), dtype)

    def anchored(run, p_anchor, half):
        """(kind, cut, log q) drawn for an anchor's own run, and log q of the given one."""
        can_cut = length[run] >= 2
        cuts = u_kind[run] < _RUN_CUT
        cut = cut_any[run]
        # A cut after the anchor puts it in the first part, else in the second.
        kind = jnp.where(cuts & can_cut, jnp.where((cut > p_anchor) == (half == 0), 2, 3),
                         half).astype(jnp.int32)
        lq = jnp.where(kind == half, log_whole[run], log_cut[run])
        g_kind = given_kind[run]
        g_lq = jnp.where(g_kind == half, log_whole[run], jnp.where(
            g_kind == 1 - half, -jnp.inf, log_cut[run]))
        return kind, cut, lq, g_lq

    ka_kind, ka_cut, ka_lq, ka_glq = anchored(run_a, pos_a, 0)
    kb_kind, kb_cut, kb_lq, kb_glq = anchored(run_b, pos_b, 1)
    same_glq = jnp.where((given_kind[run_a] == kind_same) & (given_cut[run_a] > lo)
                         & (given_cut[run_a] <= hi), -jnp.log((hi - lo).astype(dtype)), -jnp.inf)
    kind = jnp.zeros(max_runs, jnp.int32)
    cut = jnp.zeros(max_runs, jnp.int32)
    kind = jnp.where(evaluate, given_kind, kind.at[run_a].set(ka_kind).at[run_b].set(
        jnp.where(same, kind_same, kb_kind).astype(jnp.int32)))
    cut = jnp.where(evaluate, given_cut, cut.at[run_a].set(ka_cut).at[run_b].set(
        jnp.where(same, cut_same, kb_cut).astype(jnp.int32)))
    log_q = jnp.where(same, jnp.where(evaluate, same_glq, -jnp.log((hi - lo).astype(dtype))),
                      jnp.where(evaluate, ka_glq + kb_glq, ka_lq + kb_lq))

    # The halves start from the anchors' runs.
    is_anchor_run = (code == run_a) | (code == run_b)
    seed_code = jnp.where(is_anchor_run & merged,
                          _run_parts(kind, cut, jnp.minimum(code, max_runs - 1), pos), 2)
    # Statistics of the anchors' runs' parts (segment 2 r + half, r = 0 for anchor a's run, 1
    # for b's) and of every other run (segment 4 + run), in one pass over the frames; each
    # segment lies in one sequence, which the per-sequence layout [N, 4 + M, ...] needs.
    which = jnp.where(code == run_a, 0, 1)
    segment = jnp.where(is_anchor_run, 2 * which + seed_code, 4 + code).astype(jnp.int32)
    seq_of_run = per_run(jnp.repeat(jnp.arange(code.shape[0], dtype=jnp.int32), code.shape[1]),
                         jax.ops.segment_max)
    seq_of = jnp.concatenate([jnp.repeat(seq_of_run[jnp.stack([run_a, run_b])], 2), seq_of_run])
    in_seq = jnp.arange(code.shape[0])[:, None] == seq_of[None, :]  # [N, 4 + M]
    per_seq = jax.tree.map(
        lambda a: jnp.where(in_seq.reshape(in_seq.shape + (1,) * (a.ndim - 1)), a[None], 0.0),
        _segment_stats(fam, data, segment, max_runs + 4))
    runs = jax.tree.map(lambda a: a[:, 4:], per_seq)  # [N, M, ...]
    alloc = jax.tree.map(lambda a: a[:, 0:2] + a[:, 2:4], per_seq)  # [N, 2, ...]
    lm = _half_log_marginals(fam, prior2, alloc)

    slot = jnp.arange(max_runs)
    priority = jnp.where((slot == run_a) | (slot == run_b) | (slot >= num_runs), 2.0,
                         jax.random.uniform(k_order, (max_runs,), dtype))
    order = jnp.argsort(priority)

    def visit(carry, j):
        alloc, lm, kind, cut, log_q = carry
        valid = (j < num_runs) & (j != run_a) & (j != run_b)
        grow = jax.tree.map(lambda a, r: a + r[:, j][:, None], alloc, runs)
        lm_new = _half_log_marginals(fam, prior2, grow)  # run j in a (column 0) or in b
        d = (lm_new[1] - lm[1]) - (lm_new[0] - lm[0])  # log p(b) - log p(a), given whole
        # The kinds' probabilities (a cut's position is uniform, drawn beforehand).
        log_p = jnp.stack([log_whole[j] + jax.nn.log_sigmoid(-d),
                           log_whole[j] + jax.nn.log_sigmoid(d), log_cut_kind[j],
                           log_cut_kind[j]])
        drawn = jax.random.categorical(jax.random.fold_in(k_visit, j), log_p).astype(jnp.int32)
        k = jnp.where(evaluate, kind[j], drawn)
        c = jnp.where(evaluate, cut[j], cut_any[j])
        whole = k < 2
        alloc = jax.tree.map(lambda a, g: jnp.where(valid & whole, a.at[:, k].set(g[:, k]), a),
                             alloc, grow)
        lm = jnp.where(valid & whole, lm.at[k].set(lm_new[k]), lm)
        log_pos = jnp.where(whole, 0.0, -jnp.log(positions[j]))
        log_q = log_q + jnp.where(valid, log_p[k] + log_pos, 0.0)
        return (alloc, lm, kind.at[j].set(jnp.where(valid, k, kind[j])),
                cut.at[j].set(jnp.where(valid, c, cut[j])), log_q), None

    (_, _, kind, cut, log_q), _ = lax.scan(visit, (alloc, lm, kind, cut, log_q), order)
    x = merged & _run_parts(kind, cut, jnp.minimum(code, max_runs - 1), pos)
    has_a, has_b = jnp.any(merged & ~x, 1), jnp.any(x, 1)
    # Each sequence's options: log P(opt) [N, 3].
    extra = jnp.log(jnp.asarray(_RUN_EXTRA_FEATURE, dtype))
    rest = jnp.log1p(-jnp.asarray(_RUN_EXTRA_FEATURE, dtype))
    ninf = jnp.full(has_a.shape, -jnp.inf, dtype)
    log_opt = jnp.stack([
        jnp.where(has_b, ninf, jnp.where(has_a, rest, rest + jnp.log(0.5))),
        jnp.where(has_a, ninf, jnp.where(has_b, rest, rest + jnp.log(0.5))),
        jnp.where(has_a & has_b, 0.0, extra)], axis=1)
    opt = jnp.where(evaluate, opt_given,
                    jax.random.categorical(k_opt, log_opt, axis=1).astype(jnp.int32))
    log_q = log_q + jnp.sum(jnp.where(
        in_s, jnp.take_along_axis(log_opt, opt[:, None], 1)[:, 0], 0.0))
    log_q = jnp.where(evaluate & ~given_ok, -jnp.inf, log_q)
    return x, opt, jnp.where(eligible, log_q, -jnp.inf), eligible


# Compact views of the frames (split_merge_once): widths T // d for these d, where at least
# MIN_COMPACT_FRAMES. Each width compiles the proposal once more (the sweep's compile at
# 4 x 14000 went from 25 to 36 s with the three) and its buffers add to the peak memory
# (2.0 -> 2.3 GB at 4 x 100 000, where the sweep is 1.2x faster); at 128 x 2000 a view of
# 1000 frames gained nothing (some sequence of 128 nearly always needs more).
COMPACT_FRAME_DIVISORS = (8, 4, 2)
MIN_COMPACT_FRAMES = 1024


def compact_frame_widths(num_frames):
    """The widths of the compact views of sequences of ``num_frames`` frames, ascending."""
    return tuple(sorted({num_frames // d for d in COMPACT_FRAME_DIVISORS
                         if num_frames // d >= MIN_COMPACT_FRAMES}))


def _kept_frames(merged, order):
    """``[N, T]`` the frames a split proposal reads: the merged ones and the ``max(order, 1)``
    frames before each (a VAR frame's lags; the frame before a run, not merged, keeps two
    runs apart, so the proposal's two-state chain sees the same runs)."""
    keep = merged
    for lag in range(1, max(order, 1) + 1):
        keep = keep | jnp.pad(merged[:, lag:], ((0, 0), (0, lag)))
    return keep


def _compact_view(data, keep, width):
    """Each sequence's kept frames (:func:`_kept_frames`) in order, padded to ``width`` with
    frames of no data. Returns (index [N, width]: each one's frame in its sequence, T for
    padding; the view, a :class:`inference.sweep.SweepData`; ``take(a)``: an [N, T] array
    at the view's frames; ``back(x)``: a view's [N, width] values at their frames, zero at
    the others). A proposal reads the same frames, lags and runs in the view as in the
    sequences, so it draws the same split, up to the order of floating-point sums."""
    num_seq = keep.shape[0]
    rows = jnp.arange(num_seq)[:, None]
    filled = jnp.cumsum(keep, axis=1, dtype=jnp.int32)  # kept frames up to each frame
    # The j-th kept frame is the first frame with j + 1 kept up to it (gathers, no scatter).
    index = jax.vmap(lambda c: jnp.searchsorted(c, jnp.arange(1, width + 1, dtype=c.dtype)))(
        filled).astype(jnp.int32)

    def take(a):  # padding (index T) reads zeros, without a padded copy of the frames
        return a.at[rows, index].get(mode="fill", fill_value=0)

    def back(x):
        at = jnp.take_along_axis(x, jnp.clip(filled - 1, 0, width - 1), axis=1)
        return jnp.where(keep, at, jnp.zeros((), x.dtype))

    view = data._replace(y=take(data.y), mask=take(data.mask), usable=take(data.usable),
                         extent=take(data.extent))
    return index, view, take, back


def _on_view(data, fam, frame_widths, allocations, frames):
    """``allocations(view, *frames, time=None)`` (its first output x ``[N, T]``, the rest
    anything) on all frames, or with ``frame_widths`` on a compact view of the frames the
    proposal reads (``frames[0]``, the merged state's, and their lags) at the least width that
    holds them, chosen by ``lax.switch`` (a split of a small state reads a small part of the
    frames); ``frames``: ``[N, T]`` masks, taken onto the view; x is put back on all frames."""
    if not frame_widths:
        return allocations(data, *frames)
    keep = _kept_frames(frames[0], getattr(fam.family, "order", 0))

    def compact(width):
        def branch():
            index, view, take, back = _compact_view(data, keep, width)
            x, *rest = allocations(view, *(take(m) for m in frames), time=index)
            return (back(x), *rest)
        return branch

    which = jnp.searchsorted(jnp.asarray(frame_widths), jnp.max(jnp.sum(keep, 1)))
    return lax.switch(which, [compact(w) for w in frame_widths]
                      + [lambda: allocations(data, *frames)])


def _state_sizes(z, usable, num_feat, dtype):
    """[L] the number of usable frames in each state (a scatter over the frames: a try
    makes one and updates it for the other configuration)."""
    return jnp.zeros(num_feat, dtype).at[z.reshape(-1)].add(usable.reshape(-1).astype(dtype))


def _first_anchor_log_probs(z, usable, num_feat, frames=None, n_k=None):
    """[N*T] log P(anchor 1 = frame | z): an even mixture of the uniform law on usable frames
    and "a state uniformly among those in use, then one of its frames", so that small states
    (the usual spurious ones) are picked as often as large ones. ``frames``: at these flat
    frame indices only; ``n_k``: :func:`_state_sizes` of z, when the caller has them."""
    zf, u = z.reshape(-1), usable.reshape(-1)
    if n_k is None:
        n_k = _state_sizes(z, usable, num_feat, jnp.float32)
    num_used = jnp.sum(n_k > 0)
    at = (lambda a: a) if frames is None else (lambda a: a[frames])
    lp = jnp.logaddexp(jnp.log(0.5) - jnp.log(jnp.sum(u)),
                       jnp.log(0.5) - jnp.log(num_used) - jnp.log(jnp.maximum(n_k[at(zf)], 1.0)))
    return jnp.where(at(u), lp, -jnp.inf)


def _partner_stats(fam, data, z, num):
    """The statistics of ``num`` states under z that the tries carry (the partner law, both
    configurations' targets and the sweep's conjugate draws read them): the plain conjugate
    ones ``[num, ...]``, or with sequence offsets the per-sequence ones ``[N, num, ...]`` (so
    the offsets are integrated out, as in the target: two states of one behaviour at two
    drivers' postures pool well only so)."""
    if fam.concentration is None:
        return fam.stats(data.y, data.mask, z, num)
    return fam.family.sequence_stats(data.y, data.mask, z, num)


def _state_axis(fam):
    return 0 if fam.concentration is None else 1


def _merge_partner_log_probs(ka, z, stats, data, prior_all, fam, n_k=None):
    """[L] log P(partner state | anchor 1's state ka, z): a softmax over the other used states
    of the gain in the emission marginal likelihood from pooling their frames with ka's
    (``stats``: :func:`_partner_stats` under z; any function of (z, y) keeps the ratio exact,
    and this one ranks duplicates and look-alike small states first; ``n_k``:
    :func:`_state_sizes` of z, when the caller has them). All -inf when no other state is
    used."""
    num_feat = prior_all.dof.shape[0]
    if n_k is None:
        n_k = _state_sizes(z, data.usable, num_feat, prior_all.dof.dtype)
    axis = _state_axis(fam)

    def score(st):
        if fam.concentration is None:
            return fam.log_marginal(prior_all, fam.posterior(prior_all, st))
        pooled, log_norm = fam.family.offset_stats(st, fam.concentration)
        return fam.log_marginal(prior_all, fam.posterior(prior_all, pooled)) + log_norm

    alone = score(stats)
    with_ka = jax.tree.map(lambda a: jnp.take(a, ka[None], axis=axis) + a, stats)
    gain = score(with_ka) - alone - alone[ka]
    ok = (n_k > 0) & (jnp.arange(num_feat) != ka)
    return jnp.where(jnp.any(ok), jax.nn.log_softmax(jnp.where(ok, gain, -jnp.inf)), -jnp.inf)


def _second_anchor_log_probs(a1, z, data, partner, *, frames=None, similar=None, n_k=None):
    """[N*T] log P(anchor 2 = frame | anchor 1, z): an even mixture of the uniform law on the
    other usable frames, a law favouring frames whose data are close to anchor 1's (squared
    distance relative to its mean over frames; proposes merges of look-alike states), the
    uniform law on the other usable frames of anchor 1's state (proposes splits), and "a
    partner state from ``partner`` (:func:`_merge_partner_log_probs` at this z), then one of
    its frames uniformly" (proposes the merges the data favour, whatever their size).

    Returns (the law, whether any other frame is usable, the second part's law, which does
    not depend on z). ``frames`` with ``similar`` (that part, from a call at another z): the
    law at these flat frame indices only, without a pass over the data; ``n_k``:
    :func:`_state_sizes` of z, when the caller has them."""
    dim = data.y.shape[-1]
    usable = data.usable.reshape(-1)
    zf = z.reshape(-1)
    ok = usable & (jnp.arange(usable.size) != a1)
    num_ok = jnp.sum(ok)
    if similar is None:
        y = data.y.reshape(-1, dim)
        d2 = jnp.sum((y - y[a1]) ** 2, -1)
        scale = jnp.sum(jnp.where(ok, d2, 0.0)) / jnp.maximum(num_ok, 1)
        similar = jax.nn.log_softmax(
            jnp.where(ok, -2.0 * d2 / jnp.maximum(scale, jnp.finfo(d2.dtype).tiny), -jnp.inf))
    dtype = similar.dtype
    if n_k is None:
        n_k = _state_sizes(z, data.usable, partner.shape[0], dtype)
    num_same = n_k[zf[a1]] - 1.0  # the other frames of anchor 1's state (anchor 1 is usable)
    has_partner = jnp.any(jnp.isfinite(partner))
    at = (lambda a: a) if frames is None else (lambda a: a[frames])
    ok_at, z_at = at(ok), at(zf)
    parts = [jnp.where(ok_at, -jnp.log(num_ok.astype(dtype)), -jnp.inf), at(similar),
             jnp.where(ok_at & (z_at == zf[a1]), -jnp.log(num_same), -jnp.inf),
             jnp.where(at(usable) & has_partner,
                       partner[z_at] - jnp.log(jnp.maximum(n_k[z_at], 1.0)), -jnp.inf)]
    # An empty part (anchor 1 alone in its state, or no other state used) leaves the others.
    num_parts = 2.0 + (num_same > 0) + has_partner
    return logsumexp(jnp.stack(parts), axis=0) - jnp.log(num_parts), num_ok > 0, similar


def split_merge_once(key, f, z, stats, data, prior1, fam, config, gamma, kappa, ibp_mass, *,
                     frame_widths=()):
    """One split-merge try; ``stats``: :func:`_partner_stats` of every state under z (for
    the partner law); ``frame_widths``: the widths of the compact views of the frames that
    the frame-level allocations may run on (:func:`compact_frame_widths`; () = all frames).
    Returns (f, z, stats, is_split, tried, accepted)."""
    num_seq, num_frames = z.shape
    dtype = prior1.dof.dtype
    prior2 = jax.tree.map(lambda a: jnp.broadcast_to(a[0], (2,) + a.shape[1:]), prior1)
    k_a1, k_a2, k_slot, k_mix, k_alloc, k_acc = jax.random.split(key, 6)
    num_feat = f.shape[1]
    n_k = _state_sizes(z, data.usable, num_feat, dtype)
    a1 = _categorical(k_a1, _first_anchor_log_probs(z, data.usable, num_feat, n_k=n_k))
    prior_all = jax.tree.map(lambda a: jnp.broadcast_to(a[0], (num_feat,) + a.shape[1:]),
                             prior1)
    flat = z.reshape(-1)
    ka = flat[a1]  # anchor 1's state in both configurations

    def second_anchor(zc, stats_c, n_c, **at):
        partner = _merge_partner_log_probs(ka, zc, stats_c, data, prior_all, fam, n_k=n_c)
        return _second_anchor_log_probs(a1, zc, data, partner, n_k=n_c, **at)

    logits2, have_pair, similar = second_anchor(z, stats, n_k)
    a2 = _categorical(k_a2, logits2)
    kb_now = flat[a2]
    is_split = ka == kb_now
    free = ~jnp.any(f, 0)
    new_slot = jax.random.categorical(k_slot, jnp.where(free, 0.0, -jnp.inf)).astype(z.dtype)
    kb = jnp.where(is_split, new_slot, kb_now)
    tried = have_pair & (~is_split | jnp.any(free))

    f_merged = f.at[:, ka].set(f[:, ka] | f[:, kb]).at[:, kb].set(False)
    z_merged = jnp.where(z == kb, ka, z)
    in_s = f_merged[:, ka]
    n_free_merged = jnp.sum(~jnp.any(f_merged, 0)).astype(dtype)
    merged = (z_merged == ka) & in_s[:, None]
    anchor_a = (jnp.arange(num_seq * num_frames) == a1).reshape(num_seq, num_frames)
    anchor_b = (jnp.arange(num_seq * num_frames) == a2).reshape(num_seq, num_frames)
    opt_now = jnp.where(f[:, ka] & f[:, kb], 2, jnp.where(f[:, kb], 1, 0)).astype(jnp.int32)
    # The split proposal is an even mixture of two sequential allocations that differ in what
    # stands in for the sequences not yet visited: the anchors' neighbourhoods alone (Hughes
    # et al.; good at recreating any split of one behaviour, so duplicates can merge) or the
    # anchored 2-means launch (good at separating two behaviours). Both share the visiting
    # order (same key); the split is drawn from one and scored under both.
    # A third allocation, of whole runs (_allocate_runs), joins the mixture where it applies
    # (off, the key stream and so the chain are those of the two-part mixture).
    max_runs = config.split_merge_max_runs
    if max_runs:
        k_runs, k_mix = jax.random.split(k_mix)
        x_runs, opt_runs, log_q_runs, eligible = _allocate_runs(
            k_runs, data, fam, prior2, merged, in_s, anchor_a, anchor_b, max_runs, ~is_split,
            z == kb, opt_now)
    else:
        x_runs, opt_runs, eligible = merged, opt_now, jnp.zeros((), bool)
    num_parts = 2.0 + eligible
    u_mix = jax.random.uniform(k_mix) * num_parts
    use_launch, use_runs = u_mix < 1.0, is_split & (u_mix >= 2.0)

    def pick(a, b):
        return jax.tree.map(lambda u, v: jnp.where(use_launch, u, v), a, b)

    x_given = jnp.where(is_split, x_runs, z == kb)
    opt_given = jnp.where(is_split, opt_runs, opt_now)

    def allocations(view, merged, anchor_a, anchor_b, x_given, time=None):
        """(x, opt, log q of both frame-level allocations, the per-sequence statistics of x's
        halves) on a view of the frames (``time``: a compact view's index of each frame in
        its sequence)."""
        # One pass over the frames for each set of statistics, shared by both allocations.
        whole = _whole_stats(fam, view, merged)
        shared = _shared_offsets(fam, prior2, whole)
        seeds, launched, seed_stats, launch_stats = _provisional_codes(
            view, fam, prior2, merged, anchor_a, anchor_b, config, shared=shared, whole=whole,
            time=time, with_stats=True)
        first = jnp.where(use_launch, launched, seeds)
        second = jnp.where(use_launch, seeds, launched)
        x, opt, log_q1, halves = _allocate(
            k_alloc, view, fam, prior2, merged, in_s, anchor_a, anchor_b, first, launched,
            ~is_split | use_runs, x_given, opt_given,
            inputs=(pick(launch_stats, seed_stats), launch_stats, whole, shared),
            frames=None if time is None else (time, num_frames))
        log_q2 = _allocate(
            k_alloc, view, fam, prior2, merged, in_s, anchor_a, anchor_b, second, launched,
            True, x, opt, inputs=(pick(seed_stats, launch_stats), launch_stats, whole,
                                  shared))[2]
        return x, opt, log_q1, log_q2, halves

    x, opt, log_q1, log_q2, halves = _on_view(data, fam, frame_widths, allocations,
                                              (merged, anchor_a, anchor_b, x_given))
    log_q = jnp.logaddexp(log_q1, log_q2)
    if max_runs:
        # The run allocation's own probability of the split: what it returned, unless a
        # frame-level allocation drew the split.
        log_q3 = lax.cond(is_split & ~use_runs, lambda: _allocate_runs(
            k_runs, data, fam, prior2, merged, in_s, anchor_a, anchor_b, max_runs, True, x,
            opt)[2], lambda: log_q_runs)
        log_q = jnp.logaddexp(log_q, log_q3)
    log_q = log_q - jnp.log(num_parts)
    f_split = (f_merged.at[:, ka].set(in_s & (opt != 1))
               .at[:, kb].set(in_s & (opt != 0)))
    z_split = jnp.where(merged & x, kb, z_merged)

    # The other configuration's statistics from the current ones: a merge pools kb into ka,
    # a split moves its second part from ka to kb (the statistics of the part are those the
    # allocation summed, pooled over the sequences unless the offsets need them per sequence).
    axis = _state_axis(fam)
    part = jax.tree.map(lambda a: a[:, 1:] if axis else jnp.sum(a[:, 1:], 0), halves)

    def other(a, p):
        a, p = jnp.moveaxis(a, axis, 0), jnp.moveaxis(p, axis, 0)[0]
        m = jnp.where(is_split, p, a[kb])
        a = a.at[ka].add(jnp.where(is_split, -m, m)).at[kb].set(jnp.where(is_split, m, 0.0))
        return jnp.moveaxis(a, 0, axis)

    stats_other = jax.tree.map(other, stats, part)
    # The state sizes likewise: a split moves its second part's usable frames to kb.
    moved = jnp.sum(merged & x & data.usable).astype(dtype)
    n_other = jnp.where(is_split, n_k.at[ka].add(-moved).at[kb].set(moved),
                        n_k.at[ka].add(n_k[kb]).at[kb].set(0.0))
    n_split, n_merged = jnp.where(is_split, n_other, n_k), jnp.where(is_split, n_k, n_other)
    # Both anchors' laws depend on the state, so their probability under each configuration
    # enters the ratio; the current z is one of the two, so the second anchor's law needs one
    # more evaluation, at the other.
    second_other = second_anchor(jnp.where(is_split, z_split, z_merged), stats_other, n_other,
                                 frames=a2, similar=similar)[0]
    log_second = jnp.where(is_split, second_other - logits2[a2], logits2[a2] - second_other)
    log_anchor = (_first_anchor_log_probs(z_split, data.usable, num_feat, frames=a1, n_k=n_split)
                  - _first_anchor_log_probs(z_merged, data.usable, num_feat, frames=a1,
                                            n_k=n_merged)
                  + log_second)
    # The targets read the two states' statistics alone: no pass over the frames.
    pair = jnp.stack([ka, kb])
    pair_now, pair_other = (jax.tree.map(lambda a: jnp.take(a, pair, axis=axis), st)
                            for st in (stats, stats_other))

    def target(fc, zc, split_config):
        return collapsed_pair_log_target(
            fc, zc, ka, kb, data, prior2, fam, gamma, kappa, ibp_mass,
            stats=jax.tree.map(lambda a, b: jnp.where(is_split == split_config, a, b),
                               pair_other, pair_now))  # the other configuration's, or z's

    log_split = (target(f_split, z_split, True) - target(f_merged, z_merged, False)
                 + log_anchor - log_q
                 + jnp.log(jnp.maximum(n_free_merged, 1.0)))
    log_ratio = jnp.where(is_split, log_split, -log_split)
    accept = tried & (jnp.log(jax.random.uniform(k_acc, dtype=dtype)) < log_ratio)
    f_new = jnp.where(is_split, f_split, f_merged)
    z_new = jnp.where(is_split, z_split, z_merged)
    stats_new = jax.tree.map(lambda a, b: jnp.where(accept, a, b), stats_other, stats)
    return (jnp.where(accept, f_new, f), jnp.where(accept, z_new, z), stats_new, is_split,
            tried, accept)


def resplit_once(key, f, z, stats, data, prior1, fam, config, gamma, kappa, ibp_mass, *,
                 frame_widths=()):
    """One re-split try (a restricted merge-split, Jain & Neal 2004).

    Two anchors drawn as :func:`split_merge_once` draws them; when they lie in two states
    ``ka != kb``, the frames of both are pooled and split again by the split proposal's
    sequential allocation from the anchored 2-means launch (anchor 1's part stays ``ka``,
    anchor 2's ``kb``), and Metropolis-Hastings accepts the new split with
    ``log r = log p(new) - log p(now) + log P(anchors | new) - log P(anchors | now)
    + log q(now) - log q(new)``: the reverse try, from the new state with the same anchors and
    visiting order, proposes the current split with probability q(now). It moves frames
    between two states in several sequences at once, which neither a split nor a merge does
    alone (two states that each hold one behaviour in some sequences and another, or
    transition frames, in others). Same arguments and returns as :func:`split_merge_once`
    (``is_split`` always False; anchors in one state: not tried)."""
    num_seq, num_frames = z.shape
    dtype = prior1.dof.dtype
    prior2 = jax.tree.map(lambda a: jnp.broadcast_to(a[0], (2,) + a.shape[1:]), prior1)
    k_a1, k_a2, k_alloc, k_acc = jax.random.split(key, 4)
    num_feat = f.shape[1]
    n_k = _state_sizes(z, data.usable, num_feat, dtype)
    first_law = _first_anchor_log_probs(z, data.usable, num_feat, n_k=n_k)
    a1 = _categorical(k_a1, first_law)
    prior_all = jax.tree.map(lambda a: jnp.broadcast_to(a[0], (num_feat,) + a.shape[1:]),
                             prior1)
    flat = z.reshape(-1)
    ka = flat[a1]

    def second_anchor(zc, stats_c, n_c, **at):
        partner = _merge_partner_log_probs(ka, zc, stats_c, data, prior_all, fam, n_k=n_c)
        return _second_anchor_log_probs(a1, zc, data, partner, n_k=n_c, **at)

    logits2, have_pair, similar = second_anchor(z, stats, n_k)
    a2 = _categorical(k_a2, logits2)
    kb = flat[a2]
    tried = have_pair & (ka != kb)

    def attempt():
        f_merged = f.at[:, ka].set(f[:, ka] | f[:, kb]).at[:, kb].set(False)
        z_merged = jnp.where(z == kb, ka, z)
        in_s = f_merged[:, ka]
        merged = (z_merged == ka) & in_s[:, None]
        anchor_a = (jnp.arange(num_seq * num_frames) == a1).reshape(num_seq, num_frames)
        anchor_b = (jnp.arange(num_seq * num_frames) == a2).reshape(num_seq, num_frames)
        x_now = merged & (z == kb)
        opt_now = jnp.where(f[:, ka] & f[:, kb], 2, jnp.where(f[:, kb], 1, 0)).astype(jnp.int32)

        def allocations(view, merged, anchor_a, anchor_b, x_now, time=None):
            """(x, opt, log q of the new split, log q of the current one, the per-sequence
            statistics of x's halves) on a view of the frames. One allocation, the anchored
            2-means launch standing in for the sequences not yet visited (split_merge_once's
            mixture part that separates two behaviours), which also scores the current split."""
            whole = _whole_stats(fam, view, merged)
            shared = _shared_offsets(fam, prior2, whole)
            _, launched, _, launch_stats = _provisional_codes(
                view, fam, prior2, merged, anchor_a, anchor_b, config, shared=shared, whole=whole,
                time=time, with_stats=True)
            inputs = (launch_stats, launch_stats, whole, shared)
            x, opt, log_q_new, halves = _allocate(
                k_alloc, view, fam, prior2, merged, in_s, anchor_a, anchor_b, launched, launched,
                False, x_now, opt_now, inputs=inputs,
                frames=None if time is None else (time, num_frames))
            log_q_now = _allocate(k_alloc, view, fam, prior2, merged, in_s, anchor_a, anchor_b,
                                  launched, launched, True, x_now, opt_now, inputs=inputs)[2]
            return x, opt, log_q_new, log_q_now, halves

        x, opt, log_q_new, log_q_now, halves = _on_view(data, fam, frame_widths, allocations,
                                                        (merged, anchor_a, anchor_b, x_now))
        f_new = (f_merged.at[:, ka].set(in_s & (opt != 1)).at[:, kb].set(in_s & (opt != 0)))
        z_new = jnp.where(merged & x, kb, z_merged)

        # The new state's statistics: the pooled two states less the new second part, and it.
        axis = _state_axis(fam)
        part = jax.tree.map(lambda a: a[:, 1] if axis else jnp.sum(a[:, 1], 0), halves)

        def moved_to_kb(a, p):
            a = jnp.moveaxis(a, axis, 0)
            a = a.at[ka].set(a[ka] + a[kb] - p).at[kb].set(p)
            return jnp.moveaxis(a, 0, axis)

        stats_new = jax.tree.map(moved_to_kb, stats, part)
        moved = jnp.sum(merged & x & data.usable).astype(dtype)
        n_new = n_k.at[ka].set(n_k[ka] + n_k[kb] - moved).at[kb].set(moved)
        log_anchor = (_first_anchor_log_probs(z_new, data.usable, num_feat, frames=a1, n_k=n_new)
                      - first_law[a1]
                      + second_anchor(z_new, stats_new, n_new, frames=a2, similar=similar)[0]
                      - logits2[a2])
        pair = jnp.stack([ka, kb])

        def target(fc, zc, st):
            return collapsed_pair_log_target(
                fc, zc, ka, kb, data, prior2, fam, gamma, kappa, ibp_mass,
                stats=jax.tree.map(lambda a: jnp.take(a, pair, axis=axis), st))

        log_ratio = (target(f_new, z_new, stats_new) - target(f, z, stats) + log_anchor
                     + log_q_now - log_q_new)
        accept = jnp.log(jax.random.uniform(k_acc, dtype=dtype)) < log_ratio
        stats_out = jax.tree.map(lambda a, b: jnp.where(accept, a, b), stats_new, stats)
        return jnp.where(accept, f_new, f), jnp.where(accept, z_new, z), stats_out, accept

    # Anchors in one state: nothing to re-split, and no pass over the frames.
    f_out, z_out, stats_out, accept = lax.cond(
        tried, attempt, lambda: (f, z, stats, jnp.zeros((), bool)))
    return f_out, z_out, stats_out, jnp.zeros((), bool), tried, accept


def split_merge(key, f, z, data, prior1, fam, config, gamma, kappa, ibp_mass, *, compact=True,
                with_stats=False):
    """``config.num_split_merge`` tries in a row, then ``config.num_resplits`` re-split tries
    (:func:`resplit_once`); returns (f, z, counts [6] = split tries, split accepts, merge
    tries, merge accepts, re-split tries, re-split accepts), and with ``with_stats`` the
    :func:`_partner_stats` of the final z, which the tries carry (the sweep's conjugate
    draws read them). ``compact``: the proposals run on compact views of the frames where
    they are long (:func:`compact_frame_widths`); under vmap (vectorized chains) every branch
    of the choice would run, so the sweep turns it off."""
    widths = compact_frame_widths(z.shape[1]) if compact else ()

    def body(carry, key):
        f, z, stats = carry
        f, z, stats, is_split, tried, accepted = split_merge_once(
            key, f, z, stats, data, prior1, fam, config, gamma, kappa, ibp_mass,
            frame_widths=widths)
        counts = jnp.stack([tried & is_split, accepted & is_split, tried & ~is_split,
                            accepted & ~is_split]).astype(jnp.int32)
        return (f, z, stats), counts

    # The states' statistics are computed once and carried (each try updates them).
    stats = _partner_stats(fam, data, z, f.shape[1])
    if config.num_resplits:  # split, not fold_in: fold_in(k, i) is split(k, n)[i]
        key, k_resplit = jax.random.split(key)
    (f, z, stats), counts = lax.scan(body, (f, z, stats),
                                     jax.random.split(key, config.num_split_merge))
    counts = jnp.sum(counts, 0)
    if config.num_resplits:
        def resplit(carry, key):
            f, z, stats = carry
            f, z, stats, _, tried, accepted = resplit_once(
                key, f, z, stats, data, prior1, fam, config, gamma, kappa, ibp_mass,
                frame_widths=widths)
            return (f, z, stats), jnp.stack([tried, accepted]).astype(jnp.int32)

        (f, z, stats), re_counts = lax.scan(
            resplit, (f, z, stats),
            jax.random.split(k_resplit, config.num_resplits))
        counts = jnp.concatenate([counts, jnp.sum(re_counts, 0)])
    else:
        counts = jnp.concatenate([counts, jnp.zeros(2, counts.dtype)])
    if with_stats:
        return f, z, counts, stats
    return f, z, counts


# ---------------------------------------------------------------------------------------------
# Swaps: relabel two features within one sequence


def swap_once(key, f, z, data, prior1, fam, config, gamma, kappa, ibp_mass):
    """One swap try; returns (f, z, tried, accepted).

    Sequence i uniformly; ``ka`` uniformly among i's features that another sequence also uses
    (A_i & O_i), ``kb`` uniformly among the features another sequence uses (O_i), kb != ka; in
    sequence i alone, exchange the two labels in z and in f. Same target as the split-merge
    move. The proposal is symmetric: the swap leaves O_i alone and |A_i & O_i| unchanged, so
    the reverse swap has the same probability, and the MH ratio is the target ratio (in which
    sequence i's transition term cancels: its Dirichlet-multinomial does not see labels).
    With sequence offsets a feature can stand for different behaviours in different
    sequences (offsets absorb the difference): a chain that started so has no other move that
    relabels one sequence's states without changing its segmentation.
    """
    num_seq, num_feat = f.shape
    dtype = prior1.dof.dtype
    prior2 = jax.tree.map(lambda a: jnp.broadcast_to(a[0], (2,) + a.shape[1:]), prior1)
    k_seq, k_a, k_b, k_acc = jax.random.split(key, 4)
    i = jax.random.randint(k_seq, (), 0, num_seq)
    others = jnp.any(f & (jnp.arange(num_seq) != i)[:, None], axis=0)
    first = f[i] & others
    ka = jax.random.categorical(k_a, jnp.where(first, 0.0, -jnp.inf)).astype(z.dtype)
    second = others & (jnp.arange(num_feat) != ka)
    kb = jax.random.categorical(k_b, jnp.where(second, 0.0, -jnp.inf)).astype(z.dtype)
    tried = jnp.any(first) & jnp.any(second)
    z_i = z[i]
    z_new = z.at[i].set(jnp.where(z_i == ka, kb, jnp.where(z_i == kb, ka, z_i)))
    f_new = f.at[i, ka].set(f[i, kb]).at[i, kb].set(f[i, ka])

    def target(fc, zc):
        return collapsed_pair_log_target(fc, zc, ka, kb, data, prior2, fam, gamma, kappa,
                                         ibp_mass)

    log_ratio = target(f_new, z_new) - target(f, z)
    accept = tried & (jnp.log(jax.random.uniform(k_acc, dtype=dtype)) < log_ratio)
    return jnp.where(accept, f_new, f), jnp.where(accept, z_new, z), tried, accept


def swaps(key, f, z, data, prior1, fam, config, gamma, kappa, ibp_mass):
    """``config.swap_tries`` swap tries in a row; returns (f, z, counts [2] = tries,
    accepts)."""

    def body(carry, key):
        f, z = carry
        f, z, tried, accepted = swap_once(key, f, z, data, prior1, fam, config, gamma, kappa,
                                          ibp_mass)
        return (f, z), jnp.stack([tried, accepted]).astype(jnp.int32)

    (f, z), counts = lax.scan(body, (f, z), jax.random.split(key, config.swap_tries(f.shape[0])))
    return f, z, jnp.sum(counts, 0)
