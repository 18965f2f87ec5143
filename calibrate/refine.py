"""Refinement rounds: correct the proxy's targets by what the confirmations measured and optimise again, or
confirm the point between two confirmed candidates that bracket the measurements.

Contract: a calibration job optimises on a proxy scene and confirms on another
(the paper's scene with ``--full``; fresh fills of the proxy otherwise). Where
the confirmation misses, :func:`shifted_targets` gives the targets of the next
round: each measured value minus the offset between the confirmed mean and the
proxy's mean at the same candidate,

    target'_k = target_k - (confirmed_k(theta*) - proxy_k(theta*)),

so that a proxy point meeting target' is, to first order, a confirmed point
meeting the target (the constant-offset form of what the space-mapping
literature calls output space mapping, e.g. Bandler et al., IEEE Trans.
Microwave Theory Tech. 52, 2004). :func:`stop_reason` says why no further round is worth running;
:func:`round_seed0` gives every round's confirmation its own fresh fills.

Why: the proxy (600 particles, 100 mm pad, 1.5 s) and the paper's scene
disagree at the same parameters by more than the measurement std, and by a
different amount per observable: at session 38's mixture candidate the proxy's
image angle was 35.46 deg and the paper's scene's 39.21 deg (+3.75), the
formula angle 36.94 against 36.51 (-0.43), and the measurement std is 1.03 and
0.59 deg. An optimiser that meets the targets on the proxy therefore misses them
on the scene it is confirmed on; one that meets the shifted targets need not.

The offset is estimated from two noisy means: the confirmation's (its standard
error, 0.6 deg over nine fills on the paper's scene) and the proxy's over the
optimiser's seeds. The proxy's seeds are the same at every iterate (common
random numbers), so their part of the offset is the same wherever the next
round looks near the candidate and cancels; the confirmation's part does not,
which is why each round confirms on fills of its own (:func:`round_seed0`)
instead of on those its targets were corrected with.

From the second refinement round on, two candidates have been confirmed, and
:func:`scene_gains` measures how much the confirmed scene moved per degree the
proxy moved between them (a secant, per observable). The constant offset
assumes a gain of 1; session 39's mixture measured 1.98 on the formula angle
(the paper's scene moved 3.24 deg where the proxy moved 1.64), which is why its
one constant-offset round overshot. :func:`next_targets` then aims the proxy at

    target'_k = proxy_k(last) + (target_k - confirmed_k(last)) / gain_k,

which is the constant-offset form for a gain of 1 and the secant through both
confirmed candidates otherwise. A gain is used only where its confirmed change
is resolved (at least ``GAIN_SIGNIFICANCE`` standard errors of the difference of
the two means) and positive; it is clipped to ``GAIN_BOUNDS``, so that one noisy
round cannot make the next step four times larger or smaller than the offset's.
Elsewhere the gain stays 1, and the reason is recorded.

Once two confirmed candidates bracket the measurements, the proxy is not needed
to find a point between them: :func:`confirmed_segment` fits the confirmed
observables linearly along the segment from the best confirmed candidate to the
second best, ``y(t) = y_a + t (y_b - y_a)``, takes the ``t`` that minimises
``sum_k ((y_k(t) - target_k) / std_k)^2`` and confirms that point directly (a
segment round: no optimisation, one candidate on fills of its own). Why:
session 40's mixture round 2 let the proxy choose, and its best point lay 0.28
of the search range from both confirmed candidates (confirmed 35.65 / 31.93
deg, loss 108.6), while rounds 0 and 1 (0.08 of the range apart) had
confirmed 39.21 / 36.51 and 41.10 / 39.75 deg against 40.08 / 37.55: a
bracket on both angles, with the line's best point at t = 0.34. A segment round
is run only where the best point lies inside the segment (``SEGMENT_ENDS`` from
either end: otherwise it would extrapolate, or confirm a point already
confirmed) and at least one confirmed change along it is resolved at
``GAIN_SIGNIFICANCE`` standard errors (otherwise the line is noise); elsewhere
the round optimises on the proxy as above, and the reason is recorded.

A segment round's point lies on the line it was placed on, so a later round
fits that line to every confirmation on it, not to its two ends alone: least
squares in ``t``, weighted by the fills, with the scatter of one fill pooled
over the points, and the slope's standard error from it. Why: at nine fills a
confirmed mean is uncertain by 0.4-0.7 deg, as much as the measurement std of
the mixture's formula angle (0.59), so the two ends' secant is noise-limited;
session 41's segment point (t = 0.335, confirmed 38.52 / 36.65 deg, predicted
39.84 / 37.60) is 1.5 standard errors from the secant on each angle, and the
line through all three confirmations (27 fills) moves the best point to
t = 0.448. A point nearly on the line but not placed there (another round's
candidate) is left out: ``LINE_TOLERANCE``.
"""

