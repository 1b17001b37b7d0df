"""A stack or a sequence registered onto one frame: every frame's H into the reference, each
frame's verdict, error bound and reasons.

Two ways, by ``[align] chain``:

- **direct** (stacks: brackets, focus stacks, bursts): each frame registered to the reference by
  :func:`~homog_cli.pipeline.align_pair` on the registration copies
  (:func:`~homog_cli.align.prepare.registration_copy`); the reference copy is held, the others
  made one at a time.
- **chained** (sequences: a timelapse, hundreds of frames whose first and last share little):
  each frame registered to its ``neighbours`` previous frames, the maximum spanning tree of the
  verified pairs chained to the reference, then every transform adjusted jointly over every
  verified pair (:func:`~homog_cli.mosaic.adjust_transforms`, Brown and Lowe's bundle adjustment
  with homographies), so that drift does not accumulate. Frames are read one at a time: memory is
  ``neighbours + 1`` registration copies and the correspondences.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from .. import SCHEMA_VERSION
from ..config import Config
from ..errors import EstimationError, InvalidInputError
from ..quality import Verdict
from .prepare import registration_copy

__all__ = ["FrameResult", "StackRegistration", "register_stack", "reference_index"]

#: Features per frame that choose an ``auto`` reference (their votes, not a registration).
VOTE_FEATURES = 600


@dataclass
class FrameResult:
    """One frame of a registered stack.

    Attributes
    ----------
    index : int
    name : str
    H : (3, 3) array or None
        Frame pixels -> reference frame pixels; None when the frame could not be placed.
    verdict : str
        ``ok``, ``suspect`` or ``failed`` (the reference: ``ok``).
    error_bound_px : float or None
        The 95% corner bound of its registration to the reference (direct); None when chained
        (the frame is placed by the adjustment, which gives no bound of its own per frame).
    reasons : list of str
    via : str
        ``reference`` (the frame itself), ``direct``, or ``chain`` (through its neighbours).
    n_inliers : int
    size : (width, height)
    """

    index: int
    name: str
    H: np.ndarray | None
    verdict: str
    error_bound_px: float | None = None
    reasons: list = field(default_factory=list)
    via: str = "direct"
    n_inliers: int = 0
    size: tuple = (0, 0)

    def to_dict(self) -> dict:
        return {"index": self.index, "name": self.name, "H": None if self.H is None else (self.H / self.H[2, 2]).tolist(),
                "verdict": self.verdict, "error_bound_px": self.error_bound_px, "reasons": list(self.reasons),
                "via": self.via, "n_inliers": int(self.n_inliers), "size": list(self.size)}


@dataclass
class StackRegistration:
    """Outcome of :func:`register_stack`.

    Attributes
    ----------
    reference : int
    frames : list of FrameResult
        One per frame, in input order.
    mode : {"direct", "chain"}
    size : (width, height)
        Of the reference frame: the frame every other is registered into.
    pairs : list of dict
        Chained: every pair tried (``i``, ``j``, verdict, inliers, reasons).
    adjustment : dict or None
        Chained: what the global adjustment did.
    timings : dict
        Milliseconds: ``register``, ``adjust``.
    """

    reference: int
    frames: list
    mode: str
    size: tuple
    pairs: list = field(default_factory=list)
    adjustment: dict | None = None
    timings: dict = field(default_factory=dict)

    @property
    def failed(self) -> list:
        """Frames not placed (no H)."""
        return [f for f in self.frames if f.H is None]

    def to_dict(self) -> dict:
        return {"schema_version": SCHEMA_VERSION, "reference": self.reference, "mode": self.mode,
                "size": list(self.size), "frames": [f.to_dict() for f in self.frames],
                "pairs": self.pairs, "adjustment": self.adjustment, "timings": self.timings}


def reference_index(spec: str, n: int, chained: bool, votes: np.ndarray | None = None) -> int:
    """The reference frame of ``n`` by ``[align] reference``: ``first``, ``middle``, an index, or
    ``auto`` (chained: the middle; else, of the frames whose features vote for the others within
    10% of the most, the one nearest the middle).

    Raises
    ------
    InvalidInputError
        An index out of range.
    """
    if spec == "first":
        return 0
    if spec == "middle" or (spec == "auto" and (chained or votes is None)):
        return (n - 1) // 2
    if spec == "auto":
        # Among the frames within 10% of the most connected, the one nearest the middle: a
        # stack is shot in order (exposures, focus), and its middle frame is the safest reference
        # (a bracket's 0 EV frame: its votes differ from the brightest frame's by noise).
        score = votes.sum(axis=0) + votes.sum(axis=1)
        near = [k for k in range(n) if score[k] >= 0.9 * score.max()]
        return min(near, key=lambda k: (abs(k - (n - 1) / 2), k))
    k = int(spec)
    if not 0 <= k < n:
        raise InvalidInputError(f"--ref {spec}: expected a frame index from 0 to {n - 1}")
    return k


def _in_order(fn, items, workers: int):
    """``fn`` of each item, yielded in the items' order, on ``workers`` threads (OpenCV and the
    kernels release the GIL); each result depends on its item alone, so any number gives the same."""
    if workers <= 1:
        yield from map(fn, items)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers) as pool:
        yield from pool.map(fn, items)


def _features(frames, cfg: Config, workers: int):
    """Every frame's features and tracking corners, detected once on its registration copy (the
    pairs reuse them, as a mosaic's do): ``(keypoints, corners, sizes)``."""
    from ..features import detect, to_grey
    from ..pipeline import tracking_corners

    def one(k):
        img = frames[k]
        grey, mask = to_grey(registration_copy(img, cfg.align))
        kp = detect(grey, cfg.features, mask)
        return kp, (tracking_corners(grey, kp) if cfg.pipeline.track else None), (img.shape[1], img.shape[0])

    found = list(_in_order(one, range(len(frames)), workers))
    return [f[0] for f in found], [f[1] for f in found], [f[2] for f in found]


