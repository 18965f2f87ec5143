"""The hidden-effect proof: synthesize a study, compare, diagnose, add the verdict, calibrate, score.

Contract: :func:`prove_design` runs the whole missing-effect workflow on one
synthetic design, the way a user would on a real study, and only at the end
opens the answer key (``truth.json``) to score it:

1. ``synthesize`` the design into ``out/study`` (truth runs reused when complete);
2. ``compare`` the starting model (the study's materials, no effects) -- does it
   flag the misfit?
3. ``diagnose`` it over the candidate effects -- which one does it recommend?
4. if it recommends one, add that effect with bounds to the model, at the
   strength the diagnosis recommends (:func:`calibrate.diagnose.recommended_strength`), and ``calibrate``
   it on the study: chi²/dof before and after, the recovered strength and its
   Laplace std. A static verdict (``size_spread``: no gradient reaches the radii) is not
   calibrated: it is fixed at the best point of its confirmation line, whose chi² scan gives its
   std, and compared on fresh fills.

With ``resume=True`` a compare or diagnosis already finished in ``out`` on the same
study (and, for the diagnosis, the same candidates and fill seeds) is read back instead
of run again, and the calibration resumes from its checkpoint: a proof killed during
its calibration goes on where it stopped.

It returns one JSON-serialisable row; :func:`score_row` states the targets of
the proof (hidden effect ranked first, chi²/dof from above 5 to below 1.5,
strength within 2 sigma -- of a std the data made at most half the prior's --, no verdict
on a control) and which of them hold.
Used by ``experiments/hidden_effect_proof.py``, the slow test
``tests/test_hidden_effect.py`` and the missing-effect notebook.
"""

from __future__ import annotations

import json
from pathlib import Path

from jaxdem.study.catalog import get_entry

from .candidates import candidate_bounds  # the bounds the verdict's effect is calibrated within
from .diagnosis_report import recommended_strength

# the targets of the proof (issue: "from above 5 to below 1.5", "within 2 sigma")
FLAG_CHI2_DOF = 5.0
FITTED_CHI2_DOF = 1.5
RECOVERY_SIGMAS = 2.0
# "within its reported uncertainty" means something only where the data fix the strength: the posterior
# std at most this fraction of the prior's (the uniform distribution over the bounds) -- session 13's
# small_rolling_friction calibration reported the prior's own std (0.115 on [-0.1, 0.3]), its six
# evaluated strengths 0.262-0.280 too close together for their slopes to rise above the fill noise
MAX_STD_OF_PRIOR = 0.5
RANKING_KEYS = ("effect", "z", "statistic", "p_value", "refit_chi2_dof", "refit_strength", "one_step_strength")


def _finished(path: Path, study_dir: Path, **same):
    """The JSON result at ``path`` if it exists and was made on ``study_dir`` with the values ``same``
    (key -> value, read from the result), else None."""
    if not path.exists():
        return None
    result = json.loads(path.read_text())
    if Path(result.get("study", "")).resolve() != study_dir.resolve():
        return None
    return result if all(result.get(k) == v for k, v in same.items()) else None


def prove_design(design, out_dir, *, optimizer, candidates=None, progress=True, resume=False) -> dict:
    """Run the workflow of the module docstring on ``design`` (a shipped name or a design file).

    ``candidates``: the effects the diagnosis tries; None, as for ``jaxdem diagnose``, is every catalog
    effect (and registered plug-in) the starting model lacks."""
    from jaxdem.study import load_model, load_study
    from jaxdem.study.compare import compare
    from jaxdem.study.synthetic import synthesize

    from .diagnose import default_candidates, diagnose
    from .study_job import calibrate_study

    out = Path(out_dir)
    study_dir = out / "study"
    if not (study_dir / "measurements.csv").exists():
        synthesize(design, study_dir, progress=progress, overwrite=True)
    study = load_study(study_dir)
    model = load_model(None)
    candidates = list(candidates or default_candidates(model))
    cmp = _finished(out / "compare" / "compare.json", study_dir, model=None) if resume else None
    if cmp is None:
        cmp = compare(study, model, out / "compare", progress=progress, overwrite=True)
    diag = None
    if resume:
        diag = _finished(out / "diagnose" / "diagnosis.json", study_dir, model=None, seeds=list(range(optimizer.seeds)))
        if diag is not None and sorted(r["effect"] for r in diag["ranking"]) != sorted(candidates):
            diag = None
    if diag is None:
        diag = diagnose(
            study, model, out / "diagnose", candidates=list(candidates), optimizer=optimizer, progress=progress
        )
    row = {
        "design": str(design),
        "compare_chi2_dof": cmp["chi2"]["chi2_per_dof"],
        "compare_failures": cmp["failures"],
        "diagnose_chi2_dof": diag["chi2_dof"],
        "verdict": diag["verdict"],
        "ranking": [{k: r.get(k) for k in RANKING_KEYS} for r in diag["ranking"]],
        "diagnose_particle_steps": diag["cost"]["particle_steps"],
    }
    if diag["verdict"] != "none" and not get_entry(diag["verdict"]).traced:
        row.update(_fix_static_verdict(study, model, diag, out, optimizer, progress))
    elif diag["verdict"] != "none":
        name = diag["verdict"]
        entry = next(r for r in diag["ranking"] if r["effect"] == name)
        bounds = tuple(entry.get("bounds") or candidate_bounds(name))  # the range the diagnosis tried it in
        start = recommended_strength(entry, bounds)
        row["calibrate_start"] = start
        with_effect = model.with_effect(name, start, bounds)
        cal = calibrate_study(study, with_effect, out / "calibrate", optimizer=optimizer, progress=progress)
        row.update(
            chi2_dof_before=cal["chi2_dof_before"],
            chi2_dof_after=cal["chi2_dof_after"],
            recovered=cal["params"][f"effects.{name}"],
            recovered_std=cal["param_std"][f"effects.{name}"],
            recovered_prior_std=cal["identifiability"]["prior_std"][f"effects.{name}"],
            calibrate_particle_steps=cal["cost"]["particle_steps"],
        )
        scan = (cal["identifiability"].get("slices") or {}).get(f"effects.{name}")
        if scan is not None:  # what a chi² scan along the range allows, where the slopes said nothing
            row["recovered_interval"] = {k: scan[k] for k in ("interval", "closed_below", "closed_above")}
        moved = cal["identifiability"].get("moved")
        if moved is not None:  # the fit stopped short of the minimum and its scan moved it
            row["moved_from"] = moved["from"]
        row["misfit_scale"] = cal["identifiability"].get("misfit_scale", 1.0)
    # the answer key, read only now, to score what the workflow found
    truth = json.loads((study_dir / "truth.json").read_text())
    row["hidden"] = {n: truth["truth"]["strengths"][n] for n in truth["truth"]["hidden_effects"]}
    return score_row(row)


