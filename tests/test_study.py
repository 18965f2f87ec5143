"""Model vs measurement: study/model formats, the effect catalog, and one tiny end-to-end comparison.

Every bad input must be refused with the file, line and field named (before
anything is simulated). The end-to-end run is a 31-particle heap from a small
funnel (24 mm outlet 40 mm above a 72 mm pad; a soft 0.1 MPa shear modulus for
a long Rayleigh step), 2 seeds, 0.2 s after release: about 30 s.
"""

import dataclasses
import json
import math
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.cli import main
from jaxdem.effects import BodyContext, get_effect, register_effect
from jaxdem.errors import ParameterError
from jaxdem.funnel.experiment import AorConfig, make_particles, mean_particle_mass, particle_budget, prepare
from jaxdem.funnel.geometry import FunnelGeometry
from jaxdem.materials import particle_set, preset, seed_facts
from jaxdem.simulation import Simulation
from jaxdem.study import CATALOG, StudyError, get_entry, load_model, load_study
from jaxdem.study.catalog import apply_all
from jaxdem.study.compare import observable_stats, score
from jaxdem.study.simulate import plan_experiment

STUDY = """\
title = "tiny"
[defaults]
material = "sawdust"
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
id = "small"
funnel_outlet_diameter_mm = 24.0
"""
MEASUREMENTS = """\
experiment,observable,value,std,unit
small,aor_formula_deg,20.0,2.0,deg
small,heap_height_mm,5,,mm
small,heap_height_mm,7,,mm
small,mass_on_pad_g,0.39,0.01,g
"""
MODEL = """\
[parameters]
shear_modulus_MPa = 0.1     # soft: a long Rayleigh step keeps the test short
[effects.air_drag]
strength = 0.0
"""
SMALL_GEOMETRY = FunnelGeometry(
    outlet_diameter_m=0.024, outlet_height_m=0.04, pad_diameter_m=0.072, top_diameter_m=0.06
)


def write(folder, study=STUDY, measurements=MEASUREMENTS, model=MODEL):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "study.toml").write_text(study)
    (folder / "measurements.csv").write_text(measurements)
    (folder / "model.toml").write_text(model)
    return folder


def line_of(text: str, needle: str) -> int:
    return next(k for k, line in enumerate(text.splitlines(), 1) if needle in line)


def raises_at(fn, file: str, line: int, field: str) -> StudyError:
    with pytest.raises(StudyError) as info:
        fn()
    e = info.value
    assert e.file.endswith(file), str(e)
    assert (e.line, e.field) == (line, field), str(e)
    assert str(e).startswith(f"{e.file}:{line}: {field}"), str(e)
    return e


# ---------------------------------------------------------------- the seed study
def test_seed_study_has_the_papers_numbers_and_counts():
    study = load_study("seed")
    facts = seed_facts()
    assert [e.id for e in study.experiments] == ["sawdust", "tree_leaves", "mixture"]
    model = load_model(None)
    for e in study.experiments:
        m = facts["materials"][e.id]
        measured = study.measured(e.id)
        assert measured["aor_image_deg"].value == m["aor_image_mean_deg"]
        assert measured["aor_image_deg"].std == m["aor_image_std_deg"]
        assert measured["aor_formula_deg"].value == m["aor_formula_mean_deg"]
        assert measured["aor_formula_deg"].std == m["aor_formula_std_deg"]
        assert (e.outlet_diameter_m, e.outlet_height_m, e.pad_diameter_m, e.sample_mass_kg) == (0.045, 0.15, 0.15, 0.1)
        assert e.seeds == (0, 1, 2)
        # the written radius gives back the paper's EDEM particle count for 100 g
        plan = plan_experiment(e, model, prepare_runs=False)
        assert plan.particle_count == m["sim_particle_count"]
        assert plan.sample_mass_kg == pytest.approx(0.1, rel=1e-12)


def test_a_particle_count_off_the_sample_mass_is_warned_about(tmp_path):
    """particle_count wins over sample_mass_g (study format); where the two disagree by more than 5 %
    the plan says which sample is simulated, since heap height and formula AoR scale with it. The count
    the mass itself gives (31 for the tiny study) is not warned about."""
    from jaxdem.study.simulate import COUNT_MASS_TOLERANCE

    model = load_model(None)
    plain = load_study(write(tmp_path / "a"))
    n = plan_experiment(plain.experiments[0], model, prepare_runs=False).particle_count
    for count, warned in ((n, False), (2 * n, True)):
        study = load_study(write(tmp_path / f"c{count}", STUDY + f"particle_count = {count}\n"))
        plan = plan_experiment(study.experiments[0], model, prepare_runs=False)
        assert plan.particle_count == count
        assert abs(plan.sample_mass_kg / 4e-4 - 1) > COUNT_MASS_TOLERANCE or not warned
        assert any("particle_count" in w for w in plan.warnings) is warned, plan.warnings


