"""Several processes joined by jax.distributed, started for real by inference.launch.

Two processes on 127.0.0.1, each with its own forced host CPU devices, against one process
with as many devices: the same draws for the same key. The sequence-sharded fit and the
kill-and-resume case compile other programs and sit in the slow tier (`make test-slow`).
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from inference import launch

REPO = Path(__file__).resolve().parent.parent

# Written into each test's folder and run by every process; argv: mode, output, [checkpoint].
SCRIPT = """
import dataclasses, os, pickle, sys
import jax, numpy as np
from tests.problems import tiny_data, TINY
from inference.gibbs import fit_bphmm

mode, out = sys.argv[1], sys.argv[2]
# The default tier's check compiles the sweep without its optional moves (the test then takes
# 31 s here, against 64 s with them): it tests the processes' plumbing, the same for every move.
LIGHT = dataclasses.replace(TINY, moves=())
folder = os.path.dirname(out)
with open(os.path.join(folder, f"pid{jax.process_index()}"), "w") as f:
    f.write(str(os.getpid()))
y, mask = tiny_data()
key = jax.random.PRNGKey(5)
P, p = jax.process_count(), jax.process_index()

def refused(**kw):
    try:
        fit_bphmm(key, kw.pop("y", y), kw.pop("mask", mask), TINY, 2, 3, progress_bar=False,
                  **kw)
    except ValueError as err:
        return str(err)
    raise AssertionError(f"fit_bphmm accepted {kw}")

if mode == "chains":
    if P > 1:  # bad configurations are refused in every process, before sampling
        other = y + (p == 1)
        msg = refused(y=other, num_chains=4, chain_method="sharded")
        assert "process 1 has a different data from process 0" in msg, msg
        msg = refused(num_chains=3, chain_method="sharded")
        assert "num_chains divisible by the number of devices (4)" in msg, msg
        msg = refused(num_chains=4)
        assert 'needs chain_method="sharded" or shard_sequences=True' in msg, msg
        n = y.shape[0] // P
        bad = y.copy()
        bad[n, 3] = np.nan  # in process 1's share only
        msg = refused(y=bad[p * n:(p + 1) * n], mask=mask[p * n:(p + 1) * n],
                      shard_sequences=True, num_chains=2,
                      devices=[jax.local_devices(process_index=i)[0] for i in range(P)])
        assert f"sequence {n}, frame 3" in msg and ("process 1" in msg or p == 1), msg
    result = fit_bphmm(key, y, mask, LIGHT, 2, 3, num_chains=4, progress_bar=False,
                       chain_method="sharded")
elif mode == "sequences":  # each process passes only its own sequences
    n = y.shape[0] // P
    result = fit_bphmm(key, y[p * n:(p + 1) * n], mask[p * n:(p + 1) * n], TINY, 2, 3,
                       num_chains=2, progress_bar=False, shard_sequences=True)
    assert (result.data is None) == (P > 1)
    np.testing.assert_array_equal(result.mask, mask)
elif mode == "long":  # long enough to be killed mid-run, with a checkpoint to resume from
    result = fit_bphmm(key, y, mask, TINY, 0, 3000, num_chains=4, progress_bar=False,
                       chain_method="sharded", thinning=100, checkpoint=sys.argv[3],
                       checkpoint_every=100)
if p == 0:
    with open(out, "wb") as f:
        pickle.dump({k: np.asarray(v) for k, v in result.samples.items()}, f)
