"""Figures of a simulated heap: side view with both angle readings, the radial profile, and the
discharge history (fraction of the sample in the funnel and kinetic energy against time).

Contract: functions take plain arrays plus the dict from
:func:`jaxdem.funnel.measure.heap_metrics`, write one PNG and return its path.
matplotlib runs on the Agg backend (no display); figures are closed after saving.
Axes are in millimetres, with the pad surface at z = pad_z.
"""

from __future__ import annotations

import math
import os

import matplotlib

matplotlib.use("Agg")  # files only, never a window: this runs on headless machines
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

from jaxdem.funnel.geometry import FunnelGeometry  # noqa: E402
from jaxdem.funnel.measure import silhouette  # noqa: E402

__all__ = ["plot_discharge", "plot_heap", "plot_profile"]

_HEAP_COLOR = "#b0875a"  # sawdust brown
_IMAGE_COLOR = "tab:red"
_FORMULA_COLOR = "tab:blue"
_MM = 1e3


def _funnel_outline(ax, geometry: FunnelGeometry) -> None:
    """Draw the funnel wall section in the x-z plane (both sides)."""
    zs = [geometry.outlet_z_m, geometry.cone_bottom_z_m, geometry.top_z_m]
    rs = [geometry.outlet_radius_m, geometry.outlet_radius_m, geometry.top_radius_m]
    for sign in (-1.0, 1.0):
        ax.plot(
            [sign * r * _MM for r in rs],
            [z * _MM for z in zs],
            color="0.35",
            lw=1.5,
            label="funnel" if sign > 0 else None,
        )