# ------------------------------------------------------------------ study parsing
def test_defaults_material_table_and_replicates(tmp_path):
    study = STUDY + textwrap.dedent("""
        [[experiment]]
        id = "custom"
        funnel_outlet_diameter_mm = 30.0
        seeds = [4, 7]
        particle_density_kg_m3 = 500.0
        [experiment.material]
        name = "pellets"
        poisson = 0.3
        shear_modulus_MPa = 2.0
        restitution = 0.4
        static_friction = 0.5
        rolling_friction = 0.05
        jkr_surface_energy_J_m2 = 0.0
        bulk_density_kg_m3 = 300.0

        [[experiment]]
        id = "modified"
        funnel_outlet_diameter_mm = 24.0
        material = { base = "tree_leaves", static_friction = 0.3 }
        """)
    measurements = MEASUREMENTS + "custom,heap_height_mm,0.012,0.001,m\ncustom,mass_on_pad_g,0.0004,,kg\n"
    measurements += "custom,mass_on_pad_g,0.0003,,kg\n"
    s = load_study(write(tmp_path / "s", study, measurements))
    small, custom, modified = s.experiments
    assert small.outlet_height_m == pytest.approx(0.04) and small.seeds == (0, 1)
    assert small.cone_angle_deg == 60.0 and small.particle_density_kg_m3 is None  # documented defaults
    h = s.measured("small")["heap_height_mm"]
    assert (h.value, h.std, h.n_replicates) == (6.0, pytest.approx(math.sqrt(2.0)), 2)  # mean, sample std
    assert s.measured("custom")["heap_height_mm"].value == pytest.approx(12.0)  # m -> mm
    pad = s.measured("custom")["mass_on_pad_g"]
    assert (pad.value, pad.std) == (pytest.approx(0.35), pytest.approx(math.sqrt(0.005)))  # kg -> g
    assert custom.material == "pellets" and custom.material_values["shear_modulus"] == 2e6
    assert custom.seeds == (4, 7) and custom.particle_density_kg_m3 == 500.0
    assert modified.material == "tree_leaves" and modified.material_values == {"static_friction": 0.3}
    assert any("'modified' has no measurements" in w for w in s.warnings)


BAD_STUDIES = [
    # (replace this, with this, field, the line to expect (a needle in the bad text))
    ("seeds = 2", "seeds = 2\nfunnel_diameter_mm = 3", "funnel_diameter_mm", "funnel_diameter_mm"),
    ('id = "small"', 'id = "small"\nwhatever = 1', "whatever", "whatever"),
    (
        "funnel_outlet_diameter_mm = 24.0",
        'funnel_outlet_diameter_mm = "wide"',
        "funnel_outlet_diameter_mm",
        "funnel_outlet_diameter_mm",
    ),
    ("funnel_outlet_diameter_mm = 24.0\n", "", "funnel_outlet_diameter_mm", "[[experiment]]"),
    ('material = "sawdust"', 'material = "oak"', "material", "material ="),
    ('material = "sawdust"', "material = { poisson = 0.3 }", "material.shear_modulus_MPa", "material ="),
    ('material = "sawdust"', 'material = { base = "sawdust", hardness = 2 }', "material.hardness", "material ="),
    ('material = "sawdust"', 'material = { base = "sawdust", poisson = 0.7 }', "material.poisson", "material ="),
    ("pad_diameter_mm = 72.0", "pad_diameter_mm = 20.0", "pad_diameter_mm", "pad_diameter_mm"),
    ("duration_s = 0.2", "duration_s = 0.001", "duration_s", "duration_s"),
    ("seeds = 2", "seeds = 0", "seeds", "seeds"),
    (
        "particle_radius_spread = 0.1",
        "particle_radius_spread = 1.5",
        "particle_radius_spread",
        "particle_radius_spread",
    ),
    ("sample_mass_g = 0.4", "sample_mass_g = -1", "sample_mass_g", "sample_mass_g"),
    ('title = "tiny"', 'title = "tiny"\nauthor = "me"', "author", "author"),
    ("seeds = 2", "seeds = 2\nparticle_density_kg_m3 = 400", None, None),  # valid: control
]


@pytest.mark.parametrize("old, new, field, needle", BAD_STUDIES)
def test_bad_study_names_file_line_and_field(tmp_path, old, new, field, needle):
    text = STUDY.replace(old, new, 1)
    folder = write(tmp_path / "s", text)
    if field is None:
        load_study(folder)
        return
    raises_at(lambda: load_study(folder), "study.toml", line_of(text, needle), field)


