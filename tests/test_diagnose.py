"""Missing-effect diagnosis: the score test against closed-form linear-Gaussian results, the verdict logic,
and the one-sided test; the engine end to end is tests/test_hidden_effect.py (slow)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from calibrate.diagnose import score_test


def _linear_problem(seed=0, n=12, hidden=0.0):
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(n, 3))  # columns: one present parameter, two candidates
    sigma = rng.uniform(0.5, 1.5, n)
    truth = np.array([0.0, hidden, 0.0])
    data = J @ truth + sigma * rng.normal(size=n)
    # refit the present parameter alone (weighted least squares): residuals at the restricted optimum
    W = np.diag(1 / sigma**2)
    x = J[:, 0]
    a = (x @ W @ data) / (x @ W @ x)
    residual = data - a * x
    return J, sigma, data, residual


def test_score_statistic_equals_the_chi2_reduction_of_a_linear_model():
    """For a linear Gaussian model the Rao score statistic of adding one parameter equals the drop in
    chi² when that parameter is fitted too (exactly, up to round-off: tolerance 1e-9 relative)."""
    J, sigma, data, residual = _linear_problem(hidden=0.8)
    W = np.diag(1 / sigma**2)
    chi2_restricted = residual @ W @ residual
    rows = score_test(J, residual, sigma, ["present"], ["a", "b"], {})
    for k, row in enumerate(rows):
        cols = [0, 1 + k]
        A = J[:, cols]
        coef = np.linalg.solve(A.T @ W @ A, A.T @ W @ data)
        r = data - A @ coef
        drop = chi2_restricted - r @ W @ r
        assert row["statistic"] == pytest.approx(drop, rel=1e-9)
        assert row["p_value"] == pytest.approx(2 * norm.sf(np.sqrt(drop)), rel=1e-9)


def test_one_step_strength_is_the_least_squares_fit_of_a_linear_model():
    """The Gauss-Newton step U*/V from strength 0 (present parameter re-fitted) equals the candidate's
    coefficient when it is fitted together with the present parameter (exact for a linear Gaussian model:
    tolerance 1e-9 relative)."""
    J, sigma, data, residual = _linear_problem(seed=2, n=40, hidden=0.8)
    W = np.diag(1 / sigma**2)
    rows = score_test(J, residual, sigma, ["present"], ["a", "b"], {})
    for k, row in enumerate(rows):
        A = J[:, [0, 1 + k]]
        coef = np.linalg.solve(A.T @ W @ A, A.T @ W @ data)
        assert row["one_step_strength"] == pytest.approx(coef[1], rel=1e-9)


def test_hidden_parameter_is_found_and_no_false_alarm_at_5_percent():
    """Ranking: with a strong hidden effect (5x its noise level) candidate 'a' comes first with a tiny
    p-value; without one, the smallest Bonferroni-corrected p-value exceeds 5 % in about 95 % of
    draws (checked over 400 seeded draws: false alarms between 1 % and 9 %)."""
    J, sigma, _, residual = _linear_problem(seed=3, n=30, hidden=1.5)
    rows = sorted(score_test(J, residual, sigma, ["present"], ["a", "b"], {}), key=lambda r: r["p_value"])
    assert rows[0]["effect"] == "a" and rows[0]["p_value"] < 1e-4
    alarms = 0
    for seed in range(400):
        J, sigma, _, residual = _linear_problem(seed=100 + seed, n=30, hidden=0.0)
        rows = score_test(J, residual, sigma, ["present"], ["a", "b"], {})
        alarms += min(r["p_value"] for r in rows) < 0.05 / 2
    assert 0.01 < alarms / 400 < 0.09


def test_one_sided_effects_ignore_the_impossible_direction():
    """An effect whose strength can only be positive: a score pointing to a negative strength is not
    evidence for it (p >= 0.5)."""
    J, sigma, _, residual = _linear_problem(seed=5, n=30, hidden=-2.0)
    row = score_test(J, residual, sigma, ["present"], ["a"], {"a": True})[0]
    assert row["z"] < 0 and row["p_value"] >= 0.5


def test_rivals_are_the_candidates_that_fit_the_misfit_about_as_well():
    """Candidate 'b' is 'a' plus a little noise (the same predicted pattern): whichever ranks first,
    the other is its rival, with a pattern correlation near 1 (> 0.95, as built), and its statistic gap
    equals the difference of the two single-effect chi² drops (exact for a linear model: 1e-9). An
    unrelated candidate 'c' whose fit is far worse (gap >= 4) is not a rival."""
    from calibrate.diagnose import rivals

    rng = np.random.default_rng(7)
    n = 30
    x, a = rng.normal(size=n), rng.normal(size=n)
    J = np.column_stack([x, a, a + 0.05 * rng.normal(size=n), rng.normal(size=n)])
    sigma = rng.uniform(0.5, 1.5, n)
    data = 1.5 * a + sigma * rng.normal(size=n)
    W = np.diag(1 / sigma**2)
    residual = data - (x @ W @ data) / (x @ W @ x) * x
    ranking = sorted(score_test(J, residual, sigma, ["present"], ["a", "b", "c"], {}), key=lambda r: r["p_value"])
    assert {ranking[0]["effect"], ranking[1]["effect"]} == {"a", "b"}
    close = rivals(J, sigma, ["present"], ranking, ["a", "b", "c"])
    assert [r["effect"] for r in close] == [ranking[1]["effect"]]
    assert close[0]["pattern_correlation"] > 0.95
    assert close[0]["statistic_gap"] == pytest.approx(ranking[0]["statistic"] - ranking[1]["statistic"], rel=1e-9)
    gap_c = ranking[0]["statistic"] - next(r for r in ranking if r["effect"] == "c")["statistic"]
    assert gap_c >= 4


def test_confirmation_points_follow_the_joint_linear_fit():
    """The 1x confirmation point of each candidate is the joint weighted least-squares fit of a linear
    model (present parameter moved by -I_pp⁻¹ I_pk s, strength s = U*/V): exact, 1e-9 relative; the
    0.5x and 2x points, and the -1x point of these two-sided candidates, lie on the same line; points are
    clipped into the bounds."""
    from calibrate.diagnose import LINE_MULTIPLES, REVERSE_MULTIPLE, line_points

    LINE_MULTIPLES = (*LINE_MULTIPLES, REVERSE_MULTIPLE)  # noqa: N806 (neither candidate is one-sided)

    J, sigma, data, residual = _linear_problem(seed=2, n=40, hidden=0.8)
    W = np.diag(1 / sigma**2)
    x = J[:, 0]
    a0 = (x @ W @ data) / (x @ W @ x)
    rows = score_test(J, residual, sigma, ["present"], ["a", "b"], {})
    theta0 = np.array([a0, 0.0, 0.0])
    lo, hi = np.full(3, -100.0), np.full(3, 100.0)
    points, owners, _ = line_points(J, sigma, ["present"], ["a", "b"], rows, theta0, lo, hi)
    assert owners == [0] * len(LINE_MULTIPLES) + [1] * len(LINE_MULTIPLES)
    for k in range(2):
        A = J[:, [0, 1 + k]]
        coef = np.linalg.solve(A.T @ W @ A, A.T @ W @ data)
        mine = points[[i for i, o in enumerate(owners) if o == k]]
        one = mine[LINE_MULTIPLES.index(1.0)]
        assert one[0] == pytest.approx(coef[0], rel=1e-9) and one[1 + k] == pytest.approx(coef[1], rel=1e-9)
        assert one[2 - k] == 0.0  # the other candidate stays off
        for m, point in zip(LINE_MULTIPLES, mine, strict=True):
            assert point - theta0 == pytest.approx(m * (one - theta0), rel=1e-9, abs=1e-12)
    # tight bounds: the points are clipped inside, and duplicates after clipping are dropped
    hi_tight = np.array([100.0, 1e-3, 100.0])
    points, owners, _ = line_points(J, sigma, ["present"], ["a", "b"], rows, theta0, lo, hi_tight)
    assert rows[0]["one_step_strength"] > 2e-3  # so that every positive multiple clips to the bound
    # the 0.5x, 1x and 2x points clip to one, the reverse run stays: two left
    assert np.all(points[:, 1] <= 1e-3) and owners.count(0) == 2 and points[owners.index(0) + 1, 1] < 0


def test_a_one_sided_candidate_pointing_below_zero_is_still_confirmed_inside_its_bounds():
    """Strength bounds [0, 20] and a score pointing negative: the confirmation steps into the allowed
    side (5 % of the range, +1.0) rather than sitting at zero."""
    from calibrate.diagnose import line_points

    J, sigma, _, residual = _linear_problem(seed=5, n=30, hidden=-2.0)
    rows = score_test(J[:, [0, 1]], residual, sigma, ["present"], ["a"], {"a": True})
    assert rows[0]["one_step_strength"] < 0
    points, _, _ = line_points(J[:, [0, 1]], sigma, ["present"], ["a"], rows, np.zeros(2), [-10, 0], [10, 20])
    assert points[:, 1].min() > 0 and 1.0 == pytest.approx(points[:, 1][1], rel=1e-6)


def test_ranking_puts_the_best_fitting_significant_candidate_first():
    """Significant candidates are ordered by the chi²/dof their confirmation reached, not by the score:
    'steep' (largest z²) fits worse than 'true' and comes second; a non-significant candidate comes after
    both even though its fitted chi²/dof is lowest (the test did not find it)."""
    from calibrate.diagnose import rank

    entries = [
        {"effect": "steep", "statistic": 114.0, "p_value": 1e-26, "fitted_chi2_dof": 5.0},
        {"effect": "true", "statistic": 71.0, "p_value": 1e-17, "fitted_chi2_dof": 1.3},
        {"effect": "noise", "statistic": 2.0, "p_value": 0.16, "fitted_chi2_dof": 1.0},
        {"effect": "flat", "statistic": 0.1, "p_value": 0.75, "fitted_chi2_dof": 9.0},
    ]
    assert [e["effect"] for e in rank(entries, 0.05)] == ["true", "steep", "noise", "flat"]


def test_holm_step_down_admits_the_next_candidate_once_one_is_significant():
    """Session 21's custom-material diagnosis: p = 1e-7, 6e-4, 0.015, 0.045, 0.87 over K = 5. Bonferroni
    (0.01 for all) stops at two; Holm's levels 0.01, 0.0125, 0.0167, 0.025, 0.05 admit the third (the
    hidden effect), then stop at the fourth (0.045 >= 0.025), and the fifth stays out although its own
    level is 0.05: the step-down stops at the first failure. Where the smallest p is above alpha / K
    nothing is significant, as with Bonferroni (the false-alarm rate on a control is unchanged)."""
    from calibrate.score_test import mark_significant

    ps = {"cohesion": 1e-7, "size_spread": 6e-4, "rolling_friction": 0.015, "air_drag": 0.045, "wall": 0.87}
    entries = mark_significant([{"effect": k, "p_value": p} for k, p in ps.items()], 0.05)
    assert [e["effect"] for e in entries if e["significant"]] == ["cohesion", "size_spread", "rolling_friction"]
    assert [round(e["holm_level"], 4) for e in entries] == [0.01, 0.0125, 0.0167, 0.025, 0.05]
    late = mark_significant([{"effect": "a", "p_value": 0.03}, {"effect": "b", "p_value": 0.026}], 0.05)
    assert not any(e["significant"] for e in late)  # 0.026 >= 0.05 / 2: nothing, though 0.03 < 0.05


def test_line_points_at_other_multiples_stay_on_the_same_line():
    """``multiples``/``only``: the 4x point of one candidate is 4x its 1x step from the start (1e-9
    relative: the same linear algebra), and the other candidate gets no point."""
    from calibrate.diagnose import line_points

    J, sigma, data, residual = _linear_problem(seed=2, n=40, hidden=0.8)
    rows = score_test(J, residual, sigma, ["present"], ["a", "b"], {})
    theta0 = np.array([0.3, 0.0, 0.0])
    lo, hi = np.full(3, -100.0), np.full(3, 100.0)
    one, _, _ = line_points(J, sigma, ["present"], ["a", "b"], rows, theta0, lo, hi, multiples=(1.0,), only=["b"])
    four, owners, multiples = line_points(
        J, sigma, ["present"], ["a", "b"], rows, theta0, lo, hi, multiples=(4.0,), only=["b"]
    )
    assert owners == [1] and multiples == [4.0] and len(one) == 1
    assert four[0] - theta0 == pytest.approx(4.0 * (one[0] - theta0), rel=1e-9, abs=1e-12)
    assert four[0][1] == 0.0


def test_line_is_extended_only_while_the_largest_step_is_best_and_the_fit_still_poor():
    """The next multiple is 2x the largest tried only if that point is the best, chi² fell to it, the
    fit is still above chi²/dof 1.5, the candidate is significant and the point is not on a bound."""
    from calibrate.diagnose import extension_multiple

    def pts(*chi2, strengths=(1.0, 2.0, 4.0)):
        return [
            {"multiple": m, "strength": s, "chi2": c} for m, s, c in zip((0.5, 1.0, 2.0), strengths, chi2, strict=True)
        ]

    dof = 10
    assert extension_multiple(pts(60.0, 40.0, 30.0), 1e-6, 0.0125, dof) == 4.0  # still 3.0 per dof, falling
    assert extension_multiple(pts(60.0, 40.0, 12.0), 1e-6, 0.0125, dof) is None  # 1.2 per dof: good enough
    assert extension_multiple(pts(60.0, 20.0, 30.0), 1e-6, 0.0125, dof) is None  # the best is inside the line
    assert extension_multiple(pts(60.0, 40.0, 30.0), 0.02, 0.0125, dof) is None  # not significant
    assert extension_multiple(pts(60.0, 40.0, 30.0), 1e-6, 0.0125, dof, bounds=(0.0, 4.0)) is None  # on the bound
    extended = pts(60.0, 40.0, 30.0) + [{"multiple": 4.0, "strength": 8.0, "chi2": 20.0}]
    assert extension_multiple(extended, 1e-6, 0.0125, dof, bounds=(0.0, 20.0)) == 8.0
    # the reverse run of a two-sided effect best, still poor and below its neighbour: the line goes on that way
    reverse = pts(60.0, 70.0, 80.0) + [{"multiple": -1.0, "strength": -2.0, "chi2": 30.0}]
    assert extension_multiple(reverse, 1e-6, 0.0125, dof, bounds=(-20.0, 20.0)) == -2.0
    assert extension_multiple(reverse, 1e-6, 0.0125, dof, bounds=(-2.0, 20.0)) is None  # on the bound
    reverse[-1]["chi2"] = 12.0
    assert extension_multiple(reverse, 1e-6, 0.0125, dof) is None  # 1.2 per dof: good enough


def test_only_a_two_sided_candidate_gets_a_reverse_run():
    """line_points: a candidate in ONE_SIDED gets the LINE_MULTIPLES only; a two-sided one also
    REVERSE_MULTIPLE, the strength on the other side of the start; extensions (``multiples`` given) none."""
    from calibrate.diagnose import LINE_MULTIPLES, REVERSE_MULTIPLE, line_points
    from calibrate.score_test import ONE_SIDED

    J, sigma, _, residual = _linear_problem(seed=2, n=40, hidden=0.8)
    rows = score_test(J, residual, sigma, ["present"], ["air_drag", "wall_friction"], ONE_SIDED)
    theta0 = np.array([0.3, 0.0, 0.0])
    lo, hi = np.full(3, -100.0), np.full(3, 100.0)
    points, owners, multiples = line_points(J, sigma, ["present"], ["air_drag", "wall_friction"], rows, theta0, lo, hi)
    assert multiples == [*LINE_MULTIPLES, *LINE_MULTIPLES, REVERSE_MULTIPLE] and owners == [0] * 3 + [1] * 4
    one, reverse = points[owners.index(1) + LINE_MULTIPLES.index(1.0)], points[-1]
    assert reverse - theta0 == pytest.approx(REVERSE_MULTIPLE * (one - theta0), rel=1e-9, abs=1e-12)
    _, _, given = line_points(
        J, sigma, ["present"], ["air_drag", "wall_friction"], rows, theta0, lo, hi, multiples=(4.0,)
    )
    assert given == [4.0, 4.0]


def test_calibration_yardstick_counts_the_optimisation_and_both_compare_runs():
    """One calibration = its optimisation + the before/after compare over 3 fresh fills each. With a
    re-fit, the optimisation is the fit's measured cost; without one, iterations x starts points of
    optimizer.seeds fills. Exact arithmetic: no tolerance."""
    from calibrate.config import OptimizerConfig
    from calibrate.diagnose import calibration_reference

    opt = OptimizerConfig(starts=2, seeds=2, iterations=6)
    # per point over 2 fills: 10 -> 5 per fill
    assert calibration_reference(10.0, 2, opt, fit_cost=100.0) == 100.0 + 2 * 3 * 5.0
    assert calibration_reference(10.0, 2, opt) == 6 * 2 * 2 * 5.0 + 2 * 3 * 5.0
    assert calibration_reference(10.0, 2, opt, fit_cost=0) == calibration_reference(10.0, 2, opt)


def test_budget_admits_an_extension_only_with_the_reserved_refit_inside_it():
    from calibrate.diagnose import affordable

    assert affordable(200.0, 50.0, 50.0, 100.0, 3.0)  # 300 <= 300
    assert not affordable(200.0, 50.0, 51.0, 100.0, 3.0)  # the reserved refit would pass the budget
    assert not affordable(260.0, 50.0, 0.0, 100.0, 3.0)
    assert affordable(1e9, 1.0, 0.0, 100.0, 0)  # 0: no cap
    assert affordable(1e9, 1.0, 0.0, 100.0, None)


def test_chi2_standard_error_matches_the_spread_of_chi2_over_fills():
    """chi2_se against Monte Carlo: draw the simulated mean of n fills around a fixed truth, recompute
    chi² each time. The estimate made from each draw's own (observed) residual is unbiased in the
    variance but for its floor (the variance at zero residual), which can only raise it: here, with
    residuals about as large as the noise, the mean of se² over the draws lies between the variance
    of chi² and 15 % above it (20 000 draws: ~1 % sampling error; measured 10 % above)."""
    from calibrate.diagnose import chi2_se

    rng = np.random.default_rng(3)
    keys = ["a", "b", "c"]
    measured = np.array([10.0, 2.0, 35.0])
    mu = np.array([9.0, 2.5, 33.0])  # the point's expected observables
    fill_std = np.array([1.5, 0.4, 3.0])
    sigma = np.array([1.0, 0.5, 2.0])
    n = 2
    good = np.ones(3, bool)
    sims = mu + fill_std / np.sqrt(n) * rng.normal(size=(20_000, 3))
    chi2 = (((measured - sims) / sigma) ** 2).sum(axis=1)
    spread = dict(zip(keys, fill_std, strict=True))
    se2 = [chi2_se(dict(zip(keys, row, strict=True)), spread, keys, measured, sigma, good, n) ** 2 for row in sims]
    assert 0.97 * chi2.var() <= np.mean(se2) <= 1.15 * chi2.var()
    # one fill: no std, no noise term
    assert chi2_se(dict(zip(keys, mu, strict=True)), {}, keys, measured, sigma, good, 1) == 0.0


def test_a_gap_inside_the_simulation_noise_makes_a_rival():
    """A confirmed chi² gap of 6.8 (above the fixed margin 4) is a rival when twice the combined noise
    of the two chi² values exceeds it, and not when the runs are precise."""
    from calibrate.diagnose import rivals

    J = np.array([[1.0, 0.2], [0.3, 1.0], [0.5, 0.5]])
    sigma = np.ones(3)

    def ranking(se, p_b=2e-3):
        return [
            {"effect": "a", "statistic": 9.0, "p_value": 1e-3, "refit_chi2": 16.2, "refit_chi2_se": se},
            {"effect": "b", "statistic": 8.0, "p_value": p_b, "refit_chi2": 23.0, "refit_chi2_se": se},
        ]

    noisy = rivals(J, sigma, [], ranking(3.0), ["a", "b"])
    assert [r["effect"] for r in noisy] == ["b"]
    assert noisy[0]["gap_noise"] == pytest.approx(2 * np.hypot(3.0, 3.0))
    assert rivals(J, sigma, [], ranking(0.5), ["a", "b"]) == []
    # a candidate its own test does not find (p = 0.08 > 0.05 / 2) gets no noise allowance
    assert rivals(J, sigma, [], ranking(3.0, p_b=0.08), ["a", "b"]) == []


def _contenders():
    top = {"effect": "cohesion", "refit_chi2_dof": 1.1, "refit_chi2": 16.0, "p_value": 1e-6}
    rival = {"effect": "air_drag", "refit_chi2_dof": 1.5, "refit_chi2": 23.0, "p_value": 1e-5}
    close = [{"effect": "air_drag", "statistic_gap": 7.0, "gap_noise": 9.5, "pattern_correlation": 0.9}]
    best = {"cohesion": np.array([0.0, 0.06]), "air_drag": np.array([8.4, 0.0])}
    return [top, rival], close, best


def test_tie_break_runs_only_the_fills_the_budget_can_pay_for():
    """The tie-break's fills are capped by the budget's room: room for 2 contenders x 2 fills is no
    more than the line's 2 fills, so nothing runs (the problem is never touched: None) and the reason
    says how many fills were affordable; with one contender there is nothing to decide."""
    from calibrate.diagnose import tie_break

    ranking, close, best = _contenders()
    args = (["a"], np.zeros(1), np.ones(1), np.ones(1, bool))
    out = tie_break(None, ranking, close, best, (0, 1), 6, args, 15, per_fill=10.0, room=45.0)
    assert out["candidates"] == ["cohesion", "air_drag"]
    assert "room for 2 fills per contender, no more than the line's 2" in out["skipped"]
    assert "particle_steps" not in out and "tie_break" not in ranking[0]  # nothing changed
    out = tie_break(None, ranking, [], best, (0, 1), 6, args, 15, per_fill=10.0, room=None)
    assert "fewer than two contenders" in out["skipped"]
    best.pop("air_drag")  # a rival without complete runs (a static effect) cannot be repeated
    assert "skipped" in tie_break(None, ranking, close, best, (0, 1), 6, args, 15, per_fill=10.0, room=None)


def test_paired_slopes_cancel_the_fill_noise_and_report_their_own_error():
    """Per-fill paired differences: a fill-to-fill scatter common to both points (std 10) cancels, so the
    slope (2.0 and -1.0 over steps 0.1 and 0.2) is found to the independent noise's level (std 0.01 per
    value: slope error about 0.01 * sqrt(2) / step / sqrt(fills), tolerance 5 of those); the covariance is
    the covariance of the per-fill slopes over the fills / n; a fill with a missing value is left out; with
    fewer than two fills there is no slope and no claimed precision."""
    from calibrate.fd_jacobian import fd_steps, paired_slopes

    rng = np.random.default_rng(3)
    fills = 400
    common = 10.0 * rng.normal(size=fills)
    steps = np.array([0.1, 0.2])
    base = 5.0 + common + 0.01 * rng.normal(size=fills)
    shifted = np.stack([5.0 + common + s * k for s, k in zip((2.0, -1.0), steps, strict=True)])
    shifted += 0.01 * rng.normal(size=shifted.shape)
    slope, cov = paired_slopes(base, shifted, steps)
    err = 0.01 * np.sqrt(2) / steps / np.sqrt(fills)
    assert np.all(np.abs(slope - [2.0, -1.0]) < 5 * err)
    per_fill = (shifted - base) / steps[:, None]
    np.testing.assert_allclose(cov, np.cov(per_fill, ddof=1) / fills, rtol=1e-12)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), err, rtol=0.2)  # the reported error is the real one
    base[0] = np.nan
    slope_nan, _ = paired_slopes(base, shifted, steps)
    np.testing.assert_allclose(slope_nan, per_fill[:, 1:].mean(axis=1), rtol=1e-12)
    zero, zero_cov = paired_slopes(base[:2], shifted[:, :2], steps)  # one finite fill left
    assert not zero.any() and not zero_cov.any()
    # the step: a tenth of the range, turned inwards at the upper bound
    np.testing.assert_allclose(fd_steps([0.5, 0.95], [0.0, 0.0], [1.0, 1.0]), [0.1, -0.1])


def test_explanation_of_a_static_verdict_fixes_it_instead_of_bounding_it():
    """diagnosis.md's snippet for a size_spread verdict: the best strength of its complete runs and no
    bounds -- jaxdem calibrate refuses bounds on a static effect, and the snippet once offered [-1, 1]."""
    from calibrate.diagnosis_report import explain

    entry = {
        "effect": "size_spread",
        "z": 4.0,
        "statistic": 16.0,
        "p_value": 6e-5,
        "one_step_strength": 0.21,
        "refit_points": [
            {"multiple": 0.5, "strength": 0.1, "chi2": 20.0, "chi2_dof": 2.0},
            {"multiple": 1.0, "strength": 0.2, "chi2": 12.0, "chi2_dof": 1.2},
        ],
        "refit_strength": 0.2,
        "refit_chi2_dof": 1.2,
        "fitted_chi2_dof": 1.2,
        "method": "finite difference",
    }
    text = explain([entry], "size_spread", 3.0, 0.01)
    snippet = text.split("```toml")[1].split("```")[0]
    assert "[effects.size_spread]" in snippet and "strength = 0.2" in snippet and "bounds" not in snippet
    assert "cannot be calibrated by gradient" in text
    traced = explain([{**entry, "effect": "air_drag"}], "air_drag", 3.0, 0.01)
    assert "bounds = [0, 20]" in traced.split("```toml")[1]  # the catalog's range
    # the range the diagnosis tried it in, raised where an experiment's base would go negative
    kept = explain([{**entry, "effect": "rolling_friction", "bounds": [0.0, 0.3]}], "rolling_friction", 3.0, 0.01)
    assert "bounds = [0, 0.3]" in kept.split("```toml")[1]
