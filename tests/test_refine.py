"""Refinement rounds (calibrate.refine and the job's rounds): the offset, the shifted targets, the stop rule,
every round's own fills, and a finished job that keeps its first round when one more is asked for.

The end-to-end test runs the tiny funnel of tests/test_calibrate.py (60 particles, 0.25 s) with a target
std of 0.1 deg, so that no confirmation lands within it and the round is run; it checks what the round
was given and what it wrote, not that the tiny heap calibrates (that is the experiments' job).
"""

from __future__ import annotations

import json
import math

import pytest
from test_calibrate import TINY, run_cli, write

from calibrate.config import Target, load_config
from calibrate.refine import (
    GAIN_BOUNDS,
    ROUND_SEED_STRIDE,
    SEGMENT_ENDS,
    confirmed_segment,
    next_targets,
    offsets,
    round_seed0,
    scene_gains,
    shifted_targets,
    stop_reason,
)

TARGETS = (Target("aor_image_deg", 40.08, 1.03), Target("aor_formula_deg", 37.55, 0.59))


def test_offsets_and_shifted_targets_from_session_38s_mixture_candidate():
    """The numbers of session 38's mixture job (calibrate/refine.py's docstring): a proxy 3.75 deg low on the
    image angle gets an image target 3.75 deg lower, and the formula target 0.43 deg higher. Exact
    arithmetic: tolerance 1e-12."""
    confirmed = {"aor_image_deg": {"mean": 39.21}, "aor_formula_deg": {"mean": 36.51}}
    proxy = {"aor_image_deg": 35.46, "aor_formula_deg": 36.94}
    off = offsets(TARGETS, confirmed, proxy)
    assert off["aor_image_deg"] == pytest.approx(3.75, abs=1e-12)
    assert off["aor_formula_deg"] == pytest.approx(-0.43, abs=1e-12)
    shifted = shifted_targets(TARGETS, off)
    assert [t.name for t in shifted] == [t.name for t in TARGETS]
    assert shifted[0].value == pytest.approx(36.33, abs=1e-12) and shifted[0].std == 1.03
    assert shifted[1].value == pytest.approx(37.98, abs=1e-12) and shifted[1].std == 0.59


# session 39's mixture: round 0 (session 38's candidate) and round 1 (its constant-offset round), 9 fills each
ROUND0 = {
    "proxy": {"aor_image_deg": 35.46114675688541, "aor_formula_deg": 36.94268030122229},
    "confirm": {
        "aor_image_deg": {"mean": 39.20583106596547, "std": 1.9709245391362296, "n_seeds": 9},
        "aor_formula_deg": {"mean": 36.51409393061877, "std": 1.857371959869836, "n_seeds": 9},
    },
}
ROUND1 = {
    "proxy": {"aor_image_deg": 36.66796383549732, "aor_formula_deg": 38.579638865514056},
    "confirm": {
        "aor_image_deg": {"mean": 41.09509809760381, "std": 2.5035840767501223, "n_seeds": 9},
        "aor_formula_deg": {"mean": 39.749602305901675, "std": 2.6062931638044047, "n_seeds": 9},
    },
}


def test_scene_gains_from_session_39s_two_mixture_rounds():
    """The formula angle's confirmed change, 3.24 deg, is 3.0 standard errors of the difference (SE 1.07):
    its gain is the secant 3.24 / 1.64 = 1.98. The image angle's, 1.89 deg, is 1.78 SE: not resolved, so
    it keeps the constant offset (gain 1). Hand arithmetic to 3 digits, the code's to 1e-12."""
    g = scene_gains(TARGETS, ROUND0, ROUND1)
    dy = 39.749602305901675 - 36.51409393061877
    dp = 38.579638865514056 - 36.94268030122229
    assert g["aor_formula_deg"]["gain"] == pytest.approx(dy / dp, rel=1e-12)
    assert g["aor_formula_deg"]["gain"] == pytest.approx(1.98, abs=0.005)
    assert "secant" in g["aor_formula_deg"]["why"]
    assert g["aor_image_deg"]["gain"] == 1.0 and "not resolved" in g["aor_image_deg"]["why"]
    # the next targets: proxy(last) + (target - confirmed(last)) / gain
    targets, shift = next_targets(TARGETS, ROUND1["confirm"], ROUND1["proxy"], g)
    formula = 38.579638865514056 + (37.55 - 39.749602305901675) / (dy / dp)
    image = 36.66796383549732 + (40.08 - 41.09509809760381)
    assert targets[1].value == pytest.approx(formula, abs=1e-12) and targets[1].value == pytest.approx(37.47, abs=0.01)
    assert targets[0].value == pytest.approx(image, abs=1e-12) and targets[0].std == 1.03
    assert shift["aor_formula_deg"] == pytest.approx(37.55 - formula, abs=1e-12)
    # the secant passes through both confirmed candidates: the same targets from round 0 as the base
    from_round0, _ = next_targets(TARGETS, ROUND0["confirm"], ROUND0["proxy"], g)
    assert from_round0[1].value == pytest.approx(formula, abs=1e-9)


