"""Scale-out: the batch axis sharded over every device of every host.

Contract:

* A batch of B members (parameter sets x seeds) is split over a 1-D
  :class:`jax.sharding.Mesh` with the axis ``"batch"``
  (``NamedSharding(mesh, PartitionSpec("batch"))`` on axis 0 of every leaf).
  Members are independent, so each device runs its members with the same
  per-member code as a single-device run; the only communication is one
  scalar all-reduce per step (the batch-wide neighbour-rebuild decision, see
  :mod:`jaxdem.neighbors`), so every member makes the same rebuilds as in the
  unsharded run of the same batch and its discrete state is identical.
  Floating-point values agree up to the last bits, not always bit for bit:
  XLA compiles the per-device program of a multi-device run with other fusion
  choices (a multiply and an add fused into one loop become an FMA), and
  contacts amplify the first one-ulp difference like any round-off.
* A batch that does not divide evenly is padded by repeating its last member
  (:func:`pad_batch`); the copies change nothing (their rebuild decisions equal
  the last member's) and are dropped again (:func:`unpad_batch`). A batch
  smaller than the device count uses only B devices.
* :class:`~jaxdem.simulation.Simulation` uses this automatically whenever more
  than one device is available (``Simulation.run`` pads, shards, runs and
  hands back the real members; ``Simulation.rollout`` shards over the local
  devices). One device: no sharding, results bit-identical to before.
* Multi-host: every process builds the same inputs (the set-up is
  deterministic), calls :func:`initialize` before any JAX computation, and
  contributes the shard of its own devices (:func:`shard_batch` uses
  ``jax.make_array_from_callback``); results are gathered with
  ``multihost_utils.process_allgather`` (:func:`to_local`), so every process,
  host 0 included, holds all members after a run; only process 0 writes files
  (:func:`is_primary`, :func:`output_folder`).
* Bad input raises :class:`DistributedError` (a
  :class:`~jaxdem.errors.ParameterError`): more devices asked for than present,
  a coordinator that does not answer within the timeout, processes that
  disagree on the process count or on the batch.

JAX aborts the whole process (it does not raise) when its coordination
service times out, so :func:`initialize` first runs its own short TCP
handshake on the coordinator port: process 0 waits for every other process to
say hello, the others wait for process 0 to answer, and either side raises a
clear error after ``timeout_s`` instead of hanging or aborting.
"""

from __future__ import annotations

import argparse
import atexit
import os
import shutil
import socket
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ParameterError

AXIS = "batch"

_default_devices: int | None = None  # set by configure(); None: all devices


class DistributedError(ParameterError):
    """A multi-device / multi-host set-up that cannot work (raised before or instead of a hang)."""


# ----------------------------------------------------------------------------- processes
def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    timeout_s: float = 60,
) -> bool:
    """Join a multi-process (multi-host) JAX run; returns True if one was joined.

    Sources, in order: the arguments; ``JAX_COORDINATOR_ADDRESS``,
    ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``; a SLURM job step or an OpenMPI
    launch with more than one task (JAX reads those itself). With none of
    them (or one process) nothing happens. Must run before any JAX
    computation. Raises :class:`DistributedError` on inconsistent options or
    when the other processes do not answer within ``timeout_s`` seconds.
    """
    env = os.environ
    if coordinator is None and env.get("JAX_COORDINATOR_ADDRESS"):
        coordinator = env["JAX_COORDINATOR_ADDRESS"]
        if num_processes is None:
            num_processes = _env_int("JAX_NUM_PROCESSES")
        if process_id is None:
            process_id = _env_int("JAX_PROCESS_ID")
    if coordinator is None:
        if num_processes is not None or process_id is not None:
            raise DistributedError("--num-processes / --process-id need --coordinator HOST:PORT")
        cluster = _cluster_launch()
        if cluster is None:
            return False
        _check_not_started()
        try:
            jax.distributed.initialize(initialization_timeout=int(max(1, timeout_s)))
        except Exception as e:  # noqa: BLE001  (JAX raises several types here)
            raise DistributedError(f"could not start the {cluster} multi-process run: {e}") from None
        return True
    host, port = _parse_address(coordinator)
    if num_processes is None or process_id is None:
        raise DistributedError(
            f"coordinator {coordinator} given without the process count and id "
            "(--num-processes N --process-id K, or JAX_NUM_PROCESSES / JAX_PROCESS_ID)"
        )
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise DistributedError(
            f"need num_processes >= 1 and 0 <= process_id < num_processes, got {num_processes}, {process_id}"
        )
    if num_processes == 1:
        return False
    if jax.distributed.is_initialized():
        return True
    _check_not_started()
    if process_id == 0:
        _handshake_serve(port, num_processes, timeout_s)
    else:
        _handshake_join(host, port, num_processes, process_id, timeout_s)
    jax.distributed.initialize(coordinator, num_processes, process_id, initialization_timeout=int(max(1, timeout_s)))
    return True


