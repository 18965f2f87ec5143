"""Identifiability (calibrate.identify) on a linear model with a known answer.

The observable is exactly linear in the parameters, so the local weighted fit must recover the
slopes to round-off (tolerance 1e-9 relative), and the Laplace std must equal the closed form
1 / sqrt(a²/σ² + 12/range²) for one parameter -- with σ the measurement std alone, or the combined
std sqrt(σ_meas² + s²/n) when the number of seeds is given (s: the pooled fill-to-fill spread).
"""

import math

import numpy as np
import pytest

from calibrate.config import Target
from calibrate.identify import identifiability, simulation_std


def _history(slope, s, thetas, keys=("aor",)):
    return [
        {
            "theta": [t],
            "loss": (slope * t - 30.0) ** 2,
            "observables": {k: 10.0 + slope * t for k in keys},
            "observables_std": {k: s for k in keys},
        }
        for t in thetas
    ]


def test_linear_jacobian_and_laplace_std_match_closed_form():
    slope, s, lo, hi = 40.0, 3.0, 0.2, 0.8
    history = _history(slope, s, np.linspace(0.4, 0.6, 7))
    target = Target("aor", 30.0, 0.9)
    for n_seeds, sigma in ((None, 0.9), (2, math.sqrt(0.9**2 + s**2 / 2))):
        out = identifiability(history, ["mu"], [target], [0.5], [lo], [hi], n_seeds=n_seeds)
        assert out["jacobian"][0][0] == pytest.approx(slope, rel=1e-9)
        expected = 1.0 / math.sqrt(slope**2 / sigma**2 + 12.0 / (hi - lo) ** 2)
        assert out["param_std"]["mu"] == pytest.approx(expected, rel=1e-9)
        assert out["target_std"]["aor"] == pytest.approx(sigma, rel=1e-12)


def test_simulation_noise_widens_the_uncertainty():
    history = _history(40.0, 3.0, np.linspace(0.4, 0.6, 7))
    target = Target("aor", 30.0, 0.9)
    narrow = identifiability(history, ["mu"], [target], [0.5], [0.2], [0.8])["param_std"]["mu"]
    wide = identifiability(history, ["mu"], [target], [0.5], [0.2], [0.8], n_seeds=2)["param_std"]["mu"]
    assert wide > 2.0 * narrow  # sqrt(0.81 + 4.5) / 0.9 = 2.56 while the prior is negligible


def test_simulation_std_pools_variances_and_skips_missing():
    history = _history(1.0, 2.0, [0.5, 0.5]) + _history(1.0, float("nan"), [0.5])
    history[1]["observables_std"]["aor"] = 4.0
    # equal weights at the same point: sqrt((4 + 16) / 2); the NaN entry (one seed) is left out
    assert simulation_std(history, ["aor"], [0.5], [0.0], [1.0])[0] == pytest.approx(math.sqrt(10.0))
    assert math.isnan(simulation_std(_history(1.0, float("nan"), [0.5]), ["aor"], [0.5], [0.0], [1.0])[0])


def test_noisy_slopes_do_not_inflate_the_fisher_information():
    """Slopes fitted to noisy runs: E[ĉ²] = c² + Var ĉ, so the plain Fisher term over-reads the truth;
    ĉ² minus the fit's own slope variance is unbiased. Monte Carlo, 4000 fits of 6 points (slope 2,
    noise 1): the corrected mean is within 0.4 of c² = 4 (about 5 standard errors of the mean), the
    plain one near 4 + 1/0.7 = 5.43. A slope that is pure noise gets zero information after the
    positive semi-definite projection, not a negative one."""
    from calibrate.identify import corrected_fisher, weighted_slopes

    rng = np.random.default_rng(11)
    theta = np.linspace(-0.5, 0.5, 6)
    A = np.stack([np.ones_like(theta), theta], axis=1)
    plain, corrected = [], []
    for _ in range(4000):
        y = 3.0 + 2.0 * theta + rng.normal(size=theta.size)
        coef, cov = weighted_slopes(A, y, np.ones_like(theta))
        plain.append(coef[1] ** 2)
        corrected.append(coef[1] ** 2 - cov[1, 1])
    assert np.mean(corrected) == pytest.approx(4.0, abs=0.4)
    assert np.mean(plain) == pytest.approx(4.0 + 1.0 / np.sum(theta**2), abs=0.4)
    # exact data: no correction
    coef, cov = weighted_slopes(A, 3.0 + 2.0 * theta, np.ones_like(theta))
    assert np.allclose(cov, 0.0, atol=1e-20) and coef[1] == pytest.approx(2.0, rel=1e-12)
    assert corrected_fisher(np.array([[0.1]]), np.array([[[0.5]]]), np.array([1.0]))[0, 0] == 0.0


