"""Plane tracks from pair matches: union-find joins, same-frame conflicts resolved by score, property tests."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from seqplanes.fusion.tracks import build_tracks, mutual_best_matches
from seqplanes.types import PairPrediction


def pair(a, b, matches, scores=None):
    m = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    s = np.ones(len(m)) if scores is None else np.asarray(scores, dtype=np.float64)
    return PairPrediction(a=a, b=b, cam_a_from_cam_b=np.eye(4), matches=m, match_scores=s)


def test_chains_of_matches_become_tracks_and_unmatched_planes_stay_single():
    # frame 0: planes 0, 1; frame 1: planes 0, 1, 2; frame 2: planes 0, 1
    pairs = [pair(0, 1, [[0, 1], [1, 0]]), pair(1, 2, [[1, 0], [2, 1]])]
    tracks, stats = build_tracks([2, 3, 2], pairs)
    assert tracks == [((0, 0), (1, 1), (2, 0)), ((0, 1), (1, 0)), ((1, 2), (2, 1))]
    assert stats["used"] == 4 and stats["refused_same_frame"] == 0

    tracks, _ = build_tracks([2, 3, 2], [pairs[0]])
    assert ((2, 0),) in tracks and ((2, 1),) in tracks and ((1, 2),) in tracks
    assert sum(len(t) for t in tracks) == 7


def test_same_frame_conflict_keeps_the_stronger_match():
    # An extra edge (0, 2) says plane 0 of frame 0 is plane 1 of frame 2, but the chain 0 -> 1 -> 2 says it is
    # plane 0 of frame 2: one track would hold planes 0 and 1 of frame 2. The weaker match must lose.
    chain = [pair(0, 1, [[0, 0]], [0.9]), pair(1, 2, [[0, 0]], [0.8])]
    tracks, stats = build_tracks([1, 1, 2], chain + [pair(0, 2, [[0, 1]], [0.3])])
    assert ((0, 0), (1, 0), (2, 0)) in tracks and ((2, 1),) in tracks
    assert stats["refused_same_frame"] == 1

    # now the extra edge is the strongest: it wins, and the weakest chain link is refused
    tracks, stats = build_tracks([1, 1, 2], chain + [pair(0, 2, [[0, 1]], [0.95])])
    assert ((0, 0), (1, 0), (2, 1)) in tracks and ((2, 0),) in tracks
    assert stats["refused_same_frame"] == 1


def test_voted_matches_join_before_any_network_match():
    """A match the keypoints voted for (``match_voted``, its score a share in [0, 1]) wins a same-frame conflict
    against a network match of a higher score: voted matches join first."""
    chain = [pair(0, 1, [[0, 0]], [0.9]), pair(1, 2, [[0, 0]], [0.95])]
    voted = PairPrediction(a=0, b=2, cam_a_from_cam_b=np.eye(4), matches=np.array([[0, 1]]),
                           match_scores=np.array([0.6]), match_voted=np.array([True]))
    tracks, stats = build_tracks([1, 1, 2], [*chain, voted])
    assert tracks == [((0, 0), (2, 1)), ((1, 0), (2, 0))] and stats["refused_same_frame"] == 1  # (0, 1) lost
    # the same match unvoted is the weakest, and it is the one refused
    tracks, _ = build_tracks([1, 1, 2], [*chain, dataclasses.replace(voted, match_voted=None)])
    assert tracks == [((0, 0), (1, 0), (2, 0)), ((2, 1),)]
    with pytest.raises(ValueError, match="match_voted"):
        build_tracks([1, 1, 2], [*chain, dataclasses.replace(voted, match_voted=np.array([True, False]))])


def test_mutual_best_keeps_one_to_one_matches_by_score():
    m = np.array([[0, 0], [0, 1], [1, 1], [2, 2]])
    keep = mutual_best_matches(m, np.array([0.5, 0.9, 0.7, 0.1]))
    np.testing.assert_array_equal(keep, [1, 3])  # (0,1) beats both (0,0) and (1,1)
    with pytest.raises(ValueError, match="disagree"):
        mutual_best_matches(m, np.ones(3))


def test_bad_pairs_are_value_errors():
    with pytest.raises(ValueError, match="outside"):
        build_tracks([1, 1], [pair(0, 1, [[0, 3]])])
    with pytest.raises(ValueError, match="two different frames"):
        build_tracks([1, 1], [pair(0, 5, [[0, 0]])])


@st.composite
def random_sequences(draw):
    n = draw(st.integers(2, 7))
    num_planes = draw(st.lists(st.integers(0, 5), min_size=n, max_size=n))
    pairs = []
    for a in range(n):
        for b in range(a + 1, min(n, a + 4)):
            if not draw(st.booleans()) or num_planes[a] == 0 or num_planes[b] == 0:
                continue
            M = draw(st.integers(0, 6))
            ka = draw(st.lists(st.integers(0, num_planes[a] - 1), min_size=M, max_size=M))
            kb = draw(st.lists(st.integers(0, num_planes[b] - 1), min_size=M, max_size=M))
            sc = draw(st.lists(st.floats(0, 1), min_size=M, max_size=M))
            pairs.append(pair(a, b, np.stack([ka, kb], 1) if M else np.zeros((0, 2)), sc))
    return num_planes, pairs


@settings(max_examples=200, deadline=None)
@given(random_sequences())
def test_property_no_track_holds_two_planes_of_one_frame(seq):
    num_planes, pairs = seq
    tracks, _ = build_tracks(num_planes, pairs)
    all_obs = [o for t in tracks for o in t]
    # a partition of all planes
    assert sorted(all_obs) == [(f, k) for f, P in enumerate(num_planes) for k in range(P)]
    for t in tracks:
        frames = [f for f, _ in t]
        assert len(frames) == len(set(frames))
        assert list(t) == sorted(t)
    # deterministic
    assert build_tracks(num_planes, pairs)[0] == tracks
