"""The hidden-effect proof at small scale, end to end with the engine (slow: run with ``-m slow``).

Two shipped designs of four experiments of 100-180 particles and 0.6 s
(``small_air_drag``: tree-leaf fragments with air drag C_d = 8 hidden;
``small_control``: the same experiments, no hidden effect) go through the
user's workflow (:func:`calibrate.proof.prove_design`: synthesize, compare,
diagnose, add the verdict, calibrate) and are scored against the answer key
only at the end. The checks are the issue's targets:

(a) compare flags the misfit: chi²/dof above 5;
(b) diagnose ranks the hidden effect first and recommends it;
(c) after adding it, calibration brings chi²/dof below 1.5 and recovers the
    hidden strength within 2 of its reported (Laplace) std;
(d) on the control, diagnose says ``none``.

Each is a statistical statement about one noise realisation (the designs' fixed
noise seeds), so a failure here is a real failure of the method at this scale,
not flakiness: the seeds never change between runs.
"""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def proofs(tmp_path_factory):
    from calibrate.config import OptimizerConfig
    from calibrate.proof import prove_design

    root = tmp_path_factory.mktemp("proof")
    optimizer = OptimizerConfig()
    return {
        name: prove_design(name, root / name, optimizer=optimizer, progress=False)
        for name in ("small_air_drag", "small_control")
    }


def test_compare_flags_the_hidden_effect(proofs):
    row = proofs["small_air_drag"]
    assert row["compare_chi2_dof"] > 5.0, row["compare_chi2_dof"]
    assert row["compare_failures"], "no failure listed in words"


def test_diagnose_ranks_the_hidden_effect_first(proofs):
    row = proofs["small_air_drag"]
    assert row["ranking"][0]["effect"] == "air_drag", row["ranking"]
    assert row["verdict"] == "air_drag"


def test_adding_it_brings_chi2_near_one_and_recovers_the_strength(proofs):
    row = proofs["small_air_drag"]
    assert row["chi2_dof_after"] < 1.5, row
    assert row["checks"]["strength_within_2_sigma"], (row["recovered"], row["recovered_std"], row["truth"])


def test_no_false_alarm_on_the_control(proofs):
    row = proofs["small_control"]
    assert row["hidden"] == {}
    assert row["verdict"] == "none", row["ranking"]