def plot_heap(
    path: str | os.PathLike,
    positions,
    radii,
    on_pad,
    metrics: dict,
    geometry: FunnelGeometry,
    *,
    azimuth_rad: float = 0.0,
    title: str | None = None,
    dpi: int = 120,
) -> str:
    """Side view of the heap at ``azimuth_rad`` (default 0: the x-z plane).

    Shows the binary silhouette of the on-pad particles (as the image method
    sees it), the pad, the funnel outline, the fitted flank lines of this
    azimuth (red) and the formula cone (blue: apex at H on the axis, through the
    pad rim). The legend gives both angles.
    """
    pixel = metrics.get("pixel_m")
    r = np.asarray(radii, dtype=float)
    on = np.asarray(on_pad, dtype=bool)
    if pixel is None or not np.isfinite(pixel):
        pixel = float(np.median(r[on])) / 5.0 if np.any(on) else 1e-3
    pad_r, pad_z = geometry.pad_radius_m, geometry.pad_z_m
    height = float(metrics.get("heap_height_m", 0.0))
    reach = max(pad_r, geometry.top_radius_m) * 1.1
    z_top_view = max(geometry.top_z_m + 0.05 * geometry.top_height_m, pad_z + 1.2 * height)

    fig, ax = plt.subplots(figsize=(6.5, 8.0))
    if np.any(on):
        extent = (-reach, reach, pad_z - 0.01 * reach, pad_z + height + 4.0 * float(np.max(r[on])))
        image, frame = silhouette(positions, r, on, azimuth_rad, pixel, extent)
        ext = [v * _MM for v in frame.extent_m]
        ax.imshow(
            np.where(image, 1.0, np.nan),
            extent=ext,
            cmap=ListedColormap([_HEAP_COLOR]),
            vmin=0.0,
            vmax=1.0,
            interpolation="nearest",
            origin="upper",
            zorder=1,
        )
    ax.fill_between([-pad_r * _MM, pad_r * _MM], pad_z * _MM - 3.0, pad_z * _MM, color="0.2", zorder=2, label="pad")
    _funnel_outline(ax, geometry)

    first = True
    for line in metrics.get("aor_image_lines", []):
        if not math.isclose(line["azimuth_rad"], azimuth_rad, abs_tol=1e-9):
            continue
        s = np.array([line["s_from_m"], line["s_to_m"]])
        z = line["intercept_m"] + line["slope"] * s
        ax.plot(
            s * _MM,
            z * _MM,
            color=_IMAGE_COLOR,
            lw=2.5,
            zorder=4,
            label=(
                f"image flanks: {metrics['aor_image_deg']:.2f}° ± {metrics['aor_image_std_deg']:.2f}°"
                f" (mean of {sum(np.isfinite(metrics.get('aor_image_flanks_deg', [])))})"
            )
            if first
            else None,
        )
        first = False
    if height > 0.0:
        ax.plot(
            [-pad_r * _MM, 0.0, pad_r * _MM],
            [pad_z * _MM, (pad_z + height) * _MM, pad_z * _MM],
            color=_FORMULA_COLOR,
            lw=1.5,
            ls="--",
            zorder=3,
            label=f"formula atan(2H/d): {metrics['aor_formula_deg']:.2f}° (H = {height * _MM:.1f} mm)",
        )
    ax.set_xlim(-reach * _MM, reach * _MM)
    ax.set_ylim(pad_z * _MM - 5.0, z_top_view * _MM)
    ax.set_aspect("equal")
    ax.set_xlabel(f"s along azimuth {math.degrees(azimuth_rad):.0f}° (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_title(title or f"heap: {metrics.get('n_on_pad', int(on.sum()))} particles on the pad")
    # below the axes: inside, it would hide the funnel or the heap
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2, fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return os.fspath(path)


def plot_profile(
    path: str | os.PathLike,
    metrics: dict,
    geometry: FunnelGeometry,
    *,
    title: str | None = None,
    dpi: int = 120,
) -> str:
    """Radial surface profile h(r) of the heap with the formula cone H (1 - r / R)."""
    r = np.asarray(metrics["profile_r_m"], dtype=float)
    h = np.asarray(metrics["profile_h_m"], dtype=float)
    height = float(metrics["heap_height_m"])
    pad_r = geometry.pad_radius_m
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    ax.plot(r * _MM, h * _MM, "o-", color="0.2", ms=3, label="surface h(r) (max over azimuth)")
    ax.plot(
        [0.0, pad_r * _MM],
        [height * _MM, 0.0],
        color=_FORMULA_COLOR,
        ls="--",
        label=f"formula cone: {metrics['aor_formula_deg']:.2f}°",
    )
    ax.axvline(pad_r * _MM, color="0.6", lw=1, ls=":", label="pad rim")
    ax.set_xlabel("r (mm)")
    ax.set_ylabel("h above pad (mm)")
    ax.set_xlim(0.0, pad_r * _MM * 1.05)
    ax.set_ylim(0.0, max(h.max(initial=0.0), height) * _MM * 1.15 + 1.0)
    ax.set_title(title or "radial profile of the heap")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return os.fspath(path)


def plot_discharge(
    path: str | os.PathLike,
    time_s,
    fraction_in_funnel,
    kinetic_energy_ratio,
    labels: list[str],
    *,
    discharged_fraction: float,
    rest_threshold: float,
    title: str | None = None,
    dpi: int = 120,
) -> str:
    """Two panels against time after release, one line per batch member: the mass fraction
    of the sample still above the outlet (an arched funnel shows as a plateau), and the
    kinetic energy per particle over ``m g 2r`` on a log scale (the at-rest criterion).

    ``fraction_in_funnel`` and ``kinetic_energy_ratio`` are [records, members].
    """
    t = np.asarray(time_s, dtype=float)
    frac = np.asarray(fraction_in_funnel, dtype=float).reshape(len(t), -1)
    ke = np.asarray(kinetic_energy_ratio, dtype=float).reshape(len(t), -1)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True)
    for b in range(frac.shape[1]):
        label = labels[b] if b < len(labels) else f"member {b}"
        (line,) = top.plot(t, frac[:, b], lw=1.4, label=label)
        # A kinetic energy of exactly zero (an empty scene) has no place on a log axis.
        bottom.semilogy(t, np.where(ke[:, b] > 0, ke[:, b], np.nan), lw=1.0, color=line.get_color())
    top.axhline(discharged_fraction, color="0.5", ls=":", lw=1, label=f"empty ({discharged_fraction:.0%} left)")
    top.set_ylabel("fraction of the sample in the funnel")
    top.set_ylim(-0.02, 1.02)
    top.legend(fontsize=8, ncol=2)
    bottom.axhline(rest_threshold, color="0.5", ls=":", lw=1, label="at-rest threshold")
    bottom.set_ylabel("kinetic energy / (m g 2r)")
    bottom.set_xlabel("time after release (s)")
    bottom.legend(fontsize=8)
    top.set_title(title or "discharge")
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return os.fspath(path)
