"""Refinement rounds: correct the proxy's targets by the offset a confirmation measured, optimise again.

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


__all__ = ["ROUND_SEED_STRIDE", "offsets", "round_seed0", "shifted_targets", "stop_reason"]