def test_a_gain_of_one_is_exactly_the_constant_offset_so_round_1_keeps_its_identity():
    """Bit-for-bit (==, not approx): round 1's folder key holds its offset, and a finished round 1 must be
    read back, not run again, by the code that knows gains."""
    off = offsets(TARGETS, ROUND0["confirm"], ROUND0["proxy"])
    for gain in (None, {t.name: {"gain": 1.0, "why": ""} for t in TARGETS}):
        targets, shift = next_targets(TARGETS, ROUND0["confirm"], ROUND0["proxy"], gain)
        assert shift == off and targets == shifted_targets(TARGETS, off)


def test_a_gain_against_the_proxy_or_beyond_its_bounds_is_not_used_as_measured():
    steep = {
        "proxy": {"aor_image_deg": 35.5, "aor_formula_deg": 37.0},
        "confirm": {
            "aor_image_deg": {"mean": 30.0, "std": 0.3, "n_seeds": 9},  # -9.2 deg against the proxy's +0.01
            "aor_formula_deg": {"mean": 46.0, "std": 0.3, "n_seeds": 9},  # +9.5 deg for the proxy's +0.01
        },
    }
    base = {**steep, "proxy": {"aor_image_deg": 35.49, "aor_formula_deg": 36.99}}
    base["confirm"] = {
        "aor_image_deg": {"mean": 39.2, "std": 0.3, "n_seeds": 9},
        "aor_formula_deg": {"mean": 36.5, "std": 0.3, "n_seeds": 9},
    }
    g = scene_gains(TARGETS, base, steep)
    assert g["aor_image_deg"]["gain"] == 1.0 and "where the proxy moved" in g["aor_image_deg"]["why"]
    assert g["aor_formula_deg"]["gain"] == GAIN_BOUNDS[1] and "clipped" in g["aor_formula_deg"]["why"]
    one_fill = {**steep, "confirm": {k: {**v, "n_seeds": 1} for k, v in steep["confirm"].items()}}
    assert all(v["gain"] == 1.0 and "no secant" in v["why"] for v in scene_gains(TARGETS, base, one_fill).values())


# session 40's mixture round 2 (the proxy's choice, far from both): the worst of the three
ROUND2 = {
    "proxy": {"aor_image_deg": 35.0, "aor_formula_deg": 37.0},
    "confirm": {
        "aor_image_deg": {"mean": 35.6469377758755, "std": 2.9145284839388994, "n_seeds": 9},
        "aor_formula_deg": {"mean": 31.929414691334653, "std": 2.75268255282237, "n_seeds": 9},
    },
}
PARAMS = (
    {"static_friction": 0.6186077748989436, "rolling_friction": 0.17138303266990923, "restitution": 0.0848},
    {"static_friction": 0.6568373954628022, "rolling_friction": 0.20817146049137247, "restitution": 0.0967},
    {"static_friction": 0.6686480089192189, "rolling_friction": 0.0762229232278874, "restitution": 0.0657},
)


def _summaries(rounds, targets=TARGETS, params=PARAMS):
    out = []
    for k, (rd, theta) in enumerate(zip(rounds, params, strict=False)):
        loss = sum(((rd["confirm"][t.name]["mean"] - t.value) / t.std) ** 2 for t in targets)
        out.append({**rd, "round": k, "params_si": theta, "confirmed_loss": loss})
    return out


