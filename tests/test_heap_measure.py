"""Heap measurements: both angle-of-repose readings on synthetic cones of known angle,
the silhouette, profile, density, rest criterion, on-pad mask and the plots."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from jaxdem.errors import ParameterError
from jaxdem.funnel import measure as M
from jaxdem.funnel.geometry import FunnelGeometry
from jaxdem.funnel.plots import plot_heap, plot_profile

BASE_R = 0.075  # cone base radius = pad radius of the paper (150 mm pad)
PARTICLE_R = 0.0025


@pytest.fixture(scope="module")
def cones():
    return {a: M.synthetic_cone(a, BASE_R, PARTICLE_R, seed=int(a)) for a in (30.0, 35.0, 40.0)}


def test_aor_formula_by_hand():
    # atan(0.05 / 0.075) = 33.690067525979785 deg (computed by hand / calculator); exact to 1e-12
    assert M.aor_formula(0.05, 0.15) == pytest.approx(33.690067525979785, rel=1e-12)
    assert M.aor_formula(0.075, 0.15) == pytest.approx(45.0, rel=1e-12)
    with pytest.raises(ParameterError, match="pad_diameter_m"):
        M.aor_formula(0.05, 0.0)
    with pytest.raises(ParameterError, match="heap_height_m"):
        M.aor_formula(-0.01, 0.15)


@pytest.mark.parametrize("angle", [30.0, 35.0, 40.0])
def test_synthetic_cone_reads_its_angle_by_both_methods(cones, angle):
    # Tolerance 1 deg (the brief's). Expected errors are smaller: the formula reads
    # low by the apex sphere's offset r (1/cos - 1) below the apex (0.2-0.35 deg
    # here), the image by the random gaps between surface spheres (~0.3 deg).
    pos, rad = cones[angle]
    geometry = FunnelGeometry(pad_diameter_m=2 * BASE_R)  # pad diameter = cone base diameter
    active = np.ones(len(rad), dtype=bool)
    met = M.heap_metrics(pos, rad, np.full(len(rad), 1e-4), active, geometry)
    assert met["aor_formula_deg"] == pytest.approx(angle, abs=1.0)
    assert met["aor_image_deg"] == pytest.approx(angle, abs=1.0)
    assert met["aor_image_std_deg"] < 1.0
    assert len(met["aor_image_flanks_deg"]) == 16 and all(np.isfinite(met["aor_image_flanks_deg"]))
    # the heap height is the apex sphere's top, exactly as constructed (1e-9 m)
    h_expected = BASE_R * math.tan(math.radians(angle)) - PARTICLE_R * (1 / math.cos(math.radians(angle)) - 1)
    assert met["heap_height_m"] == pytest.approx(h_expected, abs=1e-9)
    json.dumps(met)  # everything JSON-serialisable
    for key in (
        "aor_formula_deg",
        "aor_image_deg",
        "aor_image_std_deg",
        "heap_height_m",
        "bulk_density_kg_m3",
        "n_on_pad",
        "mass_on_pad_kg",
        "profile_r_m",
        "profile_h_m",
    ):
        assert key in met


def test_profile_and_bulk_density_on_a_cone(cones):
    angle = 35.0
    pos, rad = cones[angle]
    on = np.ones(len(rad), dtype=bool)
    r_b, h_b = M.radial_profile(pos, rad, on, BASE_R, 30)
    cone = BASE_R * math.tan(math.radians(angle)) - r_b * math.tan(math.radians(angle))
    # all spheres lie inside the cone: the surface never rises above it (1e-12 m)
    assert np.all(h_b <= cone + 1e-12)
    # on the flank the surface is within one particle radius below the cone
    flank = (r_b > 0.1 * BASE_R) & (r_b < 0.85 * BASE_R)
    assert np.all(cone[flank] - h_b[flank] < PARTICLE_R)
    # volume under h(r) within 5 % of the cone volume (the envelope is the cone, up to gaps)
    mass = np.full(len(rad), 2e-5)
    rho, vol = M.heap_bulk_density(mass, on, r_b, h_b, BASE_R)
    v_cone = math.pi * BASE_R**2 * BASE_R * math.tan(math.radians(angle)) / 3
    assert vol == pytest.approx(v_cone, rel=0.05)
    assert rho == pytest.approx(mass.sum() / vol, rel=1e-12)


def test_silhouette_of_one_sphere_is_a_disc():
    # pixel = r / 12: the digitised disc area is within 3 % of pi r^2 (Gauss circle
    # error ~ perimeter * pixel / area ~ 1 / 12 at worst, in practice < 1 %)
    r, pixel = 0.003, 0.00025
    pos = np.array([[0.01, -0.02, 0.05]])
    img, frame = M.silhouette(pos, [r], [True], 0.0, pixel)
    area = img.sum() * pixel**2
    assert area == pytest.approx(math.pi * r * r, rel=0.03)
    rows, cols = np.nonzero(img)
    assert frame.col_to_s(cols).mean() == pytest.approx(0.01, abs=pixel)  # s = x at azimuth 0
    assert frame.row_to_z(rows).mean() == pytest.approx(0.05, abs=pixel)
    img90, frame90 = M.silhouette(pos, [r], [True], math.pi / 2, pixel)
    assert frame90.col_to_s(np.nonzero(img90)[1]).mean() == pytest.approx(-0.02, abs=pixel)  # s = y
    with pytest.raises(ParameterError, match="pixel_m"):
        M.silhouette(pos, [r], [True], 0.0, 0.0)


def test_heap_height_ignores_a_particle_perched_off_axis(cones):
    pos, rad = cones[35.0]
    on = np.ones(len(rad), dtype=bool)
    h0 = M.heap_height(pos, rad, on)
    top = pos[:, 2].max() + PARTICLE_R
    # a stray particle half a radius above the apex top, 1.2 radii off the axis
    stray = np.array([[1.2 * PARTICLE_R, 0.0, top + 0.5 * PARTICLE_R]])
    pos2, rad2 = np.vstack([pos, stray]), np.append(rad, PARTICLE_R)
    h1 = M.heap_height(pos2, rad2, np.ones(len(rad2), dtype=bool))
    assert (pos2[:, 2] + rad2).max() - top > PARTICLE_R  # the raw maximum jumps by > r
    assert h1 == pytest.approx(h0, abs=0.05 * PARTICLE_R)  # the median over sectors does not
    assert M.heap_height(pos, rad, np.zeros(len(rad), dtype=bool)) == 0.0


def test_on_pad_mask():
    g = FunnelGeometry()
    r = np.full(6, 0.003)
    pos = np.array(
        [
            [0.0, 0.0, 0.003],  # on the pad
            [0.0, 0.0, 0.2],  # still in the funnel (above the outlet)
            [0.08, 0.0, 0.003],  # beyond the rim by more than its radius
            [0.077, 0.0, 0.003],  # overhanging the rim, centre within rim + r
            [0.0, 0.0, -0.01],  # fallen below the pad
            [0.01, 0.0, 0.003],  # removed
        ]
    )
    active = np.array([True, True, True, True, True, False])
    np.testing.assert_array_equal(M.on_pad_mask(pos, r, active, g), [True, False, False, True, False, False])


def test_at_rest_by_hand():
    # E = 1/2 * 1 * 1^2 + 1/2 * (2/5 * 1 * 0.01^2) * 10^2 = 0.502 J; m g d = 9.81 * 0.02 J
    v = np.array([[1.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    w = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 0.0]])
    rest, ratio = M.at_rest(v, w, [1.0, 1.0], [0.01, 0.01], [True, False])  # inactive one ignored
    assert ratio == pytest.approx(0.502 / (9.81 * 0.02), rel=1e-12)
    assert not rest
    rest, ratio = M.at_rest(np.zeros((2, 3)), np.zeros((2, 3)), [1.0, 1.0], [0.01, 0.01], [True, True])
    assert rest and ratio == 0.0


def test_aor_image_rejects_a_bad_window(cones):
    pos, rad = cones[30.0]
    with pytest.raises(ParameterError, match="window"):
        M.aor_image(pos, rad, np.ones(len(rad), bool), BASE_R, window=(0.8, 0.2))


def test_plots_are_written(cones, tmp_path):
    pos, rad = cones[35.0]
    g = FunnelGeometry()
    active = np.ones(len(rad), dtype=bool)
    met = M.heap_metrics(pos, rad, np.full(len(rad), 1e-4), active, g, n_azimuths=4)
    on = M.on_pad_mask(pos, rad, active, g)
    paths = (plot_heap(tmp_path / "heap.png", pos, rad, on, met, g), plot_profile(tmp_path / "profile.png", met, g))
    for path in paths:
        with open(path, "rb") as fh:
            data = fh.read()
        assert len(data) > 10_000 and data[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_plug_hanging_in_an_arched_outlet_is_not_heap():
    """An arched funnel leaves particles hanging just below the outlet over a nearly empty pad.

    Counted as heap they read as a heap of the outlet's height; only particles linked to the pad
    by a chain of gaps below one radius are heap. Exact: the answer is a set of indices.
    """
    g = FunnelGeometry()
    r = 0.003
    z_out = g.outlet_z_m
    heap = [[0.0, 0.0, r], [2 * r, 0.0, r], [r, 0.0, r + 2 * r * 0.866]]  # a small touching pile
    plug = [[0.0, 0.0, z_out - r], [2 * r, 0.0, z_out - r]]  # touching each other, far from the pile
    stray = [[0.03, 0.0, 3.5 * r]]  # airborne: its gap to the pad is 2.5 r
    pos = np.array(heap + plug + stray)
    rad = np.full(len(pos), r)
    on = M.on_pad_mask(pos, rad, np.ones(len(pos), bool), g)
    np.testing.assert_array_equal(on, [True, True, True, False, False, False])
    met = M.heap_metrics(pos, rad, np.full(len(pos), 1e-4), np.ones(len(pos), bool), g, n_azimuths=4)
    assert met["n_on_pad"] == 3
    alone = M.heap_height(pos[:3], rad[:3], np.ones(3, bool))  # the pile without plug and stray
    assert met["heap_height_m"] == pytest.approx(alone, rel=1e-12)
    assert met["heap_height_m"] < 4 * r
