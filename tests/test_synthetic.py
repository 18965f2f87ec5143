"""Synthetic studies with a hidden effect: design validation, the written study, the noise, the answer key.

Every bad design must be refused with file, line and field (before anything is
simulated). The generated study is tiny: two experiments of 31 particles (a
24 mm outlet 40 and 50 mm above a 72 mm pad, soft 0.1 MPa shear modulus for a
long Rayleigh step), 2 truth seeds, 0.2 s after release -- about a minute; every
later synthesis reuses those runs (only the noise and the files change).
"""

import csv
import json
import math

import numpy as np
import pytest

from jaxdem.cli import main
from jaxdem.study import StudyError, load_study
from jaxdem.study.simulate import plan_experiment
from jaxdem.study.synthetic import DEFAULT_NOISE, add_noise, load_design, study_toml, synthesize

TINY = """\
title = "tiny synthetic series"
seeds = 2
noise_seed = 7

[truth.parameters]
shear_modulus_MPa = 0.1     # soft: a long Rayleigh step keeps the test short
[truth.effects.air_drag]
strength = 2.0

[noise]
aor_formula_deg = 0.9
heap_height_mm = 1.0
mass_on_pad_g = "default"

[defaults]
material = "sawdust"
funnel_outlet_diameter_mm = 24.0
funnel_outlet_height_mm = 40.0
pad_diameter_mm = 72.0
funnel_top_diameter_mm = 60.0
sample_mass_g = 0.4
particle_radius_mm = 2.0
particle_radius_spread = 0.1
duration_s = 0.2
settle_s = 0.03
seeds = 2

[[experiment]]
id = "h40"

[[experiment]]
id = "h50"
funnel_outlet_height_mm = 50.0
"""
NOISE = {"aor_formula_deg": 0.9, "heap_height_mm": 1.0, "mass_on_pad_g": DEFAULT_NOISE["mass_on_pad_g"]}

FACTORIAL = """\
seeds = [5]
[truth]
[noise]
aor_image_deg = "default"
[design]
outlet_diameter_mm = [24.0, 30.0]
outlet_height_mm = [40.0, 50.0]
particle_radius_mm = [2.0]
[design.base]
material = "sawdust"
pad_diameter_mm = 90.0
funnel_top_diameter_mm = 60.0
sample_mass_g = 0.4
particle_radius_spread = 0.1
duration_s = 0.2
"""


def write(folder, text, name="design.toml"):
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(text)
    return path


def line_of(text: str, needle: str) -> int:
    return next(k for k, line in enumerate(text.splitlines(), 1) if needle in line)


def raises_at(fn, line: int, field: str, file: str = "design.toml") -> StudyError:
    with pytest.raises(StudyError) as info:
        fn()
    e = info.value
    assert e.file.endswith(file), str(e)
    assert (e.line, e.field) == (line, field), str(e)
    return e


def read_csv(path) -> dict:
    with open(path) as f:
        rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
    header = rows[0]
    return {(r[0], r[1]): dict(zip(header, r, strict=True)) for r in rows[1:]}


# ------------------------------------------------------------------ validation
BAD_DESIGNS = [
    # (replace this, with this, field, a needle in the line to expect)
    ("noise_seed = 7", 'noise_seed = 7\ncolour = "red"', "colour", "colour"),
    ("aor_formula_deg = 0.9", "aor_formula_deg = 0.0", "noise.aor_formula_deg", "aor_formula_deg"),
    ("aor_formula_deg = 0.9", "aor_formula_deg = -1.5", "noise.aor_formula_deg", "aor_formula_deg"),
    ("aor_formula_deg = 0.9", 'aor_formula_deg = "big"', "noise.aor_formula_deg", "aor_formula_deg"),
    ("aor_formula_deg = 0.9", "aor_formula_deg = nan", "noise.aor_formula_deg", "aor_formula_deg"),
    ("aor_formula_deg = 0.9", "aor_sideways_deg = 0.9", "noise.aor_sideways_deg", "aor_sideways_deg"),
    ("seeds = 2\nnoise_seed", "seeds = 0\nnoise_seed", "seeds", "seeds = 0"),
    ("seeds = 2\nnoise_seed", "seeds = [3, 3]\nnoise_seed", "seeds", "seeds = [3, 3]"),
    ("noise_seed = 7", "noise_seed = -1", "noise_seed", "noise_seed"),
    ("noise_seed = 7", "noise_seed = 1.5", "noise_seed", "noise_seed"),
    ("shear_modulus_MPa = 0.1", "stiffness = 0.1", "truth.parameters.stiffness", "stiffness"),
    ("strength = 2.0", "strength = 2.0\nbounds = [0, 5]", "truth.effects.air_drag.bounds", "bounds"),
    ("strength = 2.0", "strength = 2.0\nlift = 1", "truth.effects.air_drag.lift", "lift"),
    ("[truth.effects.air_drag]", "[truth.effects.magnetism]", "truth.effects.magnetism", "magnetism"),
    ("[truth.parameters]", "[truth.colour]", "truth.colour", "colour"),
    ('id = "h40"', 'id = "h40"\nfunnel_diameter_mm = 3', "funnel_diameter_mm", "funnel_diameter_mm"),
    ("duration_s = 0.2", "duration_s = 0.001", "duration_s", "duration_s"),
    ("seeds = 2\nnoise_seed", "seeds = 3\nnoise_seed", None, None),  # valid: control
]


