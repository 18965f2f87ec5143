"""Calibration: configuration errors, the parameter transform, the surrogate, window derivatives and a tiny job.

The end-to-end job runs a tiny funnel (60 particles, 0.25 s) so that the whole
file stays within a few minutes on a 2-core machine; it checks the files and
keys the command promises and that a killed job resumes to the same result,
not that the tiny heap is a good calibration (that is the experiments' job).
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from calibrate.config import ConfigError, default_config, load_config
from calibrate.space import ParameterSpace

TINY = """
material = "sawdust"
[targets]
aor_formula_deg = { value = 30.0, std = 2.0 }
[parameters]
static_friction = [0.2, 0.8]
rolling_friction = [0.02, 0.3]
[fixed]
jkr_surface_energy_J_m2 = 0.0
[scene]
particles = 60
outlet_diameter_mm = 30.0
outlet_height_mm = 40.0
pad_diameter_mm = 50.0
duration_s = 0.25
settle_s = 0.02
[optimizer]
starts = 2
seeds = 1
iterations = 2
windows = 1
window_steps = 50
[confirm]
top = 1
seeds = 2
"""


def write(tmp_path, text, name="cal.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------ config
@pytest.mark.parametrize(
    "edit, message",
    [
        (("[optimizer]", "[optimiser]"), "unknown key"),
        (("{ value = 30.0, std = 2.0 }", "{ value = 30.0 }"), "has no std"),
        (("static_friction = [0.2, 0.8]", "static_friction = [0.8, 0.2]"), "inverted"),
        (("rolling_friction = [0.02, 0.3]", "restitution = [0.1, 1.5]"), "physical range"),
        (("aor_formula_deg =", "aor_sideways_deg ="), "unknown observable"),
        (("top = 1", "top = 3"), "exceeds optimizer.starts"),
        (("seeds = 2\n", "seeds = 1\n"), "no std over seeds"),
        (("window_steps = 50", "window_steps = 0"), "must be positive"),
        (('material = "sawdust"', 'material = "gravel"'), "not a preset"),
        (("particles = 60", "particles = 60\nbogus = 1"), "unknown key 'bogus'"),
    ],
)
def test_bad_config_is_refused_before_any_simulation(tmp_path, edit, message):
    old, new = edit
    assert old in TINY
    with pytest.raises(ConfigError, match=message):
        load_config(write(tmp_path, TINY.replace(old, new, 1)))


def test_default_config_uses_the_papers_ranges_and_measurements():
    cfg = default_config("tree_leaves")
    assert cfg.space.names == ("static_friction", "rolling_friction", "surface_energy", "restitution")
    assert cfg.space.lower[0] == 0.2 and cfg.space.upper[0] == 0.9  # Table 1, tree leaves
    targets = {t.name: t for t in cfg.targets}
    assert targets["aor_image_deg"].value == 41.72 and targets["aor_image_deg"].std == 1.704


def test_confirmation_takes_two_candidates_unless_there_are_fewer_starts(tmp_path):
    """Without a [confirm] top the best candidate of each of the first two starts is confirmed (one
    start: one candidate); a top the file names stays as written and is checked against the starts."""
    from calibrate.config import default_config, load_config

    assert default_config("sawdust").confirm.top == 2
    no_top = TINY.replace("top = 1\n", "")
    assert load_config(write(tmp_path, no_top)).confirm.top == 2
    one_start = no_top.replace("starts = 2", "starts = 1")
    assert load_config(write(tmp_path, one_start, "one.toml")).confirm.top == 1
    assert load_config(write(tmp_path, TINY, "top1.toml")).confirm.top == 1


def test_full_job_confirms_the_best_candidate_over_nine_fills(tmp_path):
    """--full (or [confirm] full = true) confirms on the paper's scene with the full job's defaults,
    FULL_CONFIRM_TOP candidates x FULL_CONFIRM_SEEDS fills; a top or seeds the file names stays, and the
    proxy job keeps its 2 x 3. Exact values: these are the documented defaults."""
    from calibrate.config import FULL_CONFIRM_SEEDS, FULL_CONFIRM_TOP, default_config, load_config

    assert (FULL_CONFIRM_TOP, FULL_CONFIRM_SEEDS) == (1, 9)
    full = default_config("sawdust", full=True).confirm
    assert (full.full, full.top, full.seeds) == (True, 1, 9)
    proxy = default_config("sawdust").confirm
    assert (proxy.full, proxy.top, proxy.seeds) == (False, 2, 3)
    in_file = 'material = "sawdust"\n[confirm]\nfull = true\n'
    assert load_config(write(tmp_path, in_file, "full.toml")).confirm.seeds == 9
    named = load_config(write(tmp_path, TINY, "named.toml"), full=True).confirm  # TINY names top 1, seeds 2
    assert (named.full, named.top, named.seeds) == (True, 1, 2)
    assert default_config("sawdust", full=True, confirm={"top": 2}).confirm.top == 2


def test_transform_round_trip_and_jacobian():
    space = ParameterSpace(("static_friction", "restitution"), (0.1, 0.05), (0.9, 0.8))
    theta = np.array([[0.3, 0.5], [0.89, 0.06]])
    u = space.to_unconstrained(theta)
    np.testing.assert_allclose(space.to_theta(u), theta, rtol=1e-12)
    # d theta / d u against central differences (tolerance: O(h²) truncation with h = 1e-5)
    h = 1e-5
    numeric = (space.to_theta(u + h) - space.to_theta(u - h)) / (2 * h)
    np.testing.assert_allclose(space.dtheta_du(u), numeric, rtol=1e-8)
    samples = space.sample(5, seed=3)
    assert samples.shape == (5, 2) and np.all(samples > space.lower) and np.all(samples < space.upper)


# --------------------------------------------------------------- surrogate
def test_soft_height_and_slope_of_a_known_cone():
    """The soft surrogates of a synthetic 35° cone: height within one particle radius of the true
    apex height (the soft max weights the top few particles), slope angle within 3° (three soft
    surface points, each smoothed over 1.5 radii)."""
    import jax.numpy as jnp

    from calibrate.surrogate import soft_observables
    from jaxdem.funnel.geometry import FunnelGeometry
    from jaxdem.funnel.measure import synthetic_cone

    geometry = FunnelGeometry(pad_diameter_m=0.15)
    pos, radii = synthetic_cone(35.0, 0.075, 0.003, seed=0)
    mass = 1e-4 * np.ones(len(radii))
    soft = soft_observables(
        jnp.asarray(pos),
        jnp.zeros_like(jnp.asarray(pos)),
        jnp.ones(len(radii), bool),
        jnp.asarray(radii),
        jnp.asarray(mass),
        geometry,
    )
    height, slope = float(soft[0]), float(soft[1])
    true_height = float(np.max(pos[:, 2] + radii))
    assert abs(height - true_height) < 0.003
    assert abs(math.degrees(math.atan(slope)) - 35.0) < 3.0
    assert float(soft[2]) == pytest.approx(mass.sum(), rel=0.05)  # all on the pad, well inside the rim


def test_window_derivative_equals_finite_differences(tmp_path):
    """Forward-mode derivative of the soft observables over a 40-step window against central
    differences of the same deterministic window (float64, h = 1e-6 of the value): over so short
    a window the dynamics are smooth, so they agree to 1e-4 relative (FD truncation), plus the
    resolution of the differences themselves: a component far below the others (the slope's
    derivative in friction, ~5e-10 against ~1e-7) is resolved only to the rounding error of the two
    windows, a few ulp(observable) each after 40 steps: four ulps of each difference, 4 ulp / h, which
    for a slope near 0.7 is ~4e-10 (session 27: 1.1e-11 off; session 37, another CPU's rounding,
    1.2e-10 off, 1.1 ulp / h, where one ulp / h had been allowed). The components that carry the
    gradient (~1e-7) are still held to 1e-4 relative."""
    from calibrate.problem import from_config
    from calibrate.rollout import WindowGradient, forward
    from calibrate.scene import build_scene, member_theta
    from calibrate.surrogate import batch_soft_observables

    problem = from_config(load_config(write(tmp_path, TINY)))
    scene = build_scene(problem, problem.tasks[0], 1, [0])
    theta = member_theta(np.array([[0.5, 0.1]]), 1)
    dt = scene.sim.model.dt
    fwd = forward(scene, theta, [int(0.15 / dt)])
    window = WindowGradient(scene, 40)
    d = window(theta, fwd.snapshots[0])[0]  # [4, P]
    radius = scene.run.particles.radius
    mass = scene.run.particles.mass()

    def soft(th):
        end = scene.sim.rollout(scene.params(th), fwd.snapshots[0], 40)
        return np.asarray(batch_soft_observables(end, radius, mass, scene.run.config.geometry))[0]

    for p in range(2):
        h = 1e-6 * theta[0, p]
        up, down = theta.copy(), theta.copy()
        up[0, p] += h
        down[0, p] -= h
        f_up, f_down = soft(up), soft(down)
        numeric = (f_up - f_down) / (2 * h)
        resolution = 4 * np.spacing(np.maximum(np.abs(f_up), np.abs(f_down))) / h  # 4 ulps of each difference
        allowed = 1e-4 * (np.abs(numeric) + 1e-3 * np.abs(numeric).max()) + resolution
        assert np.all(np.abs(d[:, p] - numeric) <= allowed), (p, d[:, p], numeric, allowed)


def test_resolution_says_how_many_fills_would_decide_a_target():
    """The mean over n fills of std s has standard error s / sqrt(n); a 2-SE band fits inside a
    target's +- std once n >= (2 s / std)^2. Checked on numbers worked by hand: the session-29 default
    job's image angle scattered by 5.39 deg over 3 fills against a measured 0.88 deg."""
    from calibrate.confirm import resolution

    r = resolution(5.39, 3, 0.88)
    assert r["standard_error"] == pytest.approx(5.39 / np.sqrt(3), rel=1e-12)  # 3.112
    assert r["fills_to_resolve"] == 151  # (2 x 5.39 / 0.88)^2 = 150.07, rounded up
    assert resolution(0.2, 3, 0.88)["fills_to_resolve"] == 2  # fills tighter than the measurement: 2 suffice
    assert resolution(1.0, 4, 1.0) == {"standard_error": 0.5, "fills_to_resolve": 4}  # exactly 4
    # one fill has no fill-to-fill std; a NaN std (a missing observable) says nothing either
    assert resolution(float("nan"), 1, 0.88) == {"standard_error": None, "fills_to_resolve": None}
    assert resolution(float("nan"), 3, 0.88)["fills_to_resolve"] is None