from __future__ import annotations

import math

from .config import Target

ROUND_SEED_STRIDE = 1000  # round r confirms on seeds confirm_seed0 + r * stride, ...: never a fill seen before


def round_seed0(confirm_seed0: int, round_index: int) -> int:
    return confirm_seed0 + ROUND_SEED_STRIDE * round_index


def offsets(targets, confirmed: dict, proxy: dict) -> dict:
    """Per target: confirmed mean minus the proxy's mean at the same candidate (NaN where either is missing).

    ``confirmed``: observable -> {"mean", ...} (a confirmation's candidate); ``proxy``: observable -> mean
    (the optimiser's evaluation of that candidate)."""
    out = {}
    for t in targets:
        c = confirmed.get(t.name, {}).get("mean", math.nan)
        p = proxy.get(t.name, math.nan)
        out[t.name] = float(c - p) if math.isfinite(c) and math.isfinite(p) else math.nan
    return out


def shifted_targets(targets, offset: dict) -> tuple:
    """The next round's proxy targets: each value minus its offset, the measurement std unchanged."""
    return tuple(Target(t.name, t.value - offset[t.name], t.std) for t in targets)


GAIN_BOUNDS = (0.25, 4.0)  # a secant outside: clipped (a step at most 4x, at least 1/4 of the offset's)
GAIN_SIGNIFICANCE = 2.0  # the confirmed change between two rounds, in standard errors, before a gain is used


def _standard_error(confirmed: dict) -> float:
    n = confirmed.get("n_seeds", 0)
    return confirmed.get("std", math.nan) / math.sqrt(n) if n and n > 1 else math.nan


def scene_gains(targets, earlier: dict, last: dict) -> dict:
    """Per target: ``{"gain", "why"}``, the confirmed scene's change per unit change of the proxy between two
    rounds' candidates. ``earlier`` and ``last``: ``{"proxy": name -> mean, "confirm": name -> {"mean",
    "std", "n_seeds"}}`` of the two rounds. A gain of 1 (the constant offset) where the secant is not usable,
    with the reason."""
    out = {}
    lo, hi = GAIN_BOUNDS
    for t in targets:
        a_c, b_c = earlier["confirm"].get(t.name, {}), last["confirm"].get(t.name, {})
        dy = b_c.get("mean", math.nan) - a_c.get("mean", math.nan)
        dp = last["proxy"].get(t.name, math.nan) - earlier["proxy"].get(t.name, math.nan)
        se = math.hypot(_standard_error(a_c), _standard_error(b_c))
        if not (math.isfinite(dy) and math.isfinite(dp) and math.isfinite(se)) or dp == 0.0:
            out[t.name] = {"gain": 1.0, "why": "no secant (a mean, a standard error or a proxy change missing)"}
        elif abs(dy) < GAIN_SIGNIFICANCE * se:
            out[t.name] = {
                "gain": 1.0,
                "why": f"confirmed change {dy:+.3g} not resolved (SE {se:.2g}); constant offset",
            }
        elif dy / dp <= 0.0:
            out[t.name] = {
                "gain": 1.0,
                "why": f"the scene moved {dy:+.3g} where the proxy moved {dp:+.3g}; constant offset",
            }
        else:
            g = dy / dp
            clipped = min(max(g, lo), hi)
            why = f"secant {dy:+.3g} / {dp:+.3g} = {g:.3g}" + (f", clipped to {clipped:g}" if clipped != g else "")
            out[t.name] = {"gain": clipped, "why": why}
    return out


def next_targets(targets, confirmed: dict, proxy: dict, gain: dict | None = None) -> tuple[tuple, dict]:
    """The next round's proxy targets and their shift (``target - target'``) from the last round's confirmed
    means and proxy values; ``gain``: :func:`scene_gains`'s, None for the constant offset (gain 1). For a
    gain of 1 the shift is exactly :func:`offsets`'s, so a round run before gains existed keeps its identity."""
    shift = offsets(targets, confirmed, proxy)
    for t in targets:
        g = 1.0 if gain is None else gain[t.name]["gain"]
        if g != 1.0:
            # target' = p + (target - y) / g, i.e. shift = (y - p) + (target - y) (1 - 1/g)
            y = confirmed[t.name]["mean"]
            shift[t.name] = shift[t.name] + (t.value - y) * (1.0 - 1.0 / g)
    return shifted_targets(targets, shift), shift


