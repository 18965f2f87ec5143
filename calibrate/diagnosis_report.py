"""What a diagnosis says: the explanation in words (diagnosis.md), the strength it recommends, the figure.

Contract: functions of a finished ranking (the entries :func:`calibrate.diagnose.diagnose` fills in:
score test, confirmation points, refit, tie-break) and of the fitted model's chi²/dof; nothing here runs
a simulation or changes an entry. :func:`recommended_strength` chooses the strength to add the verdict's
effect at (also what :mod:`calibrate.proof` calibrates from); :func:`explain` writes the Markdown,
:func:`_plot` the PNG.
"""

from __future__ import annotations

import math

from jaxdem.study.catalog import get_entry

from . import score_test as stats  # RIVAL_MARGIN read when used, so that a patch of it reaches the words
from .candidates import candidate_bounds


def explain(ranking: list, verdict: str, chi2_dof: float, threshold: float, close: list = (), tie=None) -> str:
    lines = [f"The fitted model has chi2/dof = {chi2_dof:.2f}."]
    if tie and "particle_steps" in tie:
        by_name = {e["effect"]: e for e in ranking}
        moved = ", ".join(
            f"'{n}' {by_name[n]['tie_break']['line_chi2_dof']:.2f} -> {by_name[n]['tie_break']['chi2_dof']:.2f}"
            for n in tie["candidates"]
        )
        lines.append(
            f"The line's runs left {len(tie['candidates']) - 1} rival(s) within the simulation noise of the top "
            f"candidate, so their best points were run again over {tie['fills']} fills (chi2/dof over "
            f"the line's fills -> over {tie['fills']}): {moved}; the ranking below uses the latter."
        )
    elif tie:
        lines.append(f"Rivals remained, but they were not run again over more fills: {tie['skipped']}.")
    if verdict == "none":
        lines.append(
            "No missing effect stands out: no candidate's score test is significant at 5 % (Holm over the "
            f"candidates: the smallest p below {threshold:.3g}, the next below 0.05/(K-1), ...) with a refit that "
            "lowers chi2/dof."
        )
    elif len(ranking) > 1 and ranking[0]["statistic"] < max(e["statistic"] for e in ranking):
        steepest = max(ranking, key=lambda e: e["statistic"])
        lines.append(
            f"Ranked by the chi2/dof each significant candidate reaches when added: '{verdict}' fits better "
            f"than '{steepest['effect']}', whose score at zero strength is larger (z = {steepest['z']:.2f}) "
            f"but whose runs reached only chi2/dof = {steepest['fitted_chi2_dof']:.2f}."
        )
    if verdict != "none":
        top = ranking[0]
        direction = "positive" if top["z"] > 0 else "negative"
        found = (
            f"The misfit points to '{verdict}': score z = {top['z']:.2f} (p = {top['p_value']:.2g}), "
            f"a {direction} strength would reduce it; the linearised fit puts it at {_g(top.get('one_step_strength'))}"
            f"{_confirmation(top)}."
        )
        if get_entry(verdict).traced:  # the range it was tried in (else its own: a plug-in's, those it declared)
            lo, hi = top.get("bounds") or candidate_bounds(verdict)
            guess = recommended_strength(top, (lo, hi))
            lines.append(found + " Add it to model.toml and run jaxdem calibrate on the study:")
            toml = [f"strength = {guess:.4g}", f"bounds = [{lo:g}, {hi:g}]"]
        else:  # size_spread changes the radii: no gradient reaches it, so it is fixed, not calibrated
            guess = recommended_strength(top, (-math.inf, math.inf))
            lines.append(
                found + f" '{verdict}' changes static quantities (the particle radii) and cannot be calibrated by "
                "gradient: fix it in model.toml at the best strength its complete runs reached and check it with "
                "jaxdem compare on other seeds (jaxdem calibrate fits the model's other free parameters with it fixed):"
            )
            toml = [f"strength = {guess:.4g}"]
        lines += ["", "```toml", f"[effects.{verdict}]", *toml, "```"]
        if close:
            names = ", ".join(
                f"'{r['effect']}' (chi2 gap {r['statistic_gap']:.2g}"
                + (f", twice its simulation noise {r['gap_noise']:.2g}" if r.get("gap_noise") else "")
                + f", pattern correlation {_g(r['pattern_correlation'])})"
                for r in close
            )
            lines += [
                "",
                f"**Not decisive:** {names} would explain the misfit about as well (a fit with either leaves "
                f"chi2 within {stats.RIVAL_MARGIN:g}, or within twice the simulation noise of the two chi² values, "
                "of the other). Before trusting "
                f"'{verdict}', add experiments whose conditions move these effects differently (fall "
                "height, particle size, outlet), or calibrate each and compare on fresh seeds.",
            ]
    lines.append("")
    lines.append("| effect | z | p | one-step strength | refit chi2/dof | refit strength | method |")
    lines.append("|---|---|---|---|---|---|---|")
    for e in ranking:
        rc = "-" if e["refit_chi2_dof"] is None else f"{e['refit_chi2_dof']:.2f}"
        rs = _g(e["refit_strength"])
        lines.append(
            f"| {e['effect']} | {e['z']:.2f} | {e['p_value']:.2g} | {_g(e.get('one_step_strength'))} | {rc} | {rs} "
            f"| {e['method']} |"
        )
    return "\n".join(lines)


