"""Several processes joined by ``jax.distributed``: what ``fit_bphmm`` needs to run in each.

Multi-controller JAX: every process runs the same script, ``jax.devices()`` lists every
process's devices, and a jitted program over a mesh of them runs in all processes at once
(XLA's CPU collectives go through gloo). Start the processes with :mod:`inference.launch`
(one machine, or a cluster's launcher through ``jax.distributed.initialize``'s own detection).

What this module adds, each a collective that every process must call in the same order:

- :func:`to_host`: a fit's arrays as numpy on every process (`process_allgather` for arrays
  spread over other processes' devices);
- :func:`agree`: the processes compare what must be equal (config, key, sizes, data) and
  every process raises the same clear error, naming the process, before any sampling, so that
  no process waits forever in a collective that another one never enters;
- :func:`global_sequences`: a process's own sequences as its share of one global array, so
  that no process loads the whole data set (XLA's partitioned sweep still gathers them:
  docs/usage.md, "Several processes");
- :func:`broadcast_from_first`: a checkpoint read by process 0 given to all.

In one process every function is the plain single-process operation.
"""

from __future__ import annotations

import itertools
import pickle
import zlib

import jax
import numpy as np
from jax.experimental import multihost_utils

__all__ = ["agree", "broadcast_from_first", "global_sequences", "is_first_process",
           "num_processes", "to_host"]

# The exchange of :func:`agree` has a fixed size, so that a process that failed before it
# knew its fields still takes part: room for this many fields and an error message (UTF-8).
_MAX_FIELDS = 32
_MESSAGE_BYTES = 1024


def num_processes() -> int:
    """The number of processes joined by ``jax.distributed`` (1 without it)."""
    return jax.process_count()


def is_first_process() -> bool:
    """True on process 0, the one that writes files (checkpoints, results)."""
    return jax.process_index() == 0


# How long a process waits for the others at a barrier (s): they may be compiling, or writing a
# checkpoint. A dead process ends the wait sooner, by jax's heartbeats.
BARRIER_TIMEOUT = 3600
_barriers = itertools.count()


def _barrier() -> None:
    """Wait for every process (jax's coordination service, not a device collective): the gloo
    collectives after it then start together, as they must (gloo gives up on a peer that is
    30 s late, and a process that compiled from the persistent cache is minutes early)."""
    from jax._src import distributed  # the runtime client that jax.distributed started

    distributed.global_state.client.wait_at_barrier(f"pomdp_hrc_{next(_barriers)}",
                                                    BARRIER_TIMEOUT * 1000)


def _spread(leaf) -> bool:
    return isinstance(leaf, jax.Array) and not leaf.is_fully_addressable


def to_host(tree):
    """Every leaf as a numpy array holding its global value, on every process.

    Arrays whose shards sit on other processes' devices are all-gathered (a collective);
    arrays this process holds whole (numpy, replicated or local arrays) are converted."""
    leaves, treedef = jax.tree.flatten(tree)
    spread = [i for i, leaf in enumerate(leaves) if _spread(leaf)]
    if spread:
        _barrier()
        gathered = multihost_utils.process_allgather([leaves[i] for i in spread], tiled=True)
        for i, value in zip(spread, gathered):
            leaves[i] = value
    return treedef.unflatten([np.asarray(leaf) for leaf in leaves])


def _fingerprint(value) -> int:
    """A 32-bit checksum of a value: of its arrays' dtypes, shapes and bytes, of the rest's
    repr (configs, numbers, strings)."""
    leaves, treedef = jax.tree.flatten(value)
    check = zlib.crc32(repr(treedef).encode())
    for leaf in leaves:
        if isinstance(leaf, (np.ndarray, np.generic, jax.Array)):
            leaf = np.asarray(jax.random.key_data(leaf) if jax.dtypes.issubdtype(
                leaf.dtype, jax.dtypes.prng_key) else leaf)
            data = leaf.dtype.str.encode() + repr(leaf.shape).encode() + leaf.tobytes()
        else:
            data = repr(leaf).encode()
        check = zlib.crc32(data, check)
    return check


def agree(fields: dict, *, error: BaseException | None = None, what: str = "fit_bphmm"):
    """Check across processes that every process has the same ``fields`` (name -> value; numpy
    arrays by content) and that no process has an ``error``; raise the same error in every
    process otherwise. Its message names the first process that differs, and the field, or
    carries the failing process's own message (the process that failed raises its own error).

    A collective: every process must call it, with the same field names in the same order (a
    process with an ``error`` may pass no fields)."""
    if num_processes() == 1:
        if error is not None:
            raise error
        return
    names = list(fields)
    if len(names) > _MAX_FIELDS:
        raise ValueError(f"agree compares at most {_MAX_FIELDS} fields, got {len(names)}")
    prints = np.zeros(_MAX_FIELDS, np.uint32)
    prints[:len(names)] = [_fingerprint(fields[n]) for n in names]
    prints = prints.view(np.int32)  # gathered as int32: no 64-bit or unsigned types needed
    message = np.zeros(_MESSAGE_BYTES, np.uint8)
    if error is not None:
        text = f"{type(error).__name__}: {error}".encode()[:_MESSAGE_BYTES - 1]
        message[:len(text)] = np.frombuffer(text, np.uint8)
        message[-1] = 1  # a flag, so that an empty message still counts as an error
    _barrier()
    all_prints, all_messages = multihost_utils.process_allgather((prints, message))
    failed = np.flatnonzero(all_messages[:, -1])
    if failed.size:
        if error is not None:
            raise error
        first = int(failed[0])
        text = bytes(all_messages[first, :-1]).rstrip(b"\0").decode(errors="replace")
        raise ValueError(f"{what}: process {first} of {num_processes()} refused its input "
                         f"({text}); every process stops before sampling")
    for p in range(1, all_prints.shape[0]):
        differs = np.flatnonzero(all_prints[p] != all_prints[0])
        if differs.size:
            name = names[int(differs[0])]
            raise ValueError(f"{what}: process {p} has a different {name} from process 0; "
                             f"every process must call it with the same {', '.join(names)}")


def global_sequences(y_local: np.ndarray, mask_local: np.ndarray, devices):
    """This process's sequences ``[N_local, T, D]`` as its share of one global ``[N, T, D]``
    array split along the sequence axis over ``devices`` (its mask likewise): process p holds
    global sequences ``p * N_local ... (p + 1) * N_local - 1``."""
    mesh = jax.sharding.Mesh(np.asarray(devices), ("sequences",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("sequences"))
    if num_processes() == 1:
        return jax.device_put(y_local, sharding), jax.device_put(mask_local, sharding)
    return (jax.make_array_from_process_local_data(sharding, np.asarray(y_local)),
            jax.make_array_from_process_local_data(sharding, np.asarray(mask_local)))


def broadcast_from_first(obj):
    """Process 0's ``obj`` (any picklable value; the other processes' are ignored) on every
    process: a checkpoint read by process 0 reaches the others without a shared file system."""
    if num_processes() == 1:
        return obj
    blob = np.frombuffer(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
    _barrier()
    size = int(multihost_utils.broadcast_one_to_all(np.int32(blob.size)))
    if not is_first_process():
        blob = np.zeros(size, np.uint8)
    return pickle.loads(np.asarray(multihost_utils.broadcast_one_to_all(blob)).tobytes())