SEGMENT_ENDS = 0.05  # a best point within 5 % of the segment's length of an end: no bracket, a proxy round
LINE_TOLERANCE = 1e-9  # a candidate this far off the line (relative, per-parameter scaled): not on it


def _line_position(params: dict, a: dict, b: dict) -> float | None:
    """Where ``params`` lies on the line ``a + t (b - a)``, or None where it is off the line. Each
    parameter is scaled by its larger magnitude at the two ends, so that a friction of 0.6 and a surface
    energy of 0.008 J/m^2 count alike; a segment round's point is ``a + t (b - a)`` to rounding."""
    names = list(a)
    scale = [max(abs(a[n]), abs(b[n])) or 1.0 for n in names]
    d = [(b[n] - a[n]) / s for n, s in zip(names, scale, strict=True)]
    p = [(params[n] - a[n]) / s for n, s in zip(names, scale, strict=True)]
    dd = sum(x * x for x in d)
    t = sum(x * y for x, y in zip(p, d, strict=True)) / dd
    off = math.sqrt(sum((y - t * x) ** 2 for x, y in zip(d, p, strict=True)) / dd)
    return t if off <= LINE_TOLERANCE else None


def _line_fit(points: list, name: str) -> dict:
    """The straight line through the confirmed means of one observable at the positions ``t`` of
    ``points`` (``(t, summary)``), and the standard error of its slope. Two points: the secant (the line
    through both means, exactly). More: least squares weighted by the number of fills, the scatter of one
    fill pooled over the points (each point's own std over nine fills is uncertain by about 25 %, more than
    the heap's scatter changes along a short segment). The slope's standard error is the pooled std over
    ``sqrt(sum n (t - mean t)^2)``, which for two points of equal fills is the standard error of the
    difference of their means."""
    ts = [t for t, _ in points]
    obs = [s["confirm"][name] for _, s in points]
    ns = [o["n_seeds"] for o in obs]
    dof = sum(n - 1 for n in ns if n > 1)
    ss = sum((n - 1) * o["std"] ** 2 for n, o in zip(ns, obs, strict=True) if n > 1)
    pooled = math.sqrt(ss / dof) if dof and math.isfinite(ss) else math.nan
    n_all = sum(ns)
    t_bar = sum(n * t for n, t in zip(ns, ts, strict=True)) / n_all
    sxx = sum(n * (t - t_bar) ** 2 for n, t in zip(ns, ts, strict=True))
    if len(points) == 2:
        # the secant: exact at both ends, and the same arithmetic as before lines had more points (t = 0, 1)
        slope = (obs[1]["mean"] - obs[0]["mean"]) / (ts[1] - ts[0])
        intercept = obs[0]["mean"] - slope * ts[0]
    else:
        y_bar = sum(n * o["mean"] for n, o in zip(ns, obs, strict=True)) / n_all
        slope = sum(n * (t - t_bar) * (o["mean"] - y_bar) for n, t, o in zip(ns, ts, obs, strict=True)) / sxx
        intercept = y_bar - slope * t_bar
    return {"intercept": intercept, "slope": slope, "slope_se": pooled / math.sqrt(sxx)}