def test_duplicate_id_and_empty_study_and_bad_toml(tmp_path):
    text = STUDY + '[[experiment]]\nid = "small"\nfunnel_outlet_diameter_mm = 24.0\n'
    e = raises_at(lambda: load_study(write(tmp_path / "a", text)), "study.toml", len(text.splitlines()) - 1, "id")
    assert "duplicate experiment id 'small' (first at line 15)" in str(e)
    empty = STUDY.split("[[experiment]]")[0]
    raises_at(lambda: load_study(write(tmp_path / "b", empty)), "study.toml", 1, "experiment")
    broken = STUDY.replace("seeds = 2", "seeds = = 2")
    raises_at(lambda: load_study(write(tmp_path / "c", broken)), "study.toml", line_of(broken, "seeds"), "")
    with pytest.raises(StudyError, match="no such study folder"):
        load_study(tmp_path / "missing")


BAD_MEASUREMENTS = [
    ("small,aor_formula_deg,20.0,2.0,deg", "large,aor_formula_deg,20.0,2.0,deg", "experiment"),
    ("small,aor_formula_deg,20.0,2.0,deg", "small,aor_sideways_deg,20.0,2.0,deg", "observable"),
    ("small,aor_formula_deg,20.0,2.0,deg", "small,aor_formula_deg,20.0,2.0,mm", "unit"),
    ("small,aor_formula_deg,20.0,2.0,deg", "small,aor_formula_deg,twenty,2.0,deg", "value"),
    ("small,aor_formula_deg,20.0,2.0,deg", "small,aor_formula_deg,20.0,n/a,deg", "std"),
    ("small,aor_formula_deg,20.0,2.0,deg", "small,aor_formula_deg,20.0,-2,deg", "std"),
    ("small,aor_formula_deg,20.0,2.0,deg", "small,aor_formula_deg,20.0,,deg", "std"),  # no std, one row
    ("small,mass_on_pad_g,0.39,0.01,g", "small,mass_on_pad_g,0.39,0.01,g\nsmall,mass_on_pad_g,0.38,0.01,g", "std"),
    ("small,heap_height_mm,7,,mm", "small,heap_height_mm,7,0.5,mm", "std"),  # replicates mixed with a std
    ("small,heap_height_mm,7,,mm", "small,heap_height_mm,7,,mm,extra", ""),
    ("experiment,observable,value,std,unit", "experiment,observable,value,unit", "std"),
    ("experiment,observable,value,std,unit", "experiment,observable,value,std,unit,lab", "lab"),
]


@pytest.mark.parametrize("old, new, field", BAD_MEASUREMENTS)
def test_bad_measurements_name_file_line_and_field(tmp_path, old, new, field):
    text = MEASUREMENTS.replace(old, new, 1)
    bad_line = new.splitlines()[-1]
    raises_at(
        lambda: load_study(write(tmp_path / "s", measurements=text)), "measurements.csv", line_of(text, bad_line), field
    )


def test_measurements_without_rows_and_comments(tmp_path):
    header = "experiment,observable,value,std,unit\n"
    raises_at(lambda: load_study(write(tmp_path / "a", measurements=header)), "measurements.csv", 1, "")
    raises_at(lambda: load_study(write(tmp_path / "b", measurements="")), "measurements.csv", 1, "")
    commented = "# from the lab book\n\n" + MEASUREMENTS.replace("small,mass", "# small,mass")
    s = load_study(write(tmp_path / "c", measurements=commented))
    assert set(s.measured("small")) == {"aor_formula_deg", "heap_height_mm"}
    assert s.measured("small")["aor_formula_deg"].lines == (4,)


# ------------------------------------------------------------------ model parsing
def test_model_parameters_effects_and_calibration(tmp_path):
    text = textwrap.dedent("""\
        [parameters]
        static_friction = 0.6
        shear_modulus_MPa = 2.0
        [parameters.tree_leaves]
        static_friction = 0.4
        [calibrate]
        static_friction = [0.2, 0.9]
        shear_modulus_MPa = [1, 10]
        [effects.rolling_friction]
        strength = 0.05
        bounds = [0, 0.3]
        [effects.air_drag]
        strength = 0.5
        air_density = 1.1
        [settings]
        dtype = "float64"
        contact_variant = "liggghts"
        """)
    (tmp_path / "model.toml").write_text(text)
    m = load_model(tmp_path / "model.toml")
    assert m.parameters == {"static_friction": 0.6, "shear_modulus": 2e6}
    assert m.base_params("tree_leaves") == {"static_friction": 0.4, "shear_modulus": 2e6}
    assert m.free_parameters() == {
        "static_friction": (0.2, 0.9),
        "shear_modulus": (1e6, 1e7),
        "effects.rolling_friction": (0.0, 0.3),
    }
    assert m.n_calibrated == 3 and m.dtype == "float64"
    assert m.contact_variant == "liggghts" and m.identity()["contact_variant"] == "liggghts"
    assert m.engine_effects() == {"air_drag": {"air_density": 1.1}}
    member = m.member({"static_friction": 0.7, "effects.rolling_friction": 0.1}, label="x")
    assert member == {"params": {"static_friction": 0.7}, "effects": {"rolling_friction": 0.1}, "label": "x"}
    assert set(m.with_effect("cohesion").effects) == {"rolling_friction", "air_drag", "cohesion"}