def _votes(keypoints: list, cfg: Config) -> np.ndarray:
    """Votes between the frames' features (a few hundred of each)."""
    from ..mosaic.verification import subsample
    from ..mosaic.votes import image_votes

    small = [subsample(k, VOTE_FEATURES) for k in keypoints]
    return image_votes(small, k=min(cfg.stitch.vote_neighbours, max(2, len(small))), ratio=cfg.stitch.vote_ratio)


def _pair(copy_a, copy_b, cfg: Config, rng, label: str, keypoints=None, corners=None):
    """``align_pair`` of two registration copies, or None when no homography was found (with the
    error's line)."""
    from ..pipeline import align_pair

    try:
        return align_pair(copy_a, copy_b, cfg, rng=rng, label=label, keypoints=keypoints, corners=corners), None
    except EstimationError as exc:
        return None, str(exc).splitlines()[0]


def _frame(k: int, name: str, pair, error: str | None, via: str, size) -> FrameResult:
    if pair is None or pair.H is None or pair.verdict == Verdict.FAILED:
        why = [error] if error else list(pair.quality.reasons) if pair is not None else []
        return FrameResult(k, name, None, "failed", None, why, via, 0 if pair is None else pair.robust.n_inliers,
                           size)
    return FrameResult(k, name, pair.H, str(pair.verdict), pair.quality.metrics.get("error_bound_px"),
                       list(pair.quality.reasons), via, pair.robust.n_inliers, size)


def _direct(frames, names, spec: str, cfg: Config, rng, progress, workers: int) -> tuple[int, list]:
    """Each frame to the reference, on features detected once per frame: ``(reference, results)``."""
    kps, corners, sizes = _features(frames, cfg, workers)
    ref = reference_index(spec, len(frames), False, _votes(kps, cfg) if spec == "auto" else None)
    ref_copy = registration_copy(frames[ref], cfg.align)
    out = [None] * len(frames)
    out[ref] = FrameResult(ref, names[ref], np.eye(3), "ok", 0.0, [], "reference", 0, sizes[ref])
    if progress:
        progress({"id": names[ref], "verdict": "ok"})

    def one(k):
        pair, err = _pair(registration_copy(frames[k], cfg.align), ref_copy, cfg, rng, f"{names[k]} -> {names[ref]}",
                          (kps[k], kps[ref]), (corners[k], corners[ref]))
        return _frame(k, names[k], pair, err, "direct", sizes[k])

    todo = [k for k in range(len(frames)) if k != ref]
    for k, res in zip(todo, _in_order(one, todo, workers)):
        out[k] = res
        if progress:
            progress({"id": names[k], "verdict": res.verdict})
    return ref, out


