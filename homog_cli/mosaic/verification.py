"""Pairwise verification of a mosaic: a cheap pre-screen on a few hundred features, then the
two-image pipeline, run over lists of pairs on threads of this process, on a process pool or on a
dask cluster, with the same answers in the same order whatever the executor."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..errors import EstimationError, HomogError
from ..features import Keypoints, Corners, match
from ..pipeline import align_pair
from ..robust import find_homography

__all__ = ["MosaicState", "verify_pair", "Verifier", "evenly", "subsample"]


@dataclass(frozen=True)
class MosaicState:
    """What verifying any pair of a mosaic reads: sent once to each worker.

    Attributes
    ----------
    images : list of arrays
    features : list of Keypoints
        Each image's features at the stitching scale.
    prescreen : list of Keypoints
        A few hundred of them (``StitchConfig.prescreen_features``), for the pre-screen.
    corners : list of Corners or None
        Each image's corner candidates for tracking (found once, tracked in every pair).
    config : Config
    seed : int
    names : list of str
        What log lines call each image (the paths given to ``homog stitch``).
    """

    images: list
    features: list
    prescreen: list
    corners: list
    config: Config
    seed: object
    names: list = dataclasses.field(default_factory=list)


def evenly(n: int, most: int) -> np.ndarray:
    """At most ``most`` indices of ``range(n)``, evenly spread."""
    return np.arange(n) if n <= most else np.linspace(0, n - 1, most).astype(np.int64)


def subsample(k: Keypoints, n: int) -> Keypoints:
    """``n`` features evenly chosen along the detector's order (its strongest first)."""
    if len(k) <= n:
        return k
    idx = evenly(len(k), n)
    return Keypoints(k.points[idx], k.sizes[idx], k.descriptors[idx], k.binary, k.scale)


def verify_pair(state: MosaicState, i: int, j: int, escalate: bool):
    """Verify one pair of a mosaic: ``(edge record, H(i -> j) or None, inlier correspondences or
    None)``; a pure function of ``state``, so that any worker, local or remote, gives the same
    answer.

    Without ``escalate`` the pair is pre-screened first and runs with ``pipeline.escalate`` off
    (escalation is for images that would otherwise connect to nothing); the edge records it
    (``escalate``) with the effective values the pipeline ran with (``effective``).
    """
    cfg = state.config
    if not escalate:
        cfg = dataclasses.replace(cfg, pipeline=dataclasses.replace(cfg.pipeline, escalate=False))
        why = _prescreen(state.prescreen[i], state.prescreen[j], cfg, state.seed)
        if why:
            return ({"i": i, "j": j, "verdict": "failed", "n_inliers": 0, "error": why, "reasons": [why],
                     "escalate": False}, None, None)
    try:
        pair = align_pair(state.images[i], state.images[j], cfg, rng=state.seed,
                          keypoints=(state.features[i], state.features[j]),
                          corners=(state.corners[i], state.corners[j]),
                          label=f"{state.names[i]} -> {state.names[j]}" if state.names else None)
    except EstimationError as exc:
        return ({"i": i, "j": j, "verdict": "failed", "n_inliers": 0, "error": str(exc), "reasons": [str(exc)],
                 "escalate": escalate}, None, None)
    edge = {"i": i, "j": j, "verdict": pair.verdict, "n_inliers": pair.robust.n_inliers,
            "reasons": list(pair.quality.reasons), "escalated": pair.escalated, "escalate": escalate,
            "tracked": pair.detector.endswith("+track"), "effective": pair.effective}
    if pair.verdict != "ok":
        return edge, None, None
    inl = np.flatnonzero(pair.robust.inliers)
    keep = inl[evenly(len(inl), cfg.stitch.adjust_points)]
    return edge, pair.H, (pair.points_a[keep].copy(), pair.points_b[keep].copy())


def _prescreen(a: Keypoints, b: Keypoints, cfg: Config, rng) -> str | None:
    """Why a pair is not worth verifying, from a few hundred features of each image: fewer than
    ``prescreen_matches`` matches, or fewer than ``prescreen_inliers`` of them consistent with one
    homography (the configured estimator at twice the threshold, in full-resolution px of
    features found at the registration scale). Matches alone let through pairs that share only
    look-alike blobs (on a 5x5 grid, 88 of 92 pairs that do not overlap reached full
    verification); their consensus is 7 at most there, against 12 or more for true neighbours."""
    sc = cfg.stitch
    m = match(a, b, cfg.matching)
    if len(m) < sc.prescreen_matches:
        return f"no overlap (fewer than {sc.prescreen_matches} matches among {sc.prescreen_features} features each)"
    robust = dataclasses.replace(cfg.robust, threshold=2 * cfg.robust.threshold / max(1e-6, min(a.scale, b.scale)))
    try:
        n_in = find_homography(a.points[m.idx_a], b.points[m.idx_b], rng=rng, config=robust).n_inliers
    except HomogError:
        n_in = 0
    if n_in < sc.prescreen_inliers:
        return (f"no overlap (of {len(m)} matches among {sc.prescreen_features} features each, "
                f"{n_in} agree on a homography; {sc.prescreen_inliers} needed)")
    return None


