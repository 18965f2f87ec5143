"""Batch sharding over several devices (jaxdem.distributed) reproduces the unsharded run.

Several CPU devices exist only if ``XLA_FLAGS=--xla_force_host_platform_device_count=K``
is set before JAX starts, so every case runs in a fresh subprocess: this file is
also the worker script (``python tests/test_sharding.py <case> '<json args>'``),
which runs the same batch unsharded (``Simulation(devices=1)``) and sharded in
one process and prints the comparison as JSON.

Tolerances. Discrete state (neighbour lists, active flags, steps, rebuild counts,
error codes) must be identical: the sharded run makes the same batch-wide
rebuild decisions (one all-reduce per step). Floating-point state is compared
relative to the largest magnitude of each array, within ``1e4`` machine epsilons
(2.2e-12 in float64, 1.2e-3 in float32). It is not bit-identical because XLA
compiles the per-device program of a multi-device run with other fusion and
algebraic-simplification choices than the single-device program: e.g. where a
multiply and an add end up in one fused loop, LLVM contracts them into an FMA
(checked: with ``--xla_cpu_max_isa=AVX``, no FMA, the force evaluation agrees
bit for bit, but other rewrites still differ). The first difference is one ulp;
contacts amplify it, measured about 100x over 300 steps (7e-15 in float64,
1.1e-5 in float32), hence 1e4 ulps. The single-device engine shows the same
one-ulp effect between a member run alone and inside a batch.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
ROOT = HERE.parents[1]


# ----------------------------------------------------------------------------- the worker
def _scene(n_particles=40, batch=5, dtype="float64", devices=None, mode=None):
    from jaxdem.contact.law import ContactLaw
    from jaxdem.model import Model
    from jaxdem.params import make_params, stack
    from jaxdem.simulation import Simulation
    from jaxdem.timestep import choose_time_step
    from jaxdem.walls import ConeWall, PlaneWall

    rng = np.random.default_rng(1)
    radius = 0.003 * rng.uniform(0.9, 1.1, n_particles)
    sets = [
        make_params(
            shear_modulus=[6e6],
            poisson=[0.3],
            density=[383.0],
            restitution=0.2 + 0.1 * (b % 4),
            static_friction=0.3 + 0.1 * b,
            rolling_friction=0.1,
            wall_shear_modulus=(7e10,),
            wall_poisson=(0.3,),
        )
        for b in range(batch)
    ]
    params = stack(sets)
    dt = choose_time_step(sets[0], radius, np.zeros(n_particles, int))
    R = 0.03
    model = Model(
        dt=dt,
        domain_lower=(-R - 0.01, -R - 0.01, -0.01),
        domain_upper=(R + 0.01, R + 0.01, 0.2),
        law=ContactLaw(rolling="constant_torque"),  # Hertz-Mindlin + rolling: history on pairs and walls
        walls=(PlaneWall("floor", (0, 0, 0), (0, 0, 1)), ConeWall("container", 0.0, R, 0.2, R)),
        dtype=dtype,
        cell_list=False,  # 40 particles: the all-pairs list compiles fastest (the funnel test uses cells)
        batch_mode=mode,
    )
    sim = Simulation(model, radius, np.zeros(n_particles, np.int32), devices=devices)
    s = 2.2 * radius.max()
    grid = [
        (x, y) for x in np.arange(-0.024, 0.024, s) for y in np.arange(-0.024, 0.024, s) if x * x + y * y < 0.024**2
    ]
    pts = np.array([(*grid[k % len(grid)], s * (0.6 + k // len(grid))) for k in range(n_particles)])
    # every member moves differently (own velocities): their rebuild times differ
    velocity = np.stack([0.4 * rng.standard_normal((n_particles, 3)) for _ in range(batch)])
    positions = np.broadcast_to(pts, (batch, n_particles, 3))
    return sim, params, positions, velocity


def _leaves(state):
    import jax

    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_leaves_with_path(state)}


def _compare(a, b):
    """Per leaf: [entries that differ, largest difference / largest magnitude of the leaf] (0, 0: bit-identical)."""
    la, lb = _leaves(a), _leaves(b)
    assert la.keys() == lb.keys()
    out = {}
    for k in la:
        x, y = la[k], lb[k]
        if x.shape != y.shape:
            out[k] = f"shape {x.shape} vs {y.shape}"
            continue
        same = (x == y) | (np.isnan(x) & np.isnan(y)) if x.dtype.kind == "f" else x == y
        scale = float(np.max(np.abs(x))) if x.size and x.dtype.kind == "f" else 1.0
        diff = float(np.max(np.abs(x - y))) / (scale or 1.0) if x.dtype.kind == "f" and x.size else float(np.sum(~same))
        out[k] = [int(np.sum(~same)), diff]
    return out


def worker_run(batch, dtype, mode, steps):
    import jax

    from jaxdem.simulation import Simulation

    sim1, params, positions, velocity = _scene(batch=batch, dtype=dtype, devices=1, mode=mode)
    simN = Simulation(sim1.model, sim1.radius, sim1.type_id)  # default: all devices
    t = time.perf_counter()
    ref = sim1.run(params, sim1.init(params, positions, velocity), steps, chunk=steps // 3)
    t1 = time.perf_counter() - t
    seen = []
    init = simN.init(params, positions, velocity)
    t = time.perf_counter()
    out = simN.run(params, init, steps, chunk=steps // 3, callback=lambda s, d: seen.append(s.position.shape[0]))
    tN = time.perf_counter() - t
    mesh = simN._mesh(batch)
    # the compiled sharded chunk really splits the batch: each device holds batch/devices members
    from jaxdem import distributed

    (p, s), _ = distributed.pad_batch((simN.check_params(params), init), mesh.devices.size)
    one = simN._sharded_chunk(mesh)(*distributed.shard_batch((p, s), mesh), 1)
    return {
        "devices": len(jax.devices()),
        "mesh": int(mesh.devices.size),
        "spec": [str(a) for a in one.position.sharding.spec],
        "shard_shapes": [list(x.data.shape) for x in one.position.addressable_shards],
        "diff": _compare(ref, out),
        "callback_batch": seen,
        "rebuilds": np.asarray(out.n_rebuilds).tolist(),
        "moved": float(np.max(np.abs(np.asarray(out.position) - positions))),
        "contacts": int(np.sum(np.asarray(out.history.tangential) != 0)),
        "t_single": t1,
        "t_sharded": tN,
    }


def worker_grad(batch, steps):
    import jax
    import jax.numpy as jnp

    from jaxdem.simulation import Simulation

    sim1, params, positions, velocity = _scene(batch=batch, dtype="float64", devices=1, n_particles=20)
    simN = Simulation(sim1.model, sim1.radius, sim1.type_id)
    state = sim1.init(params, positions, velocity)
    p = sim1.check_params(params)

    def loss(sim):
        return lambda p: jnp.sum(jnp.mean(sim.rollout(p, state, steps).position[..., 2], -1) * jnp.arange(batch))

    g1 = jax.jit(jax.grad(loss(sim1)))(p)
    gN = jax.jit(jax.grad(loss(simN)))(p)
    f1 = sim1.rollout(p, state, steps)
    fN = jax.jit(lambda p: simN.rollout(p, state, steps))(p)
    return {
        "grad_diff": _compare(g1, gN),
        "state_diff": _compare(f1, fN),
        "mesh": int(simN._mesh(batch, True).devices.size),
    }


def worker_errors():
    """Bad input: each case's exception type and message."""
    import jax

    from jaxdem import distributed
    from jaxdem.simulation import Simulation

    out = {}

    def catch(name, fn):
        try:
            fn()
            out[name] = None
        except Exception as e:  # noqa: BLE001
            out[name] = [type(e).__name__, str(e)]

    # before JAX starts: option checks and the handshake with the other processes
    catch("bad_address", lambda: distributed.initialize("no-port-here", 2, 1))
    catch("no_count", lambda: distributed.initialize("127.0.0.1:1234"))
    catch("count_without_coordinator", lambda: distributed.initialize(num_processes=2, process_id=1))
    catch("bad_id", lambda: distributed.initialize("127.0.0.1:1234", 2, 2))
    catch("single_process", lambda: distributed.initialize("127.0.0.1:1234", 1, 0))
    # a coordinator that does not answer: a clear error after the timeout, not a hang or an abort
    t = time.perf_counter()
    catch("silent_coordinator", lambda: distributed.initialize(f"127.0.0.1:{_free_port()}", 2, 1, timeout_s=2))
    out["silent_coordinator_s"] = time.perf_counter() - t
    t = time.perf_counter()
    catch("missing_workers", lambda: distributed.initialize(f"127.0.0.1:{_free_port()}", 3, 0, timeout_s=2))
    out["missing_workers_s"] = time.perf_counter() - t
    import socket

    with socket.create_server(("127.0.0.1", 0)) as mute:  # accepts connections, never answers
        t = time.perf_counter()
        address = f"127.0.0.1:{mute.getsockname()[1]}"
        catch("mute_coordinator", lambda: distributed.initialize(address, 2, 1, timeout_s=2))
        out["mute_coordinator_s"] = time.perf_counter() - t
    out["jax_started"] = _backend_started()
    # devices
    sim, *_ = _scene(batch=2)
    catch("simulation_devices", lambda: Simulation(sim.model, sim.radius, sim.type_id, devices=len(jax.devices()) + 1))
    catch("configure", lambda: distributed.configure(64))
    catch("zero", lambda: distributed.configure(0))
    jax.numpy.zeros(1).block_until_ready()
    catch("too_late", lambda: distributed.initialize("127.0.0.1:1234", 2, 1))
    return out