@pytest.mark.parametrize("old, new, field, needle", BAD_DESIGNS)
def test_bad_design_names_file_line_and_field(tmp_path, old, new, field, needle):
    assert old in TINY
    text = TINY.replace(old, new, 1)
    path = write(tmp_path, text)
    if field is None:
        load_design(path)
        return
    raises_at(lambda: load_design(path), line_of(text, needle), field)


def test_empty_or_ambiguous_designs_are_refused(tmp_path):
    no_experiments = TINY.split("[defaults]")[0]
    e = raises_at(lambda: load_design(write(tmp_path / "a", no_experiments)), 1, "experiment")
    assert "no experiments" in str(e)
    no_noise = TINY.replace('aor_formula_deg = 0.9\nheap_height_mm = 1.0\nmass_on_pad_g = "default"\n', "")
    raises_at(lambda: load_design(write(tmp_path / "b", no_noise)), line_of(no_noise, "[noise]"), "noise")
    no_truth = TINY.replace("[truth.parameters]\nshear_modulus_MPa = 0.1", "").replace(
        "[truth.effects.air_drag]\nstrength = 2.0", ""
    )
    raises_at(lambda: load_design(write(tmp_path / "c", no_truth)), 1, "truth")
    factors = FACTORIAL.split("[design]")[1].split("[design.base]")[0]
    empty = FACTORIAL.replace(factors, "\n")
    raises_at(lambda: load_design(write(tmp_path / "d", empty)), line_of(empty, "[design]"), "design")
    both = FACTORIAL + '[[experiment]]\nid = "x"\nfunnel_outlet_diameter_mm = 24.0\n'
    raises_at(lambda: load_design(write(tmp_path / "e", both)), line_of(both, "[design]"), "design")
    duplicate = TINY.replace('id = "h50"', 'id = "h40"')
    e = raises_at(lambda: load_design(write(tmp_path / "f", duplicate)), len(duplicate.splitlines()) - 1, "id")
    assert "duplicate experiment id 'h40'" in str(e)
    with pytest.raises(StudyError, match="no such design file"):
        load_design(tmp_path / "missing.toml")


def test_truth_from_a_model_file_and_its_errors(tmp_path):
    (tmp_path / "truth.toml").write_text("[effects.cohesion]\nstrength = 0.2\n")
    text = TINY.split("[noise]")[0].split("[truth.parameters]")[0] + 'truth = "truth.toml"\n[noise]'
    text += TINY.split("[noise]")[1]
    design = load_design(write(tmp_path, text))
    assert design.truth.strengths() == {"cohesion": 0.2} and design.truth_source.endswith("truth.toml")
    (tmp_path / "truth.toml").write_text("[parameters]\nhardness = 2\n")
    raises_at(lambda: load_design(tmp_path / "design.toml"), 2, "parameters.hardness", file="truth.toml")