# ------------------------------------------------------------- end to end
def run_cli(args, **kw):
    return subprocess.run([sys.executable, "-m", "jaxdem.cli", *args], capture_output=True, text=True, **kw)


def test_tiny_calibration_writes_results_and_a_rerun_resumes(tmp_path):
    config = write(tmp_path, TINY)
    full = tmp_path / "full"
    r = run_cli(["calibrate", "--config", str(config), "--out", str(full), "--no-progress"])
    assert r.returncode in (0, 1), r.stderr  # 1: ran, but the tiny heap missed its target
    result = json.loads((full / "calibration.json").read_text())
    for key in ("material", "params", "param_std", "targets", "confirm", "rel_error", "cost"):
        assert key in result
    for key in ("particle_steps", "wall_time_s", "n_full_runs", "n_gradient_evals"):
        assert result["cost"][key] > 0
    assert result["confirm"]["aor_formula_deg"]["n_seeds"] == 2
    # what the two fills resolve: the mean's standard error, and the fills a 2-SE band inside the std needs
    for name, t in result["targets"].items():
        c, res = result["confirm"][name], result["resolution"][name]
        if np.isfinite(c["std"]):
            assert res["standard_error"] == pytest.approx(c["std"] / np.sqrt(2), rel=1e-12)
            assert res["fills_to_resolve"] == max(2, int(np.ceil((2 * c["std"] / t["std"]) ** 2)))
    # the fills that left more than 1 % of the sample in the funnel, named by seed
    left = [m["fraction_left_in_funnel"] for m in json.loads((full / "confirm/result.json").read_text())["members"]]
    assert result["undischarged_seeds"] == [1000 + j for j, f in enumerate(left[:2]) if f > 0.01]
    for name in ("loss.png", "parameters.png", "tradeoff.png", "log.h5", "confirm/result.json"):
        assert (full / name).exists(), name
    import h5py

    with h5py.File(full / "log.h5") as f:
        assert sorted(k for k in f if k.startswith("iteration_")) == ["iteration_0000", "iteration_0001"]
    # the same command in the same folder resumes from the checkpoint: nothing is rerun, same result
    r = run_cli(["calibrate", "--config", str(config), "--out", str(full), "--no-progress"])
    assert r.returncode in (0, 1), r.stderr
    again = json.loads((full / "calibration.json").read_text())
    assert again["params"] == result["params"] and again["confirm"] == result["confirm"]
    assert again["cost"]["particle_steps"] == result["cost"]["particle_steps"]