def test_a_segment_between_session_39s_two_mixture_rounds_is_placed_by_their_confirmations():
    """Rounds 0 (39.21 / 36.51 deg) and 1 (41.10 / 39.75 deg) bracket the measurements (40.08 / 37.55 deg)
    on both angles. The weighted least-squares t along the line is sum w dy (target - y0) / sum w dy^2 =
    0.335 by hand (w = 1/std^2); the line predicts 39.84 / 37.60 deg there, inside both stds. Round 2 (loss
    108.6) is the worst of three, so it takes no part. Tolerances: 0.001 on t and 0.01 deg on the
    hand-rounded figures; the parameters are the segment's to 1e-12."""
    point, why = confirmed_segment(TARGETS, _summaries((ROUND0, ROUND1, ROUND2)))
    assert point is not None and "rounds 0 and 1 bracket" in why
    assert point["between"] == [0, 1]
    assert point["t"] == pytest.approx(0.335, abs=0.001)
    assert point["predicted"]["aor_image_deg"] == pytest.approx(39.84, abs=0.01)
    assert point["predicted"]["aor_formula_deg"] == pytest.approx(37.60, abs=0.01)
    assert point["predicted_loss"] < 0.1
    t = point["t"]
    for name in PARAMS[0]:
        assert point["params_si"][name] == pytest.approx(
            PARAMS[0][name] + t * (PARAMS[1][name] - PARAMS[0][name]), rel=1e-12
        )
    # only the formula angle's change (3.0 SE) is resolved; the image angle's (1.78 SE) is not
    assert point["resolved"] == ["aor_formula_deg"]
    # session 40's round 2 is off the line: the line is the two ends' secant
    assert point["fitted"] == [0, 1]
    # the order the rounds come in does not matter: the best confirmed candidate is the segment's start
    again, _ = confirmed_segment(TARGETS, _summaries((ROUND0, ROUND1, ROUND2))[::-1])
    assert again == point


SEGMENT2 = {  # session 41's segment round: t = 0.3345 between rounds 0 and 1, confirmed on seeds 3000-3008
    "confirm": {
        "aor_image_deg": {"mean": 38.52084618696574, "std": 2.061454242838671, "n_seeds": 9},
        "aor_formula_deg": {"mean": 36.64780561739601, "std": 1.1795258337264054, "n_seeds": 9},
    },
}
T_SEGMENT2 = 0.33454679796635234


def _on_segment(t):
    return {n: PARAMS[0][n] + t * (PARAMS[1][n] - PARAMS[0][n]) for n in PARAMS[0]}


def test_a_later_segment_is_fitted_to_every_confirmation_on_its_line():
    """Session 41's three mixture confirmations on one line (rounds 0, 1 and the segment round at t = 0.3345,
    nine fills each): the best two by loss are rounds 0 and the segment round, 0.3345 apart, whose
    confirmations alone resolve no change (0.68 and 0.13 deg); the line is fitted to all three instead.
    Expected values from numpy.polyfit (an independent least squares; equal fills, so unweighted) and the
    same weighted t as for two points;
    by hand t = 0.448, predicted 39.61 / 37.65 deg. The slopes' standard errors: the pooled std (the root
    mean square of the three) over sqrt(9 sum (t - mean t)^2): 1.01 and 0.91 deg, so 2.14 and 3.77 SE,
    both resolved. Session 40's round 2 (off the line) takes no part. Tolerances: 1e-9 against numpy
    (different summation order), 0.01 on the hand-rounded figures."""
    import numpy as np

    rounds = _summaries((ROUND0, ROUND1, ROUND2, SEGMENT2), params=(*PARAMS, _on_segment(T_SEGMENT2)))
    point, why = confirmed_segment(TARGETS, rounds)
    assert point is not None and "rounds 0 and 1 bracket" in why and "fitted to rounds 0, 3, 1" in why
    assert point["between"] == [0, 1] and point["fitted"] == [0, 3, 1]
    ts = np.array([0.0, T_SEGMENT2, 1.0])
    fits = {}
    for t in TARGETS:
        ys = [rd["confirm"][t.name]["mean"] for rd in (ROUND0, SEGMENT2, ROUND1)]
        fits[t.name] = np.polyfit(ts, ys, 1)  # slope, intercept
    num = sum(fits[t.name][0] * (t.value - fits[t.name][1]) / t.std**2 for t in TARGETS)
    den = sum(fits[t.name][0] ** 2 / t.std**2 for t in TARGETS)
    assert point["t"] == pytest.approx(num / den, abs=1e-9)
    assert point["t"] == pytest.approx(0.448, abs=0.001)
    for t in TARGETS:
        slope, intercept = fits[t.name]
        assert point["predicted"][t.name] == pytest.approx(intercept + slope * point["t"], abs=1e-9)
    assert point["predicted"]["aor_image_deg"] == pytest.approx(39.61, abs=0.01)
    assert point["predicted"]["aor_formula_deg"] == pytest.approx(37.65, abs=0.01)
    assert point["resolved"] == ["aor_image_deg", "aor_formula_deg"]
    for name, value in _on_segment(point["t"]).items():
        assert point["params_si"][name] == pytest.approx(value, rel=1e-12)
    # without the third point the two best (rounds 0 and 3) resolve no change: no segment at all
    alone, why = confirmed_segment(TARGETS, [rounds[0], rounds[3]])
    assert alone is None and "rounds 0 and 3 is resolved at 2 SE" in why