def _fix_static_verdict(study, model, diag, out, optimizer, progress) -> dict:
    """A static verdict (``size_spread``: it changes the radii, which no gradient reaches) is not
    calibrated: its confirmation line of complete runs is already a one-parameter scan. The effect is
    added at the line's best strength and the model compared on fresh fills (``after-fresh/``, seeds
    ``VALIDATION_SEED0`` ...); the strength's std is the scan's (:func:`calibrate.slices.slice_summary`,
    None unless the line's chi² rises on both sides)."""
    from jaxdem.study.compare import compare

    from .slices import slice_summary
    from .study_job import VALIDATION_SEED0

    name = diag["verdict"]
    entry = next(r for r in diag["ranking"] if r["effect"] == name)
    points = entry["refit_points"]
    scan = slice_summary([t["strength"] for t in points], [t["chi2"] for t in points], [t["chi2_se"] for t in points])
    strength = entry["refit_strength"]
    fresh = list(range(VALIDATION_SEED0, VALIDATION_SEED0 + optimizer.seeds + 1))
    after = compare(
        study, model.with_effect(name, strength), out / "after-fresh", seeds=fresh, progress=progress, overwrite=True
    )
    return {
        "calibrate_start": strength,
        "chi2_dof_before": diag["chi2_dof"],
        "chi2_dof_after": after["chi2"]["chi2_per_dof"],
        "recovered": strength,
        "recovered_std": scan["std"],
        "recovered_interval": {k: scan[k] for k in ("interval", "closed_below", "closed_above")},
        "static_verdict": "fixed at its confirmation line's best strength, compared on fresh fills (not calibrated)",
    }


def score_row(row: dict) -> dict:
    """Add ``checks`` (target name -> bool) to a row of :func:`prove_design`."""
    hidden = row["hidden"]
    checks = {}
    if not hidden:  # a control: no false alarm
        checks["no_false_alarm"] = row["verdict"] == "none"
    else:
        first = row["ranking"][0]["effect"] if row["ranking"] else None
        checks["flagged_by_compare"] = row["compare_chi2_dof"] is not None and row["compare_chi2_dof"] > FLAG_CHI2_DOF
        checks["ranked_first"] = first in hidden
        checks["verdict_is_hidden"] = row["verdict"] in hidden
        if "chi2_dof_after" in row:
            checks["chi2_dof_falls_below_1.5"] = row["chi2_dof_after"] < FITTED_CHI2_DOF
            truth = hidden.get(row["verdict"])
            std = row["recovered_std"]
            sigmas = (row["recovered"] - truth) / std if truth is not None and std and std > 0 else None
            row["recovered_sigmas"] = sigmas
            row["truth"] = truth
            prior = row.get("recovered_prior_std")
            constrained = prior is None or (std is not None and std <= MAX_STD_OF_PRIOR * prior)
            row["strength_constrained"] = constrained
            checks["strength_within_2_sigma"] = sigmas is not None and abs(sigmas) <= RECOVERY_SIGMAS and constrained
    row["checks"] = checks
    return row


__all__ = ["prove_design", "score_row"]