BAD_MODELS = [
    ("[parameters]\nstiffness = 3\n", "stiffness", "parameters.stiffness"),
    ("[parameters]\nrestitution = 1.5\n", "restitution", "parameters.restitution"),
    ("[calibrate]\nstatic_friction = [0.9, 0.2]\n", "static_friction", "calibrate.static_friction"),
    ("[effects.magnetism]\nstrength = 1\n", "magnetism", "effects.magnetism"),
    ("[effects.cohesion]\nstrength = 0.1\ncolour = 2\n", "colour", "effects.cohesion.colour"),
    ("[effects.cohesion]\nstrength = 0.5\nbounds = [0, 0.3]\n", "strength = 0.5", "effects.cohesion.strength"),
    ('[settings]\nrolling = "sticky"\n', "rolling", "settings.rolling"),
    ('[settings]\ncontact_variant = "edem"\n', "contact_variant", "settings.contact_variant"),
    ('units = "SI"\n', "units", "units"),
    ('plugins = ["no/such/file.py"]\n', "plugins", "plugins"),
]


@pytest.mark.parametrize("text, needle, field", BAD_MODELS)
def test_bad_model_names_file_line_and_field(tmp_path, text, needle, field):
    path = tmp_path / "model.toml"
    path.write_text("# a model\n" + text)
    raises_at(lambda: load_model(path), "model.toml", line_of("# a model\n" + text, needle), field)


# ------------------------------------------------------------------ the catalog
BASE = dict(
    preset("sawdust").best_fit,
    wall_static_friction=0.6,
    wall_rolling_friction=0.1,
    wall_restitution=0.8,
    wall_surface_energy=0.0,
)


@pytest.mark.parametrize("name", list(CATALOG))
def test_every_effect_is_off_at_zero(name):
    out = get_entry(name).apply(BASE, 0.0)
    assert out.params == BASE  # exactly the base parameters
    assert out.radius_spread_offset == 0.0
    for values in out.effects.values():
        assert all(v == 0.0 for v in values.values())


def test_air_drag_force_is_exactly_zero_at_zero_strength():
    effect = get_effect(get_entry("air_drag").engine_effect)
    ctx = BodyContext(
        position=jnp.zeros((3, 3)),
        velocity=jnp.array([[1.0, -2.0, 0.5], [0.0, 0.0, -3.0], [0.0, 0.0, 0.0]]),
        angular_velocity=jnp.ones((3, 3)),
        radius=jnp.full(3, 2e-3),
        mass=jnp.full(3, 1e-5),
        type_id=jnp.zeros(3, int),
        active=jnp.ones(3, bool),
    )
    params = apply_all(BASE, {"air_drag": 0.0}, {"air_drag": {"air_density": 1.2}}).effects["air_drag"]
    force, _ = effect.fn(ctx, effect.resolve(params, jnp.float64))
    assert np.all(np.asarray(force) == 0.0)
    force, _ = effect.fn(ctx, effect.resolve({"drag_coefficient": 0.5}, jnp.float64))
    assert np.all(np.asarray(force)[0] * np.array([1.0, -2.0, 0.5]) < 0)  # and opposes the motion when on


def test_cohesion_is_parametrised_by_the_square_root_of_the_surface_energy():
    entry = get_entry("cohesion")
    bare = dict(BASE, surface_energy=0.0)
    assert entry.apply(bare, 0.3).params["surface_energy"] == pytest.approx(0.09)  # γ = s² from 0
    assert entry.apply(BASE, 0.1).params["surface_energy"] == pytest.approx((math.sqrt(0.12) + 0.1) ** 2)
    # linear in s at 0: the JKR attraction ∝ √γ = √γ_base + s has slope 1 there, also from γ_base = 0
    with pytest.raises(ParameterError, match="below"):
        entry.apply(bare, -0.1)  # would fold back to γ = 0.01
    assert get_entry("rolling_friction").apply(BASE, 0.05).params["rolling_friction"] == pytest.approx(0.17)
    assert get_entry("wall_friction").apply(BASE, -0.2).params["wall_static_friction"] == pytest.approx(0.4)
    traced = {n: e.traced for n, e in CATALOG.items()}
    assert traced == {
        "rolling_friction": True,
        "cohesion": True,
        "air_drag": True,
        "wall_friction": True,
        "size_spread": False,
    }