SEGMENT3 = {  # session 42's round 3: t = 0.4477 on the same line, confirmed on seeds 4000-4008
    "confirm": {
        "aor_image_deg": {"mean": 40.22817184399051, "std": 1.9189238919030116, "n_seeds": 9},
        "aor_formula_deg": {"mean": 38.09347474662749, "std": 1.3079259735630868, "n_seeds": 9},
    },
}
T_SEGMENT3 = 0.4476829284675554


def test_a_line_is_read_from_its_earlier_round_whichever_end_confirmed_best():
    """After session 42's round 3 (loss 0.86, the best) the two best candidates are rounds 3 and 0, so the
    line's frame starts at round 3 and round 1 is its far end; the point is still named from the earlier
    round, "between rounds 0 and 1", fitted to all four confirmations in their order along the line. By
    hand (numpy.polyfit over the four, as above): t = 0.411, predicted 39.69 / 37.63 deg. Tolerance 0.001
    on the hand-rounded t, 0.01 deg on the angles; the parameters on the segment to 1e-12."""
    params = (*PARAMS[:2], _on_segment(T_SEGMENT2), _on_segment(T_SEGMENT3))
    rounds = _summaries((ROUND0, ROUND1, SEGMENT2, SEGMENT3), params=params)
    point, why = confirmed_segment(TARGETS, rounds)
    assert "rounds 0 and 1 bracket" in why and point["between"] == [0, 1]
    assert point["fitted"] == [0, 2, 3, 1]
    assert point["t"] == pytest.approx(0.411, abs=0.001)
    assert point["predicted"]["aor_image_deg"] == pytest.approx(39.69, abs=0.01)
    assert point["predicted"]["aor_formula_deg"] == pytest.approx(37.63, abs=0.01)
    for name, value in _on_segment(point["t"]).items():
        assert point["params_si"][name] == pytest.approx(value, rel=1e-12)
    # two points, the later round the better: t from round 0 all the same, the point unchanged
    swapped = _summaries((ROUND0, ROUND1))
    swapped[1]["confirmed_loss"] = 0.5 * swapped[0]["confirmed_loss"]
    p2, _ = confirmed_segment(TARGETS, swapped)
    p1, _ = confirmed_segment(TARGETS, _summaries((ROUND0, ROUND1)))
    assert p2["between"] == [0, 1] and p2["t"] == pytest.approx(p1["t"], abs=1e-12)
    for name in PARAMS[0]:
        assert p2["params_si"][name] == pytest.approx(p1["params_si"][name], rel=1e-12)


