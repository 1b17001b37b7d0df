"""Registering many images of one plane: features once per image, candidate pairs, verification,
the maximum spanning tree, loop closures and the global adjustment; every image's transform into
one reference image (:func:`register_views`)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..errors import InvalidInputError, StitchError
from ..quality import Verdict
from .adjustment import adjust_transforms
from .graph import candidate_pairs, chain, has_loop, spanning_tree
from .verification import MosaicState, Verifier, detect_all, subsample
from .votes import image_votes

__all__ = ["Registration", "register_views", "best_pair", "describe_best"]


@dataclass(frozen=True)
class Registration:
    """Outcome of :func:`register_views`: where every image lies in the reference image.

    Attributes
    ----------
    transforms : dict
        ``transforms[k]`` maps image k into the reference image, for every connected image.
    reference : int
    skipped : tuple of int
        Images that connect to nothing (only with ``partial``).
    edges : tuple of dict
        Every pair tried: ``i``, ``j``, verdict, inliers, why it was tried (``candidate``:
        ``all``, ``votes`` or ``overlap``), whether escalation was allowed (``escalate``), whether
        the spanning tree used it, and after the adjustment its median residual (``residual_px``)
        and whether it was kept.
    adjustment : dict or None
        What :func:`~homog_cli.mosaic.adjust_transforms` did, None when it did not run.
    timings : dict
        Milliseconds: ``features``, ``pairs``, ``adjust``.
    """

    transforms: dict
    reference: int
    skipped: tuple
    edges: tuple
    adjustment: dict | None
    timings: dict


def describe_best(best: dict | None) -> str:
    """``best pair with B: suspect, 12 inliers: REASONS`` for an unconnected image's best pair
    (:attr:`~homog_cli.errors.StitchError.unconnected`), or ``no pair tried``."""
    if best is None:
        return "no pair tried"
    why = "; ".join(best.get("reasons") or []) or best.get("error") or ""
    return f"best pair with {best['with']}: {best['verdict']}, {best['n_inliers']} inliers" + (f": {why}" if why else "")


def best_pair(k: int, edges: list, names: list) -> dict | None:
    """The pair of image ``k`` that came closest to verification: best verdict, then most inliers."""
    mine = [e for e in edges if k in (e["i"], e["j"])]
    if not mine:
        return None
    e = max(mine, key=lambda e: (Verdict.parse(e["verdict"]).rank, e["n_inliers"]))
    best = {"with": names[e["j"] if e["i"] == k else e["i"]], "verdict": e["verdict"], "n_inliers": e["n_inliers"]}
    if e.get("reasons"):
        best["reasons"] = list(e["reasons"])
    if e.get("error"):
        best["error"] = e["error"]
    return best


def _describe(u: dict) -> str:
    return f"{u['image']} ({describe_best(u['best'])})"


def _check_args(images, reference, workers) -> int:
    n = len(images)
    if n < 2:
        raise InvalidInputError(f"stitch: expected at least two images, got {n}")
    if reference is not None and not 0 <= reference < n:
        raise InvalidInputError(f"stitch: reference {reference} is not an image index (0..{n - 1})")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InvalidInputError(f"stitch: expected workers >= 1, got {workers!r}")
    return n


def _as_arrays(images: list, names, cfg: Config):
    """Images given as paths (str or os.PathLike) are read as the CLI reads them (orientation,
    pixel limit); arrays pass as they are. Names default to the paths, else ``image k``."""
    import os

    paths = [isinstance(im, (str, os.PathLike)) for im in images]
    default = [os.fspath(im) if p else f"image {k}" for k, (im, p) in enumerate(zip(images, paths))]
    if any(paths):
        from ..io import load_image

        images = [load_image(im, cfg.pipeline.max_pixels, ignore_orientation=cfg.pipeline.ignore_orientation).pixels
                  if p else im for im, p in zip(images, paths)]
    return list(images), list(names) if names else default


class _PairGraph:
    """The pairs of a mosaic verified so far: each pair's edge record, and for the verified ones
    their H, inlier count (the spanning tree's weight) and inlier correspondences (the
    adjustment's)."""

    def __init__(self, n: int, reference: int | None):
        self.n, self.reference = n, reference
        self.H, self.weights, self.edges, self.corr = {}, {}, {}, {}

    def record(self, pairs, results, how) -> None:
        for (i, j), (edge, H, c) in zip(pairs, results):
            edge["candidate"] = how if (i, j) not in self.edges else self.edges[(i, j)]["candidate"]
            self.edges[(i, j)] = edge
            if H is not None:
                self.H[(i, j)], self.weights[(i, j)], self.corr[(i, j)] = H, edge["n_inliers"], c

    def tree(self) -> tuple[int, dict]:
        """``(reference, parent)``: the reference (given, else the image with the most verified
        inliers) and the maximum spanning tree of verified inlier counts from it."""
        ref = self.reference
        if ref is None:
            score = [sum(w for (i, j), w in self.weights.items() if k in (i, j)) for k in range(self.n)]
            ref = int(np.argmax(score))
        return ref, spanning_tree(self.n, self.weights, ref)


def _unconnected(skipped, edges, names) -> StitchError:
    """The error naming the images that connect to no other, each with its best pair."""
    n = len(names)
    named = [dict(e, a=names[e["i"]], b=names[e["j"]]) for e in edges]
    unconnected = [{"image": names[k], "best": best_pair(k, named, names)} for k in skipped]
    tail = " (partial=True stitches the rest)" if len(skipped) < n else " (no two images connect)"
    return StitchError("these images connect to no other: " + "; ".join(_describe(u) for u in unconnected) + tail,
                       unconnected=unconnected, pairs=named, n_images=n, n_connected=n - len(skipped))


def _adjust(T: dict, ref: int, corr: dict, sizes, edges: list, sc) -> tuple[dict, dict | None]:
    """Every transform adjusted jointly over every verified pair when they contain a loop
    (``stitch.adjust``): ``(transforms, what the adjustment did or None)``; the edges gain their
    residuals and whether they were kept."""
    verified = [p for p in sorted(corr) if p[0] in T and p[1] in T]
    if not (sc.adjust and has_loop(set(T), verified)):
        return T, None
    adj = adjust_transforms(T, ref, {p: corr[p] for p in verified}, sizes, loss_scale=sc.adjust_loss_scale,
                            max_residual=sc.adjust_max_residual, max_evaluations=sc.adjust_max_evaluations)
    for e in edges:
        p = (e["i"], e["j"])
        if p in adj.residuals:
            e["residual_px"] = round(adj.residuals[p], 4)
        if p in adj.dropped:
            e["adjusted"] = False
    return adj.transforms, adj.to_dict()


def register_views(images: list, config: Config | None = None, *, reference: int | None = None,
                   partial: bool = False, names: list[str] | None = None, rng=0, progress=None, workers: int = 1,
                   scheduler: str | None = None) -> Registration:
    """Register two or more images of a plane: every image's transform into one reference image.

    ``images`` are arrays (grey, BGR or BGRA, as OpenCV reads them) or paths, read as the CLI
    reads them (EXIF orientation applied, ``config.pipeline.max_pixels`` checked).

    1. Features once per image (:func:`~homog_cli.mosaic.verification.detect_all`).
    2. Candidate pairs (:func:`~homog_cli.mosaic.candidate_pairs`): every pair of up to
       ``stitch.max_partners + 1`` images, else those the features vote for
       (:func:`~homog_cli.mosaic.votes.image_votes`).
    3. Each verified by :func:`~homog_cli.pipeline.align_pair` without escalation, after a
       pre-screen on a few hundred features; a pair counts when its verdict is ``ok`` (a
       ``suspect`` pair would bend the whole chain).
    4. The maximum spanning tree of verified inlier counts chains every image to the reference
       (``reference``, else the image with the most verified inliers); the pairs it then places
       over each other by at least ``stitch.min_overlap`` and not yet tried are verified too
       (loop closures the votes missed), and images still unconnected get their pairs escalated.
    5. :func:`~homog_cli.mosaic.adjust_transforms` over every verified pair when they contain a
       loop (``stitch.adjust``).

    ``workers > 1`` verifies pairs on a spawned process pool (features are detected on threads);
    ``scheduler`` (a dask.distributed address or scheduler file) on a cluster. Every pair is
    verified with the same seed and the results are used in the pairs' order, so the result is
    the same for any executor. ``progress``, when given, is called with each pair's edge record as
    it is verified (and, if it has one, its ``expect(k)`` method with the number of pairs of each
    stage before the stage runs).

    Raises
    ------
    InvalidInputError
        Fewer than two images, a reference out of range, ``workers < 1``.
    StitchError
        Images that connect to nothing (named, each with its best pair), unless ``partial``,
        which leaves them out; with ``partial`` too when no two images connect (a one-image
        "mosaic" is not a result).
    """
    from ..geometry import footprint_overlap

    from ..robust import check_rng

    check_rng(rng)
    cfg = config or Config()
    sc = cfg.stitch
    n = _check_args(images, reference, workers)
    images, names = _as_arrays(images, names, cfg)
    t0 = time.perf_counter()
    sizes = [(im.shape[1], im.shape[0]) for im in images]
    feats, corners = detect_all(images, cfg, workers)
    small = [subsample(f, sc.prescreen_features) for f in feats]
    t_detect = time.perf_counter()
    if n <= sc.max_partners + 1:
        candidates, why = candidate_pairs(np.zeros((n, n)), sc.max_partners), "all"
    else:
        votes = image_votes(small, k=sc.vote_neighbours, ratio=sc.vote_ratio)
        candidates, why = candidate_pairs(votes, sc.max_partners, sc.min_votes), "votes"
    g = _PairGraph(n, reference)
    state = MosaicState(images, feats, small, corners, cfg, rng, names)
    with Verifier(state, workers, scheduler) as verifier:
        g.record(candidates, verifier.run(candidates, False, progress), why)
        ref, parent = g.tree()
        # Loop closures: pairs the verified ones place over each other, not tried yet.
        T = chain(parent, ref, g.H)
        ov = footprint_overlap([T.get(k) for k in range(n)], sizes)
        more = [(i, j) for i in range(n) for j in range(i + 1, n)
                if ov[i, j] >= sc.min_overlap and (i, j) not in g.edges]
        if more:
            g.record(more, verifier.run(more, False, progress), "overlap")
            ref, parent = g.tree()
        if cfg.pipeline.escalate and len(parent) < n:
            retry = [(i, j) for (i, j) in sorted(g.edges)
                     if (i not in parent or j not in parent) and (i, j) not in g.H]
            g.record(retry, verifier.run(retry, True, progress), None)
            ref, parent = g.tree()
    edges = [g.edges[k] for k in sorted(g.edges)]
    t1 = time.perf_counter()
    skipped = tuple(k for k in range(n) if k not in parent)
    if len(parent) < 2:  # the reference connects to nothing either: no two images make a mosaic
        skipped = tuple(range(n))
    if skipped and (not partial or len(skipped) == n):
        raise _unconnected(skipped, edges, names)
    T = chain(parent, ref, g.H)
    in_tree = {(min(c, p), max(c, p)) for c, p in parent.items() if p is not None}
    for e in edges:
        e["in_tree"] = (e["i"], e["j"]) in in_tree
    T, adjustment = _adjust(T, ref, g.corr, sizes, edges, sc)
    t2 = time.perf_counter()
    return Registration(transforms=T, reference=ref, skipped=skipped, edges=tuple(edges), adjustment=adjustment,
                        timings={"features": (t_detect - t0) * 1e3, "pairs": (t1 - t_detect) * 1e3,
                                 "adjust": (t2 - t1) * 1e3})