def test_a_users_plugin_is_a_catalog_candidate(tmp_path):
    plugin = tmp_path / "my_effects.py"
    plugin.write_text(
        textwrap.dedent("""\
        import jax.numpy as jnp
        from jaxdem.effects import register_effect

        @register_effect("test_buoyancy", kind="body", parameters={"fluid_density": 0.0}, replace=True)
        def buoyancy(ctx, p):
            volume = 4.0 / 3.0 * jnp.pi * ctx.radius ** 3
            return (p["fluid_density"] * 9.81 * volume)[:, None] * jnp.array([0.0, 0.0, 1.0]), None
        """)
    )
    (tmp_path / "model.toml").write_text('plugins = ["my_effects.py"]\n[effects.test_buoyancy]\nbounds = [0, 2]\n')
    m = load_model(tmp_path / "model.toml")
    entry = get_entry("test_buoyancy")
    assert entry.traced and entry.target == "effects.test_buoyancy.fluid_density"
    assert entry.apply(BASE, 0.0).effects == {"test_buoyancy": {"fluid_density": 0.0}}
    assert m.free_parameters() == {"effects.test_buoyancy": (0.0, 2.0)}
    assert m.engine_effects() == {"test_buoyancy": {}}


def test_a_plugin_a_model_loads_is_a_default_candidate_with_its_declared_bounds(tmp_path):
    from calibrate.candidates import candidate_bounds, default_candidates
    from calibrate.diagnose import diagnose

    (tmp_path / "bridges.py").write_text(
        textwrap.dedent("""\
        import jax.numpy as jnp
        from jaxdem.effects import register_effect

        @register_effect("test_bridge", kind="pair", parameters={"tension": 0.0}, strength_bounds=(0.0, 0.08),
                         replace=True)
        def bridge(g, c, normal, p):
            return jnp.where(g.in_range, 2 * jnp.pi * g.radius_eff * p["tension"], 0.0) * g.normal, jnp.zeros(3)

        @register_effect("test_unbounded", kind="body", parameters={"push": 0.0}, replace=True)
        def push(ctx, p):
            return p["push"] * jnp.ones_like(ctx.velocity), None
        """)
    )
    (tmp_path / "model.toml").write_text('plugins = ["bridges.py"]\n')
    model = load_model(tmp_path / "model.toml")
    assert model.plugin_effects == ("test_bridge", "test_unbounded")
    assert load_model(tmp_path / "model.toml").plugin_effects == model.plugin_effects  # imported once, still named
    # not switched on, so a diagnosis tries them after the catalog's effects
    assert default_candidates(model) == [*CATALOG, "test_bridge", "test_unbounded"]
    assert candidate_bounds("test_bridge") == (0.0, 0.08)
    assert candidate_bounds("cohesion") == (0.0, 0.5)
    # a plug-in without declared bounds, an unknown name, an effect already on: refused before any run
    # (the optimizer argument is never reached: nothing may simulate)
    with pytest.raises(ParameterError, match="strength_bounds"):
        diagnose(None, model, tmp_path / "d", candidates=["test_unbounded"], optimizer=None)
    with pytest.raises(ParameterError, match="unknown effect 'no_such'"):
        diagnose(None, model, tmp_path / "d", candidates=["no_such"], optimizer=None)
    on = load_model(None).with_effect("air_drag", 0.5, None)
    with pytest.raises(ParameterError, match="already on"):
        diagnose(None, on, tmp_path / "d", candidates=["air_drag"], optimizer=None)
    with pytest.raises(ValueError, match="0 inside"):
        register_effect("test_bad", kind="body", parameters={"s": 0.0}, strength_bounds=(0.1, 1.0))


# ---------------------------------------------------- explicit particles, per-member effects
def test_explicit_particle_specification():
    # unchanged without a specification: the preset's paper count and 100 g
    mat = preset("sawdust")
    p = make_particles(AorConfig(material="sawdust", members=[{}]))
    assert np.array_equal(p.radius, particle_set(mat.components, mat.sample_mass, mat.particle_count).radius)
    # radius given, count derived: the sample mass is kept
    c = AorConfig(material="sawdust", members=[{}], particle_radius_m=2e-3, sample_mass_kg=0.4e-3)
    m1 = mean_particle_mass(mat.components, 2e-3, packing_fraction=0.6, radius_spread=0.1)
    assert m1 == pytest.approx(230 / 0.6 * 4 / 3 * math.pi * 8e-9 * 1.01)
    assert particle_budget(c) == (round(0.4e-3 / m1), 0.4e-3)
    # radius and count given: the radius is kept, the mass follows
    assert particle_budget(AorConfig(material="sawdust", members=[{}], particle_radius_m=2e-3, n_particles=10)) == (
        10,
        pytest.approx(10 * m1),
    )
    custom = AorConfig(
        material="pellets",
        members=[{}],
        particle_radius_m=2e-3,
        sample_mass_kg=1e-3,
        particle_density_kg_m3=800.0,
        material_values=dict(
            poisson=0.3,
            shear_modulus=1e6,
            restitution=0.5,
            static_friction=0.5,
            rolling_friction=0.1,
            surface_energy=0.0,
            bulk_density_kg_m3=400.0,
        ),
    )
    p = make_particles(custom)
    assert (
        p.density == (800.0,) and p.sample_mass == 1e-3 and p.n == round(1e-3 / (800 * 4 / 3 * math.pi * 8e-9 * 1.01))
    )
    with pytest.raises(ParameterError, match="lacks"):
        make_particles(
            AorConfig(material="pellets", members=[{}], particle_radius_m=2e-3, material_values={"poisson": 0.3})
        )
    with pytest.raises(ParameterError, match="one-component"):
        make_particles(AorConfig(material="mixture", members=[{}], particle_density_kg_m3=300.0))


