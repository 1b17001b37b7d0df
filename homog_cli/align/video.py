"""Video stabilisation: every frame onto the first frame's view (or onto a camera path smoothed
over ``2 smooth + 1`` frames), frames streamed in and out.

Between consecutive frames, corners (Shi and Tomasi) are tracked by pyramidal Lucas-Kanade on
copies ``track_width`` px wide, kept where the track back agrees to 0.5 px, and fitted by homog's
robust estimator; the frame-to-frame homographies are chained to the first frame. Video frames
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

#: Corners tracked per frame (Shi-Tomasi), their spacing (px of the tracking copy), and the
#: forward-backward agreement a track must keep (px).
TRACK_CORNERS = 400
CORNER_SPACING = 10
BACK_TRACK_PX = 0.5
#: Tracks a frame-to-frame fit needs; fewer and the frame keeps the previous frame's place.
MIN_TRACKS = 20


@dataclass
class StabiliseResult:
    """What :func:`stabilise` did.

    Attributes
    ----------
    frames : int
    held : list of int
        Frames where tracking failed (too few tracks or no fit): placed as the frame before.
    tracks : list of int
        Inlier tracks of each frame's fit to the one before (0 for the first and held frames).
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


def _step(prev, cur, cfg: Config, rng) -> tuple[np.ndarray | None, int]:
    """H mapping ``cur`` into ``prev`` (both tracking copies), and its inlier count."""
    import cv2

    from ..robust import find_homography

    pts = cv2.goodFeaturesToTrack(prev, TRACK_CORNERS, 0.01, CORNER_SPACING, blockSize=7)
    if pts is None or len(pts) < MIN_TRACKS:
        return None, 0
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None, winSize=(21, 21), maxLevel=3, criteria=crit)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, nxt, None, winSize=(21, 21), maxLevel=3, criteria=crit)
    ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm((back - pts)[:, 0], axis=1) < BACK_TRACK_PX)
    if ok.sum() < MIN_TRACKS:
        return None, int(ok.sum())
    a, b = nxt[ok, 0].astype(np.float64), pts[ok, 0].astype(np.float64)
    try:
        r = find_homography(a, b, threshold=1.0, rng=rng, config=cfg.robust, image_size=(cur.shape[1], cur.shape[0]))
    except EstimationError:
        return None, 0
    if r.n_inliers < MIN_TRACKS:
        return None, int(r.n_inliers)
    return r.H, int(r.n_inliers)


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
    prev_small, P = None, np.eye(3)
    pending: deque = deque()  # (frame, P) awaiting the look-ahead
    path: deque = deque(maxlen=2 * ac.smooth + 1)

    def emit(frame, Pk, window):
        W = Pk if not ac.smooth else np.linalg.solve(_smoothed(list(window), size), Pk)
        write(cv2.warpPerspective(frame, W, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))

    for k, frame in enumerate(frames):
        small = cv2.cvtColor(cv2.resize(frame, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA),
                             cv2.COLOR_BGR2GRAY) if s < 1 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if prev_small is not None:
            Hs, n = _step(prev_small, small, cfg, rng)
            if Hs is None:
                res.held.append(k)
                res.tracks.append(n)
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