FACTORIAL_BAD = [
    ("outlet_height_mm = [40.0, 50.0]", "outlet_height_mm = []", "design.outlet_height_mm", "outlet_height_mm"),
    ("outlet_height_mm = [40.0, 50.0]", "outlet_height_mm = 40.0", "design.outlet_height_mm", "outlet_height_mm"),
    ("particle_radius_mm = [2.0]", "particle_size_mm = [2.0]", "design.particle_size_mm", "particle_size_mm"),
    ("particle_radius_mm = [2.0]", 'id = ["a", "b"]', "design.id", "id ="),
    (
        "particle_radius_mm = [2.0]",
        "particle_radius_mm = [2.0]\nfunnel_outlet_height_mm = [45.0]",
        "design.funnel_outlet_height_mm",
        "funnel_outlet_height_mm",
    ),
    ("sample_mass_g = 0.4", "sample_mass_g = 0.4\nparticle_radius_mm = 2.0", "design.particle_radius_mm", "[2.0]"),
    ('material = "sawdust"', 'material = "oak"', "material", "material"),
    ('material = "sawdust"', 'material = "sawdust"\nid = "x"', "design.base.id", "id ="),
]


@pytest.mark.parametrize("old, new, field, needle", FACTORIAL_BAD)
def test_bad_factorial_design_names_file_line_and_field(tmp_path, old, new, field, needle):
    assert old in FACTORIAL
    text = FACTORIAL.replace(old, new, 1)
    raises_at(lambda: load_design(write(tmp_path, text)), line_of(text, needle), field)


def test_an_impossible_combination_names_its_id(tmp_path):
    # Beverloo: 0.021 s through the 24 mm outlet, 0.010 s through the 30 mm one
    text = FACTORIAL.replace("duration_s = 0.2", "duration_s = 0.015")
    e = raises_at(lambda: load_design(write(tmp_path, text)), line_of(text, "duration_s"), "duration_s")
    assert "(combination 'd24-h40')" in str(e)


def test_factorial_design_expands_to_a_loadable_study(tmp_path):
    design = load_design(write(tmp_path, FACTORIAL))
    assert [e.id for e in design.experiments] == ["d24-h40", "d24-h50", "d30-h40", "d30-h50"]
    assert [(e.outlet_diameter_m, e.outlet_height_m) for e in design.experiments] == [
        (0.024, 0.04),
        (0.024, 0.05),
        (0.03, 0.04),
        (0.03, 0.05),
    ]
    assert design.seeds == (5,) and design.noise == {"aor_image_deg": DEFAULT_NOISE["aor_image_deg"]}
    assert design.truth.effects == {} and design.factors["funnel_outlet_diameter_mm"] == [24.0, 30.0]
    folder = tmp_path / "study"
    write(folder, study_toml(design), "study.toml")
    write(folder, "experiment,observable,value,std,unit\nd24-h40,aor_image_deg,30,1,deg\n", "measurements.csv")
    study = load_study(folder)
    assert [e.id for e in study.experiments] == [e.id for e in design.experiments]
    for written, designed in zip(study.experiments, design.experiments, strict=True):
        assert written.conditions() == designed.conditions() and written.seeds == (0, 1, 2)


def test_noise_draws_are_seeded_and_do_not_move_when_a_value_is_missing():
    means = {"a": {"x": 1.0, "y": 2.0}, "b": {"x": None, "y": 4.0}}
    noise = {"x": 0.5, "y": 2.0}
    one, again, other = add_noise(means, noise, 3), add_noise(means, noise, 3), add_noise(means, noise, 4)
    assert one == again and one != other
    z = np.random.default_rng(3).standard_normal(4)
    assert one[("a", "x")] == (1.0 + 0.5 * z[0], z[0]) and one[("b", "y")] == (4.0 + 2.0 * z[3], z[3])
    assert one[("b", "x")] is None


# ---------------------------------------------------------------- shipped designs
@pytest.mark.parametrize(
    "name, strengths",
    [("hidden_air_drag", {"air_drag": 8.0}), ("hidden_wall_friction", {"wall_friction": -0.4}), ("control", {})],
)
def test_shipped_designs_are_full_scale_and_share_their_experiments(name, strengths):
    design = load_design(name)
    control = load_design("control")
    assert design.truth.strengths() == strengths and not design.truth.calibrate
    assert [e.conditions() for e in design.experiments] == [e.conditions() for e in control.experiments]
    assert len(design.experiments) == 6 and set(design.noise) >= {"aor_image_deg", "aor_formula_deg"}
    for key in ("aor_image_deg", "aor_formula_deg"):
        assert 0.9 <= design.noise[key] <= 1.7  # the seed paper's measurement std
    conditions = [e.conditions() for e in design.experiments]
    for varied in ("funnel_outlet_diameter_mm", "funnel_outlet_height_mm", "particle_radius_mm"):
        assert len({c[varied] for c in conditions}) == 3, varied
    for e in design.experiments:
        plan = plan_experiment(e, design.truth, [{"label": "truth"}], design.seeds, prepare_runs=False)
        assert 300 <= plan.particle_count <= 1000, (e.id, plan.particle_count)
        assert e.geometry().validate(e.particle_radius_m * (1 + e.radius_spread)) == []  # no scene warning
    study_text = study_toml(design)
    for leak in ("air_drag", "wall_friction", "strength", "hidden", "control"):
        assert leak not in study_text, leak


