"""benchmarks/chain_modes.py's single-block probe, on a score whose optimum is known."""

import jax.numpy as jnp
import numpy as np

from benchmarks.chain_modes import single_block_probe


def test_single_block_probe_moves_blocks_to_the_scores_optimum_and_frees_the_feature():
    # Two sequences of 40 blocks in states 0 and 1; block 25 of sequence 1 sits in state 2, the
    # only block of that state. The score wants it in state 1 (30 nats a wrong block: any
    # other draw has probability ~1e-13), so the probe must move it there and switch feature
    # 2 off in sequence 1, and leave every right block where it is.
    target = np.zeros((2, 40), np.int32)
    target[:, 20:] = 1
    z = target.copy()
    z[1, 25] = 2
    f = np.zeros((2, 4), bool)
    f[:, :2] = True
    f[1, 2] = True
    mask = np.ones((2, 40), bool)

    def score(f_, z_, *hyper):
        return -30.0 * jnp.sum(z_ != jnp.asarray(target))

    f_new, z_new = single_block_probe(f, z, mask, score, (1.0, 2.0, 3.0), 2,
                                      np.random.default_rng(0))
    np.testing.assert_array_equal(z_new, target)
    assert not f_new[1, 2] and f_new[1, 1] and f_new[0, 0]
    # Inputs are not modified in place.
    assert z[1, 25] == 2 and f[1, 2]
