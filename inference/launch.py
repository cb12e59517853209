"""Run a script in several processes joined by ``jax.distributed``.

One machine (N local processes on 127.0.0.1, a free coordinator port, each with its own
forced host CPU devices)::

    python -m inference.launch --num-processes 2 --devices-per-process 2 my_fit.py --my-arg 1

A cluster (one process per task, started by the cluster's launcher; SLURM, Open MPI and the
other environments ``jax.distributed.initialize()`` detects)::

    srun --ntasks 8 python -m inference.launch --cluster my_fit.py --my-arg 1

Every process runs ``my_fit.py`` as ``__main__`` after ``jax.distributed.initialize``, so the
script is the one a single process runs: ``fit_bphmm(..., chain_method="sharded")`` or
``shard_sequences=True`` spreads the work over every process's devices, and the script writes
its files on process 0 only (``jax.process_index() == 0``). On one machine the launcher watches
its processes: when one dies, it names it, stops the others and exits with an error; a process
whose peer died without the launcher noticing (a cluster) stops within
``--heartbeat-timeout`` seconds, by jax's own heartbeats.

A script started otherwise may call :func:`initialize` itself before its first jax
computation.
"""

from __future__ import annotations

import argparse
import os
import runpy
import signal
import socket
import subprocess
import sys
import time

__all__ = ["initialize", "launch_local", "main"]

# What a local launcher tells its processes.
_COORDINATOR = "POMDP_HRC_COORDINATOR"
_NUM_PROCESSES = "POMDP_HRC_NUM_PROCESSES"
_PROCESS_ID = "POMDP_HRC_PROCESS_ID"
_HEARTBEAT = "POMDP_HRC_HEARTBEAT_TIMEOUT"
DEFAULT_HEARTBEAT_TIMEOUT = 30  # s; jax's own default is 100


def initialize(*, cluster: bool = False, heartbeat_timeout_seconds: int | None = None) -> None:
    """Join this process to the others: from the variables :func:`launch_local` sets, or, with
    ``cluster``, by ``jax.distributed.initialize()``'s own cluster detection. Without either
    (a plain single process) it does nothing."""
    import jax

    timeout = int(heartbeat_timeout_seconds or os.environ.get(_HEARTBEAT,
                                                              DEFAULT_HEARTBEAT_TIMEOUT))
    if _COORDINATOR in os.environ:
        jax.distributed.initialize(coordinator_address=os.environ[_COORDINATOR],
                                   num_processes=int(os.environ[_NUM_PROCESSES]),
                                   process_id=int(os.environ[_PROCESS_ID]),
                                   heartbeat_timeout_seconds=timeout)
    elif cluster:
        jax.distributed.initialize(heartbeat_timeout_seconds=timeout)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _describe(code: int) -> str:
    if code < 0:
        try:
            return f"was killed by signal {-code} ({signal.Signals(-code).name})"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _die_with_parent() -> None:
    """In a started process, before it runs: on Linux, have the kernel kill it when the
    launcher dies, even by SIGKILL, so that no process is left running alone (SIGKILL: jax's
    preemption notifier catches SIGTERM in a joined process and carries on)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: the launcher's own clean-up still stops them


def launch_local(script: str, args: list[str], *, num_processes: int,
                 devices_per_process: int = 1, heartbeat_timeout_seconds: int | None = None,
                 grace_seconds: float = 10.0) -> int:
    """Start ``num_processes`` processes of ``script`` on this machine, joined on 127.0.0.1,
    each with ``devices_per_process`` forced host CPU devices; wait for them. Returns 0 when
    every process succeeded; otherwise, as soon as one fails, names it on stderr, stops the
    others (SIGTERM, then SIGKILL after ``grace_seconds``: a joined process may ignore
    SIGTERM) and returns 1."""
    if num_processes < 1 or devices_per_process < 1:
        raise ValueError(f"num_processes and devices_per_process must be >= 1, got "
                         f"{num_processes} and {devices_per_process}")
    flags = os.environ.get("XLA_FLAGS", "")
    flags = " ".join(f for f in flags.split()
                     if not f.startswith("--xla_force_host_platform_device_count"))
    env = dict(os.environ, XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count="
                                     f"{devices_per_process}".strip(),
               **{_COORDINATOR: f"127.0.0.1:{_free_port()}",
                  _NUM_PROCESSES: str(num_processes),
                  _HEARTBEAT: str(heartbeat_timeout_seconds or DEFAULT_HEARTBEAT_TIMEOUT)})
    command = [sys.executable, "-m", "inference.launch", "--worker", script, *args]
    procs = [subprocess.Popen(command, env=dict(env, **{_PROCESS_ID: str(i)}),
                              preexec_fn=_die_with_parent)
             for i in range(num_processes)]
    # SIGTERM and SIGHUP (a job killed, a terminal closed) stop the processes as Ctrl-C does.
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _interrupt)
    try:
        while True:
            codes = [p.poll() for p in procs]
            failed = [i for i, c in enumerate(codes) if c not in (None, 0)]
            if failed:
                i = failed[0]
                print(f"inference.launch: process {i} of {num_processes} (pid {procs[i].pid}) "
                      f"{_describe(codes[i])}; stopping the other processes",
                      file=sys.stderr, flush=True)
                return 1
            if all(c == 0 for c in codes):
                return 0
            time.sleep(0.2)
    finally:  # on failure or Ctrl-C: no process outlives the launcher
        alive = [p for p in procs if p.poll() is None]
        for p in alive:
            p.terminate()
        deadline = time.monotonic() + grace_seconds
        for p in alive:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def main(argv: list[str] | None = None) -> int:
    """The command line (the module docstring); returns the exit code."""
    parser = argparse.ArgumentParser(
        prog="python -m inference.launch", description=__doc__.split("\n\n")[0])
    parser.add_argument("--num-processes", type=int, default=2,
                        help="local processes to start (default 2)")
    parser.add_argument("--devices-per-process", type=int, default=1,
                        help="forced host CPU devices in each local process (default 1)")
    parser.add_argument("--cluster", action="store_true",
                        help="this process is one task of a cluster job: join the others by "
                             "jax.distributed.initialize()'s cluster detection, start nothing")
    parser.add_argument("--heartbeat-timeout", type=int, default=DEFAULT_HEARTBEAT_TIMEOUT,
                        help="seconds after which a silent peer counts as dead (default "
                             f"{DEFAULT_HEARTBEAT_TIMEOUT})")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("script", help="the Python script every process runs")
    parser.add_argument("args", nargs=argparse.REMAINDER, help="the script's arguments")
    opts = parser.parse_args(argv)
    if opts.worker or opts.cluster:
        initialize(cluster=opts.cluster, heartbeat_timeout_seconds=opts.heartbeat_timeout)
        sys.argv = [opts.script, *opts.args]
        sys.path.insert(0, os.path.dirname(os.path.abspath(opts.script)))
        runpy.run_path(opts.script, run_name="__main__")
        return 0
    return launch_local(opts.script, opts.args, num_processes=opts.num_processes,
                        devices_per_process=opts.devices_per_process,
                        heartbeat_timeout_seconds=opts.heartbeat_timeout)


if __name__ == "__main__":
    sys.exit(main())