def confirmed_segment(targets, summaries: list) -> tuple[dict | None, str]:
    """The point on the line through the two best confirmed candidates that the confirmations along it put
    nearest the measurements, or None, and why. ``summaries``: the rounds' summaries (``round``,
    ``params_si``, ``confirm``: name -> {"mean", "std", "n_seeds"}, ``confirmed_loss``). The point:
    ``{"between": [a, b], "t", "params_si", "predicted", "predicted_loss", "resolved", "fitted"}``: ``a``
    and ``b`` the rounds at the line's two outermost confirmed points, the earlier first, ``t`` from ``a``
    towards ``b``, its parameters ``a + t (b - a)`` in
    SI, ``predicted`` the line's observables there, ``fitted`` the rounds whose confirmations the line was
    fitted to (the two best, and every other round confirmed on the same line: an earlier segment
    round's point). With only the two, the line passes through both confirmed means."""
    # a finite confirmed loss is a finite confirmed mean on every target (the loss is made of them)
    usable = [s for s in summaries if math.isfinite(s["confirmed_loss"])]
    if len(usable) < 2:
        return None, "fewer than two candidates confirmed on every target"
    a, b = sorted(usable, key=lambda s: s["confirmed_loss"])[:2]
    points = [(0.0, a), (1.0, b)]
    for s in usable:
        if s is a or s is b:
            continue
        t = _line_position(s["params_si"], a["params_si"], b["params_si"])
        if t is not None:
            points.append((t, s))
    points.sort(key=lambda p: p[0])
    # fitted in the a -> b frame, in order of t: two points are then (0, a), (1, b), the old secant's arithmetic
    fits = {t.name: _line_fit(points, t.name) for t in targets}
    if points[0][1]["round"] > points[-1][1]["round"]:
        # the line read from its earlier-round end, whichever end confirmed best: "between rounds 0 and 1 at
        # t = 0.41", not "between rounds 1 and 0 at t = 0.59" (the parameters do not depend on it)
        points.reverse()
    (t_lo, lo), (t_hi, hi) = points[0], points[-1]
    num = den = 0.0
    resolved = []
    for t in targets:
        f = fits[t.name]
        w = 1.0 / t.std**2
        num += w * f["slope"] * (t.value - f["intercept"])
        den += w * f["slope"] * f["slope"]
        if math.isfinite(f["slope_se"]) and abs(f["slope"]) >= GAIN_SIGNIFICANCE * f["slope_se"]:
            resolved.append(t.name)
    pair = f"rounds {lo['round']} and {hi['round']}"
    along = f" (fitted to rounds {', '.join(str(s['round']) for _, s in points)})" if len(points) > 2 else ""
    if not resolved:
        return None, f"no confirmed change between {pair}{along} is resolved at {GAIN_SIGNIFICANCE:g} SE"
    t_best = num / den  # den > 0: a resolved change is not zero
    u = (t_best - t_lo) / (t_hi - t_lo)  # from the earlier end; for two points t itself or 1 - t
    if not SEGMENT_ENDS <= u <= 1.0 - SEGMENT_ENDS:
        return None, f"the line through {pair}{along} is nearest the measurements at t = {u:.3g}: no bracket"
    names = list(a["params_si"])
    params = {n: a["params_si"][n] + t_best * (b["params_si"][n] - a["params_si"][n]) for n in names}
    predicted = {t.name: fits[t.name]["intercept"] + t_best * fits[t.name]["slope"] for t in targets}
    point = {
        "between": [lo["round"], hi["round"]],
        "t": u,
        "params_si": params,
        "predicted": predicted,
        "predicted_loss": sum(((predicted[t.name] - t.value) / t.std) ** 2 for t in targets),
        "resolved": resolved,
        "fitted": [s["round"] for _, s in points],
    }
    return point, f"{pair} bracket the measurements (t = {u:.3g}){along}"


def stop_reason(targets, within_std: dict, offset: dict, optimiser_stopped, complete: bool = True) -> str | None:
    """Why another round is not run, or None. A confirmation that did not finish (Ctrl-C, SIGTERM): its
    means are of heaps still forming, not an offset. Within every std: nothing left to correct. A non-finite
    offset (a heap without a fitted flank, a candidate whose fills all failed): no correction to make.
    An optimisation that stopped (non-finite loss, a parameter run onto its bound): its candidate is the
    last good iterate, not a converged one, and the user is told why in ``stopped`` instead."""
    if not complete:
        return "the last confirmation did not finish (interrupted); rerun the same command to resume"
    if all(within_std.get(t.name, False) for t in targets):
        return "confirmed within the std of every target"
    if optimiser_stopped:
        return f"the round's optimisation stopped early ({optimiser_stopped})"
    bad = [name for name, v in offset.items() if not math.isfinite(v)]
    if bad:
        return f"no offset for {', '.join(bad)} (missing from the proxy or the confirmation)"
    return None


__all__ = [
    "GAIN_BOUNDS",
    "GAIN_SIGNIFICANCE",
    "LINE_TOLERANCE",
    "ROUND_SEED_STRIDE",
    "SEGMENT_ENDS",
    "confirmed_segment",
    "next_targets",
    "offsets",
    "round_seed0",
    "scene_gains",
    "shifted_targets",
    "stop_reason",
]