@pytest.mark.slow
def test_a_killed_calibration_resumes_to_the_same_result(tmp_path):
    """Kill a job (SIGKILL) after its first checkpointed iteration, rerun the same command: the result
    equals an uninterrupted job's (every run is deterministic: same code, same seeds, bit-equal)."""
    config = write(tmp_path, TINY)
    whole = tmp_path / "whole"
    assert run_cli(["calibrate", "--config", str(config), "--out", str(whole), "--no-progress"]).returncode in (0, 1)
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "jaxdem.cli", "calibrate", "--config", str(config), "--out", str(killed)]
    proc = subprocess.Popen(
        [*cmd, "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.time() + 900
    while not (killed / "history.json").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert run_cli(["calibrate", "--config", str(config), "--out", str(killed), "--no-progress"]).returncode in (0, 1)
    a = json.loads((whole / "calibration.json").read_text())
    b = json.loads((killed / "calibration.json").read_text())
    assert a["params"] == b["params"]
    assert a["confirm"] == b["confirm"]


def test_cli_refuses_a_bad_config_with_status_2(tmp_path):
    bad = write(tmp_path, TINY.replace("{ value = 30.0, std = 2.0 }", "{ value = 30.0 }"))
    r = run_cli(["calibrate", "--config", str(bad), "--out", str(tmp_path / "o")])
    assert r.returncode == 2 and "has no std" in r.stderr
    assert not (tmp_path / "o").exists()


def test_material_job_starts_from_the_papers_set_inside_its_bounds():
    """Start 0 of a material job is the paper's best fit where it lies inside the bounds (F5's friction
    0.76 and rolling friction 0.12), the bounds' midpoint where it does not (F5's surface energy 0.12
    above the default job's cap of 0.05; its restitution 0.02 below Table 1's 0.1); the other starts
    are the seeded Latin hypercube, as with start = "latin-hypercube". A value on a bound (A7's
    rolling friction 0.07 and restitution 0.002 are the ends of Table 1's leaf ranges) starts 5 % of
    the range inside it, not at the midpoint: it is still the value asked for."""
    from calibrate.config import DEFAULT_MAX_SURFACE_ENERGY
    from calibrate.optimize import starting_points
    from calibrate.problem import from_config

    cfg = default_config("sawdust")
    assert cfg.optimizer.start == "best-fit"
    assert cfg.space.upper[cfg.space.names.index("surface_energy")] == DEFAULT_MAX_SURFACE_ENERGY
    points = starting_points(from_config(cfg))
    np.testing.assert_allclose(points[0], [0.76, 0.12, 0.025, 0.45], rtol=1e-12)
    leaves = starting_points(from_config(default_config("tree_leaves")))[0]
    np.testing.assert_allclose(leaves, [0.6, 0.07 - 0.05 * 0.05, 0.025, 0.002 + 0.05 * 0.003], rtol=1e-12)
    lhs = default_config("sawdust", optimizer={"start": "latin-hypercube"})
    np.testing.assert_allclose(points[1:], cfg.space.sample(cfg.optimizer.starts - 1, cfg.optimizer.seed))
    np.testing.assert_allclose(starting_points(from_config(lhs)), lhs.space.sample(lhs.optimizer.starts, 0))
    with pytest.raises(ConfigError, match="optimizer.start"):
        default_config("sawdust", optimizer={"start": "random"})


# ------------------------------------------------------------------ fidelity
def test_fidelity_point_parsing_names_what_is_wrong(tmp_path):
    """``jaxdem fidelity --at`` takes every calibrated parameter once, in user units, inside its bounds."""
    from calibrate.fidelity import parse_point
    from calibrate.problem import from_config
    from jaxdem.errors import ParameterError

    space = from_config(load_config(write(tmp_path, TINY))).space
    theta = parse_point(space, "rolling_friction=0.1, static_friction=0.5")
    assert np.allclose(theta, [0.5, 0.1])
    for text, message in [
        ("static_friction=0.5", "no value for rolling_friction"),
        ("static_friction=0.5,rolling_friction=0.1,restitution=0.3", "'restitution=0.3' is not NAME=VALUE"),
        ("static_friction=0.9,rolling_friction=0.1", "outside its bounds [0.2, 0.8]"),
        ("static_friction=high,rolling_friction=0.1", "is not a number"),
    ]:
        with pytest.raises(ParameterError, match=re.escape(message)):
            parse_point(space, text)


def test_fidelity_command_at_a_given_point(tmp_path):
    """The fidelity command on the tiny scene at a point given with --at: one row per target observable
    with, for every parameter, a finite-difference slope, its standard error over the 2 seeds and the
    surrogate slope, the point as given, and the particle-steps it cost. What the numbers say about
    the surrogate is not tested here (a 60-particle heap is noise); that they are computed is."""
    config = write(tmp_path, TINY)
    out = tmp_path / "fid"
    at = "static_friction=0.5,rolling_friction=0.1"
    r = run_cli(["fidelity", "--config", str(config), "--seeds", "2", "--at", at, "--out", str(out), "--no-progress"])
    assert r.returncode == 0, r.stderr
    assert "cosine similarity" in r.stdout
    result = json.loads((out / "fidelity.json").read_text())
    (row,) = result["rows"]
    assert row["observable"] == "aor_formula_deg"
    assert row["point"] == pytest.approx({"static_friction": 0.5, "rolling_friction": 0.1})
    assert row["parameters"] == ["static_friction", "rolling_friction"]
    assert np.all(np.isfinite(row["fd_slope"])) and np.all(np.isfinite(row["surrogate_slope"]))
    assert np.all(np.asarray(row["fd_stderr"]) >= 0)
    assert result["n_seeds"] == 2 and result["particle_steps"] > 0
    # every complete run is kept: the point's 2 fills and, per parameter, 2 at + and 2 at -
    runs = result["runs"]
    assert len(runs) == 2 + 2 * 2 * 2
    assert sorted((r["parameter"] or "", r["side"], r["seed"]) for r in runs) == sorted(
        [("", 0, s) for s in (0, 1)]
        + [(p, side, s) for p in ("static_friction", "rolling_friction") for side in (1, -1) for s in (0, 1)]
    )

    # the fills counted as undischarged are those runs that kept more than 1 % in the funnel, and the
    # console names a slope only where one did
    def kept(parameter, side):
        return [
            r["seed"]
            for r in runs
            if r["parameter"] == parameter and r["side"] == side and r["observables"]["fraction_left_in_funnel"] > 0.01
        ]

    for name, arched in zip(row["parameters"], row["undischarged"], strict=True):
        assert arched == {"plus": kept(name, 1), "minus": kept(name, -1)}
        assert (f"{name}: the funnel did not empty" in r.stdout) == bool(arched["plus"] or arched["minus"])
    assert row["center_undischarged"] == kept(None, 0)
    bad = run_cli(["fidelity", "--config", str(config), "--at", "static_friction=0.5"])
    assert bad.returncode == 2 and "no value for rolling_friction" in bad.stderr
    no_out = run_cli(["fidelity", "--config", str(config), "--full", "--at", at])
    assert no_out.returncode == 2 and "give --out" in no_out.stderr


def test_fidelity_in_a_folder_keeps_each_parameters_runs_and_reads_them_back(tmp_path, monkeypatch):
    """With ``out`` (``jaxdem fidelity --full``) the ± steps run as one ``jaxdem aor`` batch per point and
    parameter in ``out/fd``; the slopes are the central differences of those files' angles, paired
    seed by seed (checked against the files to the last bit), and a second call with the same folder
    reads every finished batch instead of simulating it (run_aor replaced by a function that fails)."""
    import jaxdem.funnel.experiment as experiment
    from calibrate.fidelity import _folder_runs, gradient_fidelity
    from calibrate.problem import from_config
    from calibrate.progress import Progress

    problem = from_config(load_config(write(tmp_path, TINY)))
    theta = np.array([[0.5, 0.1]])
    first = gradient_fidelity(problem, n_seeds=2, points=theta, fd_problem=problem, out=tmp_path / "f")
    (row,) = first["rows"]
    h = 0.1 * (np.array([0.8, 0.3]) - np.array([0.2, 0.02]))
    for p, name in enumerate(["static_friction", "rolling_friction"]):
        result = json.loads((tmp_path / "f" / "fd" / f"point0-{name}" / "result.json").read_text())
        assert result["complete"] and [m["seed"] for m in result["members"]] == [0, 1, 0, 1]
        assert [m["label"] for m in result["members"]] == [f"{name}+h"] * 2 + [f"{name}-h"] * 2
        plus, minus = (np.array([m["aor_formula_deg"] for m in result["members"][k : k + 2]]) for k in (0, 2))
        assert row["fd_slope"][p] == np.mean((plus - minus) / (2 * h[p]))
        assert result["members"][0]["params"]["static_friction"] == pytest.approx(0.5 + h[0] * (p == 0))
    assert first["fd_folder"] == str(tmp_path / "f" / "fd") and "60 particles" in first["fd_scene"]

    def no_simulation(*args, **kwargs):
        raise AssertionError("a finished batch was simulated again")

    # the ± steps' part of a rerun (the point's own proxy runs and windows are not in the folder)
    monkeypatch.setattr(experiment, "run_aor", no_simulation)
    shifted = [theta[0] + sign * h[p] * np.eye(2)[p] for p in range(2) for sign in (1, -1)]
    again, cost = _folder_runs(problem, shifted, 2, (0, 1), tmp_path / "f", Progress(1, False, ""), False)
    assert again == [r["observables"] for r in first["runs"][2:]] and cost > 0


def test_a_second_calibration_into_a_busy_folder_is_refused(tmp_path):
    """While one job holds the output folder, the same command elsewhere exits with status 2 and says
    why, before it simulates or writes anything."""
    from jaxdem.io.folder_lock import folder_lock

    config = write(tmp_path, TINY)
    out = tmp_path / "busy"
    out.mkdir()
    with folder_lock(out):
        r = run_cli(["calibrate", "--config", str(config), "--out", str(out), "--no-progress"])
    assert r.returncode == 2 and "is in use by another jaxdem process" in r.stderr
    assert list(out.iterdir()) == []


def test_study_summary_names_chi2_and_dof_when_chi2_dof_rises_as_chi2_falls():
    """3 values, 2 fitted parameters: chi2 318 -> 226 is a fall, chi2/dof 106 -> 226 a rise; the
    summary must say both, or a user reads the calibration as having made the model worse."""
    from calibrate.study_job import chi2_summary

    fell = {"chi2_before": 318.4, "dof_before": 3, "chi2_dof_before": 106.1}
    text = chi2_summary({**fell, "chi2_after": 226.0, "dof_after": 1, "chi2_dof_after": 226.0})
    assert "318.4 over 3 dof" in text and "226 over 1 dof" in text and "use up 2 of the 3 dof" in text
    better = chi2_summary({**fell, "chi2_after": 2.0, "dof_after": 1, "chi2_dof_after": 2.0})
    assert "rose" not in better


def one_experiment_study(tmp_path):
    """tmp_path/study: test_hidden_effect's one-experiment, 20-particle design, synthesized (seeded)."""
    from test_hidden_effect import ONE_EXPERIMENT

    from jaxdem.study.synthetic import synthesize

    design = tmp_path / "design.toml"
    design.write_text(ONE_EXPERIMENT)
    synthesize(design, tmp_path / "study", progress=False, overwrite=True)
    return tmp_path / "study"


def calibrate_tiny_study(tmp_path, strength: float, upper: float):
    """calibrate_study of air drag in [0, upper] from ``strength`` on :func:`one_experiment_study`, one
    iteration of one start and one fill, two confirmation fills, into tmp_path/cal (made if missing)."""
    from calibrate.config import OptimizerConfig
    from calibrate.study_job import calibrate_study
    from jaxdem.study import load_model, load_study

    if not (tmp_path / "study").exists():
        one_experiment_study(tmp_path)
    model = load_model(None).with_effect("air_drag", strength, (0.0, upper))
    optimizer = OptimizerConfig(starts=1, seeds=1, iterations=1, windows=1, window_steps=30)
    return calibrate_study(
        load_study(tmp_path / "study"), model, tmp_path / "cal", optimizer=optimizer, confirm_seeds=2, progress=False
    )


def test_a_calibration_left_at_its_prior_scans_chi2_along_the_range(tmp_path, monkeypatch):
    """calibrate --study's last resort for a parameter the slopes leave free (forced here by asking for
    more than any data can give, MIN_CONSTRAINED > 1; MISFIT_P 0 keeps the misfit scan, tested below, off):
    paired finite differences, then complete runs at the point and at 0/25/50/75/100 % of the range over
    the confirmation fills. The scan's values are those,
    its chi² finite and non-negative, its cost counted, and the report, the plot and the std's source say
    what it found; on a one-experiment, 20-particle study, one iteration."""
    import calibrate.study_job as study_job

    monkeypatch.setattr(study_job, "MIN_CONSTRAINED", 1.01)
    monkeypatch.setattr(study_job, "MISFIT_P", 0.0)  # the scan for a loose parameter alone (quarter grid)
    out = tmp_path / "cal"
    cal = calibrate_tiny_study(tmp_path, 1.0, 10.0)
    scan = cal["identifiability"]["slices"]["effects.air_drag"]
    theta = cal["params"]["effects.air_drag"]
    assert scan["values"] == sorted([theta, 0.0, 2.5, 5.0, 7.5, 10.0])
    assert all(np.isfinite(c) and c >= 0.0 for c in scan["chi2"]) and any(scan["allowed"])
    assert cal["identifiability"]["param_std_source"]["effects.air_drag"] in (
        "chi2 slice",
        "prior (the chi2 slice is open on one side at least)",
    )
    assert cal["cost"]["identifiability_particle_steps"] > 0 and cal["bounds"]["effects.air_drag"] == [0.0, 10.0]
    assert (out / "slices.png").exists() and "effects.air_drag: the data" in (out / "report.md").read_text()


def test_a_fit_that_stops_short_of_the_minimum_is_moved_by_its_scan(tmp_path, monkeypatch):
    """calibrate --study when the model still misfits after the fit (forced here: MISFIT_P > 1 calls every fit
    a misfit): every calibrated parameter is scanned; a fit left near the far bound (air drag 95, one
    iteration, truth 3.0; chi² 34 there, 8.9 at 6.25 over the same fills) is ruled out by its scan, the scan
    is refined around its best value (quarters of the gaps to its neighbours, same fills), the value moves
    into the scan's allowed interval, the 'after' compare runs again there (its model has the new strength)
    and the report says so; rerun in the same folder, it simulates nothing and gives the same result;
    20 particles, one experiment."""
    import calibrate.study_job as study_job

    monkeypatch.setattr(study_job, "MISFIT_P", 1.01)
    out = tmp_path / "cal"
    cal = calibrate_tiny_study(tmp_path, 100.0, 100.0)
    ident = cal["identifiability"]
    moved = ident["moved"]
    scan = ident["slices"]["effects.air_drag"]
    assert moved["parameter"] == "effects.air_drag" and moved["from"] > 80.0
    assert scan["refined"] and set(scan["refined"]) <= set(scan["values"]) and len(scan["values"]) > 6
    lo, hi = scan["interval"]
    assert cal["params"]["effects.air_drag"] == moved["to"] and lo <= moved["to"] <= hi and moved["to"] < 50.0
    assert moved["chi2_best_scanned"] < moved["chi2_at_fit"]
    after = json.loads((out / "after" / "compare.json").read_text())
    assert after["model_summary"]["effects"]["air_drag"]["strength"] == moved["to"]
    assert cal["fitted_model"]["effects"]["air_drag"] == moved["to"]
    assert "it was moved to the scan's valley" in (out / "report.md").read_text()
    assert ident["misfit_scale"] == max(1.0, np.sqrt(cal["chi2_dof_after"]))
    assert (out / "after-fit" / "compare.json").exists()  # the fit's own compare, kept
    assert scan["calibrated"] == moved["to"] and (out / "slices.png").exists()
    # the scan picked the new value on the confirmation fills 2000-2001: chi² after is read on fresh ones
    fresh = json.loads((out / "after-fresh" / "compare.json").read_text())
    assert moved["judged_on_seeds"] == [3000, 3001] == list(fresh["settings"]["seeds"])
    assert cal["chi2_after"] == fresh["chi2"]["total"] and math.isfinite(moved["chi2_dof_on_scan_fills"])

    # rerun in the same folder (a job killed at its end): nothing is simulated again, the result is the same
    import calibrate.optimize
    import calibrate.rollout
    import jaxdem.study.simulate

    def no_runs(*args, **kwargs):
        raise AssertionError("the rerun simulated again")

    for module, name in (
        (calibrate.rollout, "forward"),
        (calibrate.optimize, "forward"),
        (jaxdem.study.simulate, "run_aor"),
    ):
        monkeypatch.setattr(module, name, no_runs)
    again = calibrate_tiny_study(tmp_path, 100.0, 100.0)
    assert again["params"] == cal["params"] and again["identifiability"]["moved"] == moved
    assert again["chi2_after"] == cal["chi2_after"] and again["cost"]["particle_steps"] == cal["cost"]["particle_steps"]


def test_a_checkpoint_of_another_problem_in_the_same_folder_is_not_resumed(tmp_path):
    """optimize() keys its checkpoint on what it runs, not only on the job's description: the same
    description (study and model path, optimiser) with another effect strength as start -- a model edited in
    place, or session 14's proof, whose wall-friction calibration would have resumed the killed air-drag one
    -- starts afresh (its first point is its own start), while the same problem again resumes (no new
    evaluation: the history is the first run's, bit for bit)."""
    from calibrate.config import ConfirmConfig, OptimizerConfig
    from calibrate.optimize import optimize
    from calibrate.problem import from_study
    from jaxdem.study import load_model, load_study

    one_experiment_study(tmp_path)
    study = load_study(tmp_path / "study")
    optimizer = OptimizerConfig(starts=1, seeds=1, iterations=1, windows=1, window_steps=30, start="best-fit")
    description = {"study": str(study.path), "model": "None"}  # the same for both models below

    def run(strength):
        model = load_model(None).with_effect("air_drag", strength, (0.0, 10.0))
        problem = from_study(study, model, optimizer, ConfirmConfig(top=1, seeds=1))
        return optimize(problem, tmp_path / "fit", description)["history"]

    first = run(1.0)
    assert json.dumps(run(1.0)) == json.dumps(first)  # resumed: nothing run again (JSON: the stds hold NaN)
    other = run(4.0)
    assert [h["theta"][0] for h in other] == [pytest.approx(4.0, rel=1e-12)]
    assert [h["theta"][0] for h in first] == [pytest.approx(1.0, rel=1e-12)]


def test_complete_runs_already_done_are_read_back_not_run_again(tmp_path, monkeypatch):
    """calibrate.run_cache.RunCache through calibrate.rollout.run_points: a second call with the same points,
    seeds and identity returns the first call's observables and particle-steps exactly and runs nothing (the
    forward pass is made to fail); another point, other seeds or another identity are not read from it;
    20 particles, one experiment, one fill."""
    import calibrate.rollout as rollout
    from calibrate.config import ConfirmConfig, OptimizerConfig
    from calibrate.problem import from_study
    from calibrate.run_cache import RunCache
    from jaxdem.study import load_model, load_study

    one_experiment_study(tmp_path)
    model = load_model(None).with_effect("air_drag", 1.0, (0.0, 10.0))
    problem = from_study(load_study(tmp_path / "study"), model, OptimizerConfig(starts=1, seeds=1), ConfirmConfig(1, 1))
    cache = RunCache(tmp_path / "cache", {"study": "one experiment"})
    first = rollout.run_points(problem, [[1.0], [2.0]], (0,), cache=cache)
    assert first[1] > 0 and len(first[0][0]) == 2

    def no_runs(*args, **kwargs):
        raise AssertionError("a cached call ran the simulation again")

    monkeypatch.setattr(rollout, "forward", no_runs)
    again = rollout.run_points(problem, np.array([[1.0], [2.0]]), [0], cache=cache)
    assert json.dumps(again) == json.dumps(first)
    for points, seeds, other in (([[1.0], [2.5]], (0,), cache), ([[1.0], [2.0]], (1,), cache)):
        assert other.get(points, seeds) is None
    assert RunCache(tmp_path / "cache", {"study": "another"}).get([[1.0], [2.0]], (0,)) is None


def test_a_cached_run_of_other_code_is_read_back_with_a_warning(tmp_path, capsys):
    """A run-cache entry records the code fingerprint that simulated it (jaxdem.io.results.code_fingerprint);
    an entry of the same code is read silently, one of other code is read with one warning per cache on
    stderr that names both fingerprints and the folder (a user decides whether to delete it); no simulation."""
    from calibrate.run_cache import RunCache
    from jaxdem.io.results import code_fingerprint

    cache = RunCache(tmp_path / "cache", {"study": "s"})
    for x in (1.0, 2.0):
        cache.put([[x]], (0,), [[{"aor_formula_deg": x}]], 10)
    assert cache.get([[1.0]], (0,)) == ([[{"aor_formula_deg": 1.0}]], 10)
    assert "warning" not in capsys.readouterr().err
    for f in (tmp_path / "cache").glob("*.json"):
        stored = json.loads(f.read_text())
        assert stored["code"] == code_fingerprint()
        f.write_text(json.dumps({**stored, "code": "0123456789abcdef"}))
    cache = RunCache(tmp_path / "cache", {"study": "s"})
    assert cache.get([[1.0]], (0,)) == ([[{"aor_formula_deg": 1.0}]], 10)
    assert cache.get([[2.0]], (0,)) == ([[{"aor_formula_deg": 2.0}]], 10)
    err = capsys.readouterr().err
    assert err.count("warning:") == 1
    assert "0123456789abcdef" in err and code_fingerprint() in err and str(tmp_path / "cache") in err


def test_calibrate_study_command_prints_each_std_with_its_source(tmp_path):
    """`jaxdem calibrate --study STUDY --model MODEL --no-misfit-scan`: exit 0, the before/after line, one line
    per calibrated parameter naming where its std comes from, calibration.json with its promised keys, and no
    scan made for the misfit (a scan for a parameter left at its prior may still run); 20 particles, one
    experiment, one iteration, three confirmation fills."""

    one_experiment_study(tmp_path)
    model = tmp_path / "model.toml"
    model.write_text("[effects.air_drag]\nstrength = 1.0\nbounds = [0.0, 10.0]\n")
    out = tmp_path / "cal"
    r = run_cli(
        ["calibrate", "--study", str(tmp_path / "study"), "--model", str(model), "--out", str(out), "--no-progress"]
        + ["--starts", "1", "--seeds", "1", "--iterations", "1", "--windows", "1", "--window-steps", "30"]
        + ["--no-misfit-scan"]
    )
    assert r.returncode == 0, r.stderr
    result = json.loads((out / "calibration.json").read_text())
    source = result["identifiability"]["param_std_source"]["effects.air_drag"]
    assert "chi2/dof before" in r.stdout and f"({source})" in r.stdout and "effects.air_drag" in r.stdout
    assert {"params", "param_std", "chi2_dof_before", "chi2_dof_after", "chi2_p_after", "cost"} <= set(result)
    assert result["identifiability"]["misfit_scale"] >= 1.0
    assert not result["identifiability"].get("slice_reason", "").startswith("the model still misses")


def test_better_point_asks_for_a_gap_beyond_delta_chi2_only():
    """slices.better_point (used where the model still misfits after its fit): the parameter whose scan beats
    the calibrated point's chi² by more than DELTA_CHI2 = 4 on the same fills, the widest gap first; a gap
    of 4 or less, or no scan, moves nothing. The numbers are session 20's small_cohesion scan (40.8 at the
    fit's 0.193 against 19.5 at 0.125: inside the noise allowance of ruled_out_point, 24.8)."""
    from calibrate.slices import DELTA_CHI2, better_point, ruled_out_point

    cohesion = {"theta_chi2": 40.8, "chi2": [125.1, 55.0, 19.5, 49.8, 40.8], "theta_allowed": True}
    close = {"theta_chi2": 10.0, "chi2": [10.0 - DELTA_CHI2, 12.0], "theta_allowed": True}
    assert ruled_out_point({"effects.cohesion": cohesion}) is None
    assert better_point({"effects.cohesion": cohesion, "static_friction": close}) == "effects.cohesion"
    assert better_point({"static_friction": close}) is None and better_point({}) is None


def test_problem_identity_tells_apart_sub_models_of_one_study_and_model():
    """The key of a checkpoint and of the run cache holds each experiment's configuration and fixed
    strengths: two problems built from one study and one model that differ only in a fixed effect
    (a diagnosis's size_spread steps, the cohesion a user fixed) must not share runs. Exact: a JSON
    comparison."""
    from calibrate.config import ConfirmConfig, OptimizerConfig
    from calibrate.optimize import problem_identity
    from calibrate.problem import from_study
    from jaxdem.study import load_model, load_study

    study, model = load_study("seed"), load_model(None)
    extra = [("air_drag", (0.0, 20.0))]

    def identity(m):
        problem = from_study(study, m, OptimizerConfig(), ConfirmConfig(), extra_effects=extra)
        return json.dumps(problem_identity(problem, {"same": "description"}), sort_keys=True, default=str)

    assert identity(model.with_effect("size_spread", 0.1)) == identity(model.with_effect("size_spread", 0.1))
    assert identity(model.with_effect("size_spread", 0.1)) != identity(model.with_effect("size_spread", 0.2))
    assert identity(model.with_effect("cohesion", 0.1)) != identity(model.with_effect("cohesion", 0.2))
