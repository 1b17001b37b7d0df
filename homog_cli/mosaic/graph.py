"""The graph of a mosaic: which pairs to verify (candidates), the maximum spanning tree of the
verified pairs, the chain of transforms along it, and connectivity checks."""

from __future__ import annotations

import numpy as np

from ..errors import InvalidInputError

__all__ = ["candidate_pairs", "spanning_tree", "chain", "still_connected", "has_loop"]


def spanning_tree(n: int, weights: dict, root: int):
    """Maximum spanning tree from ``root`` (Prim) over ``weights[(i, j)] > 0``: parent of each node."""
    import heapq

    parent = {root: None}
    adj = {}
    for (i, j), w in weights.items():
        adj.setdefault(i, []).append((w, j))
        adj.setdefault(j, []).append((w, i))
    # Ties broken by the node indices, so that the tree does not depend on dict order.
    heap = [(-w, root, v) for w, v in adj.get(root, [])]
    heapq.heapify(heap)
    while heap:
        _, u, v = heapq.heappop(heap)
        if v in parent:
            continue
        parent[v] = u
        for w, x in adj.get(v, []):
            if x not in parent:
                heapq.heappush(heap, (-w, v, x))
    return parent


def chain(parent: dict, reference: int, H_pair: dict) -> dict:
    """Transforms into the reference along the tree: ``T[child] = T[parent] @ H(child -> parent)``."""
    T = {reference: np.eye(3)}
    children = {}
    for c, p in parent.items():
        if p is not None:
            children.setdefault(p, []).append(c)
    stack = [reference]
    while stack:
        p = stack.pop()
        for c in sorted(children.get(p, [])):
            T[c] = T[p] @ (np.linalg.inv(H_pair[(p, c)]) if (p, c) in H_pair else H_pair[(c, p)])
            stack.append(c)
    return T


def candidate_pairs(votes: np.ndarray, max_partners: int = 12, min_votes: int = 12, min_partners: int = 2) -> list:
    """The pairs ``(i, j)``, ``i < j``, worth verifying, from :func:`~homog_cli.mosaic.votes.image_votes`.

    With at most ``max_partners + 1`` images, every pair. Otherwise each image keeps the images
    its pair score (votes both ways) ranks highest: at most ``max_partners`` of them with at least
    ``min_votes``, and its best ``min_partners`` whatever their score (an image with weak votes
    still gets tried, and escalated if it connects to nothing). A pair is verified when either
    image keeps it, so the number of pairs grows with the images' neighbours, not their square.

    Raises
    ------
    InvalidInputError
        A non-square vote matrix.
    """
    votes = np.asarray(votes)
    if votes.ndim != 2 or votes.shape[0] != votes.shape[1]:
        raise InvalidInputError(f"candidate_pairs: expected a square vote matrix, got shape {votes.shape}")
    n = votes.shape[0]
    if n <= max_partners + 1:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    S = votes + votes.T
    np.fill_diagonal(S, -1)
    keep = set()
    for i in range(n):
        order = np.argsort(-S[i], kind="stable")
        order = order[order != i]
        strong = [j for j in order[:max_partners] if S[i, j] >= min_votes]
        for j in list(order[:min_partners]) + strong:
            keep.add((min(i, int(j)), max(i, int(j))))
    return sorted(keep)


def still_connected(nodes: set, pairs: list) -> bool:
    adj = {k: [] for k in nodes}
    for i, j in pairs:
        adj[i].append(j)
        adj[j].append(i)
    start = next(iter(nodes))
    seen, stack = {start}, [start]
    while stack:
        for v in adj[stack.pop()]:
            if v not in seen:
                seen.add(v)
                stack.append(v)
    return len(seen) == len(nodes)


def has_loop(nodes: set, pairs: list) -> bool:
    """Whether the verified pairs among ``nodes`` contain a cycle (more pairs than a tree has)."""
    return len([p for p in pairs if p[0] in nodes and p[1] in nodes]) > len(nodes) - 1