@pytest.mark.parametrize(
    "name, strengths", [("small_air_drag", {"air_drag": 8.0}), ("small_wall_friction", {"wall_friction": -0.4})]
)
def test_small_designs_share_the_small_controls_experiments(name, strengths):
    """The small hidden-effect designs that the small control answers for: the same experiments, the truth's
    strengths as stated, and nothing of the answer in the study file."""
    design, control = load_design(name), load_design("small_control")
    assert design.truth.strengths() == strengths and not design.truth.calibrate
    assert [e.conditions() for e in design.experiments] == [e.conditions() for e in control.experiments]
    study_text = study_toml(design)
    for leak in ("air_drag", "wall_friction", "strength", "hidden", "control", "slippery"):
        assert leak not in study_text, leak


def test_small_cohesion_shares_small_rolling_frictions_experiments():
    """Session 20's design, the first made after the proof's others: hidden JKR cohesion (sqrt(gamma) = 0.13)
    on the wider outlets of small_rolling_friction, and nothing of the answer in the study file."""
    design, other = load_design("small_cohesion"), load_design("small_rolling_friction")
    assert design.truth.strengths() == {"cohesion": 0.13} and not design.truth.calibrate
    assert [e.conditions() for e in design.experiments] == [e.conditions() for e in other.experiments]
    study_text = study_toml(design)
    for leak in ("cohesion", "JKR", "strength", "hidden"):  # the material's jkr_surface_energy = 0 is its own
        assert leak not in study_text, leak


def test_session_21_designs_a_mixture_and_a_custom_material_without_rolling_friction():
    """Session 21's designs unlike the others: hidden drag on the two-component mixture over six
    settings, and hidden rolling friction on a custom material whose own is 0 (the candidate at the
    edge of its domain); neither study file names the answer."""
    mixture, custom = load_design("small_mixture_drag"), load_design("small_custom_rolling")
    assert mixture.truth.strengths() == {"air_drag": 8.0} and len(mixture.experiments) == 6
    assert custom.truth.strengths() == {"rolling_friction": 0.2}
    for design, tmp in ((mixture, "m"), (custom, "c")):
        study_text = study_toml(design)
        for leak in ("air_drag", "drag", "strength", "hidden"):  # the material's own mu_r = 0 is no leak
            assert leak not in study_text, (tmp, leak)
    pellets = custom.experiments[0]
    assert pellets.material == "fibre_pellets" and pellets.material_values["rolling_friction"] == 0.0
    assert mixture.experiments[0].material == "mixture"


# ---------------------------------------------------------------- a generated study
@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    design = write(root, TINY)
    out = root / "study"
    argv = ["synthesize", str(design), "--out", str(out), "--runs", str(root / "runs"), "--no-progress"]
    assert main(argv) == 0
    return root, design, out