def eight_particles(effects: dict, members: list) -> AorConfig:
    """A run of eight 2 mm sawdust particles in the small funnel, for checks of what prepare() builds."""
    return AorConfig(
        material="sawdust",
        geometry=SMALL_GEOMETRY,
        n_particles=8,
        duration_s=0.2,
        settle_s=0.0,
        particle_radius_m=2e-3,
        effects=effects,
        members=members,
    )


def test_per_member_effect_values_are_batched():
    config = eight_particles(
        {"air_drag": {"air_density": 1.0}},
        [
            {"params": {"shear_modulus": 1e5}, "seed": 0},
            {"params": {"shear_modulus": 1e5}, "seed": 0, "effects": {"air_drag": {"drag_coefficient": 0.4}}},
        ],
    )
    run = prepare(config)
    drag = run.params.effects["air_drag"]
    assert np.asarray(drag["drag_coefficient"]).tolist() == [0.0, 0.4]
    assert np.asarray(drag["air_density"]).tolist() == [1.0, 1.0]
    bad = AorConfig(material="sawdust", members=[{"effects": {"capillary": 1.0}}], n_particles=8)
    with pytest.raises(ParameterError, match="does not enable"):
        prepare(bad)


def test_a_pair_effect_acting_across_gaps_widens_the_neighbour_reach():
    # a bridge that pulls across gaps up to 'bridge_range': pairs farther apart than the neighbour lists'
    # reach beyond contact (attraction_margin) are never evaluated, so the reach must be declared and covered
    @register_effect(
        "test_bridge_reach",
        kind="pair",
        parameters={"tension": 0.0, "bridge_range": 1e-3},
        reach="bridge_range",
        strength_bounds=(0.0, 0.1),
        replace=True,
    )
    def bridge(g, c, normal, p):
        within = g.in_range & (-g.overlap < p["bridge_range"])
        return jnp.where(within, 2 * jnp.pi * g.radius_eff * p["tension"], 0.0) * g.normal, jnp.zeros(3)

    config = eight_particles(
        {"test_bridge_reach": {"tension": 0.01}},
        [
            {"params": {"shear_modulus": 1e5, "surface_energy": 0.0}, "seed": 0},
            {
                "params": {"shear_modulus": 1e5, "surface_energy": 0.0},
                "seed": 0,
                "effects": {"test_bridge_reach": {"bridge_range": 2e-3}},
            },
        ],
    )
    run = prepare(config)
    # the longest member's reach, with the same 1.5x headroom as the JKR attraction's, rounded up to a
    # quarter-octave rung (jaxdem.rungs: nearby reaches share compiled programs)
    assert 1.5 * 2e-3 <= run.sim.model.attraction_margin <= 1.5 * 2e-3 * 2**0.25
    # the Python API: a model whose margin does not cover the reach is refused, naming the fix
    narrow = Simulation(
        dataclasses.replace(run.sim.model, attraction_margin=1e-3), run.particles.radius, run.particles.type_id
    )
    with pytest.raises(ParameterError, match="pair effect reaches 2.000e-03 m"):
        narrow.check_params(run.params)
    with pytest.raises(ValueError, match="reach must name"):
        register_effect("test_bad_reach", kind="body", parameters={"s": 0.0}, reach="s")


def test_size_spread_is_static_and_mass_exact(tmp_path):
    study = load_study(write(tmp_path / "s"))
    model = load_model(tmp_path / "s" / "model.toml").with_effect("size_spread")
    members = [{"label": "a"}, {"label": "b", "effects": {"size_spread": 0.15}}]
    plan = plan_experiment(study.experiments[0], model, members, prepare_runs=False)
    assert [g.config.radius_spread for g in plan.groups] == [pytest.approx(0.1), pytest.approx(0.25)]
    assert [g.folder for g in plan.groups] == ["small/spread0", "small/spread1"]
    a, b = (make_particles(g.config) for g in plan.groups)
    assert a.n == b.n and a.sample_mass == b.sample_mass
    assert a.mass().sum() == pytest.approx(b.mass().sum(), rel=1e-12)
    # same u_i: r_b is an affine function of r_a
    slope, offset = np.polyfit(a.radius, b.radius, 1)
    assert np.max(np.abs(slope * a.radius + offset - b.radius)) < 1e-12
    with pytest.raises(StudyError, match="outside"):
        plan_experiment(study.experiments[0], model, [{"effects": {"size_spread": 0.95}}], prepare_runs=False)
    with pytest.raises(StudyError, match="not in the model"):
        plan_experiment(study.experiments[0], load_model(None), [{"effects": {"cohesion": 0.1}}], prepare_runs=False)


