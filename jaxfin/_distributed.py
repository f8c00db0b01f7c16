"""Multi-process runs on JAX's own runtime (`jax.distributed`): start-up, and the few
host-side collectives that sweeps and tuning need.

Every process runs the same program (and reads the same config files). Process 0 is the
only one that touches the output directory; what the others need from it (a resume plan,
finished chunks) process 0 broadcasts. A process that dies makes the next collective of the
others fail ("connection closed by peer", gloo on CPU), which they raise as a
`ProcessLostError`; one that hangs stops sending heartbeats, and after
`HEARTBEAT_TIMEOUT_S` the coordinator has JAX's runtime end the others. Never a hang.
"""

from __future__ import annotations

import re

import equinox as eqx
import jax
import numpy as np

# Seconds without a heartbeat after which the coordinator declares a process dead and
# stops the others (jax.distributed's default is 100 s).
HEARTBEAT_TIMEOUT_S = 60


class ProcessLostError(ConnectionError):
    """Another process of a multi-process run died or stopped answering."""


def initialize(
    *,
    auto: bool = False,
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    initialization_timeout: int = 300,
    heartbeat_timeout: int = HEARTBEAT_TIMEOUT_S,
) -> None:
    """Join a multi-process run: `jax.distributed.initialize`, with gloo collectives on CPU.

    Either `auto=True` (the cluster's own settings: SLURM, Open MPI, …, detected by JAX) or
    all three of `coordinator_address` ("HOST:PORT" of process 0), `num_processes` K ≥ 1,
    `process_id` I in [0, K). Must run before anything initializes a JAX backend (importing
    jaxfin does not). **Raises:** `ValueError` for missing or inconsistent settings.
    """
    given = {"--coordinator-address": coordinator_address, "--num-processes": num_processes, "--process-id": process_id}
    missing = [k for k, v in given.items() if v is None]
    if len(missing) not in (0, 3):
        raise ValueError(
            f"{', '.join(missing)} missing: give --coordinator-address HOST:PORT, --num-processes K and "
            "--process-id I together (or --distributed alone on a cluster JAX detects: SLURM, Open MPI)"
        )
    if not missing:
        m = re.fullmatch(r"(\[[0-9A-Fa-f:.]+\]|[^\s:\[\]]+):(\d+)", coordinator_address)
        if m is None or not 1 <= int(m.group(2)) <= 65535:
            raise ValueError(
                f"--coordinator-address = {coordinator_address!r} is invalid: must be HOST:PORT with a port in 1..65535"
            )
        if isinstance(num_processes, bool) or not isinstance(num_processes, int) or num_processes < 1:
            raise ValueError(f"--num-processes = {num_processes!r} is invalid: must be an integer >= 1")
        if isinstance(process_id, bool) or not isinstance(process_id, int) or not 0 <= process_id < num_processes:
            raise ValueError(
                f"--process-id = {process_id!r} is invalid: must be an integer in [0, {num_processes - 1}] "
                f"(--num-processes = {num_processes})"
            )
    elif not auto:
        raise ValueError("no distributed settings given: pass --distributed or the three flags")
    from jax._src import xla_bridge

    if getattr(xla_bridge, "backends_are_initialized", lambda: False)():
        raise RuntimeError("jax.distributed must be initialized before any JAX computation (a backend is already up)")
    # CPU collectives across processes (the default CPU client has none).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            coordinator_address=coordinator_address,
            num_processes=num_processes,
            process_id=process_id,
            initialization_timeout=initialization_timeout,
            heartbeat_timeout_seconds=heartbeat_timeout,
        )
    except (ValueError, TypeError) as e:
        if missing:
            raise ValueError(
                f"--distributed: JAX detected no cluster ({' '.join(str(e).split())}); outside SLURM / Open MPI give "
                "--coordinator-address HOST:PORT --num-processes K --process-id I"
            ) from None
        raise ValueError(f"jax.distributed.initialize failed: {' '.join(str(e).split())}") from None
    except RuntimeError as e:  # e.g. no coordinator reachable within the timeout
        raise ProcessLostError(
            f"could not join the run at {coordinator_address or '(auto-detected)'}: {' '.join(str(e).split())[:300]}"
        ) from None


def is_multiprocess() -> bool:
    return jax.process_count() > 1


def is_writer() -> bool:
    """Whether this process writes files (process 0)."""
    return jax.process_index() == 0


def is_lost_peer(e: BaseException) -> bool:
    """Whether an exception from a collective means that another process is gone."""
    text = str(e)
    return is_multiprocess() and any(
        s in text for s in ("Gloo", "gloo", "closed by peer", "Connection reset", "heartbeat", "UNAVAILABLE", "DEADLINE_EXCEEDED")
    )


def lost(e: BaseException, what: str) -> ProcessLostError:
    first = " ".join(str(e).split())[:200]
    return ProcessLostError(f"another process stopped during {what} ({first})")


def gather(tree):
    """Every process's shards of the global arrays in `tree`, as numpy arrays on every process
    (arrays that live on this process's devices only are just fetched)."""
    if not is_multiprocess() or all(getattr(x, "is_fully_addressable", True) for x in jax.tree.leaves(tree)):
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    try:
        return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    except Exception as e:
        if is_lost_peer(e):
            raise lost(e, "an all-gather") from None
        raise


def broadcast_bytes(data: bytes | None) -> bytes:
    """`data` of process 0, on every process (the others pass None). Single process: as is."""
    if not is_multiprocess():
        return data or b""
    from jax.experimental import multihost_utils

    def bcast(x):
        try:
            return np.asarray(multihost_utils.broadcast_one_to_all(x))
        except Exception as e:
            if is_lost_peer(e):
                raise lost(e, "a broadcast from process 0") from None
            raise

    n = int(bcast(np.asarray(len(data) if is_writer() else 0, dtype=np.int64)))
    size = 1 << max(10, (n - 1).bit_length())  # few distinct shapes: few compilations
    buf = np.zeros(size, dtype=np.uint8)
    if is_writer():
        buf[:n] = np.frombuffer(data, dtype=np.uint8)
    return bcast(buf)[:n].tobytes()


def global_array(x, sharding) -> jax.Array:
    """A global array with `sharding` from a host value that every process holds in full."""
    a = np.asarray(x)
    return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])


def global_tree(tree, sharding):
    """`global_array` on every array leaf of a pytree (other leaves unchanged)."""
    dyn, static = eqx.partition(tree, eqx.is_array)
    return eqx.combine(jax.tree.map(lambda x: global_array(x, sharding), dyn), static)


def local_part(tree, device):
    """The shard on `device` (one of this process's) of every global array leaf of `tree`."""
    def part(x):
        for shard in x.addressable_shards:
            if shard.device == device:
                return shard.data
        raise ValueError(f"no shard of the array on {device}")

    dyn, static = eqx.partition(tree, eqx.is_array)
    return eqx.combine(jax.tree.map(part, dyn), static)


def stack_over_mesh(trees: list, devices: list, sharding):
    """Per-device results (`trees[j]` on `devices[j]`, this process's devices of a 1-D mesh)
    as global arrays with a leading device axis sharded by `sharding`."""
    n = sharding.mesh.size

    def stack(*xs):
        parts = [jax.device_put(x[None], d) for x, d in zip(xs, devices)]
        return jax.make_array_from_single_device_arrays((n, *xs[0].shape), sharding, parts)

    return jax.tree.map(stack, *trees)