def test_a_segment_round_with_two_ends_keeps_its_old_point_bit_for_bit():
    """A folder whose segment round 2 was placed by the two ends' secant (session 41) must find the same
    point when a later round is asked for, or its confirmation (keyed by its members' exact parameters)
    would be run again. Exact equality."""
    point, _ = confirmed_segment(TARGETS, _summaries((ROUND0, ROUND1)))
    t = point["t"]
    old = {n: PARAMS[0][n] + t * (PARAMS[1][n] - PARAMS[0][n]) for n in PARAMS[0]}
    assert point["params_si"] == old


def test_a_candidate_near_the_line_but_not_on_it_is_not_fitted():
    """A round whose candidate is 1e-6 (relative) off the line: another round's optimum, not a segment
    point, so it is not one of the line's points (LINE_TOLERANCE is 1e-9)."""
    near = _on_segment(T_SEGMENT2)
    near["restitution"] *= 1.0 + 1e-6
    rounds = _summaries((ROUND0, ROUND1, SEGMENT2), params=(*PARAMS[:2], near))
    rounds[2]["confirmed_loss"] = 1e3  # the worst: the line stays that of rounds 0 and 1
    point, _ = confirmed_segment(TARGETS, rounds)
    assert point["fitted"] == [0, 1]
    rounds[2]["params_si"] = _on_segment(T_SEGMENT2)
    assert confirmed_segment(TARGETS, rounds)[0]["fitted"] == [0, 2, 1]


def test_no_segment_without_a_bracket_a_resolved_change_or_two_candidates():
    # both confirmations above both targets: the line's best point lies before its start
    high = {
        "confirm": {
            "aor_image_deg": {"mean": 42.0, "std": 1.0, "n_seeds": 9},
            "aor_formula_deg": {"mean": 39.0, "std": 1.0, "n_seeds": 9},
        }
    }
    higher = {"confirm": {k: {**v, "mean": v["mean"] + 3.0} for k, v in high["confirm"].items()}}
    point, why = confirmed_segment(TARGETS, _summaries((high, higher)))
    assert point is None and "no bracket" in why and "t = -" in why
    # a bracket on paper, but the change (0.5 deg) is under 2 SE of the difference (SE 0.94 for std 2, 9 fills)
    lo = {
        "confirm": {
            k: {"mean": v.value - 0.25, "std": 2.0, "n_seeds": 9}
            for k, v in zip(("aor_image_deg", "aor_formula_deg"), TARGETS, strict=True)
        }
    }
    hi = {"confirm": {k: {**v, "mean": v["mean"] + 0.5} for k, v in lo["confirm"].items()}}
    point, why = confirmed_segment(TARGETS, _summaries((lo, hi)))
    assert point is None and "not resolved" not in why and "is resolved at 2 SE" in why
    # one candidate, or a second whose confirmation has no value
    assert confirmed_segment(TARGETS, _summaries((ROUND0,)))[0] is None
    blank = {"confirm": {k: {**v, "mean": math.nan} for k, v in ROUND1["confirm"].items()}}
    summaries = _summaries((ROUND0, blank))
    summaries[1]["confirmed_loss"] = math.nan
    point, why = confirmed_segment(TARGETS, summaries)
    assert point is None and "fewer than two" in why
    assert 0.0 < SEGMENT_ENDS < 0.5


def test_a_missing_observable_gives_no_offset_and_stops_the_rounds():
    off = offsets(TARGETS, {"aor_image_deg": {"mean": math.nan}, "aor_formula_deg": {"mean": 36.5}}, {})
    assert math.isnan(off["aor_image_deg"]) and math.isnan(off["aor_formula_deg"])
    reason = stop_reason(TARGETS, {"aor_image_deg": False, "aor_formula_deg": False}, off, None)
    assert "no offset for aor_image_deg, aor_formula_deg" in reason


def test_stop_rule_within_every_std_or_after_a_stopped_optimisation():
    finite = {"aor_image_deg": 1.0, "aor_formula_deg": -0.5}
    assert "within the std of every target" in stop_reason(
        TARGETS, {"aor_image_deg": True, "aor_formula_deg": True}, finite, None
    )
    # one target outside: another round is worth running
    assert stop_reason(TARGETS, {"aor_image_deg": True, "aor_formula_deg": False}, finite, None) is None
    assert "did not finish" in stop_reason(
        TARGETS, {"aor_image_deg": False, "aor_formula_deg": False}, finite, None, complete=False
    )
    assert "stopped early (iteration 3: x)" in stop_reason(
        TARGETS, {"aor_image_deg": False, "aor_formula_deg": False}, finite, "iteration 3: x"
    )