def _chained(frames, names, ref: int, cfg: Config, rng, progress):
    """Each frame to its neighbours, then the tree and the adjustment: ``(results, pairs, adjustment)``."""
    from ..features import detect, to_grey
    from ..mosaic import adjust_transforms
    from ..mosaic.graph import chain, has_loop, spanning_tree
    from ..mosaic.verification import evenly
    from ..pipeline import tracking_corners

    n, nb = len(frames), cfg.align.neighbours
    window: dict = {}  # the last `nb` frames' registration copies, features and corners, by index
    H_pair, weights, corr, pairs, links = {}, {}, {}, [], {}
    sizes = []
    for k in range(n):
        img = frames[k]
        sizes.append((img.shape[1], img.shape[0]))
        copy = registration_copy(img, cfg.align)
        grey, mask = to_grey(copy)
        kp = detect(grey, cfg.features, mask)
        here = (copy, kp, tracking_corners(grey, kp) if cfg.pipeline.track else None)
        for d in range(1, nb + 1):
            j = k - d
            if j < 0:
                break
            pair, err = _pair(copy, window[j][0], cfg, rng, f"{names[k]} -> {names[j]}", (kp, window[j][1]),
                              (here[2], window[j][2]))
            rec = {"i": k, "j": j, "verdict": "failed" if pair is None else str(pair.verdict),
                   "n_inliers": 0 if pair is None else int(pair.robust.n_inliers),
                   "reasons": [err] if err else list(pair.quality.reasons)}
            pairs.append(rec)
            if pair is not None and pair.verdict == Verdict.OK:
                H_pair[(k, j)] = pair.H
                weights[(k, j)] = float(pair.robust.n_inliers)
                inl = np.flatnonzero(pair.robust.inliers)
                keep = inl[evenly(len(inl), cfg.stitch.adjust_points)]
                corr[(k, j)] = (pair.points_a[keep].copy(), pair.points_b[keep].copy())
                links.setdefault(k, []).append(rec)
        window[k] = here
        window.pop(k - nb, None)
        if progress:
            progress({"id": names[k], "verdict": "ok" if k == 0 or k in links else "failed"})
    parent = spanning_tree(n, weights, ref)
    T = chain(parent, ref, H_pair)
    adjustment = None
    verified = [p for p in corr if p[0] in T and p[1] in T]
    if cfg.stitch.adjust and has_loop(set(T), verified):
        adj = adjust_transforms(T, ref, {p: corr[p] for p in verified}, sizes, loss_scale=cfg.stitch.adjust_loss_scale,
                                max_residual=cfg.stitch.adjust_max_residual,
                                max_evaluations=cfg.stitch.adjust_max_evaluations)
        T, adjustment = adj.transforms, adj.to_dict()
    out = []
    for k in range(n):
        if k == ref:
            out.append(FrameResult(k, names[k], np.eye(3), "ok", 0.0, [], "reference", 0, sizes[k]))
        elif k in T:
            mine = [p for p in pairs if k in (p["i"], p["j"]) and p["verdict"] == "ok"]
            out.append(FrameResult(k, names[k], T[k], "ok", None, [], "chain", max(p["n_inliers"] for p in mine),
                                   sizes[k]))
        else:
            mine = [p for p in pairs if k in (p["i"], p["j"])]
            why = sorted({r for p in mine for r in p["reasons"]}) or ["no verified pair with its neighbours"]
            out.append(FrameResult(k, names[k], None, "failed", None, why[:3], "chain", 0, sizes[k]))
    return out, pairs, adjustment


def register_stack(frames, config: Config | None = None, *, names: list[str] | None = None, rng=0,
                   progress=None, workers: int = 1) -> StackRegistration:
    """Register every frame of ``frames`` onto one reference frame.

    Parameters
    ----------
    frames : sequence of arrays
        Anything with ``len()`` and ``frames[k]`` giving frame k (grey, BGR or BGRA; 8 or 16 bits):
        a list, or a reader that loads each frame when asked (chained sequences are read in
        order, one frame at a time).
    config : Config
        ``config.align`` chooses the reference, direct or chained; the pipeline's sections the
        registration of each pair.
    progress : callable, optional
        Called with ``{"id", "verdict"}`` as each frame is registered.
    workers : int
        Direct registrations on this many threads.

    Returns
    -------
    StackRegistration
        Failed frames have no H (the caller decides whether the rest is a result).

    Raises
    ------
    InvalidInputError
        Fewer than two frames, a reference out of range, or frames of other sizes than the
        reference when chained.
    """
    from ..robust import check_rng

    check_rng(rng)
    cfg = config or Config()
    # A stack's frames overlap nearly whole: its own feature budget (align.max_features).
    cfg = dataclasses.replace(cfg, features=dataclasses.replace(
        cfg.features, max_features=min(cfg.features.max_features, cfg.align.max_features)))
    n = len(frames)
    if n < 2:
        raise InvalidInputError(f"align: expected at least 2 frames, got {n}")
    names = list(names) if names is not None else [f"frame{k}" for k in range(n)]
    chained = cfg.align.chain == "on" or (cfg.align.chain == "auto" and n > cfg.align.direct_max)
    t0 = time.perf_counter()
    if chained:
        ref = reference_index(cfg.align.reference, n, True)
        results, pairs, adjustment = _chained(frames, names, ref, cfg, rng, progress)
    else:
        (ref, results), pairs, adjustment = _direct(frames, names, cfg.align.reference, cfg, rng, progress,
                                                    workers), [], None
    t1 = time.perf_counter()
    return StackRegistration(ref, results, "chain" if chained else "direct", tuple(results[ref].size), pairs,
                             adjustment, {"register": (t1 - t0) * 1e3})