def _env_int(name):
    value = os.environ.get(name)
    if value is None:
        return None
    try:
        return int(value)
    except ValueError:
        raise DistributedError(f"environment variable {name}={value!r} is not an integer") from None


def _cluster_launch() -> str | None:
    env = os.environ

    def several(name):
        try:
            return int(env.get(name, "1")) > 1
        except ValueError:
            return False

    slurm = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")
    if all(v in env for v in slurm) and several("SLURM_NTASKS"):
        return "SLURM"
    if "OMPI_MCA_orte_hnp_uri" in env and several("OMPI_COMM_WORLD_SIZE"):
        return "OpenMPI"
    return None


def _check_not_started():
    from jax._src import xla_bridge  # the public API has no "has a backend started" query

    if xla_bridge.backends_are_initialized():
        raise DistributedError(
            "jaxdem.distributed.initialize must run before any JAX computation (call it first in the program)"
        )


def _parse_address(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DistributedError(f"coordinator must be HOST:PORT, got '{address}'")
    return host.strip("[]"), int(port)


_HELLO = b"jaxdem-hello"


def _handshake_serve(port: int, num_processes: int, timeout_s: float) -> None:
    """Process 0: wait until processes 1..P-1 have said hello (with a consistent count), answer them."""
    try:
        if socket.has_dualstack_ipv6():
            server = socket.create_server(("", port), family=socket.AF_INET6, dualstack_ipv6=True, reuse_port=False)
        else:
            server = socket.create_server(("", port))
    except OSError as e:
        raise DistributedError(f"process 0 cannot listen on coordinator port {port}: {e}") from None
    deadline = time.monotonic() + timeout_s
    waiting = {}
    problems = []
    with server:
        while len(waiting) < num_processes - 1:
            left = deadline - time.monotonic()
            if left <= 0:
                for conn in waiting.values():
                    conn.close()
                missing = sorted(set(range(1, num_processes)) - set(waiting))
                raise DistributedError(
                    f"processes {missing} did not reach the coordinator on port {port} within {timeout_s:g} s "
                    f"({len(waiting) + 1} of {num_processes} processes started?)"
                )
            server.settimeout(left)
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            conn.settimeout(max(1.0, min(10.0, left)))
            try:
                words = conn.recv(256).split()
            except OSError:
                conn.close()
                continue
            if len(words) != 3 or words[0] != _HELLO:
                conn.close()  # not one of ours
                continue
            pid, count = int(words[1]), int(words[2])
            if count != num_processes:
                problems.append(f"process {pid} expects {count} processes, process 0 expects {num_processes}")
            elif pid in waiting or not 0 < pid < num_processes:
                problems.append(f"process id {pid} given twice or out of range")
            if problems:
                conn.sendall(b"error " + problems[-1].encode() + b"\n")
                conn.close()
                for c in waiting.values():
                    c.sendall(b"error " + problems[-1].encode() + b"\n")
                    c.close()
                raise DistributedError(f"inconsistent processes: {problems[-1]}")
            waiting[pid] = conn
        for conn in waiting.values():
            conn.sendall(b"ok\n")
        for conn in waiting.values():  # let the clients close first: no TIME_WAIT on the coordinator's port
            try:
                conn.settimeout(5.0)
                conn.recv(16)
            except OSError:
                pass
            conn.close()


def _handshake_join(host: str, port: int, num_processes: int, process_id: int, timeout_s: float) -> None:
    """Process K > 0: say hello to process 0 (retrying until it listens), wait for its answer."""
    deadline = time.monotonic() + timeout_s
    last = None
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise DistributedError(
                f"coordinator {host}:{port} did not answer within {timeout_s:g} s ({last or 'no answer'}); "
                "is process 0 running and the address reachable from this host?"
            )
        try:
            conn = socket.create_connection((host, port), timeout=min(left, 5.0))
        except OSError as e:
            last = str(e)
            time.sleep(min(0.5, max(0.0, deadline - time.monotonic())))
            continue
        with conn:
            try:
                conn.sendall(b"%s %d %d\n" % (_HELLO, process_id, num_processes))
                conn.settimeout(max(0.1, deadline - time.monotonic()))
                reply = conn.recv(4096).decode(errors="replace").strip()
            except OSError as e:  # e.g. the timeout while the other processes have not come yet
                last = f"no reply: {e}"
                if isinstance(e, TimeoutError):
                    continue
                time.sleep(0.5)
                continue
        if reply == "ok":
            return
        if reply.startswith("error"):
            raise DistributedError(f"coordinator {host}:{port} refused this process: {reply[6:]}")
        last = f"unexpected reply {reply[:60]!r}"
        time.sleep(0.5)


def is_primary() -> bool:
    """True in process 0 (the one that writes results); always True in a single-process run."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process gets here (no-op in a single-process run)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def output_folder(out: Path) -> Path:
    """``out`` in process 0; a scratch folder (removed at exit) in the others, so that only process 0
    writes the results while every process runs the same code."""
    if is_primary():
        return Path(out)
    scratch = Path(tempfile.mkdtemp(prefix=f"jaxdem-process{jax.process_index()}-"))
    atexit.register(shutil.rmtree, scratch, ignore_errors=True)
    return scratch


# ------------------------------------------------------------------------------ devices
def configure(n_devices: int | None = None) -> None:
    """Process-wide default number of devices for the batch mesh (None: all of them)."""
    global _default_devices
    if n_devices is not None:
        _check_device_count(n_devices)
    _default_devices = n_devices


def default_devices() -> int:
    """The device count simulations shard over by default (see :func:`configure`)."""
    return _default_devices if _default_devices is not None else len(jax.devices())


def _check_device_count(n: int) -> None:
    have = len(jax.devices())
    if n < 1:
        raise DistributedError(f"--devices must be >= 1, got {n}")
    if n > have:
        hint = ""
        if jax.default_backend() == "cpu":
            hint = f" (on the CPU, XLA_FLAGS=--xla_force_host_platform_device_count={n} before start-up makes {n})"
        raise DistributedError(
            f"{n} devices requested but only {have} present: {', '.join(str(d) for d in jax.devices())}{hint}"
        )
    p = jax.process_count()
    if n > 1 and n % p:  # 1: no sharding, every process runs its batch alone
        raise DistributedError(f"{n} devices cannot be split evenly over {p} processes")


def batch_mesh(n_devices: int | None = None, local_only: bool = False) -> jax.sharding.Mesh:
    """A 1-D mesh (axis ``"batch"``) over ``n_devices`` devices (default: all; with several
    processes, the same number from every process). ``local_only``: this process's devices only."""
    if local_only:
        devices = jax.local_devices()
        n = len(devices) if n_devices is None else n_devices
        if not 1 <= n <= len(devices):
            raise DistributedError(f"{n} devices requested but this process has {len(devices)}")
        return jax.sharding.Mesh(np.array(devices[:n]), (AXIS,))
    n = len(jax.devices()) if n_devices is None else n_devices
    _check_device_count(n)
    per_process = n // jax.process_count()
    devices = []
    for p in range(jax.process_count()):
        mine = sorted((d for d in jax.devices() if d.process_index == p), key=lambda d: d.id)
        devices += mine[:per_process]
    return jax.sharding.Mesh(np.array(devices), (AXIS,))


def mesh_for_batch(batch: int, n_devices: int | None = None, local_only: bool = False):
    """The mesh a batch of ``batch`` members runs on, or None where one device does it all
    (one device, or a batch of one). A batch smaller than the device count uses ``batch`` devices
    (with several processes, a multiple of the process count)."""
    p = 1 if local_only else jax.process_count()
    if local_only:
        n = len(jax.local_devices()) if n_devices is None else min(n_devices, len(jax.local_devices()))
    else:
        n = default_devices() if n_devices is None else n_devices
        _check_device_count(n)
    if batch < n:  # fewer members than devices: leave the rest idle rather than compute copies
        n = max(p, (batch // p) * p)
    if n <= 1:
        return None
    return batch_mesh(n, local_only=local_only)


# ------------------------------------------------------------------------------ batches
def pad_batch(tree, multiple: int):
    """Pad axis 0 of every leaf to a multiple of ``multiple`` by repeating the last member.
    Returns ``(padded tree, number of real members)``. Traceable (works inside jit/grad)."""
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return tree, 0
    n = int(np.shape(leaves[0])[0])
    extra = -n % multiple
    if extra == 0:
        return tree, n

    def pad(x):
        if isinstance(x, np.ndarray):
            return np.concatenate([x, np.repeat(x[-1:], extra, axis=0)])
        return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])

    return jax.tree_util.tree_map(pad, tree), n


def unpad_batch(tree, n_real: int):
    """The first ``n_real`` members (drops what :func:`pad_batch` added)."""
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves or np.shape(leaves[0])[0] == n_real:
        return tree
    return jax.tree_util.tree_map(lambda x: x[:n_real], tree)


def batch_sharding(mesh) -> jax.sharding.NamedSharding:
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(AXIS))