def test_every_round_confirms_on_fills_no_earlier_round_used():
    nine = 9
    seen = set()
    for r in range(4):
        seeds = set(range(round_seed0(1000, r), round_seed0(1000, r) + nine))
        assert not seeds & seen and min(seeds) >= 1000
        seen |= seeds
    assert ROUND_SEED_STRIDE >= 100  # room for a confirmation of many fills per round


def test_refine_is_validated_and_left_out_of_the_first_rounds_identity(tmp_path):
    with pytest.raises(Exception, match="confirm.refine must be >= 0"):
        load_config(write(tmp_path, TINY.replace("seeds = 2\n", "seeds = 2\nrefine = -1\n"), "bad.toml"))
    plain = load_config(write(tmp_path, TINY, "plain.toml"))
    refined = load_config(write(tmp_path, TINY.replace("seeds = 2\n", "seeds = 2\nrefine = 2\n"), "r.toml"))
    assert refined.confirm.refine == 2 and refined.to_dict()["confirm"]["refine"] == 2
    assert "refine" not in refined.job_description()["confirm"]
    assert json.dumps(plain.job_description(), sort_keys=True) == json.dumps(
        {**refined.job_description(), "source": plain.source}, sort_keys=True
    )


def test_a_refinement_round_on_a_finished_job_shifts_its_targets_and_confirms_on_fresh_fills(tmp_path):
    text = TINY.replace("{ value = 30.0, std = 2.0 }", "{ value = 30.0, std = 0.1 }").replace(
        "iterations = 2", "iterations = 1"
    )
    config = write(tmp_path, text)
    out = tmp_path / "job"
    r = run_cli(["calibrate", "--config", str(config), "--out", str(out), "--no-progress"])
    assert r.returncode in (0, 1), r.stderr
    first = json.loads((out / "calibration.json").read_text())
    assert first["refinement"]["asked"] == 0 and len(first["refinement"]["rounds"]) == 1
    assert not first["within_std"]["aor_formula_deg"]  # std 0.1 deg: the tiny heap misses it
    round0_mtime = (out / "confirm" / "result.json").stat().st_mtime_ns

    r = run_cli(["calibrate", "--config", str(config), "--out", str(out), "--no-progress", "--refine", "1"])
    assert r.returncode in (0, 1), r.stderr
    assert "round 0: confirmed aor_formula_deg" in r.stdout and "round 1:" in r.stdout
    result = json.loads((out / "calibration.json").read_text())
    ref = result["refinement"]
    assert ref["asked"] == 1 and [rd["round"] for rd in ref["rounds"]] == [0, 1]
    r0, r1 = ref["rounds"]
    # the first round was read back, not run again
    assert (out / "confirm" / "result.json").stat().st_mtime_ns == round0_mtime
    assert r0["particle_steps"] == first["cost"]["particle_steps"]
    # round 1 optimised against target - (confirmed - proxy) at round 0's candidate, same std
    offset = r0["confirm"]["aor_formula_deg"]["mean"] - r0["proxy"]["aor_formula_deg"]
    assert r1["offset"]["aor_formula_deg"] == pytest.approx(offset, rel=1e-12, abs=1e-12)
    shifted = r1["optimised_targets"]["aor_formula_deg"]
    assert shifted["value"] == pytest.approx(30.0 - offset, rel=1e-12) and shifted["std"] == 0.1
    # its own folder and its own fills (seeds 2000, 2001), and every round's cost in the total
    rows = json.loads((out / "refine1" / "confirm" / "result.json").read_text())["members"]
    assert [m["seed"] for m in rows] == [2000, 2001] and r1["seeds"] == [2000, 2001]
    assert (out / "refine1" / "log.h5").exists()
    assert result["cost"]["particle_steps"] == r0["particle_steps"] + r1["particle_steps"]
    assert result["cost"]["n_full_runs"] == 4
    # the result is the round whose confirmation is nearest the measured (unshifted) target
    chosen = min(ref["rounds"], key=lambda rd: rd["confirmed_loss"])
    assert ref["chosen_round"] == chosen["round"]
    assert result["confirm"]["aor_formula_deg"] == chosen["confirm"]["aor_formula_deg"]
    for rd in ref["rounds"]:
        z = (rd["confirm"]["aor_formula_deg"]["mean"] - 30.0) / 0.1
        assert rd["confirmed_loss"] == pytest.approx(z * z, rel=1e-12)
    assert r1["gain"] is None  # one confirmed point: the constant offset

    # a second round reads rounds 0 and 1 back and shifts by the gain their two confirmations measured
    round1_mtime = (out / "refine1" / "confirm" / "result.json").stat().st_mtime_ns
    r = run_cli(["calibrate", "--config", str(config), "--out", str(out), "--no-progress", "--refine", "2"])
    assert r.returncode in (0, 1), r.stderr
    second = json.loads((out / "calibration.json").read_text())["refinement"]
    assert [rd["round"] for rd in second["rounds"]] == [0, 1, 2]
    assert (out / "refine1" / "confirm" / "result.json").stat().st_mtime_ns == round1_mtime
    s0, s1, s2 = second["rounds"]
    assert s1["offset"] == r1["offset"] and s1["confirm"] == r1["confirm"]
    tiny_target = (Target("aor_formula_deg", 30.0, 0.1),)
    segment, why = confirmed_segment(tiny_target, [s0, s1])
    assert s2["seeds"] == [3000, 3001]
    if segment is not None:
        # rounds 0 and 1 bracket the target: round 2 confirms the point between them, with no optimisation
        assert s2["kind"] == "segment" and s2["proxy"] is None and s2["segment"] == segment
        assert s2["params_si"] == pytest.approx(segment["params_si"], rel=1e-12)
        assert (out / "segment2" / "confirm" / "result.json").exists() and not (out / "refine2").exists()
        assert "between rounds" in r.stdout
    else:
        # no bracket: round 2 optimises again, shifted by the gain the two confirmations measured
        assert s2["kind"] == "proxy" and s2["segment_declined"] == why
        gain = scene_gains(tiny_target, s0, s1)
        assert s2["gain"] == gain
        expected, _ = next_targets(tiny_target, s1["confirm"], s1["proxy"], gain)
        assert s2["optimised_targets"]["aor_formula_deg"]["value"] == pytest.approx(expected[0].value, rel=1e-12)
        assert (out / "refine2" / "log.h5").exists()
    third = json.loads((out / "calibration.json").read_text())
    assert third["cost"]["particle_steps"] == sum(rd["particle_steps"] for rd in second["rounds"])