def _dask_verify(state, i, j, escalate):
    from .._workers import init_worker

    init_worker()  # a task on a dask worker: OpenCV's threads as in a pool worker
    return verify_pair(state, i, j, escalate)


#: Threads that verify pairs in the stitching process itself (no ``workers``): OpenCV's tracking
#: and detection release the GIL and leave a core idle between their parallel sections.
LOCAL_THREADS = 2


class Verifier:
    """Runs :func:`verify_pair` over lists of pairs: on :data:`LOCAL_THREADS` threads of this
    process (no ``workers``), on a spawned process pool (the state sent once per worker) or on a
    dask cluster (the state scattered once); results in the order of the pairs whatever order
    they finish in, so the mosaic does not depend on the executor. In threads too each pair is a
    pure function of the state: nothing random is shared between threads."""

    def __init__(self, state: MosaicState, workers: int = 1, scheduler: str | None = None):
        self.state, self.workers, self.scheduler = state, workers, scheduler
        self.executor = self.client = self.remote = None

    def __enter__(self):
        from .._workers import dask_client, new_pool

        if self.scheduler:
            self.client = dask_client(self.scheduler)
            self.remote = self.client.scatter(self.state, broadcast=True)
        elif self.workers > 1:
            self.executor = new_pool(self.workers, context=self.state)
        else:
            from concurrent.futures import ThreadPoolExecutor

            self.executor = ThreadPoolExecutor(max_workers=LOCAL_THREADS)
        return self

    def __exit__(self, *exc):
        if self.executor is not None:
            # Threads finish the pair they are on (no stray work after return); a pool is left at once.
            self.executor.shutdown(wait=self.workers == 1, cancel_futures=True)
        if self.client is not None:
            self.client.close()

    def _submit(self, i, j, escalate):
        from .._workers import call_with_context

        if self.client is not None:
            return self.client.submit(_dask_verify, self.remote, i, j, escalate, pure=False)
        if self.workers > 1:
            return self.executor.submit(call_with_context, verify_pair, i, j, escalate)
        return self.executor.submit(verify_pair, self.state, i, j, escalate)

    def run(self, pairs: list, escalate: bool, progress=None) -> list:
        """``verify_pair`` of every pair, in the order given.

        Raises
        ------
        HomogError
            A worker process died (out of memory, or killed).
        """
        from concurrent.futures.process import BrokenProcessPool

        if self.client is not None:
            from distributed import as_completed
        else:
            from concurrent.futures import as_completed
        if hasattr(progress, "expect"):
            progress.expect(pairs)
        out = [None] * len(pairs)
        futs = {self._submit(i, j, escalate): n for n, (i, j) in enumerate(pairs)}
        try:
            for f in as_completed(futs):
                out[futs[f]] = f.result()
                if progress is not None:
                    progress(out[futs[f]][0])
        except BrokenProcessPool as exc:
            raise HomogError("stitch: a worker process died (out of memory, or killed); each worker holds "
                             "every image: try fewer --workers") from exc
        return out


def detect_all(images: list, cfg: Config, workers: int) -> tuple[list, list]:
    """Features and tracking corners of every image, on a few threads (OpenCV's detectors release
    the GIL: 25 views of 640x480 in 0.36 s on 2 threads against 0.58 s on one; the features do not
    depend on it): ``(features, corners)``."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    from ..features import detect, to_grey
    from ..pipeline import tracking_corners

    threads = max(workers, min(4, os.cpu_count() or 1))
    # At the registration scale (work_megapixels) capped further by detect_scale (half size by
    # default: detection is the dearest step), which relies on tracking at full resolution for
    # the precision, so it applies only with tracking.
    cap = cfg.stitch.detect_scale if cfg.pipeline.track else 1.0

    def one(img) -> tuple[Keypoints, Corners | None]:
        grey, mask = to_grey(img)
        k = detect(grey, cfg.features, mask, max_scale=cap)
        # Each image is tracked in several pairs: its corner candidates are found once.
        return k, (tracking_corners(grey, k) if cfg.pipeline.track else None)

    if threads <= 1 or len(images) < 2:
        found = [one(img) for img in images]
    else:
        with ThreadPoolExecutor(max_workers=threads) as ex:
            found = list(ex.map(one, images))
    return [f for f, _ in found], [c for _, c in found]
