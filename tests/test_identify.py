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
    no Gaussian std; a valley is closed on both sides and its std is a quarter of the allowed width; a
    point 10 above the minimum is allowed when the two chi² have errors of 4 (4 + 2*sqrt(32) = 15.3) and
    ruled out when they are exact; a run without a value is never allowed and closes nothing."""
    from calibrate.slices import slice_summary

    plateau = slice_summary([0.268, -0.06, 0.02, 0.1, 0.18, 0.26], [30, 120, 118, 46, 46, 31], [0, 0, 0, 0, 0, 0])
    assert plateau["values"][0] == -0.06 and plateau["best"] == 0.268
    assert plateau["allowed"] == [False, False, False, False, True, True] and plateau["interval"] == [0.26, 0.268]
    assert plateau["closed_below"] and not plateau["closed_above"] and plateau["std"] is None
    valley = slice_summary([0.0, 1.0, 2.0, 3.0, 4.0], [50.0, 12.0, 10.0, 13.0, 60.0], [0.0] * 5)
    assert valley["interval"] == [1.0, 3.0] and valley["closed_below"] and valley["closed_above"]
    assert valley["std"] == pytest.approx(0.5, rel=1e-12)
    noisy = slice_summary([0.0, 1.0], [10.0, 20.0], [4.0, 4.0])
    assert noisy["allowed"] == [True, True] and not noisy["closed_above"] and noisy["std"] is None
    exact = slice_summary([0.0, 1.0], [10.0, 20.0], [0.0, 0.0])
    assert exact["allowed"] == [True, False] and exact["closed_above"]
    missing = slice_summary([0.0, 1.0, 2.0], [np.inf, 5.0, 6.0], [0.0, 0.0, 0.0])
    assert missing["allowed"] == [False, True, True] and not missing["closed_below"]
    with pytest.raises(ValueError, match="finite"):
        slice_summary([0.0], [np.nan], [0.0])


def test_a_closed_slice_replaces_the_prior_std_and_an_open_one_says_so():
    """calibrate.study_job._use_slices: a scan closed on both sides gives the parameter its std (and its
    'constrained' from it); an open one leaves the prior's std and names the reason in param_std_source."""
    from calibrate.study_job import _use_slices

    ident = {
        "param_std": {"a": 0.1155, "b": 0.1155, "c": 0.01},
        "prior_std": {"a": 0.1155, "b": 0.1155, "c": 0.05},
        "constrained": {"a": 0.0, "b": 0.0, "c": 0.8},
        "slices": {"a": {"std": 0.02}, "b": {"std": None}},
    }
    _use_slices(ident)
    assert ident["param_std"] == {"a": 0.02, "b": 0.1155, "c": 0.01}
    assert ident["constrained"]["a"] == pytest.approx(1 - 0.02 / 0.1155, rel=1e-12)
    assert ident["param_std_source"]["a"] == "chi2 slice" and ident["param_std_source"]["c"] == "laplace"
    assert ident["param_std_source"]["b"].startswith("prior")
