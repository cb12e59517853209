"""Chains and sequences sharded over devices (jax.sharding), on 4 forced host devices.

Each check runs in a fresh process, since the device count is fixed when jax starts.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

PRELUDE = """
import jax, numpy as np
assert jax.device_count() == 4, jax.devices()
from tests.problems import tiny_data, TINY
from inference.gibbs import TruncationWarning, fit_bphmm
import warnings
warnings.filterwarnings("ignore", category=TruncationWarning)  # TINY's L = 4 is saturated
y, mask = tiny_data()
key = jax.random.PRNGKey(5)

def fit(**kw):
    return fit_bphmm(key, y, mask, TINY, 2, 3, num_chains=4, progress_bar=False, **kw)

def same_chains(a, b):
    # Discrete draws identical; continuous ones equal up to float32 rounding (XLA may fuse
    # the same program differently inside shard_map / pmap).
    for name, x in a.samples.items():
        x, z = np.asarray(x), np.asarray(b.samples[name])
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, z, rtol=1e-4, atol=1e-5, err_msg=name)
        else:
            np.testing.assert_array_equal(x, z, err_msg=name)
"""


def _run(code: str) -> None:
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
               + " --xla_force_host_platform_device_count=4",
               PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-W", "error", "-c",
                          textwrap.dedent(PRELUDE) + textwrap.dedent(code)],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-3000:]


# Slow tier (test budget: the default run measured 12.6-18 min on this machine as its load
# varied, against CI's 15-minute limit); `make test-slow` runs it with the other sharding checks.
@pytest.mark.slow
def test_sharded_chains_match_one_device_and_pmap():
    _run("""
        four = fit(chain_method="sharded")
        one = fit(chain_method="sharded", devices=jax.devices()[:1])
        same_chains(four, one)
        same_chains(four, fit(chain_method="parallel"))
        assert four.samples["states"].shape == (4, 3) + y.shape[:2]
        assert not np.array_equal(four.samples["states"][0], four.samples["states"][1])
        try:
            fit(chain_method="sharded", devices=jax.devices()[:3])
        except ValueError as err:
            assert "num_chains divisible by the number of devices (3)" in str(err)
        else:
            raise AssertionError("4 chains on 3 devices must be refused")
        print("OK")
    """)


@pytest.mark.slow
def test_sharded_chains_and_sequences_match_sequential_chains():
    _run("""
        ref = fit()
        same_chains(fit(chain_method="sharded"), ref)
        same_chains(fit(shard_sequences=True, devices=jax.devices()[:2]), ref)
        print("OK")
    """)