def _confirmation(entry: dict) -> str:
    if entry.get("refit_points"):
        pts = entry["refit_points"]
        tried = ", ".join(f"{t['strength']:.3g} -> {t['chi2_dof']:.2f}" for t in pts)
        edge = ""
        best = min(pts, key=lambda t: t["chi2"])
        if len(pts) > 1 and best["multiple"] == max(t["multiple"] for t in pts):
            edge = "; that is the largest step tried, so the best strength may lie further out"
            if entry.get("extension_skipped"):
                edge += f" (not run further: {entry['extension_skipped']})"
        fills = f" over {entry['tie_break']['fills']} fills" if entry.get("tie_break") else ""
        return (
            f", and complete runs with it reached chi2/dof = {entry['refit_chi2_dof']:.2f}{fills} at strength "
            f"{entry['refit_strength']:.3g} (strength -> chi2/dof over the line's fills: {tried}{edge})"
        )
    if entry.get("refit_chi2_dof") is not None:
        return (
            f", and a short refit with it reached chi2/dof = {entry['refit_chi2_dof']:.2f} at strength "
            f"{_g(entry['refit_strength'])}"
        )
    return f", which would bring chi2/dof to {entry['fitted_chi2_dof']:.2f} in the linearised model"


def recommended_strength(entry: dict, bounds) -> float:
    """The strength to add a ranked candidate at, inside the bounds: the best of its confirmation runs
    where it has them (they include the linearised one-step estimate, so that point is never worse in
    chi²), else the one-step estimate, else a gradient refit's strength; 0 when there is none.

    Why not the gradient refit first: on small_rolling_friction (session 6) the one-step estimate was
    0.158 against the truth's 0.15, while the two-iteration refit had not moved from its start (0.02)."""
    value = entry.get("refit_strength") if entry.get("refit_points") else None
    if value is None:
        value = entry.get("one_step_strength")
    if value is None:
        value = entry.get("refit_strength")
    return 0.0 if value is None else float(min(max(value, bounds[0]), bounds[1]))


def _g(value) -> str:
    return "-" if value is None else f"{value:.3g}"


def _plot(path, ranking, threshold, chi2_dof, line_multiples):
    """Left: the score statistics against the significance threshold. Right: chi²/dof of each
    candidate's confirmation runs against its strength, the fitted model's chi²/dof as a line.
    ``line_multiples``: the multiples every line starts with (:data:`calibrate.diagnose.LINE_MULTIPLES`),
    always ticked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import norm

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.8))
    names = [e["effect"] for e in ranking]
    ax.barh(names[::-1], [e["statistic"] for e in ranking][::-1], color="tab:blue")
    ax.axvline(norm.isf(threshold) ** 2, color="r", ls="--", label=f"threshold (p = {threshold:.3g}, one-sided)")
    ax.set_xlabel("score statistic z²")
    ax.set_title("missing-effect ranking (best first)")
    ax.legend(fontsize=8)
    for e in ranking:
        pts = sorted(e.get("refit_points") or [], key=lambda t: t["multiple"])
        if pts:
            best = min(pts, key=lambda t: t["chi2_dof"])
            label = f"{e['effect']} (best {best['chi2_dof']:.2f} at {best['strength']:.3g})"
            bx.plot([t["multiple"] for t in pts], [t["chi2_dof"] for t in pts], "o-", label=label)
    bx.axhline(chi2_dof, color="k", ls="--", lw=1, label="without any (fitted model)")
    bx.axhline(1.0, color="0.6", ls=":", lw=1)
    bx.set_xscale("symlog", base=2, linthresh=0.5)  # the reverse run of a two-sided effect is negative
    bx.set_yscale("log")
    ticks = sorted({t["multiple"] for e in ranking for t in e.get("refit_points") or []} | set(line_multiples))
    bx.set_xticks(ticks, [f"{m:g}" for m in ticks])
    bx.set_xlabel("strength / linearised fit (one-step estimate)")
    bx.set_ylabel("chi²/dof")
    bx.set_title("confirmation runs along each linearised fit")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


__all__ = ["explain", "recommended_strength"]
