"""The gradient-free baseline's bookkeeping: which evaluations count as reaching the tolerance, and the
side-by-side experiment that confirms those hits over fresh fills."""

import importlib.util
import json
from pathlib import Path

import pytest
from test_calibrate import TINY

from calibrate.baseline import cost_to_tolerance, first_hits
from calibrate.config import load_config
from calibrate.problem import from_config

ROOT = Path(__file__).parent.parent

# the calibration tests' tiny job (60 particles, 0.25 s), with an image target beside the formula one and
# one iteration (the experiment's gradient job need not step to show its bookkeeping)
CONFIG = TINY.replace(
    "aor_formula_deg = { value = 30.0, std = 2.0 }\n",
    "aor_formula_deg = { value = 30.0, std = 2.0 }\naor_image_deg = { value = 31.0, std = 1.0 }\n",
).replace("iterations = 2", "iterations = 1")


def _problem(tmp_path, text=CONFIG):
    path = tmp_path / "cal.toml"
    path.write_text(text)
    return from_config(load_config(path)), path


def _ev(cost, theta, formula, image):
    return {"particle_steps": cost, "theta": theta, "observables": {"aor_formula_deg": formula, "aor_image_deg": image}}


def test_first_hits_need_every_target_within_its_std_in_cost_order_and_once_per_point(tmp_path):
    """Exact selection rules (no tolerance: bookkeeping). A point with one target just outside its std
    (image 32.01 against 31 +- 1) is no hit; a point evaluated twice (a CMA-ES population or a
    backtracking start) counts once; the history need not be in cost order."""
    problem, _ = _problem(tmp_path)
    evaluations = [
        _ev(300, [0.5, 0.1], 31.9, 30.5),  # hit (formula 1.9 from 30 within 2, image within 1)
        _ev(100, [0.4, 0.1], 30.0, 32.01),  # image outside: not a hit
        _ev(200, [0.6, 0.2], 28.5, 31.0),  # hit, the cheapest
        _ev(400, [0.6, 0.2], 29.0, 31.0),  # the same point again: not a second hit
        _ev(500, [0.7, 0.2], float("nan"), 31.0),  # a missing observable is never within tolerance
        _ev(600, [0.3, 0.25], 30.1, 30.9),
    ]
    hits = first_hits(problem, evaluations, 5)
    assert [h["particle_steps"] for h in hits] == [200, 300, 600]
    assert [h["particle_steps"] for h in first_hits(problem, evaluations, 2)] == [200, 300]
    assert cost_to_tolerance(problem, evaluations) == 200.0
    assert cost_to_tolerance(problem, evaluations[1:2]) is None


@pytest.mark.slow
def test_side_by_side_experiment_confirms_each_methods_hits_over_fresh_fills(tmp_path):
    """End to end on a 60-particle funnel with targets wide enough to be hit: comparison.json holds the
    gradient job and two CMA-ES runs, each hit confirmed over 2 fresh fills (seeds 1000, 1001), and
    a method's confirmed cost is one of its hits' costs, never below its first hit (exact: bookkeeping)."""
    # the image fit needs more of a heap than 60 particles make: the formula angle alone is the target
    wide = CONFIG.replace("value = 30.0, std = 2.0", "value = 20.0, std = 15.0").replace(
        "aor_image_deg = { value = 31.0, std = 1.0 }\n", ""
    )
    _, config = _problem(tmp_path, wide)
    spec = importlib.util.spec_from_file_location("cmp", ROOT / "experiments" / "calibration_vs_cmaes.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "out"
    argv = ["--config", str(config), "--out", str(out), "--budget-factor", "1", "--cma-seeds", "0,1"]
    assert module.main([*argv, "--confirm-hits", "1", "--no-progress"]) == 0
    result = json.loads((out / "comparison.json").read_text())
    assert [m["name"].split(" ")[0] for m in result["methods"]] == ["gradient", "CMA-ES", "CMA-ES"]
    for m in result["methods"]:
        assert m["cost_to_tolerance"] is not None
        hits = [c for c in m["confirmed"] if c["role"] == "hit"]
        assert len(hits) == 1 and hits[0]["seeds"] == [1000, 1001]
        assert hits[0]["particle_steps"] == m["cost_to_tolerance"]
        if m["cost_to_confirmed_tolerance"] is not None:
            assert m["cost_to_confirmed_tolerance"] >= m["cost_to_tolerance"]
            assert all(hits[0]["within_std"].values())