def test_refine_with_a_study_or_below_zero_is_refused_before_anything_runs(tmp_path):
    r = run_cli(["calibrate", "--study", str(tmp_path), "--out", str(tmp_path / "o"), "--refine", "1"])
    assert r.returncode == 2 and "--refine goes with a material job" in r.stderr
    config = write(tmp_path, TINY)
    r = run_cli(["calibrate", "--config", str(config), "--out", str(tmp_path / "o"), "--refine", "-1"])
    assert r.returncode == 2 and "--refine must be >= 0" in r.stderr
    assert not (tmp_path / "o").exists()


def test_a_job_stopped_during_its_confirmation_gives_no_verdict_and_runs_no_round(tmp_path):
    """SIGTERM (a scheduler's time limit) while the confirmation runs: exit 130, calibration.json marked
    interrupted and incomplete, no verdict printed, and no refinement round computed from the unfinished
    heaps (session 39: a job stopped this way printed 'within std' for fills 1.5 s into a 6 s run)."""
    import shlex
    import signal
    import subprocess
    import sys
    import time

    text = TINY.replace("{ value = 30.0, std = 2.0 }", "{ value = 30.0, std = 0.1 }").replace(
        "iterations = 2", "iterations = 1"
    )
    config = write(tmp_path, text)
    out = tmp_path / "job"
    args = [sys.executable, "-m", "jaxdem.cli", "calibrate", "--config", str(config), "--out", str(out)]
    command = "trap '' INT; exec " + " ".join(shlex.quote(a) for a in [*args, "--no-progress", "--refine", "1"])
    proc = subprocess.Popen(["sh", "-c", command], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 600
        # the confirmation's first chunk is checkpointed: from then on it is mid-run
        while not (out / "confirm" / "checkpoint.npz").exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.02)
        assert (out / "confirm" / "checkpoint.npz").exists(), "the confirmation never checkpointed"
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    assert "interrupted during a confirmation" in stderr and "within std" not in stdout + stderr
    result = json.loads((out / "calibration.json").read_text())
    assert result["interrupted"] is True and result["complete"] is False
    assert [rd["round"] for rd in result["refinement"]["rounds"]] == [0]
    assert "did not finish" in result["refinement"]["stopped"]
    assert not (out / "refine1").exists()