def test_identifiability_reports_slope_errors_and_the_wider_std():
    rng = np.random.default_rng(3)
    history = _history(40.0, 3.0, np.linspace(0.4, 0.6, 7))
    for h in history:
        h["observables"]["aor"] += rng.normal(scale=2.0)
    out = identifiability(history, ["mu"], [Target("aor", 30.0, 0.9)], [0.5], [0.2], [0.8])
    assert out["jacobian_std"][0][0] > 0
    assert out["fisher"][0][0] < out["fisher_uncorrected"][0][0]
    plain = 1.0 / math.sqrt(out["fisher_uncorrected"][0][0] + 12.0 / 0.6**2)
    assert out["param_std"]["mu"] > plain


def test_chi2_slice_allows_what_the_noise_cannot_rule_out():
    """calibrate.slices.slice_summary on hand-made scans (chi² values exact, so the tests are exact):
    a saturating effect (chi² 120 at the low end, a plateau of 30-46 above) is closed below only and gets
    no Gaussian std; a valley is closed on both sides and its std is a quarter of the allowed width widened
    by half the gap to the first ruled-out value on each side ((2 + 0.5 + 0.5) / 4; a valley one point wide
    gets (0 + 0.5 + 1) / 4, not 0); a point 10 above the minimum is allowed when the two chi² have errors of 4
    (4 + 2*sqrt(32) = 15.3) and ruled out when they are exact; a run without a value is never allowed and
    closes nothing; the calibrated point (given by its position before sorting) is ruled out or not."""
    from calibrate.slices import slice_summary

    plateau = slice_summary([0.268, -0.06, 0.02, 0.1, 0.18, 0.26], [30, 120, 118, 46, 46, 31], [0, 0, 0, 0, 0, 0])
    assert plateau["values"][0] == -0.06 and plateau["best"] == 0.268
    assert plateau["allowed"] == [False, False, False, False, True, True] and plateau["interval"] == [0.26, 0.268]
    assert plateau["closed_below"] and not plateau["closed_above"] and plateau["std"] is None
    valley = slice_summary([0.0, 1.0, 2.0, 3.0, 4.0], [50.0, 12.0, 10.0, 13.0, 60.0], [0.0] * 5)
    assert valley["interval"] == [1.0, 3.0] and valley["closed_below"] and valley["closed_above"]
    assert valley["std"] == pytest.approx(0.75, rel=1e-12)
    narrow = slice_summary([0.0, 1.0, 3.0], [50.0, 10.0, 60.0], [0.0] * 3)
    assert narrow["interval"] == [1.0, 1.0] and narrow["std"] == pytest.approx(1.5 / 4, rel=1e-12)
    assert "theta_allowed" not in narrow  # no theta_index: no statement about theta
    fit_at_edge = slice_summary([3.0, 0.0, 1.0], [60.0, 50.0, 10.0], [0.0] * 3, theta_index=0)
    assert fit_at_edge["theta_chi2"] == 60.0 and fit_at_edge["theta_allowed"] is False
    assert slice_summary([1.0, 0.0, 3.0], [10.0, 50.0, 60.0], [0.0] * 3, theta_index=0)["theta_allowed"]
    noisy = slice_summary([0.0, 1.0], [10.0, 20.0], [4.0, 4.0])
    assert noisy["allowed"] == [True, True] and not noisy["closed_above"] and noisy["std"] is None
    exact = slice_summary([0.0, 1.0], [10.0, 20.0], [0.0, 0.0])
    assert exact["allowed"] == [True, False] and exact["closed_above"]
    missing = slice_summary([0.0, 1.0, 2.0], [np.inf, 5.0, 6.0], [0.0, 0.0, 0.0])
    assert missing["allowed"] == [False, True, True] and not missing["closed_below"]
    with pytest.raises(ValueError, match="finite"):
        slice_summary([0.0], [np.nan], [0.0])


