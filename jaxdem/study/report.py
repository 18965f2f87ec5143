"""The human-readable side of a comparison: ``report.md`` and its PNG plots.

Contract: :func:`write_report` takes an output folder and the dict of
:func:`jaxdem.study.compare.compare` and writes, into that folder,
``report.md`` (summary, failures in words, per-experiment table, plots, the
definitions used), ``parity.png`` (simulated vs measured, one panel per
observable), ``residuals.png`` (z against every experimental condition that
varies in the study; against the experiment when none does) and
``heaps/<id>.png`` (copies of each experiment's first heap side view, shown
beside the measured angles). Returns the path of report.md. Plots only read
the dict, so a report can be redrawn from a compare.json.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: this runs on headless machines
import matplotlib.pyplot as plt  # noqa: E402

from .compare import CONDITION_WORDS, FAIL_Z  # noqa: E402
from .observables import OBSERVABLES  # noqa: E402


def _measured_names(result: dict) -> list:
    seen = {n for e in result["experiments"].values() for n in e["observables"]}
    return [n for n in OBSERVABLES if n in seen]


def _unit(name: str) -> str:
    u = OBSERVABLES[name].unit
    return "°" if u == "deg" else u


def plot_parity(path, result: dict) -> Path | None:
    names = _measured_names(result)
    if not names:
        return None
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.0 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names, strict=False):
        lo, hi = math.inf, -math.inf
        for eid, e in result["experiments"].items():
            o = e["observables"].get(name)
            if not o or o["simulated_mean"] is None:
                continue
            ax.errorbar(
                o["measured"], o["simulated_mean"], xerr=o["measured_std"], yerr=o["simulated_std"], fmt="o", capsize=3
            )
            ax.annotate(
                eid, (o["measured"], o["simulated_mean"]), textcoords="offset points", xytext=(4, 4), fontsize=8
            )
            lo = min(lo, o["measured"] - o["measured_std"], o["simulated_mean"] - o["simulated_std"])
            hi = max(hi, o["measured"] + o["measured_std"], o["simulated_mean"] + o["simulated_std"])
        if math.isfinite(lo):
            pad = 0.1 * (hi - lo) or 1.0
            ax.plot([lo - pad, hi + pad], [lo - pad, hi + pad], color="0.5", lw=1, ls="--")
            ax.set_xlim(lo - pad, hi + pad)
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_title(OBSERVABLES[name].label)
        ax.set_xlabel(f"measured ({_unit(name)})")
        ax.set_ylabel(f"simulated ({_unit(name)})")
    for ax in axes.ravel()[len(names) :]:
        ax.axis("off")
    fig.suptitle("simulated (mean ± std over seeds) vs measured (± std)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_residuals(path, result: dict) -> Path | None:
    names = _measured_names(result)
    if not names:
        return None
    ids = list(result["experiments"])
    conditions = {}
    for cond in CONDITION_WORDS:
        values = {eid: result["experiments"][eid]["conditions"][cond] for eid in ids}
        if len({str(v) for v in values.values()}) > 1:
            conditions[cond] = values
    if not conditions:  # nothing varies: one panel against the experiment
        conditions = {"experiment": {eid: eid for eid in ids}}
    cols = min(3, len(conditions))
    rows = math.ceil(len(conditions) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 3.6 * rows), squeeze=False)
    markers = "os^vDP*X"
    for ax, (cond, values) in zip(axes.ravel(), conditions.items(), strict=False):
        categorical = any(isinstance(v, str) for v in values.values())
        ticks = sorted({str(v) for v in values.values()}) if categorical else None
        for k, name in enumerate(names):
            xs, zs = [], []
            for eid in ids:
                o = result["experiments"][eid]["observables"].get(name)
                if o and o["z"] is not None:
                    xs.append(ticks.index(str(values[eid])) if categorical else values[eid])
                    zs.append(o["z"])
            if xs:
                ax.plot(xs, zs, markers[k % len(markers)], label=OBSERVABLES[name].label, alpha=0.8)
        ax.axhline(0, color="0.3", lw=0.8)
        for sign in (-1, 1):
            ax.axhline(sign * FAIL_Z, color="tab:red", lw=0.8, ls="--")
        if categorical:
            ax.set_xticks(range(len(ticks)))
            ax.set_xticklabels(ticks, rotation=20, fontsize=8)
            ax.set_xlim(-0.5, len(ticks) - 0.5)
        words, unit = CONDITION_WORDS.get(cond, (cond, ""))
        ax.set_xlabel(f"{words} ({unit})" if unit else words)
        ax.set_ylabel("z")
    axes.ravel()[0].legend(fontsize=7)
    for ax in axes.ravel()[len(conditions) :]:
        ax.axis("off")
    fig.suptitle(f"residuals z against the experimental conditions (dashed: ±{FAIL_Z:g})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def _num(x, digits=3) -> str:
    return "–" if x is None else f"{x:.{digits}g}"


def write_report(out_dir, result: dict) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    parity = plot_parity(out / "parity.png", result)
    residuals = plot_residuals(out / "residuals.png", result)
    (out / "heaps").mkdir(exist_ok=True)
    heaps = {}
    for eid, e in result["experiments"].items():
        if e.get("heap_png") and Path(e["heap_png"]).is_file():
            target = out / "heaps" / f"{eid}.png"
            shutil.copyfile(e["heap_png"], target)
            heaps[eid] = target.relative_to(out).as_posix()
    c = result["chi2"]
    md = [f"# Model vs measurement: {result.get('study_title', '')}", ""]
    model = result.get("model") or "the study's materials as given, no effects"
    md += [f"Study: `{result.get('study')}`. Model: `{model}`.", ""]
    summary = c["chi2_per_dof"]
    md += [
        f"**χ²/dof = {_num(summary)}** (χ² = {c['total']:.3g} over {c['n_compared']} measured values, "
        f"dof = {c['dof']}: {c['n_compared']} values − {c['n_calibrated']} calibrated parameters).",
        "",
    ]
    md += ["## Where the model fails", ""]
    md += [f"* {line}" for line in result["failures"]] or [f"* no measured value is off by more than {FAIL_Z:g}σ."]
    md += [""]
    if result.get("warnings"):
        md += ["## Warnings", ""] + [f"* {w}" for w in result["warnings"]] + [""]
    md += ["## Per observable", "", "| observable | χ² | values | χ²/values |", "|---|---|---|---|"]
    for name, p in c["per_observable"].items():
        md.append(f"| {name} | {p['chi2']:.3g} | {p['dof']} | {p['chi2_per_dof']:.3g} |")
    md += ["", "## Per experiment", ""]
    md += ["| experiment | observable | measured ± std | simulated mean ± std (n) | z |", "|---|---|---|---|---|"]
    for eid, e in result["experiments"].items():
        for name, o in e["observables"].items():
            u = _unit(name)
            md.append(
                f"| {eid} | {name} | {o['measured']:.4g} ± {o['measured_std']:.3g} {u} | "
                f"{_num(o['simulated_mean'], 4)} ± {_num(o['simulated_std'])} {u} ({o['n_seeds']}) | "
                f"{_num(o['z'])} |"
            )
    md += [""]
    if parity:
        md += ["## Parity", "", "![parity](parity.png)", ""]
    if residuals:
        md += ["## Residuals against the conditions", "", "![residuals](residuals.png)", ""]
    md += ["## Heaps (first seed) beside the measured angles", ""]
    for eid, e in result["experiments"].items():
        angles = []
        for name in ("aor_image_deg", "aor_formula_deg"):
            o = e["observables"].get(name)
            if o:
                angles.append(
                    f"{OBSERVABLES[name].label}: measured {o['measured']:.2f} ± {o['measured_std']:.2f}°, "
                    f"simulated {_num(o['simulated_mean'], 4)} ± {_num(o['simulated_std'])}°"
                )
        cond = e["conditions"]
        md += [
            f"### {eid}",
            "",
            f"{cond['material']}; outlet {cond['funnel_outlet_diameter_mm']:.4g} mm at "
            f"{cond['funnel_outlet_height_mm']:.4g} mm, pad {cond['pad_diameter_mm']:.4g} mm, "
            f"sample {cond['sample_mass_g']:.4g} g, particle radius {cond['particle_radius_mm']:.4g} mm. "
            + "; ".join(angles),
            "",
        ]
        if eid in heaps:
            md += [f"![{eid} heap]({heaps[eid]})", ""]
        if e.get("run_dirs"):
            md += ["Runs: " + ", ".join(f"`{d}`" for d in e["run_dirs"]), ""]
    d = result["definitions"]
    md += [
        "## Definitions",
        "",
        f"* {d['z']}; simulated std = sample std over the seeds (0 for one seed).",
        f"* {d['dof']}.",
        f"* a failure is {d['failure']}.",
        "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(md), encoding="utf-8")
    return path
