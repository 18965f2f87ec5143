"""Engine invariances, gradients and bad-input errors.

* Invariance and gradient cases of jaxdem.verify.benchmarks (Newton's third law,
  neighbour list = all pairs, forces across a rebuild, trajectories independent of
  the skin, jax.grad = finite differences, NaN-free gradients): every row passes its
  own stated tolerance (``row["why"]``).
* Bad input raises ParameterError before anything is compiled; an exploding run
  raises SimulationError naming the step, the particle and the batch member.
* Engine problems found while writing these tests are strict xfails (XPASS fails:
  remove the mark when fixed).
* Effect parameters through make_params, nested and as a bare strength.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.contact.law import ContactLaw
from jaxdem.errors import ParameterError, SimulationError
from jaxdem.model import Model
from jaxdem.params import broadcast_batch, make_params, stack
from jaxdem.simulation import Simulation
from jaxdem.timestep import rayleigh_time
from jaxdem.verify import benchmarks as B
from jaxdem.verify.report import format_table
from jaxdem.walls import PlaneWall

PHYSICS_CASES = ("invariances", "skin_invariance", "law_nan_free", "gradients")

R = 1.0e-3
G, NU, RHO = 1.0e8, 0.3, 2500.0
T_R = float(rayleigh_time(R, RHO, G, NU))


@functools.cache
def case_rows(name: str) -> tuple:
    return tuple(dict(B.cases(quick=True))[name]())


@pytest.mark.parametrize("name", PHYSICS_CASES)
def test_case_rows_pass(name):
    # tolerance: each row's own (stated in its "why")
    rows = case_rows(name)
    assert rows
    failed = [r for r in rows if not r["passed"]]
    assert not failed, "\n" + format_table(failed) + "\n" + "\n".join(r["why"] for r in failed)


def test_gradient_rows_cover_every_calibratable_parameter():
    # exact: one gradient row per leaf of Params (single type, single wall material, no effects)
    rows = [r for r in case_rows("gradients") if r["test"] == "gradient_vs_fd"]
    names = {r["quantity"].split(", ")[1].split(" ")[0] for r in rows}
    p = make_params(shear_modulus=[G], poisson=[NU], density=[RHO], restitution=0.5, static_friction=0.5)
    leaves = {
        f"{group}.{f.name}"
        for group in ("particles", "walls", "pp", "pw")
        for f in dataclasses.fields(getattr(p, group))
    }
    assert names == leaves


# ---------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------


def _params(**kw):
    base = dict(shear_modulus=[G], poisson=[NU], density=[RHO], restitution=0.5, static_friction=0.5)
    base.update(kw)
    return make_params(**base)


def _model(dt=0.2 * T_R, **kw):
    return Model(
        dt=dt,
        domain_lower=(-0.05,) * 3,
        domain_upper=(0.05,) * 3,
        law=ContactLaw(rolling="none"),
        gravity=(0.0, 0.0, 0.0),
        dtype="float64",
        cell_list=False,
        **kw,
    )


@functools.cache
def _pair_sim():
    return Simulation(_model(), [R, R], [0, 0])


PAIR = np.array([[-R - 1e-6, 0.0, 0.0], [R + 1e-6, 0.0, 0.0]])


@pytest.mark.parametrize(
    "kw, name",
    [
        (dict(poisson=[0.5]), "poisson"),
        (dict(poisson=[0.7]), "poisson"),
        (dict(poisson=[-1.0]), "poisson"),
        (dict(restitution=0.0), "restitution"),
        (dict(restitution=1.2), "restitution"),
        (dict(restitution=-0.5), "restitution"),
        (dict(shear_modulus=[-1e9]), "shear_modulus"),
        (dict(shear_modulus=[0.0]), "shear_modulus"),
        (dict(density=[-2500.0]), "density"),
        (dict(static_friction=-0.1), "static_friction"),
        (dict(surface_energy=-0.1), "surface_energy"),
        (dict(density=[float("nan")]), "density"),
    ],
)
def test_unphysical_parameters_are_refused(kw, name):
    with pytest.raises(ParameterError, match=name):
        _params(**kw)


def test_boundary_values_are_accepted():
    # e = 1 (elastic) and nu just below 0.5 are physical
    _params(restitution=1.0, poisson=[0.4999])


def test_non_positive_radius_is_refused():
    with pytest.raises(ParameterError, match="particle 1 has a non-positive radius"):
        Simulation(_model(), [R, -R], [0, 0])
    with pytest.raises(ParameterError, match="non-positive radius"):
        Simulation(_model(), [0.0, R], [0, 0])


def test_time_step_above_rayleigh_limit_is_refused():
    # the limit is 40 % of the Rayleigh time; sim.run checks it before compiling anything
    p = _params()
    st = _pair_sim().init(p, PAIR)
    too_big = Simulation(_model(dt=0.41 * T_R), [R, R], [0, 0])
    with pytest.raises(ParameterError, match="Rayleigh time"):
        too_big.run(p, st, 1)
    ok = Simulation(_model(dt=0.39 * T_R), [R, R], [0, 0])
    ok.check_params(broadcast_batch(p, 1))  # below the limit: accepted


def test_overlapping_initial_particles_are_refused():
    pos = np.array([[-0.8 * R, 0.0, 0.0], [0.8 * R, 0.0, 0.0]])  # overlap 0.4 R = 40 % of R
    with pytest.raises(ParameterError, match=r"particles 0 and 1 .*overlap by 40\.0%"):
        _pair_sim().init(_params(), pos)


def test_bad_parameter_batches_are_refused():
    sim = _pair_sim()
    p = _params()
    batch = stack([p, _params(restitution=0.3)])
    sim.check_params(batch)  # a valid batch of 2
    wrong_shape = dataclasses.replace(batch, pp=dataclasses.replace(batch.pp, restitution=jnp.full((2, 2, 2), 0.5)))
    with pytest.raises(ParameterError, match=r"pp\.restitution.*shape"):
        sim.check_params(wrong_shape)
    with_nan = dataclasses.replace(
        batch, pp=dataclasses.replace(batch.pp, static_friction=batch.pp.static_friction.at[1].set(jnp.nan))
    )
    with pytest.raises(ParameterError, match="not finite"):
        sim.check_params(with_nan)
    st = sim.init(batch, PAIR)  # B = 2
    with pytest.raises(ParameterError, match="3 members, expected 2"):
        sim.run(stack([p, p, p]), st, 1)


def _fire(speeds):
    """Two spheres fired at each other at relative speed ``speeds[b]`` in member b."""
    sim = _pair_sim()
    speeds = np.asarray(speeds, float)
    p = stack([_params()] * len(speeds)) if len(speeds) > 1 else _params()
    vel = np.zeros((len(speeds), 2, 3))
    vel[:, 0, 0], vel[:, 1, 0] = speeds / 2, -speeds / 2
    st = sim.init(p, PAIR, velocity=vel, batch=len(speeds))
    return sim, p, st


def test_exploding_run_names_step_and_particle():
    # 400 m/s closes 1.4 R in one step (dt = 0.2 T_R): far too fast for this dt and stiffness; much faster
    # spheres would pass through each other within one step unnoticed (v dt > 2 R)
    sim, p, st = _fire([400.0])
    with pytest.raises(SimulationError) as info:
        sim.run(p, st, 200)
    err = info.value
    assert err.step >= 0 and err.particle in (0, 1)
    assert f"step {err.step}" in str(err) and f"particle {err.particle}" in str(err)
    assert "overlap" in str(err)


def test_exploding_member_of_a_batch_is_named():
    # member 0 is a gentle impact, member 1 explodes
    sim, p, st = _fire([0.1, 400.0])
    with pytest.raises(SimulationError) as info:
        sim.run(p, st, 200)
    err = info.value
    assert err.member == 1
    assert "batch member 1" in str(err)
    assert f"step {err.step}" in str(err) and f"particle {err.particle}" in str(err)


# ---------------------------------------------------------------------------
# engine problems found while writing these tests (fixed; kept as regression tests)
# ---------------------------------------------------------------------------


def test_isolated_particle():
    # a single sphere dropped on a floor: it must bounce (and not crash)
    walls = (PlaneWall("floor", (0.0, 0.0, -0.01), (0.0, 0.0, 1.0)),)
    sim = Simulation(_model(walls=walls), [R], [0])
    st = sim.init(_params(), np.zeros((1, 3)), velocity=np.array([[0.0, 0.0, -1.0]]))
    st = sim.run(_params(), st, int(0.012 / (0.2 * T_R)))
    assert float(st.velocity[0, 0, 2]) > 0.0


def test_effect_parameters_through_make_params():
    # the nested form {name: {parameter: value}} validates, runs, and drag slows a moving pair (no gravity)
    p = _params(effects={"air_drag": {"drag_coefficient": 0.47}})
    sim = Simulation(_model(effects=("air_drag",)), [R, R], [0, 0])
    st = sim.run(p, sim.init(p, PAIR, velocity=np.array([[1.0, 0, 0], [1.0, 0, 0]])), 10)
    assert 0.0 < float(st.velocity[0, 0, 0]) < 1.0


def test_effect_strength_as_a_scalar():
    # exact: a bare number is the effect's strength (its first parameter, drag_coefficient)
    sim = Simulation(_model(effects=("air_drag",)), [R, R], [0, 0])
    st0 = sim.init(_params(), PAIR, velocity=np.array([[1.0, 0, 0], [1.0, 0, 0]]))
    flat = sim.run(_params(effects={"air_drag": 0.47}), st0, 10)
    nested = sim.run(_params(effects={"air_drag": {"drag_coefficient": 0.47}}), st0, 10)
    np.testing.assert_array_equal(np.asarray(flat.velocity), np.asarray(nested.velocity))


def test_tunnelling_step_is_an_error():
    # a sphere that moves more than half its radius in one step could pass through another body unseen:
    # the run stops and names the cause (no tolerance: the check is a threshold on |v| dt / R)
    sim = Simulation(_model(), [R, R], [0, 0])
    st = sim.init(
        _params(),
        np.array([[-0.3 * R * 10, 0, 0], [0.3 * R * 10, 0, 0]]),
        velocity=np.array([[0.6 * R / _model().dt, 0, 0], [0, 0, 0]]),
    )
    with pytest.raises(SimulationError, match="moved more than"):
        sim.run(_params(), st, 5)


def test_huge_domain_is_refused_with_the_reason():
    import jaxdem.model as m

    model = m.Model(dt=_model().dt, domain_lower=(-1.0, -1.0, -2.0), domain_upper=(1.0, 1.0, 2.0), cell_list=True)
    with pytest.raises(ParameterError, match="too many to allocate"):
        Simulation(model, [R], [0])
    # left to choose (cell_list=None), one particle in that box takes the all-pairs list: nothing to refuse
    assert not Simulation(model.replace(cell_list=None), [R], [0]).spec.cell_list


def test_a_signal_during_a_deferred_block_waits_for_its_end():
    """interrupts.deferred(): SIGINT sent to this process inside the block raises nothing there, the block
    runs to its end, and KeyboardInterrupt comes on leaving it; the previous handler is back afterwards;
    a block without a signal leaves quietly; where SIGINT is ignored it stays ignored and the block
    leaves quietly too.

    The test sets SIGINT's disposition itself: a suite started in the background by a non-interactive
    shell (``cmd &``) inherits SIGINT ignored, and the first part then failed (session 33)."""
    import os
    import signal

    from jaxdem import interrupts

    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    finished = []
    try:
        with pytest.raises(KeyboardInterrupt, match="signal 2"):
            with interrupts.deferred():
                os.kill(os.getpid(), signal.SIGINT)
                for _ in range(1000):  # Python runs the handler between bytecodes: give it some
                    pass
                finished.append(True)
        assert finished == [True]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        assert interrupts.requested() is None  # nothing left pending for a library caller's next run
        with interrupts.deferred():
            finished.append(True)
        assert finished == [True, True]
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a background job's SIGINT: the shell's choice, kept
        with interrupts.deferred():
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                pass
            finished.append(True)
        assert finished == [True, True, True] and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, inherited)
        interrupts.clear()


def test_a_stop_request_whose_keyboard_interrupt_was_swallowed_still_stops_the_run():
    """SIGTERM's handler raises KeyboardInterrupt in whatever Python frame is current; inside a callback
    that C code called (JAX's gc callback) Python prints and drops it. The request stays pending and the
    next chunk of Simulation.run raises it again, before any work (the state the caller holds stays
    the last completed one); clear() lets runs go on."""
    import signal

    from jaxdem import interrupts

    walls = (PlaneWall("floor", (0.0, 0.0, -0.01), (0.0, 0.0, 1.0)),)
    sim = Simulation(_model(walls=walls), [R], [0])
    st = sim.init(_params(), np.zeros((1, 3)))
    try:
        try:  # what "Exception ignored in: <function _xla_gc_callback ...>" does to the handler's exception
            interrupts._handler(signal.SIGTERM, None)
        except KeyboardInterrupt:
            pass
        assert interrupts.requested() == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt, match="signal 15"):
            sim.run(_params(), st, 10, chunk=5)
    finally:
        interrupts.clear()
    assert int(np.asarray(sim.run(_params(), st, 10, chunk=5).step)[0]) == 10


def test_a_chunk_rebuilds_and_advances_as_single_steps_do():
    """``Simulation.run`` advances a chunk by two nested loops (rebuild where due, then advance until
    the next rebuild is due); the same steps and rebuilds as ``step`` called once per step. A gas of
    40 spheres in a box of planes, two members of different restitution, a skin small enough for a
    rebuild every few steps: the rebuild counts are equal (exact), the states equal to float64
    round-off (the two programs may fuse, and so round, differently: 1e-12 of the box)."""
    rng = np.random.default_rng(3)
    k = 4
    grid = np.stack(np.meshgrid(*(np.arange(k),) * 3, indexing="ij"), -1).reshape(-1, 3)[:40]
    pos = (grid - (k - 1) / 2) * 2.4 * R
    vel = rng.normal(size=pos.shape)
    box = [
        PlaneWall(f"w{a}{s}", tuple(s * 3.5 * k * R * (np.arange(3) == a)), tuple(-s * (np.arange(3) == a)))
        for a in range(3)
        for s in (-1, 1)
    ]
    model = dataclasses.replace(_model(), walls=tuple(box), skin=0.05 * R, law=ContactLaw(rolling="constant_torque"))
    sim = Simulation(model, np.full(len(pos), R), np.zeros(len(pos), int))
    params = stack([_params(restitution=0.9, rolling_friction=0.1), _params(restitution=0.5, rolling_friction=0.1)])
    state = sim.init(params, pos, velocity=np.stack([vel, 0.5 * vel]))
    n = 120
    chunked = sim.run(params, state, n, chunk=n)
    one = jax.jit(sim.step)
    p = sim.check_params(params)
    stepped = state
    for _ in range(n):
        stepped = one(p, stepped)
    rebuilds = np.asarray(chunked.n_rebuilds) - np.asarray(state.n_rebuilds)
    assert int(rebuilds.min()) >= 10, rebuilds  # the comparison spans many rebuilds
    np.testing.assert_array_equal(np.asarray(chunked.n_rebuilds), np.asarray(stepped.n_rebuilds))
    np.testing.assert_array_equal(np.asarray(chunked.step), np.asarray(stepped.step))
    scale = 3.5 * k * R
    np.testing.assert_allclose(chunked.position, stepped.position, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(chunked.velocity, stepped.velocity, rtol=0, atol=1e-12 * float(np.abs(vel).max()))
