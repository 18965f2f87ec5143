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
