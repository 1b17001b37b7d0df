"""The verdict on an estimate: ``ok``, ``suspect`` or ``failed``, with its reasons.

Batch users rely on it to find bad pairs without looking at them. Each check is cheap and says
what it measured; ``failed`` means the estimate should not be used, ``suspect`` that it needs a look.
Conventions are those of :mod:`homog_cli.geometry`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import QualityConfig

__all__ = ["Quality", "assess", "local_scales"]


@dataclass(frozen=True)
class Quality:
    """Verdict with reasons and the numbers behind it.

    Attributes
    ----------
    verdict : {"ok", "suspect", "failed"}
    reasons : tuple of str
        One short sentence per failed check (empty when ok).
    metrics : dict
        ``n_inliers``, ``inlier_ratio``, ``coverage``, ``rmse`` (px), ``corner_uncertainty`` (px),
        ``scale_min``/``scale_max`` (local area scale of H over image a), ``mirrored``, ``horizon``.
    """

    verdict: str
    reasons: tuple = field(default_factory=tuple)
    metrics: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"verdict": self.verdict, "reasons": list(self.reasons), "metrics": self.metrics}


def local_scales(H: np.ndarray, width: int, height: int, n: int = 9):
    """Signed local area scale ``det(J) `` of H over an ``n x n`` grid of image a, and ``w`` there.

    ``det J = det(H) / w^3`` for ``w = h3 . x``: negative means mirrored, ``w <= 0`` means the point
    is sent through the horizon.
    """
    gx, gy = np.meshgrid(np.linspace(0, width - 1, n), np.linspace(0, height - 1, n))
    p = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], axis=1)
    w = p @ H[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        det = np.linalg.det(H) / w**3
    return det, w


def assess(result, points_a: np.ndarray, size_a: tuple[int, int], n_matches: int | None = None,
           config: QualityConfig | None = None) -> Quality:
    """Judge a :class:`~homog_cli.robust.RobustResult` on correspondences from image a of ``size_a``.

    Parameters
    ----------
    result : RobustResult
    points_a : (N, 2) array
        The src points the result was fitted on (for the coverage check).
    size_a : (width, height)
    n_matches : int, optional
        Putative matches the estimate came from (default: the result's point count).
    config : QualityConfig, optional

    Returns
    -------
    Quality
    """
    cfg = config or QualityConfig()
    H = result.H
    w_a, h_a = size_a
    n_in = result.n_inliers
    n_all = int(n_matches if n_matches is not None else result.inliers.size)
    ratio = n_in / n_all if n_all else 0.0
    failed, suspect = [], []

    if n_in < cfg.min_inliers:
        failed.append(f"only {n_in} inliers (at least {cfg.min_inliers} needed)")
    elif n_in < cfg.suspect_inliers:
        suspect.append(f"few inliers: {n_in} (< {cfg.suspect_inliers})")
    if ratio < cfg.min_inlier_ratio:
        suspect.append(f"low inlier ratio: {ratio:.2f} (< {cfg.min_inlier_ratio})")
    rival = getattr(result, "rival", None)
    if rival:
        suspect.append(_ambiguous(rival, n_in))

    # Spatial coverage: fraction of an 8x8 grid over image a holding at least one inlier.
    src_in = np.asarray(points_a)[result.inliers]
    coverage = 0.0
    if src_in.size:
        cx = np.clip((src_in[:, 0] / max(w_a, 1) * 8).astype(int), 0, 7)
        cy = np.clip((src_in[:, 1] / max(h_a, 1) * 8).astype(int), 0, 7)
        coverage = float(np.unique(cy * 8 + cx).size / 64.0)
        if coverage < cfg.min_coverage:
            suspect.append(f"inliers cover {100 * coverage:.0f}% of image a (< {100 * cfg.min_coverage:.0f}%)")

    Hn = H / np.linalg.norm(H)
    if abs(np.linalg.det(Hn)) < 1e-12:
        failed.append("H is singular (degenerate estimate)")
    det, w = local_scales(H, w_a, h_a)
    mirrored = bool(np.any(det[w > 0] < 0))
    horizon = bool(np.any(w <= 0) and np.any(w > 0)) or bool(np.all(w <= 0))
    if np.all(w <= 0):
        failed.append("H sends all of image a behind the camera")
    elif horizon:
        suspect.append("the horizon of H crosses image a")
    if mirrored:
        failed.append("H mirrors the image (impossible between two views of one side of a plane)")
    front = det[(w > 0) & np.isfinite(det)]
    scale_min = float(np.sqrt(np.abs(front).min())) if front.size else None
    scale_max = float(np.sqrt(np.abs(front).max())) if front.size else None
    if front.size:
        change = max(scale_max / max(scale_min, 1e-300), scale_max, 1.0 / max(scale_min, 1e-300))
        if change > cfg.max_scale_change:
            suspect.append(f"implausible scale change across image a: {change:.1f}x (> {cfg.max_scale_change:g}x)")
    rmse = float(np.sqrt(np.mean(result.residuals[result.inliers] ** 2))) if n_in else None
    if rmse is not None and rmse > cfg.max_rmse * result.config.threshold:
        suspect.append(f"high reprojection RMSE: {rmse:.2f} px")
    unc = result.corner_uncertainty
    if unc is not None and unc > cfg.max_uncertainty:
        suspect.append(f"corner uncertainty {unc:.1f} px (> {cfg.max_uncertainty:g} px)")

    verdict = "failed" if failed else ("suspect" if suspect else "ok")
    metrics = {
        "n_inliers": n_in, "n_matches": n_all, "inlier_ratio": round(ratio, 6), "coverage": coverage,
        "rmse": rmse, "corner_uncertainty": unc, "scale_min": scale_min, "scale_max": scale_max,
        "mirrored": mirrored, "horizon": horizon,
    }
    return Quality(verdict=verdict, reasons=tuple(failed + suspect), metrics=metrics)


def fit_verdict(result) -> tuple[str, list[str]]:
    """The verdict ``homog fit`` gives a :class:`~homog_cli.robust.RobustResult` (no images, so
    no coverage or scale checks): ``suspect`` when another homography is about as well supported
    (:attr:`~homog_cli.robust.RobustResult.rival`), else ``ok``; with the reasons."""
    rival = getattr(result, "rival", None)
    if rival:
        return "suspect", [_ambiguous(rival, result.n_inliers)]
    return "ok", []


def _ambiguous(rival: dict, n_inliers: int) -> str:
    """The reason a result with a rival (:attr:`~homog_cli.robust.RobustResult.rival`) is suspect."""
    return (f"ambiguous: another homography has {rival['n_inliers']} inliers against {n_inliers}, "
            f"its corners {rival['corner_distance_px']:.1f} px away")
