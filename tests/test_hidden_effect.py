"""The hidden-effect proof at small scale, end to end with the engine (the proof itself is slow: ``-m slow``).

Four shipped designs of four experiments of 100-180 particles and 0.6 s
(``small_rolling_friction``: tree-leaf fragments with rolling friction +0.25
hidden, outlets of 40 and 48 mm; ``small_air_drag``: air drag C_d = 8 hidden,
outlets of 32 and 36 mm; ``small_wall_friction``: particle-wall friction 0.2
instead of 0.6 hidden on small_control's experiments; ``small_control``:
small_air_drag's experiments, no hidden effect) go through the user's workflow
(:func:`calibrate.proof.prove_design`: synthesize, compare, diagnose, add the
verdict, calibrate) and are scored against the answer key only at the end.
The checks are the issue's targets:

(a) compare flags the misfit: chi²/dof above 5;
(b) diagnose ranks the hidden effect first and recommends it;
(c) after adding it, calibration brings chi²/dof below 1.5 and recovers the
    hidden strength within 2 of its reported std (Laplace, or a chi² scan that
    closes on both sides) (two tests);
(d) on the control, diagnose says ``none``.

Each is a statistical statement about one noise realisation (the designs' fixed
noise seeds), so a failure here is a real failure of the method at this scale,
not flakiness: the seeds never change between runs. Known misses are strict
xfails with the measured reason: they turn red when fixed.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

# A design small enough for the default suite: it checks that every step of the workflow runs and
# writes what it promises (not whether the verdict is right: that needs the slow tests below).
PIPELINE = """\
title = "pipeline check"
seeds = 1
noise_seed = 5
[truth.effects.air_drag]
strength = 3.0
[noise]
aor_formula_deg = 0.9
mass_on_pad_g = 0.05
[defaults]
material = { base = "sawdust", jkr_surface_energy_J_m2 = 0.0, shear_modulus_MPa = 0.1 }
funnel_outlet_diameter_mm = 24.0
funnel_outlet_height_mm = 40.0
pad_diameter_mm = 72.0
funnel_top_diameter_mm = 60.0
sample_mass_g = 0.4
particle_radius_mm = 2.0
particle_radius_spread = 0.1
duration_s = 0.2
settle_s = 0.03
seeds = 1
[[experiment]]
id = "h40"
[[experiment]]
id = "h60"
funnel_outlet_height_mm = 60.0
"""

ONE_EXPERIMENT = PIPELINE.split('[[experiment]]\nid = "h60"')[0]  # the first experiment alone


def test_the_whole_workflow_runs_on_a_tiny_design(tmp_path):
    """synthesize -> compare -> diagnose (score test, size_spread step, batched refits) -> calibrate,
    through calibrate.proof on two 20-particle experiments; then the files and keys each step promises."""
    from calibrate.config import OptimizerConfig
    from calibrate.proof import prove_design
    from calibrate.study_job import calibrate_study
    from jaxdem.study import load_model, load_study

    design = tmp_path / "design.toml"
    design.write_text(PIPELINE)
    optimizer = OptimizerConfig(starts=1, seeds=1, iterations=2, windows=1, window_steps=30)
    row = prove_design(
        design,
        tmp_path / "proof",
        optimizer=optimizer,
        candidates=("air_drag", "wall_friction", "size_spread"),
        progress=False,
    )
    assert row["hidden"] == {"air_drag": 3.0} and set(row["checks"]) >= {"ranked_first", "flagged_by_compare"}
    diagnosis = json.loads((tmp_path / "proof" / "diagnose" / "diagnosis.json").read_text())
    assert {"chi2_dof", "ranking", "verdict", "cost"} <= set(diagnosis)
    assert [r["effect"] for r in diagnosis["ranking"]] and all(
        {"effect", "statistic", "p_value", "refit_chi2_dof"} <= set(r) for r in diagnosis["ranking"]
    )
    # every candidate confirmed by complete runs, the static size_spread too (a batch per strength, each
    # inside the strengths that keep the experiments' radius spread of 0.1 in [0, 0.9])
    assert all(r["refit_chi2_dof"] is not None for r in diagnosis["ranking"])
    spread = next(r for r in diagnosis["ranking"] if r["effect"] == "size_spread")
    assert spread["refit_points"] and all(-0.1 <= t["strength"] <= 0.8 for t in spread["refit_points"])
    # each strength ran its own radii: before session 21 the run cache keyed every strength alike and
    # all of them read back the first one's chi² (equal to 14 digits on the small designs)
    assert len({t["chi2"] for t in spread["refit_points"]}) > 1, spread["refit_points"]
    assert (tmp_path / "proof" / "diagnose" / "diagnosis.png").exists()
    # the calibration step, whatever the verdict was: where the proof found the hidden drag it calibrated it
    # itself (in the diagnosis's range, calibrate.candidates), and its files are checked instead of a second
    # calibration of the same study (a 20-particle verdict can go either way on another machine's rounding)
    if row["verdict"] == "air_drag":
        folder, high = tmp_path / "proof" / "calibrate", 20.0
        cal = json.loads((folder / "calibration.json").read_text())
        assert row["recovered"] == cal["params"]["effects.air_drag"]
    else:
        folder, high = tmp_path / "calibrate", 10.0
        study = load_study(tmp_path / "proof" / "study")
        model = load_model(None).with_effect("air_drag", 0.0, (0.0, high))
        cal = calibrate_study(study, model, folder, optimizer=optimizer, confirm_seeds=1, progress=False)
    assert {"chi2_dof_before", "chi2_dof_after", "params", "param_std"} <= set(cal)
    assert 0.0 <= cal["params"]["effects.air_drag"] <= high
    for name in ("calibration.json", "report.md", "loss.png", "before/compare.json", "after/compare.json"):
        assert (folder / name).exists(), name


def test_a_static_verdict_is_fixed_at_its_lines_best_point_and_compared_on_fresh_fills(tmp_path):
    """A size_spread verdict (no gradient reaches the radii) is not calibrated: the proof fixes it at
    the best point of the diagnosis's confirmation line, takes the std from that line's chi² scan
    (closed on both sides here: 0.1 and 0.3 lie 40 above the best), and compares the model with it on
    fresh fills (seeds 3000...). The diagnosis is given as its result (the line's numbers are the
    premise); the compare is a real one of the 20-particle study."""
    from calibrate.config import OptimizerConfig
    from calibrate.proof import _fix_static_verdict
    from jaxdem.study import load_model, load_study
    from jaxdem.study.synthetic import synthesize

    design = tmp_path / "design.toml"
    design.write_text(ONE_EXPERIMENT)
    synthesize(design, tmp_path / "study", progress=False, overwrite=True)
    study = load_study(tmp_path / "study")
    line = [(0.1, 50.0), (0.2, 10.0), (0.3, 50.0)]
    entry = {
        "effect": "size_spread",
        "refit_points": [{"strength": s, "chi2": c, "chi2_se": 1.0} for s, c in line],
        "refit_strength": 0.2,
    }
    diag = {"verdict": "size_spread", "ranking": [entry], "chi2_dof": 20.0}
    optimizer = OptimizerConfig(starts=1, seeds=1, iterations=1, windows=1, window_steps=30)
    row = _fix_static_verdict(study, load_model(None), diag, tmp_path / "proof", optimizer, False)
    assert row["recovered"] == 0.2 and row["recovered_std"] is not None and 0 < row["recovered_std"] < 0.1
    assert row["recovered_interval"]["closed_below"] and row["recovered_interval"]["closed_above"]
    after = json.loads((tmp_path / "proof" / "after-fresh" / "compare.json").read_text())
    assert after["experiments"]["h40"]["seeds"] == [3000, 3001]
    assert row["chi2_dof_after"] == after["chi2"]["chi2_per_dof"] and row["chi2_dof_before"] == 20.0


def test_diagnose_command_with_a_free_parameter(tmp_path, capsys, monkeypatch):
    """`jaxdem diagnose` on a tiny synthetic study with a model that has a calibrated parameter:
    the present fit, the score test, the confirmation runs along the linearised fit (present parameter
    moved with the strength) and the gradient refit from their best point all run; the confirmed
    chi²/dof is the best of the points tried or lower (the refit can only improve on it).

    The line is started short (0.25x and 0.5x of the step, strengths 0.25 and 0.5 against the hidden drag
    of 3) with the good-fit bar at 0 and every candidate counted significant (alpha = 1: one experiment
    of 20 particles gives no significant score). Where chi² falls to the second point the line must be
    extended (each extra point twice the last multiple, until one is worse or two were added) and a
    budget of one calibration must cut the extension; where it rises, the line must stop at two."""
    from calibrate import diagnose as diagnose_mod
    from calibrate import score_test as score_test_mod
    from jaxdem.cli import main

    monkeypatch.setattr(diagnose_mod, "GOOD_FIT_CHI2_DOF", 0.0)
    monkeypatch.setattr(diagnose_mod, "LINE_MULTIPLES", (0.25, 0.5))
    monkeypatch.setattr(score_test_mod, "ALPHA", 1.0)
    from jaxdem.study.synthetic import synthesize

    design = tmp_path / "design.toml"
    design.write_text(ONE_EXPERIMENT)  # one experiment is enough here
    synthesize(design, tmp_path / "study", progress=False, overwrite=True)
    model = tmp_path / "model.toml"
    model.write_text("[calibrate]\nstatic_friction = [0.3, 0.8]\n")
    argv = ["diagnose", str(tmp_path / "study"), "--model", str(model), "--out", str(tmp_path / "diag")]
    argv += ["--candidates", "air_drag", "--seeds", "1", "--iterations", "2", "--windows", "1"]
    argv += ["--window-steps", "30", "--no-progress"]
    assert main(argv) == 0
    assert "verdict:" in capsys.readouterr().out
    d = json.loads((tmp_path / "diag" / "diagnosis.json").read_text())
    assert list(d["present_parameters"]) == ["static_friction"]
    (entry,) = d["ranking"]
    pts = sorted(entry["refit_points"], key=lambda t: t["multiple"])
    print("line:", [(t["multiple"], round(t["strength"], 4), round(t["chi2_dof"], 3)) for t in pts])
    assert entry["significant"]
    # Which of the first two points is lower is one 20-particle fill's outcome: it changed with the
    # rounding of the pair-force sums in session 24 (chi²/dof 5.76, then 6.63 at twice the strength;
    # before, it fell). Either way the rule holds: extend while the last point improved, else stop.
    extended = pts[1]["chi2"] < pts[0]["chi2"]
    if extended:
        assert 3 <= len(pts) <= 2 + diagnose_mod.MAX_LINE_EXTENSIONS
    else:
        assert len(pts) == 2
    assert [t["multiple"] for t in pts] == [0.25, 0.5, 1.0, 2.0][: len(pts)]
    for t in pts:  # every point on the same line: strength proportional to the multiple
        assert t["strength"] / t["multiple"] == pytest.approx(pts[0]["strength"] / pts[0]["multiple"], rel=1e-9)
    for before, after in zip(pts[1:], pts[2:-1], strict=False):  # each extension followed an improvement
        assert after["chi2"] < before["chi2"]
    assert all(0.0 < t["strength"] <= 20.0 for t in entry["refit_points"])
    assert entry["refit_chi2_dof"] <= min(t["chi2_dof"] for t in entry["refit_points"]) + 1e-12
    assert d["cost"]["fit"] > 0 and d["cost"]["refit"] > 0
    # the yardstick: the fit (this study's calibration optimisation) plus two compares of 3 fills
    assert d["cost"]["calibration_particle_steps"] > d["cost"]["fit"]
    assert d["cost"]["calibrations"] == pytest.approx(
        d["cost"]["particle_steps"] / d["cost"]["calibration_particle_steps"], rel=1e-12
    )
    assert d["cost"]["calibrations"] <= d["cost"]["budget_calibrations"] == 3.0
    assert d["verdict"] in ("air_drag", "none")
    assert (tmp_path / "diag" / "diagnosis.md").read_text().startswith("The fitted model has chi2/dof")

    if not extended:  # the budget check below needs a line that asked for an extension
        return
    # with a budget of one calibration the same diagnosis has no room for an extension (the fit, the
    # score test and the line alone come near one calibration): the line keeps its two points and says why
    # (the finished fit is copied over: the optimiser resumes it instead of running it again)
    shutil.copytree(tmp_path / "diag" / "fit", tmp_path / "diag-cut" / "fit")
    argv_cut = argv[:5] + [str(tmp_path / "diag-cut")] + argv[6:] + ["--budget-calibrations", "1"]
    assert main(argv_cut) == 0
    cut = json.loads((tmp_path / "diag-cut" / "diagnosis.json").read_text())
    (entry_cut,) = cut["ranking"]
    assert len(entry_cut["refit_points"]) == 2
    assert "1 calibrations' worth" in entry_cut["extension_skipped"]
    assert cut["cost"]["budget_calibrations"] == 1.0
    # nor for the whole gradient refit: it runs the iterations the budget leaves (here fewer than asked)
    assert cut["cost"]["refit_iterations_cut"]["run"] < cut["cost"]["refit_iterations_cut"]["requested"] == 2
    assert "the budget cut the gradient refit" in (tmp_path / "diag-cut" / "diagnosis.md").read_text()


LIFT_PLUGIN = """\
import jax.numpy as jnp
from jaxdem.effects import register_effect