def test_a_closed_slice_replaces_the_prior_std_and_an_open_one_says_so():
    """calibrate.study_job._use_slices: for a parameter the Laplace std says nothing of ('free': left at its
    prior, or moved by its scan) a scan closed on both sides gives its std (and its 'constrained'), an open
    one the prior's std, named in param_std_source; for a parameter scanned only because the model misfits,
    a closed scan replaces the Laplace std only where it is wider, and an open one changes nothing."""
    from calibrate.study_job import _use_slices

    ident = {
        "param_std": {"a": 0.1155, "b": 0.1155, "c": 0.01, "d": 0.01, "e": 0.03, "m": 0.01},
        "prior_std": {"a": 0.1155, "b": 0.1155, "c": 0.05, "d": 0.05, "e": 0.05, "m": 0.2},
        "constrained": {"a": 0.0, "b": 0.0, "c": 0.8, "d": 0.8, "e": 0.4, "m": 0.95},
        "slices": {"a": {"std": 0.02}, "b": {"std": None}, "d": {"std": 0.04}, "e": {"std": 0.02}, "m": {"std": None}},
    }
    _use_slices(ident, free={"a", "b", "m"})
    assert ident["param_std"] == {"a": 0.02, "b": 0.1155, "c": 0.01, "d": 0.04, "e": 0.03, "m": 0.2}
    assert ident["constrained"]["a"] == pytest.approx(1 - 0.02 / 0.1155, rel=1e-12) and ident["constrained"]["m"] == 0
    source = ident["param_std_source"]
    assert source["a"] == source["d"] == "chi2 slice" and source["c"] == source["e"] == "laplace"
    assert source["b"].startswith("prior") and source["m"].startswith("prior")


def test_stds_of_a_model_that_misfits_are_widened_by_the_pdg_scale_factor():
    """calibrate.study_job._scale_for_misfit: chi²/dof 4 doubles every std the data give (Laplace or a scan)
    and leaves a prior's alone; chi²/dof below 1 narrows nothing. Exact arithmetic."""
    from calibrate.study_job import _scale_for_misfit

    def ident():
        return {
            "param_std": {"a": 0.1, "b": 0.2, "c": 0.3},
            "param_std_source": {"a": "laplace", "b": "chi2 slice", "c": "prior (the chi2 slice is open)"},
        }

    wide = ident()
    _scale_for_misfit(wide, 4.0)
    assert wide["param_std"] == pytest.approx({"a": 0.2, "b": 0.4, "c": 0.3}, rel=1e-12)
    assert wide["misfit_scale"] == 2.0 and wide["param_std_unscaled"] == ident()["param_std"]
    good = ident()
    _scale_for_misfit(good, 0.5)
    assert good["param_std"] == ident()["param_std"] and good["misfit_scale"] == 1.0


def test_a_scan_is_refined_around_its_best_value_and_its_valley_vertex_found():
    """calibrate.slices: refine_values puts quarters of the gaps to the best value's neighbours (one side only
    at a bound); valley_vertex is the vertex of an exact parabola (chi² = 10 + 40 (v - 0.3)²) sampled on a
    grid, where the best grid value is 0.25; ruled_out_point names the scan that rules out the calibrated
    point by the most chi², or None."""
    from calibrate.slices import refine_values, ruled_out_point, slice_summary, valley_vertex

    interior = {"values": [0.0, 0.25, 0.5, 0.75, 1.0], "best": 0.5}
    assert refine_values(interior, 0.0, 1.0) == pytest.approx([0.4375, 0.375, 0.3125, 0.5625, 0.625, 0.6875])
    assert refine_values({"values": [0.0, 0.25, 0.5], "best": 0.0}, 0.0, 1.0) == pytest.approx([0.0625, 0.125, 0.1875])
    v = np.linspace(0.0, 1.0, 9)
    parabola = slice_summary(v, 10.0 + 40.0 * (v - 0.3) ** 2, np.zeros(9))
    assert parabola["best"] == 0.25 and valley_vertex(parabola) == pytest.approx(0.3, abs=1e-9)
    slices = {
        "x": {"theta_allowed": False, "theta_chi2": 30.0, "chi2": [30.0, 12.0]},
        "y": {"theta_allowed": False, "theta_chi2": 50.0, "chi2": [50.0, 40.0]},
        "z": {"theta_allowed": True, "theta_chi2": 90.0, "chi2": [90.0, 10.0]},
    }
    assert ruled_out_point(slices) == "x" and ruled_out_point({"z": slices["z"]}) is None