def test_a_segment_round_confirms_its_one_point_on_fills_of_its_own_without_optimising(tmp_path):
    """The job's segment round on the tiny funnel: one candidate (the segment's point) on the round's own
    fills (round 2: seeds 3000, 3001) in ``segment2/confirm``, no optimiser cost, its summary marked as a
    segment with no proxy, and its loss against the measured target."""
    from calibrate.job import _round_summary, _segment_round
    from calibrate.problem import from_config

    config = load_config(write(tmp_path, TINY))
    confirm_problem = from_config(config, full=config.confirm.full)
    segment = {
        "between": [0, 1],
        "t": 0.5,
        "params_si": {"static_friction": 0.5, "rolling_friction": 0.1},
        "predicted": {"aor_formula_deg": 30.0},
        "predicted_loss": 0.0,
        "resolved": ["aor_formula_deg"],
    }
    rd = _segment_round(config, confirm_problem, tmp_path / "segment2", False, 2, segment, {"dt_s": 1e-5})
    rows = json.loads((tmp_path / "segment2" / "confirm" / "result.json").read_text())["members"]
    assert [m["seed"] for m in rows] == [3000, 3001]
    assert all(m["params"]["static_friction"] == 0.5 and m["params"]["rolling_friction"] == 0.1 for m in rows)
    summary = _round_summary(rd)
    assert summary["kind"] == "segment" and summary["proxy"] is None and summary["segment"] == segment
    assert summary["params_si"] == {"static_friction": 0.5, "rolling_friction": 0.1}
    assert (
        summary["particle_steps"] == rd["confirmed"]["particle_steps"] > 0
        and rd["meta"]["cost"]["n_gradient_evals"] == 0
    )
    z = (summary["confirm"]["aor_formula_deg"]["mean"] - 30.0) / 2.0
    assert summary["confirmed_loss"] == pytest.approx(z * z, rel=1e-12)


def test_the_round_lines_name_a_segment_rounds_two_ends_and_its_prediction(capsys):
    from calibrate.cli import _print_rounds

    confirm = {"aor_image_deg": {"mean": 39.9}, "aor_formula_deg": {"mean": 37.4}}
    seg = {"between": [0, 1], "t": 0.3345, "predicted": {"aor_image_deg": 39.838, "aor_formula_deg": 37.597}}
    rounds = [
        {"round": 0, "confirm": confirm, "confirmed_loss": 3.78, "offset": None, "gain": None},
        {"round": 2, "confirm": confirm, "confirmed_loss": 0.1, "offset": None, "gain": None, "segment": seg},
    ]
    _print_rounds({"refinement": {"rounds": rounds, "chosen_round": 2, "asked": 2, "stopped": None}})
    line = capsys.readouterr().out.splitlines()[1]
    assert "round 2: confirmed aor_image_deg 39.90" in line and line.endswith("<- chosen")
    assert "between rounds 0 and 1 at t = 0.33 (predicted aor_image_deg 39.84, aor_formula_deg 37.60)" in line
    # a segment fitted to more confirmations than its two ends says which
    rounds[1]["segment"] = {**seg, "t": 0.4477, "fitted": [0, 2, 1]}
    _print_rounds({"refinement": {"rounds": rounds, "chosen_round": 2, "asked": 3, "stopped": None}})
    line = capsys.readouterr().out.splitlines()[1]
    assert "at t = 0.45 (predicted aor_image_deg 39.84, aor_formula_deg 37.60, line fitted to rounds 0, 2, 1)" in line
