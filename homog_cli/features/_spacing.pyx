# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
# cython: nonecheck=False, embedsignature=True
"""Greedy spacing of corner candidates (compiled): the features' kernel, behind the arguments'
conversion of :mod:`homog_cli._kernels._boundary`."""

import numpy as np

from libc.math cimport ceil
from libc.stdint cimport int64_t

from .._kernels._boundary cimport _array, _integer, _number
from .._kernels._boundary import MAX_POINTS

__all__ = ["spaced_subset"]


cdef int64_t _spaced(const double* points, int64_t n, double min_dist, int64_t max_n, double x0, double y0,
                     double cell, int64_t reach, int64_t gw, int64_t gh, int64_t* head, int64_t* nxt,
                     int64_t* keep) noexcept nogil:
    cdef double d2 = min_dist * min_dist, px, py, dx, dy
    cdef int64_t k = 0, i, cx, cy, gx, gy, j, c
    cdef bint free_
    for i in range(gw * gh):
        head[i] = -1
    for i in range(n):
        nxt[i] = -1
    for i in range(n):
        if k >= max_n:
            break
        px = points[2 * i]
        py = points[2 * i + 1]
        cx = <int64_t>((px - x0) / cell)
        cy = <int64_t>((py - y0) / cell)
        free_ = True
        for gy in range(max(0, cy - reach), min(gh, cy + reach + 1)):
            for gx in range(max(0, cx - reach), min(gw, cx + reach + 1)):
                j = head[gy * gw + gx]
                while j >= 0:
                    dx = points[2 * j] - px
                    dy = points[2 * j + 1] - py
                    if dx * dx + dy * dy < d2:
                        free_ = False
                        break
                    j = nxt[j]
                if not free_:
                    break
            if not free_:
                break
        if free_:
            c = cy * gw + cx
            nxt[i] = head[c]
            head[c] = i
            keep[k] = i
            k += 1
    return k


def spaced_subset(points, min_dist, max_n):
    """Indices of the points kept by greedy spacing: in the given order (strongest first), a point
    is kept when no point kept before lies closer than ``min_dist``; at most ``max_n`` of them.

    The rule of OpenCV's ``goodFeaturesToTrack`` (its ``minDistance``), on a grid of cells
    ``min_dist`` wide (enlarged when the points' bounding box would need over ~4 million cells),
    each holding a linked list of the points kept in it, so that a point is compared with the
    points of its 3x3 cells only.
    """
    points = _array(points, "points", (-1, 2))
    cdef double d = _number(min_dist, "min_dist", 0.0, 1e300)
    cdef int64_t cap = _integer(max_n, "max_n", 0, MAX_POINTS)
    cdef int64_t n = points.shape[0], i
    if n == 0 or cap == 0:
        return np.zeros(0, np.int64)
    cdef const double[:, ::1] p = points
    cdef double x0 = p[0, 0], y0 = p[0, 1], x1 = x0, y1 = y0
    for i in range(n):
        x0 = min(x0, p[i, 0])
        x1 = max(x1, p[i, 0])
        y0 = min(y0, p[i, 1])
        y1 = max(y1, p[i, 1])
    cdef double cell = max(d, 1e-9)
    while ((x1 - x0) / cell + 1.0) * ((y1 - y0) / cell + 1.0) > 4.0e6:
        cell *= 2.0
    cdef int64_t reach = <int64_t>ceil(d / cell)  # cells to search each side (1 unless min_dist > cell)
    cdef int64_t gw = <int64_t>((x1 - x0) / cell) + 1
    cdef int64_t gh = <int64_t>((y1 - y0) / cell) + 1
    head = np.empty(gw * gh, np.int64)
    nxt = np.empty(n, np.int64)
    keep = np.empty(min(n, cap), np.int64)
    cdef int64_t[::1] head_v = head, nxt_v = nxt, keep_v = keep
    cdef int64_t k
    with nogil:
        k = _spaced(&p[0, 0], n, d, cap, x0, y0, cell, reach, gw, gh, &head_v[0], &nxt_v[0], &keep_v[0])
    return keep[:k]
