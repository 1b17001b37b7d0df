"""Video stabilisation: every frame onto the first frame's view (or onto a camera path smoothed
over ``2 smooth + 1`` frames), frames streamed in and out.

Between consecutive frames, corners (Shi and Tomasi) are tracked by pyramidal Lucas-Kanade on
copies ``track_width`` px wide and fitted by homog's robust estimator; the inliers go on to the
next frame (new corners are found only when fewer than :data:`REDETECT_BELOW` remain), and the
frame-to-frame homographies are chained to the first frame. Video frames
follow each other closely, so the pair pipeline's features and escalation would spend their time
on what tracking gets in milliseconds; the chain drifts slowly, which stabilisation allows (a
sequence that must not drift is a stack for :func:`~homog_cli.align.register.register_stack`).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..config import Config
from ..errors import EstimationError
from ..geometry import apply_homography, outer_corners, pixel_scale

__all__ = ["StabiliseResult", "stabilise"]

#: Corners tracked per frame (Shi-Tomasi) and their spacing (px of the tracking copy).
TRACK_CORNERS = 300
CORNER_SPACING = 10
#: Lucas-Kanade's window and pyramid: consecutive frames move a few px at the tracking scale, which
#: two levels of 15 px windows follow (at half the cost of 21 px and three levels).
LK_WINDOW = (15, 15)
LK_LEVELS = 2
#: Tracks a frame-to-frame fit needs; fewer and the frame keeps the previous frame's place.
MIN_TRACKS = 20
#: Corners are found anew when fewer tracks than this go on from the frame before: finding them
#: cost as much as tracking them.
REDETECT_BELOW = 150


@dataclass
class StabiliseResult:
    """What :func:`stabilise` did.

    Attributes
    ----------
    frames : int
    held : list of int
        Frames where tracking failed (too few tracks or no fit): placed as the frame before.
    tracks : list of int
        One per frame after the first: the inliers of its fit to the frame before (for a held
        frame, the tracks it kept, too few, or 0).
    timings : dict
        Milliseconds: ``total``, and per frame ``per_frame``.
    """

    frames: int = 0
    held: list = field(default_factory=list)
    tracks: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"frames": self.frames, "held": self.held, "median_tracks": float(np.median(self.tracks or [0])),
                "timings": self.timings}


def _corners(grey) -> np.ndarray | None:
    import cv2

    return cv2.goodFeaturesToTrack(grey, TRACK_CORNERS, 0.01, CORNER_SPACING, blockSize=7)


def _step(prev, cur, pts, cfg: Config, rng) -> tuple[np.ndarray | None, int, np.ndarray | None]:
    """H mapping ``cur`` into ``prev`` (both tracking copies) from the tracks of ``pts`` (corners
    of ``prev``), its inlier count, and the inliers' places in ``cur`` (to track on)."""
    import cv2

    from ..robust import find_homography

    if pts is None or len(pts) < MIN_TRACKS:
        return None, 0, None
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None, winSize=LK_WINDOW, maxLevel=LK_LEVELS, criteria=crit)
    ok = st[:, 0] == 1
    if ok.sum() < MIN_TRACKS:
        return None, int(ok.sum()), None
    a, b = nxt[ok, 0].astype(np.float64), pts[ok, 0].astype(np.float64)
    try:
        r = find_homography(a, b, threshold=1.0, rng=rng, config=cfg.robust, image_size=(cur.shape[1], cur.shape[0]))
    except EstimationError:
        return None, 0, None
    if r.n_inliers < MIN_TRACKS:
        return None, int(r.n_inliers), None
    return r.H, int(r.n_inliers), nxt[ok][r.inliers]


def _smoothed(path: list, size) -> np.ndarray:
    """The homography from a frame to the mean place of its corners over ``path`` (frames -> the
    first frame): the camera path averaged, as corner trajectories (Grundmann et al. smooth the
    path; the mean of the corners keeps it a homography)."""
    import cv2

    corners = outer_corners(*size)
    mean = np.mean([apply_homography(P, corners) for P in path], axis=0)
    return cv2.getPerspectiveTransform(corners.astype(np.float32), mean.astype(np.float32)).astype(np.float64)


def stabilise(frames, size: tuple[int, int], write, config: Config | None = None, *, rng=0,
              progress=None) -> StabiliseResult:
    """Stabilise a stream of frames: each written (``write(frame)``, BGR uint8 of ``size``) as
    the first frame's view sees it, or with ``config.align.smooth = N`` as a camera path smoothed
    over ``2 N + 1`` frames sees it (N frames are held for the look-ahead).

    Parameters
    ----------
    frames : iterable of (h, w, 3) uint8 arrays
    size : (width, height)
    write : callable
        Called with each stabilised frame, in order.

    Returns
    -------
    StabiliseResult
    """
    import cv2

    from ..robust import check_rng

    check_rng(rng)
    cfg = config or Config()
    ac = cfg.align
    w, h = size
    s = min(1.0, ac.track_width / w)
    S = pixel_scale(s)
    Si = np.linalg.inv(S)
    res = StabiliseResult()
    t0 = time.perf_counter()
    prev_small, P, pts = None, np.eye(3), None
    pending: deque = deque()  # (frame, P) awaiting the look-ahead
    path: deque = deque(maxlen=2 * ac.smooth + 1)

    def emit(frame, Pk, window):
        W = Pk if not ac.smooth else np.linalg.solve(_smoothed(list(window), size), Pk)
        write(cv2.warpPerspective(frame, W, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))

    for k, frame in enumerate(frames):
        small = cv2.cvtColor(cv2.resize(frame, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA),
                             cv2.COLOR_BGR2GRAY) if s < 1 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if prev_small is not None:
            if pts is None or len(pts) < REDETECT_BELOW:
                pts = _corners(prev_small)
            Hs, n, pts = _step(prev_small, small, pts, cfg, rng)
            if Hs is None:
                res.held.append(k)
            else:
                P = P @ (Si @ Hs @ S)  # frame k -> frame k-1 -> ... -> the first frame
                P = P / P[2, 2]
            res.tracks.append(n)
        prev_small = small
        res.frames += 1
        if not ac.smooth:
            emit(frame, P, None)
        else:
            pending.append((frame, P.copy()))
            path.append(P.copy())
            if len(pending) > ac.smooth:
                f0, P0 = pending.popleft()
                emit(f0, P0, path)
        if progress:
            progress({"id": k, "verdict": "failed" if res.held and res.held[-1] == k else "ok"})
    while pending:  # the last frames: the window shrinks to what is left
        f0, P0 = pending.popleft()
        emit(f0, P0, list(path)[-(len(pending) + ac.smooth + 1):])
    total = (time.perf_counter() - t0) * 1e3
    res.timings = {"total": total, "per_frame": total / max(res.frames, 1)}
    return res
