"""Plane tracks: union-find over the plane matches of every pair, so one physical plane becomes one track.

Matches are joined strongest first and a join that would put two planes of one frame into a track is refused.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from seqplanes.types import Observation, PairPrediction


def mutual_best_matches(matches: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Indices of the matches ``[M, 2]`` that are the best-scoring one of both their ``k_a`` and their ``k_b``.

    The network's matches are mutual nearest neighbours already; this makes any other source (an oracle with
    corrupted matches, a user's edit) one-to-one the same way. Ties go to the earlier match.
    """
    matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(scores) != len(matches):
        raise ValueError(f"matches {matches.shape} and match_scores {scores.shape} disagree in length")
    order = np.lexsort((np.arange(len(scores)), -scores))  # best first, stable
    seen_a: set[int] = set()
    seen_b: set[int] = set()
    keep = []
    for m in order:
        ka, kb = int(matches[m, 0]), int(matches[m, 1])
        if ka in seen_a or kb in seen_b:
            continue
        seen_a.add(ka)
        seen_b.add(kb)
        keep.append(m)
    return np.sort(np.asarray(keep, dtype=np.int64))


def match_ranks(pair: PairPrediction) -> np.ndarray:
    """``[M]`` the order in which the pair's matches join tracks, highest first: the score, plus 1 for a match the
    keypoints voted for (``match_voted``), so every voted match comes before every network match."""
    scores = np.asarray(pair.match_scores, dtype=np.float64).reshape(-1)
    if pair.match_voted is None:
        return scores
    voted = np.asarray(pair.match_voted, dtype=bool).reshape(-1)
    if len(voted) != len(scores):
        raise ValueError(f"pair ({pair.a}, {pair.b}): match_voted {voted.shape} and match_scores {scores.shape} "
                         "disagree in length")
    return scores + voted


class FrameDisjointUnionFind:
    """Union-find whose sets remember the frames they hold, so a union of overlapping frame sets is refused.

    ``frame_sets[i]`` are the frames of element ``i`` (one frame for a plane, several for a track).
    """

    def __init__(self, frame_sets: Sequence[set[int]]):
        self.parent = np.arange(len(frame_sets))
        self.frames: dict[int, set[int]] = {i: set(f) for i, f in enumerate(frame_sets)}

    def find(self, x: int) -> int:
        root = x
        while self.parent[root] != root:
            root = int(self.parent[root])
        while self.parent[x] != root:  # path compression
            self.parent[x], x = root, int(self.parent[x])
        return root

    def union(self, x: int, y: int) -> bool:
        rx, ry = self.find(x), self.find(y)
        if rx == ry:
            return True
        fx, fy = self.frames[rx], self.frames[ry]
        if not fx.isdisjoint(fy):
            return False
        if len(fx) < len(fy):  # union by size keeps finds short and the set copy small
            rx, ry, fx, fy = ry, rx, fy, fx
        self.parent[ry] = rx
        fx |= fy
        del self.frames[ry]
        return True


def build_tracks(
    num_planes: Sequence[int], pairs: Sequence[PairPrediction]
) -> tuple[list[tuple[Observation, ...]], dict]:
    """Group the planes of all frames into tracks from the pairs' matches.

    Args:
        num_planes: ``[n]`` number of planes ``P_i`` of each frame.
        pairs: pair predictions; ``matches [M, 2]`` index the planes of frames ``a`` and ``b``.

    Returns:
        ``(tracks, stats)``: every plane of every frame lies in exactly one track (unmatched planes are
        single-observation tracks); a track's observations are ``(frame, k)`` sorted by frame, at most one per
        frame; tracks are ordered by their first observation. ``stats`` counts used and refused matches.

    Matches of all pairs are joined in order of decreasing rank (:func:`match_ranks`: keypoint-voted first, then by
    score; ties: pair order, then match order), so when two matches would put two planes of one frame into a track,
    the weaker one is the one refused.
    """
    num_planes = [int(p) for p in num_planes]
    n = len(num_planes)
    base = np.concatenate([[0], np.cumsum(num_planes)]).astype(np.int64)
    frame_of_node = np.repeat(np.arange(n), num_planes)

    cand = []  # (rank, pair order, match order, node_a, node_b)
    not_mutual = 0
    for p_idx, pair in enumerate(pairs):
        if not (0 <= pair.a < n and 0 <= pair.b < n) or pair.a == pair.b:
            raise ValueError(f"pair ({pair.a}, {pair.b}) does not name two different frames of {n}")
        m = np.asarray(pair.matches, dtype=np.int64).reshape(-1, 2)
        if len(m) and (
            m[:, 0].min() < 0 or m[:, 0].max() >= num_planes[pair.a] or m[:, 1].min() < 0
            or m[:, 1].max() >= num_planes[pair.b]
        ):
            raise ValueError(
                f"pair ({pair.a}, {pair.b}) matches plane indices outside [0, {num_planes[pair.a]}) x "
                f"[0, {num_planes[pair.b]})"
            )
        rank = match_ranks(pair)
        keep = mutual_best_matches(m, rank)
        not_mutual += len(m) - len(keep)
        for j in keep:
            cand.append((float(rank[j]), p_idx, int(j), base[pair.a] + m[j, 0], base[pair.b] + m[j, 1]))
    cand.sort(key=lambda c: (-c[0], c[1], c[2]))

    uf = FrameDisjointUnionFind([{int(f)} for f in frame_of_node])
    refused = sum(0 if uf.union(int(na), int(nb)) else 1 for _, _, _, na, nb in cand)

    groups: dict[int, list[Observation]] = {}
    for node in range(int(base[-1])):
        f = int(frame_of_node[node])
        groups.setdefault(uf.find(node), []).append((f, node - int(base[f])))
    tracks = sorted((tuple(sorted(obs)) for obs in groups.values()), key=lambda obs: obs[0])
    stats = {"matches": len(cand) + not_mutual, "used": len(cand) - refused, "refused_same_frame": refused,
             "dropped_not_mutual": not_mutual}
    return tracks, stats


def pair_partners(pairs: Sequence[PairPrediction]) -> dict[int, set[int]]:
    """``{frame: the frames it was paired with}`` over ``pairs`` (both directions)."""
    partners: dict[int, set[int]] = {}
    for p in pairs:
        partners.setdefault(p.a, set()).add(p.b)
        partners.setdefault(p.b, set()).add(p.a)
    return partners
