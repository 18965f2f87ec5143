"""The fixed-funnel experiment end to end at a small particle count.

Small scenes (100 particles, 0.4 s after release, a soft shear modulus of
1 MPa -- inside the paper's Table 1 range -- for a larger Rayleigh step) keep
this under a minute; the physics checks are conservation and consistency checks
that hold at any size, the heap-angle accuracy is tested on synthetic heaps in
test_heap_measure.py.
"""

import json

import numpy as np
import pytest

from jaxdem.cli import main
from jaxdem.simulation import Simulation

SMALL = ["--material", "sawdust", "--particles", "100", "--duration", "0.4", "--settle", "0.05", "--no-progress"]


@pytest.fixture(scope="module")
def soft_params(tmp_path_factory):
    path = tmp_path_factory.mktemp("p") / "soft.toml"
    path.write_text('[[set]]\nlabel = "soft"\nshear_modulus_MPa = 1.0\n')
    return path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, soft_params):
    out = tmp_path_factory.mktemp("aor") / "run"
    rc = main(["aor", *SMALL, "--seeds", "2", "--params-file", str(soft_params), "--out", str(out)])
    assert rc == 0
    return out


def test_result_file_has_every_member_and_key(run_dir):
    result = json.loads((run_dir / "result.json").read_text())
    assert result["complete"] is True
    assert len(result["members"]) == 2
    keys = {
        "aor_formula_deg",
        "aor_image_deg",
        "aor_image_std_deg",
        "heap_height_m",
        "bulk_density_kg_m3",
        "discharge_time_s",
        "n_particles",
        "n_on_pad",
        "n_lost",
        "at_rest",
        "params",
        "seed",
    }
    for m in result["members"]:
        assert keys <= set(m)
        assert m["params"]["shear_modulus"] == pytest.approx(1e6)
    assert [m["seed"] for m in result["members"]] == [0, 1]
    for key in ("wall_time_s", "steps", "particle_steps_per_s", "versions"):
        assert key in result
    # the law the run used, every static switch (jaxdem's own unless --contact-variant says otherwise)
    law = result["contact_law"]
    assert (law["normal"], law["rolling"], law["rolling_hold"], law["friction_rule"]) == (
        "jkr",
        "constant_torque",
        True,
        "elastic_load",
    )
    assert result["config"]["contact_variant"] == "jaxdem"
    assert result["versions"]["jax"]
    # the clocks: cumulative per chunk, compiling a part of the wall time (with the suite's cache, the
    # programs read back also count, as short compiles)
    rec = result["record"]
    wall, comp = np.array(rec["wall_clock_s"]), np.array(rec["compile_clock_s"])
    assert len(comp) == len(rec["time_s"]) and np.all(np.diff(comp) >= 0) and np.all(np.diff(wall) >= 0)
    assert 0 <= rec["settle_compile_s"] <= comp[0] <= result["compile_time_s"] <= result["wall_time_s"]
    assert np.all(comp <= wall)


def test_mass_is_conserved_and_the_funnel_empties(run_dir):
    # every particle is on the pad, lost over the rim, or still in flight/funnel: counts add up exactly
    result = json.loads((run_dir / "result.json").read_text())
    for m in result["members"]:
        assert m["n_on_pad"] + m["n_lost"] <= m["n_particles"]
        assert m["n_on_pad"] > 0.5 * m["n_particles"]  # most of the sample lands on a 150 mm pad
        assert m["discharge_time_s"] is not None and 0 < m["discharge_time_s"] < 0.4
        assert m["fraction_left_in_funnel"] <= 0.01
        # 100 particles make a one- or two-layer heap that may leave the axis bare (H = 0 is then correct);
        # the axis height can never exceed the highest point of the surface profile, which must be > 0
        assert 0 <= m["heap_height_m"] <= max(m["profile_h_m"]) + 1e-12
        assert 0 < max(m["profile_h_m"]) < 0.15


def test_different_seeds_give_different_heaps(run_dir):
    result = json.loads((run_dir / "result.json").read_text())
    a, b = result["members"]
    assert a["heap_height_m"] != b["heap_height_m"]


def test_output_files_exist(run_dir):
    import h5py

    for name in ("heap.png", "heap_1.png", "profile.png", "discharge.png", "trajectory.h5", "trajectory.xdmf"):
        assert (run_dir / name).stat().st_size > 0, name
    assert not (run_dir / "checkpoint.npz").exists()  # removed once complete
    with h5py.File(run_dir / "trajectory.h5") as f:
        assert f["position"].shape[1:] == (100, 3)
        assert f["position"].shape[0] >= 10