# ---------------------------------------------------------------- scoring
def test_score_z_chi2_and_failures_in_words(tmp_path):
    study_text = STUDY.split("[[experiment]]")[0]
    for k, d in enumerate((24, 28, 32)):
        study_text += f'[[experiment]]\nid = "e{k}"\nfunnel_outlet_diameter_mm = {d}.0\n'
    rows = "experiment,observable,value,std,unit\n" + "".join(f"e{k},aor_image_deg,30,1,deg\n" for k in range(3))
    study = load_study(write(tmp_path / "s", study_text, rows))
    sims = {"e0": [30.0, 30.0], "e1": [32.0, 34.0], "e2": [36.0, 38.0]}
    runs = {
        eid: [
            {
                "member": 0,
                "seed": s,
                "run_dir": None,
                "heap_png": None,
                **{
                    n: (v[s] if n == "aor_image_deg" else None)
                    for n in (
                        "aor_formula_deg",
                        "aor_image_deg",
                        "heap_height_mm",
                        "bulk_density_kg_m3",
                        "discharge_time_s",
                        "mass_on_pad_g",
                    )
                },
            }
            for s in range(2)
        ]
        for eid, v in sims.items()
    }
    result = score(study, runs, n_calibrated=1)
    o = result["experiments"]["e2"]["observables"]["aor_image_deg"]
    assert o["simulated_mean"] == 37.0 and o["simulated_std"] == pytest.approx(math.sqrt(2))
    assert o["z"] == pytest.approx(7.0 / math.sqrt(1 + 2 / 2))
    zs = [result["experiments"][e]["observables"]["aor_image_deg"]["z"] for e in ("e0", "e1", "e2")]
    assert result["chi2"]["total"] == pytest.approx(sum(z * z for z in zs))
    assert result["chi2"]["dof"] == 2 and result["chi2"]["per_observable"]["aor_image_deg"]["dof"] == 3
    text = "\n".join(result["failures"])
    assert "simulated AoR (image) too high by 7° (4.9σ) in 'e2' (outlet 32 mm)" in text
    assert "too high by 3° (2.1σ) in 'e1' (outlet 28 mm)" in text and "'e0'" not in text
    assert "residual rises with outlet" in text
    single = observable_stats(10.0, 1.0, [12.0, None])
    assert (single["n_seeds"], single["simulated_std"], single["z"]) == (1, 0.0, 2.0)


def test_failures_say_why_an_observable_has_no_simulated_value(tmp_path):
    """A missing simulated value is explained from what the runs did give: a funnel that emptied in no
    fill, or (the image angle) a heap under two particle diameters high -- session 21's mixture study
    left one layer of particles on the pad, and the old message blamed the funnel."""
    study_text = STUDY.split("[[experiment]]")[0]
    study_text += '[[experiment]]\nid = "flat"\nfunnel_outlet_diameter_mm = 24.0\n'
    study_text += '[[experiment]]\nid = "arched"\nfunnel_outlet_diameter_mm = 24.0\n'
    rows = "experiment,observable,value,std,unit\n" + "".join(
        f"{e},{o},10,1,{u}\n"
        for e in ("flat", "arched")
        for o, u in (("aor_image_deg", "deg"), ("heap_height_mm", "mm"))
    )
    study = load_study(write(tmp_path / "s", study_text, rows))
    radius_mm = study.experiments[0].particle_radius_m * 1e3

    def run(seed, height, discharge):
        values = dict.fromkeys(("aor_formula_deg", "aor_image_deg", "bulk_density_kg_m3", "mass_on_pad_g"))
        return {"member": 0, "seed": seed, "run_dir": None, "heap_png": None, **values,
                "heap_height_mm": height, "discharge_time_s": discharge}  # fmt: skip

    runs = {
        "flat": [run(s, 1.5 * radius_mm, 0.1) for s in range(2)],
        "arched": [run(s, None, None) for s in range(2)],
    }
    text = "\n".join(score(study, runs, n_calibrated=0)["failures"])
    assert "no simulated AoR (image) in 'flat'" in text and "under two particle diameters" in text
    assert "no simulated AoR (image) in 'arched'" in text and "the funnel did not empty in any fill" in text


# ---------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    root = tmp_path_factory.mktemp("compare")
    folder = write(root / "study")
    out = root / "out"
    rc = main(["compare", str(folder), "--model", str(folder / "model.toml"), "--out", str(out), "--no-progress"])
    assert rc == 0
    return folder, out


