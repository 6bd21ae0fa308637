"""Near views: a share of the synthetic paths start close to a table, desk or shelf top, looking down at it (the
views real captures at desks have, which the across-the-room view search never produces); off by default, with
every earlier path unchanged."""

import json

import numpy as np
import pytest

from seqplanes.cli import main
from seqplanes.errors import InputError
from seqplanes.geometry import intrinsics_from_fov
from seqplanes.synth.dataset import SynthPairDataset
from seqplanes.synth.furnish import build_room
from seqplanes.synth.render import RoomRenderer
from seqplanes.synth.shards import dataset_from_spec, dataset_spec
from seqplanes.synth.trajectories import (
    DEFAULT_TARGETS,
    TrajectoryTargets,
    make_trajectory,
    random_view,
    support_tops,
)
from seqplanes.train.loop import DataSpec

W, H = 96, 72
NEAR = TrajectoryTargets(near_views=1.0)


@pytest.fixture(scope="module")
def room():
    room = build_room(21, "procedural")
    return room, RoomRenderer(room, texel=0.02, nthreads=1), intrinsics_from_fov(65.0, W, H)


def _median_depth(renderer, T, K):
    return float(np.median(renderer.render(T, K, W, H).depth))


def test_support_tops_are_the_horizontal_faces_people_look_down_at(room):
    r, _, _ = room
    tops = support_tops(r)
    assert tops, "a procedural room with furniture has tops"
    plane_tops = [s for s in r.surfaces if s.is_plane and s.normal[2] > 0.97 and s.kind not in ("floor", "ceiling")
                  and 0.3 <= s.offset <= 1.6]
    assert len(tops) <= len(plane_tops)
    for verts, _ in tops:
        z = verts[:, 2]
        assert np.ptp(z) < 1e-6 and 0.3 <= z[0] <= 1.6  # flat, at table-to-shelf height
    assert not any(np.isclose(v[0, 2], 0.0) for v, _ in tops)  # never the floor


def test_near_views_look_down_at_a_top_from_close_by(room):
    r, renderer, K = room
    near, far, pitches = [], [], []
    for seed in range(8):
        T, (_, _, pitch, _) = random_view(r, renderer, K, W, H, np.random.default_rng(seed), NEAR)
        near.append(_median_depth(renderer, T, K))
        pitches.append(pitch)
        T, _ = random_view(r, renderer, K, W, H, np.random.default_rng(seed), DEFAULT_TARGETS)
        far.append(_median_depth(renderer, T, K))
    assert min(far) >= 1.2  # the across-the-room search keeps its median-depth floor (1.3 m on the probe)
    assert np.median(near) < 0.75 * np.median(far), (near, far)
    assert min(near) >= 0.45 and np.median(pitches) < -0.3  # never at the lens; looking down


def test_zero_near_views_keep_every_earlier_path(room):
    r, renderer, K = room
    for mode in ("video", "sparse"):
        a = make_trajectory(mode, r, renderer, K, W, H, 3, np.random.default_rng(5), DEFAULT_TARGETS)
        b = make_trajectory(mode, r, renderer, K, W, H, 3, np.random.default_rng(5), TrajectoryTargets(near_views=0))
        assert np.array_equal(a, b)


def test_a_room_without_tops_falls_back_to_the_view_across_the_room():
    bare = build_room(21, "procedural")
    bare = type(bare)(**{**bare.__dict__, "surfaces": tuple(s for s in bare.surfaces
                                                            if not (s.normal[2] > 0.97 and s.kind != "floor"))})
    assert support_tops(bare) == []
    renderer = RoomRenderer(bare, texel=0.02, nthreads=1)
    K = intrinsics_from_fov(65.0, W, H)
    T, _ = random_view(bare, renderer, K, W, H, np.random.default_rng(0), NEAR)
    assert _median_depth(renderer, T, K) >= 1.2


def test_bad_shares_are_refused_with_the_flag():
    with pytest.raises(ValueError, match="near_views"):
        TrajectoryTargets(near_views=1.5)
    with pytest.raises(InputError, match="near_views"):
        DataSpec(style="procedural", near_views=-0.1)


def test_datasets_with_near_views_round_trip_through_shard_specs():
    kw = dict(size=(64, 48), mode="mix", video_fraction=0.5, max_offset=3, style="procedural")
    plain = SynthPairDataset(3, 8, **kw)
    near = SynthPairDataset(3, 8, near_views=0.5, **kw)
    assert "near_views" not in dataset_spec(plain)  # stores made before near views still match
    spec = dataset_spec(near)
    assert spec["near_views"] == 0.5
    again = dataset_from_spec(json.loads(json.dumps(spec)), 8)
    assert dataset_spec(again) == spec
    a, b = near.render(1), again.render(1)
    assert np.array_equal(a[0].world_from_cam, b[0].world_from_cam) and np.array_equal(a[1].image, b[1].image)


def test_synth_records_near_views_and_refuses_bad_ones(tmp_path, capsys):
    args = ["synth", "--frames", "2", "--size", "48x36", "--seed", "3", "--style", "procedural", "-q"]
    assert main(args + ["-o", str(tmp_path / "near"), "--near-views", "1"]) == 0
    assert json.loads((tmp_path / "near" / "seq_0000" / "cameras.json").read_text())["near_views"] == 1.0
    assert main(args + ["-o", str(tmp_path / "bad"), "--near-views", "2"]) == 2
    assert "--near-views" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