def _backend_started():
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _crowded_start(sim, params, positions, velocity):
    """A state whose neighbour lists were built for a sparse lattice (capacity 0) but whose particles
    sit packed: the first rebuild overflows, and ``run`` must reallocate and rerun the chunk."""
    import jax.numpy as jnp

    g = np.arange(-0.035, 0.036, 0.014)
    lattice = np.array([(x, y, z) for z in np.arange(0.005, 0.19, 0.014) for x in g for y in g])
    sparse = np.broadcast_to(lattice[: positions.shape[1]], positions.shape)
    state = sim.init(params, sparse, velocity)
    return state.replace(position=jnp.asarray(positions, state.position.dtype))


def worker_multihost(process_id, num_processes, port, batch, steps, disagree):
    """One process of a multi-process run on this machine (2 CPU devices per process), starting
    from a state that overflows its neighbour lists (reallocation on the sharded path)."""
    from jaxdem import distributed

    distributed.initialize(f"127.0.0.1:{port}", num_processes, process_id, timeout_s=60)
    import jax

    from jaxdem.simulation import Simulation

    sim1, params, positions, velocity = _scene(batch=batch, dtype="float64", devices=1)
    if disagree and process_id == 1:
        sim1, params, positions, velocity = _scene(batch=batch + 1, dtype="float64", devices=1)
    simN = Simulation(sim1.model, sim1.radius, sim1.type_id)
    res = {"process": jax.process_index(), "devices": len(jax.devices()), "local": len(jax.local_devices())}
    start = _crowded_start(simN, params, positions, velocity)
    try:
        out = simN.run(params, start, steps, chunk=steps // 2)
    except distributed.DistributedError as e:
        res["error"] = str(e)
        return res
    # the reference: the same batch on this process's first device alone
    with jax.default_device(jax.local_devices()[0]):
        ref = sim1.run(params, _crowded_start(sim1, params, positions, velocity), steps, chunk=steps // 2)
    res["diff"] = _compare(ref, out)
    res["batch"] = int(out.position.shape[0])
    res["capacity"] = [int(start.nbrs.idx.shape[-1]), int(out.nbrs.idx.shape[-1])]
    return res


def worker_aor(out, devices_list, steps):
    """``run_aor`` (the ``jaxdem aor`` command) with 3 members, once per entry of ``devices_list``.

    ``prepare`` refuses durations shorter than the discharge, so the scene is prepared for a full
    run and ``run_aor`` is given a copy of the configuration that stops after ``steps`` steps."""
    import dataclasses

    from jaxdem import distributed
    from jaxdem.funnel.experiment import AorConfig, prepare, run_aor

    members = [{"label": f"G{k + 1}", "params": {"shear_modulus": (1 + 0.5 * k) * 1e6}, "seed": k} for k in range(3)]
    config = AorConfig(material="sawdust", members=members, n_particles=40, duration_s=0.3, settle_s=0.0)
    results, times = [], []
    for d in devices_list:
        distributed.configure(d)
        run = prepare(config)
        short = dataclasses.replace(config, duration_s=steps * run.sim.model.dt, chunk_s=steps * run.sim.model.dt / 2)
        t = time.perf_counter()
        run_aor(short, Path(out) / f"run{d}", progress=False, prepared=run)
        times.append(time.perf_counter() - t)
        results.append(json.loads((Path(out) / f"run{d}" / "result.json").read_text()))
    return {"results": results, "times": times}


WORKERS = {
    "aor": worker_aor,
    "run": worker_run,
    "grad": worker_grad,
    "errors": worker_errors,
    "multihost": worker_multihost,
}

if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    import jaxdem  # noqa: F401  (x64 on, as in the tests)

    case, args = sys.argv[1], json.loads(sys.argv[2])
    print("RESULT " + json.dumps(WORKERS[case](**args)), flush=True)
    sys.exit(0)


# ------------------------------------------------------------------------------ the tests
import pytest  # noqa: E402


def _run_worker(case, devices, timeout=300, **kwargs):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", TQDM_DISABLE="1")
    env.pop("JAX_PLATFORMS", None)
    proc = subprocess.run(
        [sys.executable, str(HERE), case, json.dumps(kwargs)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=ROOT,
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"worker failed (rc {proc.returncode}):\n{proc.stderr[-4000:]}"
    return json.loads(lines[-1][7:])


def _all_zero(diff):
    return {k: v for k, v in diff.items() if v != 0}


def _tolerance(dtype):
    return 1e4 * float(np.finfo(dtype).eps)


def _check(diff, dtype):
    """Discrete leaves equal; floating-point leaves within the tolerance (see module docstring)."""
    tol = _tolerance(dtype)
    bad = {}
    for k, v in diff.items():
        if isinstance(v, str):
            bad[k] = v
            continue
        count, rel = v
        floating = k.split(".")[-1] in FLOAT_LEAVES or "history" in k or k in FLOAT_PATHS
        if (floating and rel > tol) or (not floating and count):
            bad[k] = v
    assert not bad, f"differences beyond tolerance {tol:g}: {bad}"


FLOAT_LEAVES = {"position", "velocity", "angular_velocity", "reference_position", "radius", "offset", "enabled"}
FLOAT_PATHS = {".walls[0].offset_at_build", ".walls[1].offset_at_build"}


def test_batch_of_5_on_4_devices_padded_matches_unsharded():
    r = _run_worker("run", 4, batch=5, dtype="float64", mode="map", steps=300)
    assert r["devices"] == 4 and r["mesh"] == 4  # 5 members -> padded to 8, 2 per device
    assert r["callback_batch"] == [5, 5, 5]  # the callback and the result see only the real members
    assert min(r["rebuilds"]) >= 3 and r["contacts"] > 0 and r["moved"] > 1e-3  # a run with contacts and rebuilds
    _check(r["diff"], np.float64)
    assert r["shard_shapes"] == [[2, 40, 3]] * 4 and r["spec"] == ["batch"]


def test_vmap_float32_batch_of_3_on_2_devices_matches_unsharded():
    # vmap + float32: the GPU defaults
    r = _run_worker("run", 2, batch=3, dtype="float32", mode="vmap", steps=300)
    assert r["mesh"] == 2 and r["callback_batch"] == [3, 3, 3]
    assert r["shard_shapes"] == [[2, 40, 3]] * 2
    _check(r["diff"], np.float32)


@pytest.mark.slow
def test_gradient_through_sharded_rollout_matches_unsharded():
    r = _run_worker("grad", 2, batch=3, steps=40)
    assert r["mesh"] == 2
    _check(r["state_diff"], np.float64)
    tol = _tolerance(np.float64)
    assert all(v[1] <= tol for v in r["grad_diff"].values()), r["grad_diff"]


def test_aor_result_has_exactly_the_real_members(tmp_path):
    # 3 members on 2 devices: padded to 4 inside Simulation.run, result.json must hold 3
    r = _run_worker("aor", 4, out=str(tmp_path), devices_list=[1, 2], steps=600)
    single, sharded = r["results"]
    for res in (single, sharded):
        assert res["complete"] and len(res["members"]) == 3
        assert [m["seed"] for m in res["members"]] == [0, 1, 2]
        assert [m["label"] for m in res["members"]] == ["G1", "G2", "G3"]
        assert all(len(row) == 3 for key in ("fraction_in_funnel", "kinetic_energy_J") for row in res["record"][key])
    tol = _tolerance(np.float32)
    for a, b in zip(single["members"], sharded["members"], strict=True):
        for key, x in a.items():
            if isinstance(x, float):
                assert abs(x - b[key]) <= tol * max(1.0, abs(x)), (key, x, b[key])
            elif not isinstance(x, list):
                assert x == b[key], key
    ke_a, ke_b = np.array(single["record"]["kinetic_energy_J"]), np.array(sharded["record"]["kinetic_energy_J"])
    assert np.max(np.abs(ke_a - ke_b)) <= tol * np.max(np.abs(ke_a))
    assert single["record"]["fraction_in_funnel"] == sharded["record"]["fraction_in_funnel"]


def _multihost(port, disagree, batch=5, steps=200):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", TQDM_DISABLE="1")
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                str(HERE),
                "multihost",
                json.dumps(dict(process_id=k, num_processes=2, port=port, batch=batch, steps=steps, disagree=disagree)),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=ROOT,
        )
        for k in range(2)
    ]
    out = []
    for proc in procs:
        stdout, stderr = proc.communicate(timeout=300)
        lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
        assert proc.returncode == 0 and lines, f"process failed (rc {proc.returncode}):\n{stderr[-4000:]}"
        out.append(json.loads(lines[-1][7:]))
    return out


@pytest.mark.slow
def test_two_processes_share_the_batch_and_both_get_every_member():
    # 2 processes x 2 devices, 5 members padded to 8; results gathered with process_allgather;
    # the start overflows the neighbour lists: reallocation gathers, regrows and reshards the batch
    for r in _multihost(_free_port(), False):
        assert r["devices"] == 4 and r["local"] == 2 and r["batch"] == 5
        assert r["capacity"][0] == 0 and r["capacity"][1] > 0  # the lists overflowed and were reallocated
        _check(r["diff"], np.float64)


def test_processes_disagreeing_on_the_batch_size_are_refused():
    for r in _multihost(_free_port(), True, steps=10):
        assert "processes disagree on the batch size (process 0: 5, process 1: 6)" in r["error"]


def test_bad_input_gives_clear_errors():
    r = _run_worker("errors", 4)
    assert r["jax_started"] is False  # the option checks and the handshake run before JAX starts
    assert r["single_process"] is None  # one process: nothing to do
    expected = {
        "bad_address": "coordinator must be HOST:PORT",
        "no_count": "without the process count and id",
        "count_without_coordinator": "need --coordinator HOST:PORT",
        "bad_id": "0 <= process_id < num_processes",
        "silent_coordinator": "did not answer within 2 s",
        "mute_coordinator": "did not answer within 2 s",
        "missing_workers": "processes [1, 2] did not reach the coordinator",
        "simulation_devices": "5 devices requested but only 4 present",
        "configure": "64 devices requested but only 4 present",
        "zero": "--devices must be >= 1",
        "too_late": "must run before any JAX computation",
    }
    for case, text in expected.items():
        assert r[case] is not None and r[case][0] == "DistributedError" and text in r[case][1], (case, r[case])
    # a clear error after the timeout (2 s), not a hang, not JAX's abort
    for case in ("silent_coordinator", "mute_coordinator", "missing_workers"):
        assert 1.9 < r[f"{case}_s"] < 10


def test_cli_refuses_more_devices_than_present(capsys):
    from jaxdem.cli import main

    rc = main(["aor", "--material", "sawdust", "--devices", "64", "--out", "unused", "--no-progress"])
    assert rc == 2
    assert "64 devices requested but only 1 present" in capsys.readouterr().err


def _devices_at_import(**env_vars):
    """(return code, stdout, stderr) of a fresh process that imports jaxdem and prints its device count."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXDEM_CPU_DEVICES", "JAX_PLATFORMS")}
    env.update(env_vars)
    code = "import jaxdem, jax; print(len(jax.devices()), jax.default_backend())"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    return proc.returncode, proc.stdout.split(), proc.stderr


def test_the_host_is_split_into_one_cpu_device_per_usable_core():
    """Without XLA_FLAGS, importing jaxdem makes one CPU device per core this process may use (so a batch
    runs its members side by side, jaxdem/__init__.py); JAXDEM_CPU_DEVICES sets the count; a device count
    already in XLA_FLAGS wins; a bad JAXDEM_CPU_DEVICES is refused with its value named."""
    cores = len(os.sched_getaffinity(0))
    rc, out, err = _devices_at_import()
    assert rc == 0, err
    if out[1] == "cpu":
        assert int(out[0]) == cores
    rc, out, err = _devices_at_import(JAXDEM_CPU_DEVICES="3")
    assert rc == 0 and (out[1] != "cpu" or int(out[0]) == 3), err
    rc, out, err = _devices_at_import(JAXDEM_CPU_DEVICES="3", XLA_FLAGS="--xla_force_host_platform_device_count=2")
    assert rc == 0 and (out[1] != "cpu" or int(out[0]) == 2), err
    rc, out, err = _devices_at_import(JAXDEM_CPU_DEVICES="many")
    assert rc != 0 and "JAXDEM_CPU_DEVICES must be a whole number, got 'many'" in err
    rc, out, err = _devices_at_import(JAXDEM_CPU_DEVICES="0")
    assert rc != 0 and "JAXDEM_CPU_DEVICES must be at least 1, got 0" in err


_STALL_SCRIPT = """
import sys, time
import jaxdem  # noqa: F401  (its XLA_FLAGS: the collective timeouts)
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

mesh = Mesh(np.array(jax.devices()[:2]), ("b",))

def held_back(i):  # device 1 arrives at the all-gather STALL seconds after device 0
    if int(i) == 1:
        time.sleep(float(sys.argv[1]))
    return np.zeros((1,), np.float32)

def body(x):
    d = jax.pure_callback(held_back, jax.ShapeDtypeStruct((1,), jnp.float32), jax.lax.axis_index("b"))
    return jax.lax.all_gather(x + d, "b", tiled=True)

f = jax.jit(jax.shard_map(body, mesh=mesh, in_specs=P("b"), out_specs=P("b")))
print(np.asarray(f(jax.device_put(jnp.arange(2.0, dtype=jnp.float32), NamedSharding(mesh, P("b"))))).tolist())
"""


def test_importing_jaxdem_raises_xlas_collective_timeouts():
    """Both flags are set (the terminate flag alone leaves XLA's abort a minute into the wait, measured)."""
    code = "import os, jaxdem; print(os.environ['XLA_FLAGS'])"
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXDEM_KEEP_XLA_FLAGS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--xla_cpu_collective_call_warn_stuck_timeout_seconds=60" in out.stdout
    assert "--xla_cpu_collective_call_terminate_timeout_seconds=600" in out.stdout


@pytest.mark.slow
def test_a_device_held_back_past_xlas_limit_does_not_abort_the_process():
    """A sharded batch on a loaded machine: one device reaches the step's collective 110 s after the other.
    XLA's own limit (abort 60 s into the wait, SIGABRT: a full calibration job died of it in session 38)
    would end the process; with jaxdem's flags (report after 60 s, abort after 600 s) it finishes with the
    right values. 110 s is past XLA's 60 s and past 60 + 40 s, so the terminate flag itself is honoured."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    env["JAXDEM_CPU_DEVICES"] = "2"
    proc = subprocess.run(
        [sys.executable, "-c", _STALL_SCRIPT, "110"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=230
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split("\n")[-2] == "[0.0, 1.0, 0.0, 1.0]"


def test_padding_repeats_the_last_member():
    from jaxdem import distributed

    tree = {"a": np.arange(5.0), "b": np.arange(10).reshape(5, 2)}
    padded, n = distributed.pad_batch(tree, 4)
    assert n == 5 and padded["a"].tolist() == [0, 1, 2, 3, 4, 4, 4, 4]
    assert padded["b"][-1].tolist() == [8, 9]
    assert distributed.unpad_batch(padded, n)["a"].tolist() == [0, 1, 2, 3, 4]
    same, n = distributed.pad_batch(tree, 5)
    assert same is tree and n == 5


def test_unrolled_batch_equals_the_mapped_batch():
    """``batch_mode="unroll"`` (members one after another without the inner loop; the funnel
    experiment's choice for long CPU runs of few members) gives the same run as ``"map"``: the same
    rebuilds, and positions equal to float64 round-off (the same operations, fused differently)."""
    import dataclasses

    from jaxdem.funnel.experiment import long_run_batch_mode
    from jaxdem.simulation import Simulation

    sim, params, positions, velocity = _scene(batch=3, dtype="float64", devices=1, mode="map")
    unrolled = Simulation(dataclasses.replace(sim.model, batch_mode="unroll"), sim.radius, sim.type_id, devices=1)
    a = sim.run(params, sim.init(params, positions, velocity), 200, chunk=100)
    b = unrolled.run(params, unrolled.init(params, positions, velocity), 200, chunk=100)
    np.testing.assert_array_equal(np.asarray(a.n_rebuilds), np.asarray(b.n_rebuilds))
    assert int(np.asarray(a.n_rebuilds).min()) > 1  # the comparison spans rebuilds
    np.testing.assert_allclose(np.asarray(b.position), np.asarray(a.position), rtol=0, atol=1e-12)
    assert long_run_batch_mode(3, 4e5) == "unroll"
    assert long_run_batch_mode(3, 5e4) is None and long_run_batch_mode(8, 4e5) is None