@register_effect("test_lift", kind="body", parameters={"weight_fraction": 0.0}, strength_bounds=(0.0, 0.6),
                 replace=True)
def lift(ctx, p):
    # an upward pull of a fraction of each particle's weight (an updraught through the funnel, say)
    up = jnp.zeros_like(ctx.velocity).at[:, 2].set(1.0)
    return (p["weight_fraction"] * 9.81 * ctx.mass)[:, None] * up, None
"""


def test_a_users_plugin_as_hidden_truth_and_as_candidate(tmp_path, capsys):
    """A user's own effect end to end: a design whose truth is a plug-in registered from a file next to
    it, synthesized; then `jaxdem diagnose` with a model that loads the same file tries it beside a
    catalog effect, fits it within the bounds it declared, and reports it like a built-in one
    (one experiment of 20 particles: the plumbing, not the verdict)."""
    from jaxdem.cli import main
    from jaxdem.study.synthetic import synthesize

    (tmp_path / "lift.py").write_text(LIFT_PLUGIN)
    design = ONE_EXPERIMENT.replace(
        "[truth.effects.air_drag]\nstrength = 3.0",
        '[truth]\nplugins = ["lift.py"]\n[truth.effects.test_lift]\nstrength = 0.4',
    )
    assert "test_lift" in design and "air_drag" not in design
    (tmp_path / "design.toml").write_text(design)
    synthesize(tmp_path / "design.toml", tmp_path / "study", progress=False, overwrite=True)
    truth = json.loads((tmp_path / "study" / "truth.json").read_text())
    assert truth["truth"]["strengths"] == {"test_lift": 0.4}
    (tmp_path / "model.toml").write_text('plugins = ["lift.py"]\n')
    argv = ["diagnose", str(tmp_path / "study"), "--model", str(tmp_path / "model.toml"), "--out", str(tmp_path / "d")]
    argv += ["--candidates", "air_drag,test_lift", "--seeds", "1", "--iterations", "1", "--windows", "1"]
    argv += ["--window-steps", "30", "--no-progress", "--tie-break-fills", "0"]
    assert main(argv) == 0
    assert "verdict:" in capsys.readouterr().out
    d = json.loads((tmp_path / "d" / "diagnosis.json").read_text())
    lift = next(r for r in d["ranking"] if r["effect"] == "test_lift")
    assert lift["refit_chi2_dof"] is not None and math.isfinite(lift["p_value"])
    assert all(0.0 <= t["strength"] <= 0.6 for t in lift["refit_points"])  # inside its declared bounds


@pytest.fixture(scope="module")
def proofs(tmp_path_factory):
    import dataclasses

    from calibrate.config import OptimizerConfig
    from calibrate.proof import prove_design

    root = tmp_path_factory.mktemp("proof")
    # the optimiser of experiments/hidden_effect_proof.py, whose runs the reasons below quote
    optimizer = dataclasses.replace(OptimizerConfig(), starts=1, seeds=2, iterations=6)
    return {
        name: prove_design(name, root / name, optimizer=optimizer, progress=False)
        for name in ("small_rolling_friction", "small_air_drag", "small_wall_friction", "small_control")
    }


HIDDEN = {
    "small_rolling_friction": "rolling_friction",
    "small_air_drag": "air_drag",
    "small_wall_friction": "wall_friction",
}
ROLLING_FIT_MISS = (
    "measured in session 13 (runs/s13/proof-rf13, the redesigned small_rolling_friction: outlets 40/48 mm, truth "
    "+0.25): calibrated from the diagnosis's 0.3 (started at 0.28, 5 % inside the bound), recovered 0.268 against "
    "0.25, but the data leave the strength unconstrained: the six evaluated strengths (0.262-0.280) and then paired "
    "finite differences at a step of 0.04 over 3 fills both give slopes inside their fill noise, so the corrected "
    "Fisher information is 0 and the std is the prior's (0.115 on [-0.1, 0.3]); a recovery 'within 2 sigma' of the "
    "prior is no recovery (calibrate/proof.py: MAX_STD_OF_PRIOR). Session 14's chi2 scan of the same calibration "
    "(calibrate/slices.py, 3 fills) rules out 0.1 and below (chi2 42 against 17.8) and allows 0.18-0.268, open above: "
    "the effect saturates, so the data say 'at least ~0.15', not 0.25"
)
ROLLING_FIT = pytest.param("small_rolling_friction", marks=pytest.mark.xfail(strict=True, reason=ROLLING_FIT_MISS))


@pytest.mark.slow
@pytest.mark.parametrize("design", ["small_rolling_friction", "small_air_drag", "small_wall_friction"])
def test_compare_flags_the_hidden_effect(proofs, design):
    row = proofs[design]
    assert row["compare_chi2_dof"] > 5.0, row["compare_chi2_dof"]
    assert row["compare_failures"], "no failure listed in words"


@pytest.mark.slow
@pytest.mark.parametrize("design", ["small_rolling_friction", "small_air_drag", "small_wall_friction"])
def test_diagnose_ranks_the_hidden_effect_first(proofs, design):
    # session 10 (runs/proof-ad10): confirmed chi2/dof air drag 0.86 at C_d 8.41 (cohesion 4.19, though its score
    # was larger); session 13 (runs/s13/proof-rf13): rolling friction 2.07 at 0.3 (cohesion 6.42, air drag 4.81);
    # session 14 (runs/s14/proof-wf14): wall friction first but not decisive, at the wrong sign (+0.201, 6.56 over
    # the tie-break's 5 fills; rivals air drag 6.74 and rolling friction 2.21, not significant in the score test)
    row = proofs[design]
    assert row["ranking"][0]["effect"] == HIDDEN[design], row["ranking"]
    assert row["verdict"] == HIDDEN[design]


@pytest.mark.slow
@pytest.mark.parametrize("design", ["small_rolling_friction", "small_air_drag", "small_wall_friction"])
def test_adding_it_brings_chi2_below_1_5(proofs, design):
    # small_rolling_friction, session 13: 1.05 over the fresh seeds 2000-2002 (compare gave 7.49 over 0-2);
    # small_air_drag, session 10 (runs/proof-ad10): 0.83 (compare gave 10.6); small_wall_friction, session 15
    # (runs/s14/proof-wf14): 6.00 at the fit's +0.123, 0.98 after its chi2 scan moved it to -0.399 (compare gave 5.52)
    row = proofs[design]
    assert row["chi2_dof_after"] < 1.5, row


@pytest.mark.slow
@pytest.mark.parametrize("design", [ROLLING_FIT, "small_air_drag", "small_wall_friction"])
def test_adding_it_recovers_the_strength_within_2_sigma(proofs, design):
    # small_air_drag, session 10: C_d 8.20 +- 0.35 against the truth's 8 (0.6 sigma); small_wall_friction, session
    # 15: -0.399 +- 0.014 (the chi2 scan's interval -0.416 to -0.388, closed on both sides) against -0.4
    row = proofs[design]
    assert row["checks"]["strength_within_2_sigma"], (row["recovered"], row["recovered_std"], row["truth"])


@pytest.mark.slow
def test_no_false_alarm_on_the_control(proofs):
    row = proofs["small_control"]
    assert row["hidden"] == {}
    assert row["verdict"] == "none", row["ranking"]


def test_a_diagnosis_rerun_in_its_folder_simulates_nothing_and_says_the_same(tmp_path, monkeypatch):
    """diagnose twice into one folder, with a free parameter and two traced candidates (the present fit, the
    score test's complete runs, the confirmation lines, the refit): the second time the forward passes and
    the funnel runs are made to fail, and the diagnosis is the first one, ranking, verdict and cost; one
    experiment of 20 particles, one fill, one iteration."""
    import calibrate.optimize
    import calibrate.point_runs
    import calibrate.rollout
    from calibrate.config import OptimizerConfig
    from calibrate.diagnose import diagnose
    from jaxdem.study import load_model, load_study
    from jaxdem.study.synthetic import synthesize

    design = tmp_path / "design.toml"
    design.write_text(ONE_EXPERIMENT)
    synthesize(design, tmp_path / "study", progress=False, overwrite=True)
    study = load_study(tmp_path / "study")
    (tmp_path / "model.toml").write_text("[calibrate]\nstatic_friction = [0.3, 0.8]\n")
    model = load_model(tmp_path / "model.toml")
    optimizer = OptimizerConfig(starts=1, seeds=1, iterations=1, windows=1, window_steps=30)

    def run():
        diagnose(
            study,
            model,
            tmp_path / "diag",
            candidates=["air_drag", "wall_friction"],
            optimizer=optimizer,
            progress=False,
            tie_break_fills=0,
        )
        d = json.loads((tmp_path / "diag" / "diagnosis.json").read_text())
        return {k: d[k] for k in ("ranking", "verdict", "chi2_dof", "cost")}

    first = run()

    def no_runs(*args, **kwargs):
        raise AssertionError("the rerun simulated again")

    for module in (calibrate.rollout, calibrate.optimize, calibrate.point_runs):
        monkeypatch.setattr(module, "forward", no_runs)
    assert run() == first


def test_diagnose_breaks_a_tie_with_more_fills(tmp_path, capsys, monkeypatch):
    """`jaxdem diagnose --tie-break-fills 3` on a one-experiment tiny study with two candidates: with the
    rival margin opened wide (every other candidate is a rival) the top candidate's and the rival's best
    points are run again over 3 fills (the line's one and two fresh ones), their chi² replaced by those
    runs' and the ranking redone by them; the cost is counted and stays inside the budget, and
    diagnosis.md says what happened. (Whether the tie-break decides well is a statistical question for
    the slow proofs; this checks that it runs the right points and keeps its books.)"""
    from calibrate import score_test as score_test_mod
    from jaxdem.cli import main
    from jaxdem.study.synthetic import synthesize

    # every other candidate a rival, whatever its chi² and its own p: the tiny study is chaotic, and until
    # session 35 a change of rounding alone (LLVM's optimisation level, session 34) could leave the second
    # candidate with p >= 0.5 and so no rival and no tie-break to check
    monkeypatch.setattr(score_test_mod, "RIVAL_MARGIN", 1e9)
    monkeypatch.setattr(score_test_mod, "RIVAL_MAX_P", 1.01)
    monkeypatch.setattr(score_test_mod, "ALPHA", 1.0)
    design = tmp_path / "design.toml"
    design.write_text(ONE_EXPERIMENT)
    synthesize(design, tmp_path / "study", progress=False, overwrite=True)
    argv = ["diagnose", str(tmp_path / "study"), "--out", str(tmp_path / "diag"), "--no-progress"]
    argv += ["--candidates", "air_drag,rolling_friction", "--seeds", "1", "--tie-break-fills", "3"]
    assert main(argv) == 0
    d = json.loads((tmp_path / "diag" / "diagnosis.json").read_text())
    tie = d["tie_break"]
    assert tie is not None and "skipped" not in tie, tie
    assert tie["fills"] == 3 and tie["seeds"] == [0, 1, 2] and d["seeds"] == [0]
    assert sorted(tie["candidates"]) == ["air_drag", "rolling_friction"]
    for entry in d["ranking"]:
        tb = entry["tie_break"]
        line_best = min(entry["refit_points"], key=lambda t: t["chi2"])
        assert tb["line_chi2_dof"] == pytest.approx(line_best["chi2_dof"], rel=1e-12)  # the point re-run
        assert entry["refit_chi2_dof"] == entry["fitted_chi2_dof"] == tb["chi2_dof"]
        assert entry["refit_strength"] == line_best["strength"]
    significant = [e for e in d["ranking"] if e["significant"]]
    assert [e["fitted_chi2_dof"] for e in significant] == sorted(e["fitted_chi2_dof"] for e in significant)
    assert d["cost"]["tie_break"] > 0
    assert d["cost"]["particle_steps"] == sum(d["cost"][k] for k in ("fit", "score", "refit", "tie_break"))
    assert d["cost"]["calibrations"] <= 3.0
    assert "run again over 3 fills" in (tmp_path / "diag" / "diagnosis.md").read_text()


def test_a_resumed_proof_reads_back_only_results_of_the_same_study_and_settings(tmp_path):
    """prove_design(resume=True) reuses a finished compare/diagnosis only when it was made on the same
    study folder with the same settings (here: the same fill seeds); anything else is run again."""
    from calibrate.proof import _finished

    study = tmp_path / "study"
    study.mkdir()
    path = tmp_path / "diagnosis.json"
    assert _finished(path, study) is None  # nothing there yet
    path.write_text(json.dumps({"study": str(study), "model": None, "seeds": [0, 1]}))
    assert _finished(path, study, model=None, seeds=[0, 1])["seeds"] == [0, 1]
    assert _finished(path, study, seeds=[0, 1, 2]) is None  # other seeds
    assert _finished(path, tmp_path / "other", seeds=[0, 1]) is None  # another study


def test_recovery_counts_only_where_the_data_constrain_the_strength():
    """score_row: a strength 0.15 sigma from the truth passes the recovery check only when its std is at most
    half the prior's (the data must have said something); with the prior's own std it fails, and the row says
    the strength was not constrained."""
    from calibrate.proof import score_row

    base = {"hidden": {"rolling_friction": 0.25}, "ranking": [{"effect": "rolling_friction"}], "compare_chi2_dof": 7.5}
    base.update(verdict="rolling_friction", chi2_dof_after=1.05, recovered=0.268, recovered_prior_std=0.1155)
    unconstrained = score_row({**base, "recovered_std": 0.1155})
    assert not unconstrained["checks"]["strength_within_2_sigma"] and unconstrained["strength_constrained"] is False
    constrained = score_row({**base, "recovered_std": 0.02})
    assert constrained["checks"]["strength_within_2_sigma"] and constrained["recovered_sigmas"] == pytest.approx(0.9)
    assert not score_row({**base, "recovered_std": 0.005})["checks"]["strength_within_2_sigma"]  # 3.6 sigma


def test_paired_jacobian_equals_the_diagnosis_finite_differences(tmp_path):
    """calibrate.fd_jacobian.paired_jacobian on a one-experiment tiny study, 2 fills: with every value finite
    the mean of the per-fill paired slopes is the difference of the two points' means, so its Jacobian equals
    the diagnosis's forward differences of the same batch (fd_evaluate) to round-off (1e-9 relative); the
    slope errors are finite and non-negative and the cost is counted."""
    from calibrate.config import ConfirmConfig, OptimizerConfig
    from calibrate.diagnose import fd_evaluate
    from calibrate.fd_jacobian import paired_jacobian
    from calibrate.problem import from_study
    from jaxdem.study import load_model, load_study
    from jaxdem.study.synthetic import synthesize

    design = tmp_path / "design.toml"
    design.write_text(ONE_EXPERIMENT)
    synthesize(design, tmp_path / "study", progress=False, overwrite=True)
    model = load_model(None).with_effect("air_drag", 1.0, (0.0, 10.0))
    optimizer = OptimizerConfig(starts=1, seeds=2, iterations=1, windows=1, window_steps=30)
    problem = from_study(load_study(tmp_path / "study"), model, optimizer, ConfirmConfig(top=1, seeds=2))
    J, cov, cost = paired_jacobian(problem, [1.0], (0, 1))
    fd = fd_evaluate(problem, [1.0], (0, 1))
    keys = [k for k, _ in problem.targets()]
    for i, key in enumerate(keys):
        if np.isfinite(fd["mean"][key]):
            assert J[i, 0] == pytest.approx(fd["d"][key][0], rel=1e-9, abs=1e-12), key
    assert np.all(np.isfinite(cov)) and np.all(cov[:, 0, 0] >= 0.0)
    assert cost == fd["particle_steps"] > 0