def shard_batch(tree, mesh):
    """Place every leaf with axis 0 split over ``mesh`` (other axes whole). Axis 0 must divide evenly
    (:func:`pad_batch`). With several processes every process passes the same full batch and
    contributes the shards of its own devices."""
    sharding = batch_sharding(mesh)
    n_dev = mesh.devices.size
    for x in jax.tree_util.tree_leaves(tree):
        if np.ndim(x) == 0 or np.shape(x)[0] % n_dev:
            raise DistributedError(f"batch axis of shape {np.shape(x)} does not divide over {n_dev} devices")
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if x.sharding == sharding:
                return x
            x = to_local(x)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(put, tree)


def to_local(tree):
    """Every member in this process: arrays spread over several processes are gathered
    (``process_allgather``); arrays this process can already read are returned unchanged."""

    def local(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return jnp.asarray(multihost_utils.process_allgather(x, tiled=True))
        return x

    return jax.tree_util.tree_map(local, tree)


def gather(tree):
    """Host numpy copy of every leaf, all members (see :func:`to_local`)."""
    return jax.tree_util.tree_map(np.asarray, to_local(tree))


def check_same_on_all_processes(what: str, value) -> None:
    """Raise DistributedError unless every process passes the same small numpy ``value``."""
    if jax.process_count() == 1:
        return
    from jax.experimental import multihost_utils

    value = np.atleast_1d(np.asarray(value, np.float64))
    sizes = np.asarray(multihost_utils.process_allgather(np.array([value.size], np.int64)))
    if np.any(sizes != sizes[0]):
        raise DistributedError(f"processes disagree on {what}: sizes {sizes.ravel().tolist()}")
    every = np.asarray(multihost_utils.process_allgather(value))
    if not np.all(every == every[0]):
        if value.size <= 3:
            rows = ", ".join(f"process {k}: {_fmt(every[k])}" for k in range(every.shape[0]))
        else:
            rows = "differ in processes " + ", ".join(
                str(k) for k in range(every.shape[0]) if np.any(every[k] != every[0])
            )
        raise DistributedError(f"processes disagree on {what} ({rows}): every process must run the same batch")


def _fmt(row):
    row = [int(v) if float(v).is_integer() else float(v) for v in row]
    return str(row[0]) if len(row) == 1 else str(row)


def fingerprint(tree) -> np.ndarray:
    """[batch size, checksum of every leaf]: cheap evidence that processes hold the same batch."""
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(to_local(tree))]
    b = leaves[0].shape[0] if leaves and leaves[0].ndim else 0
    sums = [float(np.sum(x.astype(np.float64))) if x.size else 0.0 for x in leaves]
    return np.array([b, *sums], np.float64)


# ---------------------------------------------------------------------------- command line
def add_distributed_arguments(parser: argparse.ArgumentParser) -> None:
    """``--devices``, ``--coordinator``, ``--num-processes``, ``--process-id``, ``--coordinator-timeout``."""
    g = parser.add_argument_group("scale-out (see docs/scale_out.md)")
    g.add_argument(
        "--devices",
        type=int,
        help="shard the batch over this many devices (default: all present; a CPU is one per core, JAXDEM_CPU_DEVICES)",
    )
    g.add_argument("--coordinator", help="HOST:PORT of process 0 for a multi-host run (or JAX_COORDINATOR_ADDRESS)")
    g.add_argument("--num-processes", type=int, help="number of processes (hosts) of a multi-host run")
    g.add_argument("--process-id", type=int, help="this process's id, 0 .. N-1 (0 writes the results)")
    g.add_argument(
        "--coordinator-timeout", type=float, default=60.0, help="seconds to wait for the other processes (default 60)"
    )


def setup_from_args(args) -> None:
    """Apply the options of :func:`add_distributed_arguments` (before any JAX computation)."""
    initialize(args.coordinator, args.num_processes, args.process_id, timeout_s=args.coordinator_timeout)
    configure(args.devices)