def test_existing_folder_is_refused(run_dir, soft_params, capsys):
    rc = main(["aor", *SMALL, "--params-file", str(soft_params), "--out", str(run_dir)])
    assert rc == 2
    assert "exists" in capsys.readouterr().err


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--material", "oak"], "unknown material"),
        (["--duration", "0.01"], "shorter than the estimated discharge"),
        (["--pad-diameter-mm", "30"], "pad"),
    ],
)
def test_bad_input_is_refused_before_running(tmp_path, extra, message, capsys):
    args = list(SMALL)
    for i in range(0, len(extra), 2):
        if extra[i] in args:
            args[args.index(extra[i]) + 1] = extra[i + 1]
        else:
            args += extra[i : i + 2]
    rc = main(["aor", *args, "--out", str(tmp_path / "x")])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_params_file_with_unknown_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[[set]]\nshear_modulus_GPa = 1.0\n")
    rc = main(["aor", *SMALL, "--params-file", str(bad), "--out", str(tmp_path / "x")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unknown key 'shear_modulus_GPa'" in err


def test_interrupted_run_leaves_valid_incomplete_result_and_resumes(tmp_path, soft_params, monkeypatch):
    out = tmp_path / "run"
    real_run = Simulation.run
    calls = {"n": 0}

    def interrupt_after_five_chunks(self, *a, **k):
        calls["n"] += 1
        if calls["n"] > 5:
            raise KeyboardInterrupt
        return real_run(self, *a, **k)

    monkeypatch.setattr(Simulation, "run", interrupt_after_five_chunks)
    rc = main(["aor", *SMALL, "--params-file", str(soft_params), "--out", str(out)])
    assert rc == 130
    partial = json.loads((out / "result.json").read_text())
    assert partial["complete"] is False and partial["steps"] > 0
    assert (out / "checkpoint.npz").exists()
    from jaxdem.io.trajectory import read_trajectory

    before = read_trajectory(out / "trajectory.h5")["time"]
    assert len(before) > 0
    monkeypatch.setattr(Simulation, "run", real_run)
    rc = main(["aor", *SMALL, "--params-file", str(soft_params), "--out", str(out)])
    assert rc == 0
    final = json.loads((out / "result.json").read_text())
    assert final["complete"] is True
    assert final["steps"] == final["settle_steps"] + round(0.4 / final["dt_s"])
    assert np.isfinite(final["members"][0]["aor_formula_deg"])
    # the resumed run continued the trajectory: the frames before the interruption are still there
    after = read_trajectory(out / "trajectory.h5")["time"]
    np.testing.assert_array_equal(after[: len(before)], before)
    assert len(after) > len(before) and np.all(np.diff(after) > 0)
    # the compile clock continues across the resume as the wall clock does
    comp = final["record"]["compile_clock_s"]
    assert None not in comp and np.all(np.diff(comp) >= 0) and comp[-1] <= final["compile_time_s"]


def test_arch_criterion_on_recorded_fractions():
    """An arch is a funnel that still holds > 1 % of the sample and lost less than half the smallest
    particle's mass over the last 0.5 s; a funnel still draining or already empty is not arched."""
    from jaxdem.funnel.experiment import ARCH_STILL_S, _arched

    masses = np.full(100, 1e-3)  # one particle = 1 % of the sample; tolerance 0.5 %
    times = np.arange(1, 41) * 0.02  # 0.02 ... 0.8 s
    held = np.where(times < 0.2, 1.0 - times, 0.8)  # drains, then blocked from 0.2 s on
    draining = 1.0 - times
    empty = np.where(times < 0.5, 1.0 - 2 * times, 0.0)
    fractions = np.stack([held, draining, empty], axis=1)
    assert _arched(times, fractions, masses).tolist() == [True, False, False]
    # not before ARCH_STILL_S of record: the first 0.5 s cannot show an arch
    early = times < ARCH_STILL_S
    assert not _arched(times[early], fractions[early], masses).any()
    # one particle leaking out of the arch within the window is not an arch
    leak = held.copy()
    leak[-1] -= 0.01
    assert not _arched(times, leak[:, None], masses)[0]


def test_rest_must_hold_before_a_run_stops():
    """--stop-at-rest needs the kinetic-energy ratio below the threshold at every record of the last
    REST_HOLD_S, not at one instant: a dip of one record (a moving particle removed at the pad rim)
    does not stop the run, the same dip held for REST_HOLD_S does."""
    from types import SimpleNamespace

    from jaxdem.funnel.experiment import REST_HOLD_S, _all_done

    n = 100
    masses, radius = np.full(n, 1e-3), np.full(n, 2e-3)
    ref = 1e-3 * 9.81 * 2 * 2e-3
    times = np.arange(1, 61) * 0.02  # 0.02 ... 1.2 s after release
    fractions = np.where(times < 0.2, 1.0 - times, 0.8)[:, None]  # arched from 0.2 s on
    moving = np.full((len(times), 1), 1e-2 * ref * n)  # kinetic-energy sum: ratio 1e-2
    config = SimpleNamespace(rest_threshold=1e-4)

    def done(ke):
        record = {"time_s": times.tolist(), "fraction_in_funnel": fractions.tolist(), "kinetic_energy_J": ke.tolist()}
        return _all_done(masses, radius, record, config)

    assert not done(moving)
    dip = moving.copy()
    dip[-1] = 1e-6 * ref * n
    assert not done(dip)
    held = moving.copy()
    held[times >= times[-1] - REST_HOLD_S - 1e-9] = 1e-6 * ref * n
    assert done(held)


def test_stop_at_rest_ends_an_arched_run_early(tmp_path):
    """Frictional spheres over a 2-diameter outlet jam at once (a mechanical arch, no cohesion); with
    --stop-at-rest the run ends once it is at rest and nothing has come out for 0.5 s, well before the
    8 s asked for (the Beverloo estimate of the discharge is 7 s), and says so. A cohesive sample over
    a 3-diameter outlet is NOT such a case: it trickles out for seconds at a kinetic-energy ratio of
    ~0.02 (measured), and the run goes on."""
    params = tmp_path / "jam.toml"
    params.write_text('[[set]]\nlabel = "jam"\nshear_modulus_MPa = 1.0\njkr_surface_energy_J_m2 = 0.0\n')
    out = tmp_path / "run"
    args = ["aor", "--material", "sawdust", "--particles", "80", "--duration", "8.0", "--settle", "0.05"]
    args += ["--outlet-diameter-mm", "14", "--pad-diameter-mm", "60", "--outlet-height-mm", "60"]
    rc = main([*args, "--no-progress", "--stop-at-rest", "--params-file", str(params), "--out", str(out)])
    assert rc == 0
    result = json.loads((out / "result.json").read_text())
    member = result["members"][0]
    assert member["arched"] and member["fraction_left_in_funnel"] > 0.5
    assert member["discharge_time_s"] is None
    assert result["stopped_at_rest"] and 0.5 <= result["simulated_time_s"] < 3.0


def test_cohesive_arching_warning_follows_the_bond_number():
    """The warning fires when the JKR pull-off 3πγR* exceeds 1.5 particle weights with an outlet
    under 10 mean diameters: F5's γ = 0.12 J/m² on the paper's sawdust particles (r̄ 3.16 mm,
    0.50 mN) is Bo = 3.5 (by hand: 3π·0.12·1.58e-3 / 5.04e-4 = 3.55); γ = 0 and the same γ over a
    100 mm outlet (15.8 diameters) do not warn."""
    from types import SimpleNamespace

    from jaxdem.funnel.experiment import cohesive_arching_warnings
    from jaxdem.funnel.geometry import FunnelGeometry
    from jaxdem.materials import ParticleSet

    n = 200
    rng = np.random.default_rng(0)
    radius = 3.16e-3 * (1 + 0.1 * rng.uniform(-1, 1, n))
    radius *= 3.16e-3 / radius.mean()
    particles = ParticleSet(radius, np.zeros(n, int), ("sawdust",), (383.3,), 0.6, 0.1, 0.1)
    weight = particles.mass().mean() * 9.81
    params = SimpleNamespace(pp=SimpleNamespace(surface_energy=np.array([[[0.12]], [[0.0]]])))
    warns = cohesive_arching_warnings(params, particles, FunnelGeometry(), ["F5", "dry"])
    assert len(warns) == 1 and warns[0].startswith("F5:")
    expected = 3 * np.pi * 0.12 * 3.16e-3 / 2 / weight
    assert f"{expected:.1f} times" in warns[0] and abs(expected - 3.55) < 0.05
    wide = FunnelGeometry(outlet_diameter_m=0.1, top_diameter_m=0.3, pad_diameter_m=0.3)
    assert cohesive_arching_warnings(params, particles, wide) == []


def test_sigterm_ends_a_run_like_ctrl_c(tmp_path, soft_params):
    """``kill`` (SIGTERM, also a batch scheduler's time limit) stops ``jaxdem aor`` as Ctrl-C does:
    exit status 130, a valid result.json marked incomplete, the checkpoint kept for a resume. The
    run is started the way a script starts a background job, with SIGINT ignored."""
    import shlex
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    args = [sys.executable, "-m", "jaxdem.cli", "aor", *SMALL, "--duration", "30", "--params-file", str(soft_params)]
    # `trap '' INT; exec ...`: SIGINT ignored as in a script's background job (no preexec_fn, which
    # would run Python in a forked copy of this multithreaded process)
    command = "trap '' INT; exec " + " ".join(shlex.quote(a) for a in [*args, "--out", str(out)])
    proc = subprocess.Popen(["sh", "-c", command], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        while not (out / "checkpoint.npz").exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.5)
        assert (out / "checkpoint.npz").exists(), "no checkpoint within 300 s"
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=300)
    finally:
        proc.kill()
    assert rc == 130, proc.stderr.read()
    result = json.loads((out / "result.json").read_text())
    assert result["complete"] is False and result["steps"] > 0
    assert (out / "checkpoint.npz").exists()


def test_the_funnel_is_named_idle_only_once_released_and_empty_in_every_member():
    """The hint ``run_aor`` and the calibration's forward runs give ``tighten_wall_lists``: a funnel
    before release (the sample sits in it) or one that any member still holds mass in (an arched
    outlet) keeps its floor list; exact (a rule on the recorded fractions)."""
    from jaxdem.funnel.experiment import _discharged

    assert _discharged(False, np.zeros(3)) == ()
    assert _discharged(True, np.zeros(3)) == ("funnel",)
    assert _discharged(True, np.array([0.0, 0.004, 0.0])) == ()
