"""The verdict on an estimate: ``ok``, ``suspect`` or ``failed``, with its reasons, decided here
and only here (estimate, fit, batch, eval and stitch's views all call :func:`assess`).

From the evidence, in this order:

* ``failed``: no supported model. Fewer than ``min_inliers`` inliers, support that random
  correspondences would give as often (:func:`homog_cli.bounds.chance_support`, NFA above
  ``max_nfa``), or an H that no two views of a plane give (singular, mirrored, everything
  behind the camera).
* ``suspect``: a supported H whose 95% error bound (:func:`homog_cli.bounds.error_bound`) is over
  ``max_error_px`` or cannot be computed, another homography about as well supported (a rival),
  an overlap that does not agree photometrically under H (below ``min_photometric``), or a
  horizon through image a.
* ``ok`` otherwise.

Reasons name the evidence with its numbers. A large scale change, partial coverage or a low
inlier ratio are not reasons by themselves: where they make the corners uncertain, the bound says
so (and its reason says that the corners extrapolate).

The pipeline also triages its attempts (which to escalate to a stronger detector, which to keep)
with :func:`triage`'s cheaper checks: support, coverage, conditioning, uncertainty. That triage
never reaches a user: every reported verdict is :func:`assess`'s.

Verdicts are ordered (:class:`Verdict`: ``failed < suspect < ok``), written here once.
Conventions are those of :mod:`homog_cli.geometry`.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field

import numpy as np

from .bounds import chance_support, error_bound
from .config import QualityConfig
from .errors import InvalidInputError
from .geometry import jacobian_determinant

__all__ = ["Verdict", "Reason", "STRUCTURAL", "Quality", "assess", "triage", "local_scales"]


@enum.unique
class Verdict(enum.StrEnum):
    """A verdict, ordered from worst to best: ``failed < suspect < ok``. A member is its string
    (``Verdict.OK == "ok"``, and JSON writes ``"ok"``); comparisons with a plain string order it
    as its member.

    Examples
    --------
    >>> Verdict.SUSPECT < "ok" and Verdict.OK.cap("suspect") == "suspect"
    True
    """

    FAILED = "failed"
    SUSPECT = "suspect"
    OK = "ok"

    @classmethod
    def parse(cls, value) -> "Verdict":
        """``value`` as a Verdict.

        Raises
        ------
        InvalidInputError
            Anything but ``ok``, ``suspect`` or ``failed``.
        """
        try:
            return cls(value)
        except ValueError:
            raise InvalidInputError(f"verdict: expected one of ok, suspect, failed, got {value!r}") from None

    @property
    def rank(self) -> int:
        """0 for failed, 1 for suspect, 2 for ok."""
        return _RANKS[self]

    def cap(self, other) -> "Verdict":
        """The worse of this verdict and ``other``: what a result may not rise above."""
        return min(self, Verdict.parse(other))

    def __lt__(self, other):
        return self.rank < Verdict.parse(other).rank

    def __le__(self, other):
        return self.rank <= Verdict.parse(other).rank

    def __gt__(self, other):
        return self.rank > Verdict.parse(other).rank

    def __ge__(self, other):
        return self.rank >= Verdict.parse(other).rank

    __hash__ = str.__hash__


_RANKS = {Verdict.FAILED: 0, Verdict.SUSPECT: 1, Verdict.OK: 2}


class Reason(str):
    """One reason of a verdict: its sentence (what users read, and JSON writes), and ``code``, the
    name of the check that gave it (what code decides on: never the sentence)."""

    __slots__ = ("code",)

    def __new__(cls, text: str, code: str):
        self = super().__new__(cls, text)
        self.code = code
        return self

    def __reduce__(self):
        return Reason, (str(self), self.code)


#: Checks that more matches cannot change (the geometry of H itself), unlike too few inliers or
#: too large an uncertainty.
STRUCTURAL = frozenset({"scale_change", "horizon", "mirrored", "singular", "behind"})


@dataclass(frozen=True)
class Quality:
    """Verdict with reasons and the numbers behind it.

    Attributes
    ----------
    verdict : Verdict
    reasons : tuple of str
        One short sentence per failed check (empty when ok).
    metrics : dict
        ``n_inliers``, ``inlier_ratio``, ``coverage``, ``rmse`` (px), ``corner_uncertainty`` (px),
        ``scale_min``/``scale_max`` (local area scale of H over image a), ``mirrored``, ``horizon``;
        for a final verdict also ``error_bound_px``, ``overlap_error_bound_px``, ``bound`` (its
        parts, :class:`homog_cli.bounds.ErrorBound`), ``nfa`` (log10) and ``photometric`` (or None
        without images).
    """

    verdict: Verdict
    reasons: tuple = field(default_factory=tuple)
    metrics: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "verdict", Verdict.parse(self.verdict))

    @property
    def codes(self) -> tuple:
        """The names of the checks behind the reasons, in their order (None for a reason made
        elsewhere)."""
        return tuple(getattr(r, "code", None) for r in self.reasons)

    def to_dict(self) -> dict:
        return {"verdict": str(self.verdict), "reasons": [str(r) for r in self.reasons], "metrics": self.metrics}

    def capped(self, base: "Quality", label: str, why: str) -> "Quality":
        """This quality (a refinement's) held at ``base``'s verdict when that is worse: the
        reasons name this one's own numbers first (those the result reports), then ``base``'s that
        set the verdict, labelled, then why it was held. Itself when ``base`` is no worse."""
        if self.verdict <= base.verdict:
            return self
        return dataclasses.replace(self, verdict=base.verdict, reasons=tuple(self.reasons) + tuple(
            f"{label}: {r}" for r in base.reasons) + (f"verdict of the {label} kept: {why}",))


def local_scales(H: np.ndarray, width: int, height: int, n: int = 9):
    """:func:`~homog_cli.geometry.jacobian_determinant` of H over an ``n x n`` grid of image a:
    ``(det J, w)``, ``(n * n,)`` each."""
    gx, gy = np.meshgrid(np.linspace(0, width - 1, n), np.linspace(0, height - 1, n))
    return jacobian_determinant(H, np.stack([gx.ravel(), gy.ravel()], axis=1))


def _geometry(result, points_a, size_a, cfg: QualityConfig, failed: list, suspect: list) -> dict:
    """The checks every verdict makes (support, rival, conditioning, mirror, horizon, RMSE),
    appended to ``failed``/``suspect``; the metrics, ``coverage`` and the local scales included."""
    H = result.H
    w_a, h_a = size_a
    n_in = result.n_inliers
    if n_in < cfg.min_inliers:
        failed.append(Reason(f"only {n_in} inliers (at least {cfg.min_inliers} needed)", "min_inliers"))
    rival = getattr(result, "rival", None)
    if rival:
        suspect.append(Reason(_ambiguous(rival, n_in), "rival"))
    # Spatial coverage: fraction of an 8x8 grid over image a holding at least one inlier.
    src_in = np.asarray(points_a)[result.inliers]
    coverage = 0.0
    if src_in.size:
        cx = np.clip((src_in[:, 0] / max(w_a, 1) * 8).astype(int), 0, 7)
        cy = np.clip((src_in[:, 1] / max(h_a, 1) * 8).astype(int), 0, 7)
        coverage = float(np.unique(cy * 8 + cx).size / 64.0)
    Hn = H / np.linalg.norm(H)
    if abs(np.linalg.det(Hn)) < 1e-12:
        failed.append(Reason("H is singular (degenerate estimate)", "singular"))
    det, w = local_scales(H, w_a, h_a)
    mirrored = bool(np.any(det[w > 0] < 0))
    horizon = bool(np.any(w <= 0) and np.any(w > 0)) or bool(np.all(w <= 0))
    if np.all(w <= 0):
        failed.append(Reason("H sends all of image a behind the camera", "behind"))
    elif horizon:
        suspect.append(Reason("the horizon of H crosses image a", "horizon"))
    if mirrored:
        failed.append(Reason("H mirrors the image (impossible between two views of one side of a plane)", "mirrored"))
    front = det[(w > 0) & np.isfinite(det)]
    rmse = float(np.sqrt(np.mean(result.residuals[result.inliers] ** 2))) if n_in else None
    if rmse is not None and rmse > cfg.max_rmse * result.config.threshold:
        suspect.append(Reason(f"high reprojection RMSE: {rmse:.2f} px", "rmse"))
    return {"coverage": coverage, "rmse": rmse, "corner_uncertainty": result.corner_uncertainty,
            "scale_min": float(np.sqrt(np.abs(front).min())) if front.size else None,
            "scale_max": float(np.sqrt(np.abs(front).max())) if front.size else None,
            "mirrored": mirrored, "horizon": horizon}


def _quality(failed: list, suspect: list, metrics: dict) -> Quality:
    verdict = Verdict.FAILED if failed else (Verdict.SUSPECT if suspect else Verdict.OK)
    return Quality(verdict=verdict, reasons=tuple(failed + suspect), metrics=metrics)


def _counts(result, n_matches) -> dict:
    n_all = int(n_matches if n_matches is not None else result.inliers.size)
    return {"n_inliers": result.n_inliers, "n_matches": n_all,
            "inlier_ratio": round(result.n_inliers / n_all if n_all else 0.0, 6)}


def triage(result, points_a: np.ndarray, size_a: tuple[int, int], n_matches: int | None = None,
           config: QualityConfig | None = None) -> Quality:
    """The pipeline's quick judgement of one attempt (which to escalate, which to keep): the
    checks of :func:`assess` that need neither image b's points nor pixels, and the cheap proxies
    of an uncertain estimate in their place: few inliers, a low inlier ratio, a small coverage of
    image a, an implausible scale change, a corner uncertainty over ``max_uncertainty``. Never
    reported to a user.

    Parameters
    ----------
    result : RobustResult
    points_a : (N, 2) array
        The correspondences' points in image a (``result.inliers`` marks the inliers).
    size_a : (width, height)
    n_matches : int, optional
        Putative matches the estimate came from (default: the result's point count).
    config : QualityConfig, optional

    Returns
    -------
    Quality
    """
    cfg = config or QualityConfig()
    failed, found = [], []
    counts = _counts(result, n_matches)
    n_in = counts["n_inliers"]
    ratio = n_in / counts["n_matches"] if counts["n_matches"] else 0.0
    metrics = dict(counts, **_geometry(result, points_a, size_a, cfg, failed, found))
    suspect = []
    if cfg.min_inliers <= n_in < cfg.suspect_inliers:
        suspect.append(Reason(f"few inliers: {n_in} (< {cfg.suspect_inliers})", "few_inliers"))
    if ratio < cfg.min_inlier_ratio:
        suspect.append(Reason(f"low inlier ratio: {ratio:.2f} (< {cfg.min_inlier_ratio})", "inlier_ratio"))
    suspect += found
    coverage = metrics["coverage"]
    if n_in and coverage < cfg.min_coverage:
        suspect.append(Reason(f"inliers cover {100 * coverage:.0f}% of image a (< {100 * cfg.min_coverage:.0f}%)",
                              "coverage"))
    if metrics["scale_min"] is not None:
        lo, hi = metrics["scale_min"], metrics["scale_max"]
        change = max(hi / max(lo, 1e-300), hi, 1.0 / max(lo, 1e-300))
        if change > cfg.max_scale_change:
            suspect.append(Reason(f"implausible scale change across image a: {change:.1f}x (> {cfg.max_scale_change:g}x)",
                                  "scale_change"))
    unc = metrics["corner_uncertainty"]
    if unc is not None and unc > cfg.max_uncertainty:
        suspect.append(Reason(f"corner uncertainty {unc:.1f} px (> {cfg.max_uncertainty:g} px)", "uncertainty"))
    return _quality(failed, suspect, metrics)


def assess(result, points_a: np.ndarray, size_a: tuple[int, int], n_matches: int | None = None,
           config: QualityConfig | None = None, *, points_b: np.ndarray | None = None, size_b=None,
           images=None, rng=0) -> Quality:
    """The verdict on a :class:`~homog_cli.robust.RobustResult` fitted on ``points_a``/``points_b``:
    the evidence of the module's docstring, in its order.

    Parameters
    ----------
    result : RobustResult
    points_a, points_b : (N, 2) arrays
        The correspondences the result was fitted on (``result.inliers`` marks its inliers).
    size_a : (width, height)
        Image a (``homog fit``: the inliers' region, ``result.region``).
    n_matches : int, optional
        Putative matches the estimate came from (default: the result's point count).
    config : QualityConfig, optional
    size_b : (width, height), optional
        Image b: the overlap the bound and the photometric check cover, and the area of the
        chance-support test (default: the inliers' bounding box in b).
    images : (grey_a, grey_b), optional
        For the photometric agreement of the overlap.
    rng : int
        Seed of the bound's Monte-Carlo draws.

    Returns
    -------
    Quality

    Raises
    ------
    InvalidInputError
        Without ``points_b`` (the error bound is measured on the inliers' residuals; the
        pipeline's quick judgement is :func:`triage`).
    """
    cfg = config or QualityConfig()
    if points_b is None:
        raise InvalidInputError("assess: a verdict needs points_b (the error bound is measured on the inliers' "
                                "residuals); triage() is the pipeline's quick judgement")
    failed, suspect = [], []
    metrics = dict(_counts(result, n_matches), **_geometry(result, points_a, size_a, cfg, failed, suspect))
    src_in = np.asarray(points_a)[result.inliers]
    _final_evidence(result, src_in, points_b, size_a, size_b, metrics["n_matches"], metrics["coverage"], images, cfg,
                    rng, failed, suspect, metrics)
    return _quality(failed, suspect, metrics)


def _final_evidence(result, src_in, points_b, size_a, size_b, n_all, coverage, images, cfg, rng, failed, suspect,
                    metrics) -> None:
    """The evidence of a reported verdict: chance support, the error bound, photometric agreement
    (appended to ``failed``/``suspect``, recorded in ``metrics``)."""
    H = result.H
    n_in = result.n_inliers
    dst_in = None if points_b is None else np.asarray(points_b)[result.inliers]
    if size_b is not None:
        area_b = float(size_b[0]) * float(size_b[1])
    elif dst_in is not None and len(dst_in):
        area_b = float(np.prod(np.maximum(dst_in.max(axis=0) - dst_in.min(axis=0), 1.0)))
    else:
        area_b = float(size_a[0]) * float(size_a[1])
    nfa = chance_support(n_all, n_in, result.config.threshold, area_b)
    metrics["nfa"] = None if not np.isfinite(nfa) else round(nfa, 3)
    if n_in >= cfg.min_inliers and not nfa <= cfg.max_nfa:
        failed.append(Reason(f"{n_in} inliers of {n_all} are what random correspondences give (log10 NFA "
                             f"{nfa:.1f} > {cfg.max_nfa:g}): no supported model", "chance"))
    bound = None
    if dst_in is not None and not failed:
        bound = error_bound(H, src_in, dst_in, size_a, size_b, rng=rng)
    metrics["error_bound_px"] = None if bound is None else bound.corner_px
    metrics["overlap_error_bound_px"] = None if bound is None else bound.overlap_px
    metrics["bound"] = None if bound is None else bound.to_dict()
    if bound is not None and bound.corner_px is None:
        suspect.append(Reason(f"no error bound: {bound.reason}", "no_bound"))
    elif bound is not None and bound.corner_px > cfg.max_error_px:
        parts = [f"noise {bound.noise_px:.2f} px"]
        if bound.field:
            parts.append(f"model violation (lens, relief) {bound.field_px:.2f} px at the corners")
        if bound.structure_px > 0.05:
            parts.append(f"local structure {bound.structure_px:.2f} px")
        extra = (f"; inliers cover {100 * coverage:.0f}% of image a, the corners extrapolate" if coverage < 0.25
                 else "")
        suspect.append(Reason(f"error bound {bound.corner_px:.1f} px (> {cfg.max_error_px:g} px): {', '.join(parts)}{extra}",
                              "error_bound"))
    photometric = None
    if images is not None and not failed:
        from .features.agreement import photometric_agreement

        photometric = photometric_agreement(images[0], images[1], H)
        if photometric is not None and photometric["score"] < cfg.min_photometric:
            suspect.append(Reason(f"the overlap disagrees under H: photometric agreement {photometric['score']:.2f} "
                           f"(< {cfg.min_photometric:g}; a right H scores 0.6-0.95 on the real pairs)", "photometric"))
    metrics["photometric"] = photometric


def _ambiguous(rival: dict, n_inliers: int) -> str:
    """The reason a result with a rival (:attr:`~homog_cli.robust.RobustResult.rival`) is suspect."""
    return (f"ambiguous: another homography has {rival['n_inliers']} inliers against {n_inliers}, "
            f"its corners {rival['corner_distance_px']:.1f} px away")