"""


def _start(tmp_path, mode: str, out: str, *extra, processes: int, devices: int):
    script = tmp_path / "fit.py"
    script.write_text(textwrap.dedent(SCRIPT))
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    args = [str(script), mode, str(tmp_path / out), *extra]
    if processes == 1:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                            f" --xla_force_host_platform_device_count={devices}")
        command = [sys.executable, "-W", "ignore", *args]
    else:
        command = [sys.executable, "-m", "inference.launch", "--num-processes", str(processes),
                   "--devices-per-process", str(devices), "--heartbeat-timeout", "10", *args]
    return subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _finish(proc, timeout=900):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-4000:]
    return out, err


def _draws(path):
    with open(path, "rb") as f:
        return pickle.load(f)


def _same_draws(a, b):
    assert a.keys() == b.keys()
    for name in a:
        if np.issubdtype(a[name].dtype, np.floating):
            np.testing.assert_allclose(a[name], b[name], rtol=1e-5, atol=1e-6, err_msg=name)
        else:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_two_processes_give_the_draws_of_one_process_with_as_many_devices(tmp_path):
    two = _start(tmp_path, "chains", "two.pkl", processes=2, devices=2)
    one = _start(tmp_path, "chains", "one.pkl", processes=1, devices=4)
    _finish(two)
    _finish(one)
    a, b = _draws(tmp_path / "two.pkl"), _draws(tmp_path / "one.pkl")
    _same_draws(a, b)
    assert a["states"].shape == (4, 3, 2, 40)
    assert not np.array_equal(a["states"][0], a["states"][2])  # chains on both processes


@pytest.mark.slow
def test_sequences_sharded_over_two_processes_give_the_draws_of_one_process(tmp_path):
    two = _start(tmp_path, "sequences", "two.pkl", processes=2, devices=1)
    one = _start(tmp_path, "sequences", "one.pkl", processes=1, devices=2)
    _finish(two)
    _finish(one)
    _same_draws(_draws(tmp_path / "two.pkl"), _draws(tmp_path / "one.pkl"))


@pytest.mark.slow
def test_a_killed_process_stops_the_others_and_the_restart_resumes_the_same_chains(tmp_path):
    (tmp_path / "ref").mkdir()
    _finish(_start(tmp_path / "ref", "long", "draws.pkl", str(tmp_path / "ref.ckpt"),
                   processes=2, devices=2))
    checkpoint = tmp_path / "run.ckpt"
    run = _start(tmp_path, "long", "draws.pkl", str(checkpoint), processes=2, devices=2)
    deadline = time.monotonic() + 600
    while not checkpoint.exists() and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert run.poll() is None, "the run ended before a checkpoint was written"
    os.kill(int((tmp_path / "pid1").read_text()), signal.SIGKILL)
    start = time.monotonic()
    _, err = run.communicate(timeout=120)
    assert time.monotonic() - start < 60
    assert run.returncode == 1
    assert "process 1 of 2" in err and "SIGKILL" in err, err[-3000:]
    with open(checkpoint, "rb") as f:
        done = pickle.load(f)["done"]
    assert 0 < done < 3000  # stopped mid-run
    _finish(_start(tmp_path, "long", "draws.pkl", str(checkpoint), processes=2, devices=2))
    _same_draws(_draws(tmp_path / "draws.pkl"), _draws(tmp_path / "ref" / "draws.pkl"))


@pytest.mark.slow
def test_without_the_launcher_jax_heartbeats_stop_a_process_whose_peer_died(tmp_path):
    """A cluster's processes have no launcher watching them: jax's own heartbeats end the
    survivor, naming the silent task, within a few heartbeat timeouts (10 s here)."""
    script = tmp_path / "loop.py"
    script.write_text(textwrap.dedent("""
        import time
        from inference import distributed as dist
        for i in range(100000):
            dist.agree({"i": i})
            time.sleep(0.05)
    """))
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu",
               POMDP_HRC_COORDINATOR=f"127.0.0.1:{launch._free_port()}",
               POMDP_HRC_NUM_PROCESSES="2", POMDP_HRC_HEARTBEAT_TIMEOUT="10")
    procs = [subprocess.Popen([sys.executable, "-m", "inference.launch", "--worker",
                               str(script)], cwd=REPO, stderr=subprocess.PIPE, text=True,
                              env=dict(env, POMDP_HRC_PROCESS_ID=str(i))) for i in (0, 1)]
    time.sleep(20)  # joined and exchanging
    assert procs[0].poll() is None and procs[1].poll() is None
    procs[1].kill()
    procs[1].communicate(timeout=30)
    start = time.monotonic()
    _, err = procs[0].communicate(timeout=120)
    assert time.monotonic() - start < 60
    assert procs[0].returncode != 0
    assert "stopped sending heartbeats" in err, err[-3000:]
