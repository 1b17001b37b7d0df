"""Many images of one plane: pairwise verification, the spanning tree, the transforms into one canvas.

:func:`stitch_images` registers the images with :func:`homog_cli.pipeline.align_pair` (features
detected once per image), chains them to a reference along the maximum spanning tree of verified
inlier counts, and hands the pixels to :mod:`homog_cli.stitching` for composition.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from . import SCHEMA_VERSION, __version__
from .config import Config
from .errors import EstimationError, InvalidInputError, StitchError
from .features import Keypoints, detect, match, to_grey
from .pipeline import align_pair

__all__ = ["StitchResult", "stitch_images"]


@dataclass(frozen=True)
class StitchResult:
    """Outcome of :func:`stitch_images`.

    Attributes
    ----------
    pano : (h, w, 4) uint8 BGRA array
        Alpha = union of the footprints.
    transforms : list of (3, 3) arrays or None
        ``transforms[i]`` maps image i into ``pano``; None for an image left out.
    reference : int
    used, skipped : tuple of int
        Images in the mosaic, and those that connect to nothing (only with ``partial``).
    edges : tuple of dict
        Every pair tried: ``i``, ``j``, verdict, inliers, and whether the spanning tree used it.
    timings : dict
    """

    pano: np.ndarray
    transforms: list
    reference: int
    used: tuple
    skipped: tuple
    edges: tuple
    timings: dict

    def to_dict(self, names: list[str] | None = None) -> dict:
        names = names or [str(i) for i in range(len(self.transforms))]
        return {
            "canvas": {"width": int(self.pano.shape[1]), "height": int(self.pano.shape[0])},
            "reference": names[self.reference],
            "transforms": [{"image": names[i], "H": self.transforms[i].tolist()} for i in self.used],
            "skipped": [names[i] for i in self.skipped],
            "pairs": [dict(e, a=names[e["i"]], b=names[e["j"]]) for e in self.edges],
            "timings": {k: round(float(v), 3) for k, v in self.timings.items()},
            "schema_version": SCHEMA_VERSION, "version": __version__,
        }


def _best_pair(k: int, edges: list, names: list) -> dict | None:
    """The pair of image ``k`` that came closest to verification: best verdict, then most inliers."""
    rank = {"ok": 2, "suspect": 1, "failed": 0}
    mine = [e for e in edges if k in (e["i"], e["j"])]
    if not mine:
        return None
    e = max(mine, key=lambda e: (rank.get(e["verdict"], 0), e["n_inliers"]))
    best = {"with": names[e["j"] if e["i"] == k else e["i"]], "verdict": e["verdict"], "n_inliers": e["n_inliers"]}
    if e.get("reasons"):
        best["reasons"] = list(e["reasons"])
    if e.get("error"):
        best["error"] = e["error"]
    return best


def _describe(u: dict) -> str:
    b = u["best"]
    if b is None:
        return f"{u['image']} (no pair tried)"
    why = "; ".join(b.get("reasons") or []) or b.get("error") or ""
    return f"{u['image']} (best pair with {b['with']}: {b['verdict']}, {b['n_inliers']} inliers" + \
        (f": {why})" if why else ")")


def _spanning_tree(n: int, weights: dict, root: int):
    """Maximum spanning tree from ``root`` (Prim) over ``weights[(i, j)] > 0``: parent of each node."""
    parent = {root: None}
    while True:
        best = None
        for (i, j), w in weights.items():
            for u, v in ((i, j), (j, i)):
                if u in parent and v not in parent and (best is None or w > best[0]):
                    best = (w, u, v)
        if best is None:
            return parent
        parent[best[2]] = best[1]


def stitch_images(images: list, config: Config | None = None, *, reference: int | None = None,
                  blend: str = "feather", gain: bool = False, crop: bool = False, seams: bool = False,
                  partial: bool = False, names: list[str] | None = None, rng=0, progress=None) -> StitchResult:
    """Stitch two or more images of a plane into one mosaic.

    Estimates every pairwise homography with :func:`align_pair`, keeps the verified ones (verdict
    ``ok``; a ``suspect`` pair would bend the whole chain), picks the reference (``reference``,
    else the image with the most verified inliers), chains the others to it along the maximum
    spanning tree of verified inlier counts, and composites with :func:`homog_cli.stitching.mosaic`.

    ``progress``, when given, is called with each pair's edge record (``i``, ``j``, ``verdict``,
    ...) as it is verified.

    Raises
    ------
    InvalidInputError
        Fewer than two images or a reference out of range.
    EstimationError
        Images that connect to nothing (named), unless ``partial``, which leaves them out.
    CanvasError
        A horizon through an image or a canvas above ``config.pipeline.max_pixels``.
    """
    from .stitching import mosaic

    cfg = config or Config()
    n = len(images)
    names = names or [f"image {i}" for i in range(n)]
    if n < 2:
        raise InvalidInputError(f"stitch: expected at least two images, got {n}")
    if reference is not None and not 0 <= reference < n:
        raise InvalidInputError(f"stitch: reference {reference} is not an image index (0..{n - 1})")
    t0 = time.perf_counter()
    H_pair, weights, edges = {}, {}, {}

    # Features once per image, not once per pair, at the registration scale (work_megapixels)
    # capped further by stitch_detect_scale (half size by default: detection is the dearest
    # step), which relies on tracking at full resolution for the precision, so it applies only
    # with tracking.
    feats = []
    cap = cfg.pipeline.stitch_detect_scale if cfg.pipeline.track else 1.0
    for img in images:
        grey, mask = to_grey(img)
        feats.append(detect(grey, cfg.features, mask, max_scale=cap))

    def subsample(k: Keypoints, n: int = cfg.pipeline.stitch_prescreen_features) -> Keypoints:
        if len(k) <= n:
            return k
        idx = np.linspace(0, len(k) - 1, n).astype(np.int64)
        return Keypoints(k.points[idx], k.sizes[idx], k.descriptors[idx], k.binary, k.scale)

    small = [subsample(f) for f in feats]

    def overlaps(i, j) -> bool:
        # Pre-screen (PipelineConfig.stitch_prescreen_*): pairs that share nothing are common.
        return len(match(small[i], small[j], cfg.matching)) >= cfg.pipeline.stitch_prescreen_matches

    def try_pair(i, j, pair_cfg):
        _verify_pair(i, j, pair_cfg)
        if progress is not None:
            progress(edges[(i, j)])

    def _verify_pair(i, j, pair_cfg):
        if pair_cfg is cheap and not overlaps(i, j):
            edges[(i, j)] = {"i": i, "j": j, "verdict": "failed", "n_inliers": 0,
                             "error": f"no overlap (fewer than {cfg.pipeline.stitch_prescreen_matches} matches among "
                                      f"{cfg.pipeline.stitch_prescreen_features} features each)"}
            return
        try:
            pair = align_pair(images[i], images[j], pair_cfg, rng=rng, keypoints=(feats[i], feats[j]))
        except EstimationError as exc:
            edges[(i, j)] = {"i": i, "j": j, "verdict": "failed", "n_inliers": 0, "error": str(exc)}
            return
        edges[(i, j)] = {"i": i, "j": j, "verdict": pair.verdict, "n_inliers": pair.robust.n_inliers,
                         "reasons": list(pair.quality.reasons), "escalated": pair.escalated,
                         "tracked": pair.detector.endswith("+track")}
        if pair.verdict == "ok":
            H_pair[(i, j)] = pair.H
            weights[(i, j)] = pair.robust.n_inliers

    # Most pairs of a strip do not overlap: try every pair the cheap way first, and escalate only
    # the pairs of images that would otherwise connect to nothing. Every verified pair is tracked:
    # tracking only the spanning tree's pairs (weights from the feature inliers) made boat's six
    # 1.5 s faster but chained graf's through worse pairs (views 4-6 off their truth by 2.9-4.5 px
    # against 1.0-3.5 px).
    cheap = dataclasses.replace(cfg, pipeline=dataclasses.replace(cfg.pipeline, escalate=False))
    for i in range(n):
        for j in range(i + 1, n):
            try_pair(i, j, cheap)

    def tree():
        ref = reference
        if ref is None:
            score = [sum(w for (i, j), w in weights.items() if k in (i, j)) for k in range(n)]
            ref = int(np.argmax(score))
        return ref, _spanning_tree(n, weights, ref)

    ref, parent = tree()
    if cfg.pipeline.escalate and len(parent) < n:
        for (i, j) in list(edges):
            if (i not in parent or j not in parent) and (i, j) not in H_pair:
                try_pair(i, j, cfg)
        ref, parent = tree()
    reference = ref
    edges = [edges[k] for k in sorted(edges)]
    t1 = time.perf_counter()
    skipped = tuple(k for k in range(n) if k not in parent)
    if skipped and not partial:
        named = [dict(e, a=names[e["i"]], b=names[e["j"]]) for e in edges]
        unconnected = [{"image": names[k], "best": _best_pair(k, named, names)} for k in skipped]
        raise StitchError("these images connect to no other: " + "; ".join(_describe(u) for u in unconnected)
                          + " (partial=True stitches the rest)", unconnected=unconnected, pairs=named,
                          n_images=n, n_connected=n - len(skipped))
    # Chain homographies along the tree: T[child] = T[parent] @ H(child -> parent).
    T = {reference: np.eye(3)}
    order = [reference]
    while len(order) < len(parent):
        for child, par in parent.items():
            if child not in T and par in T:
                H_cp = np.linalg.inv(H_pair[(par, child)]) if (par, child) in H_pair else H_pair[(child, par)]
                T[child] = T[par] @ H_cp
                order.append(child)
    used = tuple(sorted(T))
    tree = {(min(c, p), max(c, p)) for c, p in parent.items() if p is not None}
    for e in edges:
        e["in_tree"] = (e["i"], e["j"]) in tree
    pano, T0 = mosaic([images[k] for k in used], [T[k] for k in used], blend=blend, gain=gain, crop=crop,
                      seams=seams, max_pixels=cfg.pipeline.max_pixels, names=[names[k] for k in used])
    transforms = [None] * n
    for k in used:
        transforms[k] = T0 @ T[k]
    t2 = time.perf_counter()
    return StitchResult(pano=pano, transforms=transforms, reference=reference, used=used, skipped=skipped,
                        edges=tuple(edges), timings={"pairs": (t1 - t0) * 1e3, "compose": (t2 - t1) * 1e3,
                                                     "total": (t2 - t0) * 1e3})