def test_generated_study_loads_with_the_requested_std_and_truth(generated):
    root, _, out = generated
    study = load_study(out)
    assert [e.id for e in study.experiments] == ["h40", "h50"] and study.title == "tiny synthetic series"
    assert study.experiments[1].outlet_height_m == pytest.approx(0.05) and study.experiments[0].seeds == (0, 1)
    truth = json.loads((out / "truth.json").read_text())
    assert truth["seeds"] == [1000, 1001] and truth["noise_seed"] == 7 and truth["noise_std"] == NOISE
    assert truth["truth"]["hidden_effects"] == ["air_drag"] and truth["truth"]["strengths"] == {"air_drag": 2.0}
    assert truth["truth"]["parameters_si"] == {"shear_modulus": 1e5} and truth["versions"]["jaxdem"]
    z = np.random.default_rng(7).standard_normal(6)
    k = 0
    for e in study.experiments:
        measured = study.measured(e.id)
        assert set(measured) == set(NOISE)
        for name, std in NOISE.items():
            m, o = measured[name], truth["experiments"][e.id]["observables"][name]
            values = [v for v in o["values"] if v is not None]
            # the std written holds the noise and the spread of the truth's fill mean
            spread = np.var(values, ddof=1) / len(values)
            assert m.std == pytest.approx(math.sqrt(std**2 + spread), rel=1e-9) and m.n_replicates == 1
            assert o["reported_std"] == pytest.approx(m.std, rel=1e-9)
            assert len(o["values"]) == 2 and o["n_seeds"] == len(values) == 2
            assert o["noiseless_mean"] == pytest.approx(np.mean(values), rel=1e-12)
            assert truth["noiseless_means"][e.id][name] == o["noiseless_mean"]
            assert o["simulated_std"] == pytest.approx(np.std(values, ddof=1), rel=1e-9, abs=1e-12)
            assert o["z"] == pytest.approx(z[k], rel=1e-12)  # experiment-major, in [noise] order
            assert m.value == pytest.approx(o["noiseless_mean"] + std * z[k], rel=1e-9)
            k += 1
    # the study names neither the truth nor the design file
    text = (out / "study.toml").read_text() + (out / "measurements.csv").read_text()
    assert "air_drag" not in text and "design.toml" not in text and "shear_modulus" not in text
    assert (root / "runs" / "h40" / "result.json").exists() and not (out / "truth_runs").exists()


def test_noise_is_reproducible_and_changes_with_the_noise_seed(generated):
    root, design, out = generated
    run_file = root / "runs" / "h40" / "result.json"
    before = run_file.stat().st_mtime_ns
    synthesize(design, root / "again", runs_dir=root / "runs", progress=False)
    assert (root / "again" / "measurements.csv").read_text() == (out / "measurements.csv").read_text()
    other = synthesize(design, root / "other", runs_dir=root / "runs", noise_seed=8, progress=False)
    assert run_file.stat().st_mtime_ns == before  # the truth's runs were reused, not redone
    first, second = read_csv(out / "measurements.csv"), read_csv(root / "other" / "measurements.csv")
    assert first.keys() == second.keys()
    assert all(first[k]["value"] != second[k]["value"] for k in first)
    assert all(first[k]["std"] == second[k]["std"] for k in first)
    truth = json.loads((out / "truth.json").read_text())
    assert other["noiseless_means"] == truth["noiseless_means"] and other["noise_seed"] == 8


def test_vanishing_noise_gives_the_noiseless_mean(generated):
    root, _, out = generated
    exact = TINY.replace("aor_formula_deg = 0.9", "aor_formula_deg = 1e-9").replace(
        "heap_height_mm = 1.0", "heap_height_mm = 1e-9"
    )
    exact = exact.replace('mass_on_pad_g = "default"', "mass_on_pad_g = 1e-9")
    result = synthesize(write(root / "exact", exact), root / "exact" / "study", runs_dir=root / "runs", progress=False)
    study = result["study"]
    truth = json.loads((out / "truth.json").read_text())
    for m in study.measurements:
        o = truth["experiments"][m.experiment]["observables"][m.observable]
        assert m.std == pytest.approx(math.sqrt(1e-18 + o["simulated_std"] ** 2 / o["n_seeds"]), rel=1e-6)
        mean = truth["noiseless_means"][m.experiment][m.observable]
        assert m.value == pytest.approx(mean, rel=1e-9, abs=1e-8)  # noise ~1e-9, written with 10 digits
        assert math.isclose(result["noiseless_means"][m.experiment][m.observable], mean, rel_tol=1e-12)


def test_cli_refuses_an_existing_study_and_a_bad_design(generated, tmp_path, capsys):
    _, design, out = generated
    assert main(["synthesize", str(design), "--out", str(out), "--no-progress"]) == 2
    assert "already holds a study" in capsys.readouterr().err
    bad_text = TINY.replace("heap_height_mm = 1.0", "heap_height_mm = 0")
    bad = write(tmp_path, bad_text)
    assert main(["synthesize", str(bad), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"design.toml:{line_of(bad_text, 'heap_height_mm')}: noise.heap_height_mm: " in err
    assert "must be positive" in err and not (tmp_path / "o").exists()