def test_compare_writes_json_report_and_consistent_z(compared):
    _, out = compared
    result = json.loads((out / "compare.json").read_text())
    for key in ("experiments", "chi2", "failures", "definitions", "warnings", "study", "model", "versions"):
        assert key in result
    e = result["experiments"]["small"]
    assert e["seeds"] == [0, 1] and e["particle_count"] == 31
    assert set(e["observables"]) == {"aor_formula_deg", "heap_height_mm", "mass_on_pad_g"}
    chi2 = 0.0
    for name, o in e["observables"].items():
        values = [v for v in o["simulated_values"] if v is not None]
        assert values == [v for v in e["simulated"][name] if v is not None]
        mean, std = np.mean(values), np.std(values, ddof=1)
        assert o["simulated_mean"] == pytest.approx(mean) and o["simulated_std"] == pytest.approx(std)
        combined = math.sqrt(o["measured_std"] ** 2 + std**2 / len(values))
        assert o["z"] == pytest.approx((mean - o["measured"]) / combined)
        chi2 += o["z"] ** 2
    assert e["observables"]["heap_height_mm"]["measured_std"] == pytest.approx(math.sqrt(2))  # replicates
    assert result["chi2"]["total"] == pytest.approx(chi2) and result["chi2"]["dof"] == 3
    # every particle is on the pad or lost: the simulated mass on the pad is at most the sample
    assert all(0 < v <= 0.4 + 1e-9 for v in e["simulated"]["mass_on_pad_g"])
    report = (out / "report.md").read_text()
    assert "χ²/dof" in report and "![parity](parity.png)" in report and "heaps/small.png" in report
    for name in ("parity.png", "residuals.png", "heaps/small.png", "runs/small/result.json"):
        assert (out / name).stat().st_size > 0, name


def test_compare_refuses_an_existing_comparison_and_bad_input(compared, tmp_path, capsys):
    folder, out = compared
    assert main(["compare", str(folder), "--out", str(out), "--no-progress"]) == 2
    assert "already holds a comparison" in capsys.readouterr().err
    bad = write(tmp_path / "bad", measurements=MEASUREMENTS.replace("deg\n", "degrees F\n", 1))
    assert main(["compare", str(bad), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "measurements.csv:2: unit: unit 'degrees F' is not allowed" in err
    assert not (tmp_path / "o").exists()  # refused before anything ran


def test_the_model_files_contact_variant_reaches_every_run(tmp_path):
    """``[settings] contact_variant`` is static: it is in every run's configuration, hence in its cache key."""
    import dataclasses

    from jaxdem.contact.law import CONTACT_VARIANTS
    from jaxdem.study import modelspec

    assert modelspec.CONTACT_VARIANTS == CONTACT_VARIANTS  # the literal copy stays in step with the library
    study = load_study(write(tmp_path / "s"))
    model = dataclasses.replace(load_model(tmp_path / "s" / "model.toml"), contact_variant="liggghts")
    plan = plan_experiment(study.experiments[0], model, [{"label": "a"}], prepare_runs=False)
    assert [g.config.contact_variant for g in plan.groups] == ["liggghts"]
    plain = plan_experiment(study.experiments[0], load_model(None), [{"label": "a"}], prepare_runs=False)
    assert plain.groups[0].config.contact_variant == "jaxdem"
    assert plain.groups[0].config.key() != plan.groups[0].config.key()


def test_effect_bounds_are_kept_where_every_experiments_parameters_are_valid(tmp_path):
    """A strength is an offset from each experiment's base: the catalog's rolling-friction bound -0.1 would
    run the tree-leaves preset's mu_r = 0.07 to -0.03 (a new study's diagnosis stopped there after five
    minutes of runs). from_study raises the lower bound to -0.07 -- silently for a diagnosis candidate,
    with a warning for bounds the user gave -- and refuses bounds that lie wholly below it."""
    from calibrate.config import ConfirmConfig, OptimizerConfig
    from calibrate.problem import from_study

    study = load_study(write(tmp_path / "s", study=STUDY.replace('material = "sawdust"', 'material = "tree_leaves"')))
    opt, conf = OptimizerConfig(starts=1, seeds=1), ConfirmConfig(1, 1)
    problem = from_study(study, load_model(None), opt, conf, extra_effects=[("rolling_friction", (-0.1, 0.3))])
    assert problem.space.names == ("effects.rolling_friction",)
    assert problem.space.lower == (pytest.approx(-0.07),) and problem.space.upper == (0.3,)
    user = load_model(None).with_effect("rolling_friction", 0.0, (-0.1, 0.3))
    with pytest.warns(UserWarning, match="raised to -0.07"):
        assert from_study(study, user, opt, conf).space.lower == (pytest.approx(-0.07),)
    with pytest.raises(ParameterError, match="lie below"):
        from_study(study, load_model(None), opt, conf, extra_effects=[("rolling_friction", (-0.3, -0.1))])
    # cohesion's floor is -sqrt(gamma_base) = -0.316 for the preset's 0.1 J/m^2: (0, 0.5) is untouched
    cohesion = from_study(study, load_model(None), opt, conf, extra_effects=[("cohesion", (0.0, 0.5))])
    assert cohesion.space.lower == (0.0,)
