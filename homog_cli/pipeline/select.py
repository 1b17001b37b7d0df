"""Whether a refinement replaces the fit it started from, on evidence the refinement did not make
(docs/decisions/003-refinements-and-evidence.md).

A refinement (guided matches, corners tracked under an H) is measured around the H it refines, so
its own agreement with itself says nothing about that H. It replaces the base fit when

* the base fit's own evidence admits it: its corners lie within the base's 95% error bound of the
  base's, or within ``refit_admit_px`` (the base's correspondences, which the refinement did not
  use, do not contradict it), or
* the overlap agrees better under it photometrically, by at least ``refit_photometric_gain``;

and never when its reported verdict is worse. The photometric score vetoes nothing: on the
benchmark pairs a refit admitted by the base's bound that the overlap scored worse (by up to 0.07)
was the closer to the truth in 14 of 17 (docs/benchmarks.md). A refinement that is not taken
leaves the base's verdict, but a supported one that lies outside the base's own bound says that
bound cannot be trusted: the verdict is then ``suspect`` at best, unless the overlap agrees worse
under the refinement by more than ``refit_photometric_gain`` (then the evidence says which one is
off). :func:`choose` returns the kept fit's reported quality and a ``selection``
record that says which evidence decided.
"""

from __future__ import annotations

import dataclasses
import math

from ..config import Config
from ..errors import InvalidInputError
from ..geometry import corner_error
from ..quality import Quality, Verdict, assess
from .attempt import Attempt

__all__ = ["report", "choose", "bound_admits"]


def report(att: Attempt, pair, cfg: Config, rng: int) -> Quality:
    """The reported verdict on an attempt (:func:`homog_cli.quality.assess`), held at its floor."""
    q = assess(att.robust, att.src, pair.size_a, n_matches=len(att.matches), config=cfg.quality, points_b=att.dst,
               size_b=pair.size_b, images=(pair.grey_a, pair.grey_b), rng=rng)
    return att.floor.cap(q) if att.floor is not None else q


def _score(q: Quality) -> float | None:
    p = q.metrics.get("photometric")
    return None if p is None else p.get("score")


def bound_admits(base_H, bound_px: float | None, H, size_a, floor_px: float = 0.0) -> tuple[bool, float]:
    """Whether ``H`` lies within ``bound_px`` (the base fit's 95% corner bound), or ``floor_px``,
    of ``base_H`` at the corners of image a: ``(admitted, corner distance px)``."""
    try:
        d = corner_error(H, base_H, *size_a)
    except InvalidInputError:  # a degenerate H: not admitted
        return False, math.inf
    return bool(d <= max(floor_px, bound_px if bound_px is not None else 0.0)), float(d)


def choose(base: Attempt, base_q: Quality, refit: Attempt, pair, cfg: Config, rng: int):
    """``(kept attempt, its reported quality, selection record)`` between the base fit (reported
    as ``base_q``) and a refinement of it."""
    what = "tracked refit" if refit.detector.endswith("+track") else "refinement"
    sel = {"refinement": refit.detector, "taken": False, "evidence": {}}
    if refit.robust is None:
        sel["why"] = f"the {what} found no homography"
        return base, base_q, sel
    refit_q = report(refit, pair, cfg, rng)
    gain = cfg.pipeline.refit_photometric_gain
    base_bound = base_q.metrics.get("error_bound_px")
    admitted, dist = bound_admits(base.robust.H, base_bound, refit.robust.H, pair.size_a, cfg.pipeline.refit_admit_px)
    p_base, p_refit = _score(base_q), _score(refit_q)
    delta = None if p_base is None or p_refit is None else p_refit - p_base
    sel["evidence"] = {"corner_distance_px": round(dist, 4), "base_error_bound_px": base_bound,
                       "bound_admits": admitted,
                       "photometric": {"base": p_base, "refit": p_refit,
                                       "gain": None if delta is None else round(delta, 4)}}
    worse_photometric = delta is not None and delta < -gain
    if refit_q.verdict < base_q.verdict:
        sel["why"] = f"its verdict ({refit_q.verdict}) is worse than the base fit's ({base_q.verdict})"
    elif admitted:  # within the base's bound, or refit_admit_px
        within = max(cfg.pipeline.refit_admit_px, base_bound or 0.0)
        sel.update(taken=True, why=f"the base fit's own evidence admits it ({dist:.2f} px within {within:.2f} px)")
    elif delta is not None and delta >= gain:
        sel.update(taken=True, why=f"the overlap agrees better under it (photometric {p_refit:.3f} against "
                                   f"{p_base:.3f})")
    elif worse_photometric:
        sel["why"] = (f"the base fit's error bound does not admit it ({dist:.2f} px away) and the overlap agrees "
                      f"worse under it (photometric {p_refit:.3f} against {p_base:.3f})")
    else:
        sel["why"] = (f"neither the base fit's error bound admits it ({dist:.2f} px away) nor does the overlap "
                      "agree better under it")
    if sel["taken"]:
        return refit, refit_q, sel
    if (not admitted and not worse_photometric and refit_q.verdict != Verdict.FAILED
            and base_q.verdict == Verdict.OK):
        # Two supported fits of one pair farther apart than the kept one's 95% bound: one of them
        # is off by more than that bound says, and which one the evidence cannot tell.
        base_q = dataclasses.replace(base_q, verdict=Verdict.SUSPECT, reasons=tuple(base_q.reasons) + (
            f"the {what} lies {dist:.2f} px from it, outside its error bound"
            + (f" ({base_bound:.2f} px)" if base_bound is not None else "") + ": the bound cannot be trusted",))
    return base, base_q, sel
