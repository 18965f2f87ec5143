"""Simulations of one static scene share their compiled programs, and that changes no result.

Tolerances: none. A shared program must give bit-for-bit the state a Simulation of its own
gives (the same XLA program on the same inputs), so the comparisons are exact; a scene that
differs in anything the traced code reads must not share.
"""

import jax
import numpy as np
import pytest
import trimesh

from jaxdem import shared_programs
from jaxdem.contact.law import ContactLaw
from jaxdem.model import Model
from jaxdem.simulation import Simulation
from jaxdem.verify import benchmarks as B
from jaxdem.walls import PlaneWall
from jaxdem.walls.mesh import TriangleMesh
from jaxdem.walls.mesh_wall import MeshWall


def _model(dt=2e-7, box_height=0.02):
    box = trimesh.creation.box(extents=(0.03, 0.03, box_height))
    box.apply_translation((0.0, 0.0, box_height / 2 - 1e-4))
    return Model(
        dt=dt,
        domain_lower=(-0.02, -0.02, -0.002),
        domain_upper=(0.02, 0.02, 0.022),
        law=ContactLaw(normal="jkr", rolling="constant_torque"),
        walls=(MeshWall("box", TriangleMesh.from_trimesh(box), capacity=6), PlaneWall("floor", (0, 0, 0), (0, 0, 1))),
        gravity=(0.0, 0.0, -9.81 * 2000),
        attraction_margin=2e-5,
        dtype="float64",
    )


def _cluster(seed):
    radii, pos, vel, omega = B._cluster(40, seed=seed)
    radii = radii * (1.1e-3 / radii.max())  # the same largest sphere in every cluster: one static scene
    pos[:, 2] += 5e-6 - (pos[:, 2] - radii).min()
    return radii, pos, vel - [0, 0, 0.3], omega


def _run(sim, radii, pos, vel, omega, steps=300):
    params = B._cluster_params()
    state = sim.init(params, pos, velocity=vel, angular_velocity=omega)
    state = sim.run(params, state, steps, chunk=100)
    return jax.tree_util.tree_map(np.asarray, (state.position, state.velocity, state.angular_velocity))


@pytest.fixture
def registry(monkeypatch):
    fresh = shared_programs.ProgramRegistry(8)
    monkeypatch.setattr(shared_programs, "REGISTRY", fresh)
    return fresh


def test_a_second_simulation_of_the_scene_runs_the_first_ones_programs_with_its_own_particles(registry):
    a, b = _cluster(1), _cluster(2)
    assert not np.allclose(a[0], b[0])  # other radii, other positions: only the static scene is the same
    first = Simulation(_model(), a[0], np.zeros(40, np.int32))
    second = Simulation(_model(), b[0], np.zeros(40, np.int32))  # an equal model, not the same object
    assert registry.hits == 1 and second._jit_chunk is first._jit_chunk
    shared = _run(second, *b)
    registry.clear()  # now b's scene compiles programs of its own
    alone = Simulation(_model(), b[0], np.zeros(40, np.int32))
    assert alone._jit_chunk is not first._jit_chunk
    own = _run(alone, *b)
    for x, y in zip(shared, own, strict=True):
        np.testing.assert_array_equal(x, y)


def test_scenes_that_differ_in_anything_static_do_not_share(registry):
    radii = _cluster(1)[0]
    base = Simulation(_model(), radii, np.zeros(40, np.int32))
    others = [
        Simulation(_model(dt=1.9e-7), radii, np.zeros(40, np.int32)),  # the time step
        Simulation(_model(box_height=0.021), radii, np.zeros(40, np.int32)),  # one mesh's vertices
        Simulation(_model(), radii * 1.05, np.zeros(40, np.int32)),  # a larger sphere: cutoff and skin
        Simulation(_model(), radii[:39], np.zeros(39, np.int32)),  # the particle count
    ]
    assert registry.hits == 0
    assert len({id(s._jit_chunk) for s in [base, *others]}) == 5


def test_static_key_follows_contents():
    key = shared_programs.static_key
    assert key(np.arange(3.0)) == key(np.arange(3.0)) != key(np.arange(3.0) + 1e-12)
    assert key((1, 2.0, "a")) == key((1, 2.0, "a")) != key((1, 2.0 + 1e-15, "a"))
    assert key(np.zeros(3, np.float32)) != key(np.zeros(3, np.float64))

    def f():
        return 0

    def g():
        return 0

    assert key(f) == key(f) != key(g)  # functions by identity: two plug-ins are never confused
