"""reconstruct() end to end with the ground-truth oracle on synthetic sequences: exact poses and tracks, noise,
streaming memory, options and edge cases."""

import dataclasses
import gc
import json
import tracemalloc
import weakref

import numpy as np
import pytest
from _io_helpers import assert_same_pairs

from seqplanes import geometry
from seqplanes.errors import InputError
from seqplanes.eval.tracks import gt_ids_by_iou, track_scores
from seqplanes.features.verify import VerifyOptions
from seqplanes.fusion.bundle import BundleOptions
from seqplanes.fusion.extents import ExtentOptions
from seqplanes.fusion.merge import MergeOptions
from seqplanes.fusion.multiview import MultiviewOptions
from seqplanes.fusion.point_planes import PointPlaneOptions
from seqplanes.fusion.refine import RefineOptions
from seqplanes.io.frames import read_frames
from seqplanes.pipeline import PRESETS, ReconstructOptions, Timings, fuse, predict, reconstruct
from seqplanes.predictors.oracle import OraclePredictor
from seqplanes.synth.writer import render_sequence, write_sequence
from seqplanes.types import Frames, PairPrediction

SIZE = (128, 96)


def NetworkPoses(**kw):
    """Options that keep the predictor's poses and planes: these tests check fusion of the oracle's exact predictions
    (keypoint verification of the pairs has its own tests in test_verify.py and below, the multi-view planes theirs
    in test_fusion_multiview.py and below)."""
    kw.setdefault("multiview", MultiviewOptions(enabled=False))
    return ReconstructOptions(verify=VerifyOptions(poses="network"), **kw)


def in_memory(seq):
    """(Frames, oracle arguments) of a rendered sequence."""
    n = len(seq.frames)
    frames = Frames(images=[f.image for f in seq.frames], names=tuple(f"{i:06d}.png" for i in range(n)), K=seq.K,
                    width=seq.width, height=seq.height, gt_world_from_cam=seq.world_from_cam)
    planes = {p["id"]: (np.array(p["normal"]), p["offset"]) for p in seq.room.plane_table()}
    return frames, ([f.plane_ids for f in seq.frames], planes, seq.world_from_cam, seq.K)


@pytest.fixture(scope="module")
def video_sequences():
    return [render_sequence(0, i, 10, "video", SIZE) for i in (0, 5)]


def gt_relative(world_from_cam):
    return geometry.invert(world_from_cam[0]) @ world_from_cam


def test_oracle_planes_equal_the_renderer_ground_truth(video_sequences):
    seq = video_sequences[0]
    _, args = in_memory(seq)
    oracle = OraclePredictor(*args)
    for i in (0, 7):
        f = seq.frames[i]
        planes, _ = oracle.encode(i, f.image, seq.K)
        ids = oracle.frame_plane_ids(i)
        order = np.searchsorted(f.ids, ids)
        np.testing.assert_array_equal(f.ids[order], ids)
        np.testing.assert_allclose(planes.normals, f.normals[order], atol=1e-9)
        np.testing.assert_allclose(planes.offsets, f.offsets[order], atol=1e-9)
        np.testing.assert_array_equal(planes.areas, f.areas[order])
        assert (np.diff(planes.areas) <= 0).all()  # largest first
        on = planes.segmentation >= 0
        np.testing.assert_array_equal(on, f.plane_ids > 0)
        assert np.percentile(np.abs(planes.depth[on] - f.depth[on]), 99) < 1e-3
        # each plane's mask is its id's pixels: the IoU association gives the ids back
        np.testing.assert_array_equal(gt_ids_by_iou(planes.segmentation, planes.num_planes, f.plane_ids), ids)


KEEP_SINGLES = MergeOptions(drop_unconfirmed=False)


@pytest.mark.parametrize("options", [
    NetworkPoses(extra_pairs=(2, 3), merge=KEEP_SINGLES),
    NetworkPoses(extra_pairs=(2, 3), refine=RefineOptions(enabled=True), merge=KEEP_SINGLES),
], ids=["plain", "refine"])
def test_oracle_recovers_ground_truth_poses_and_plane_ids(video_sequences, options):
    # GT planes of >= 16 pixels; edges (i, i+2), (i, i+3) bridge planes that vanish behind furniture for a frame
    # or two (adjacent pairs alone leave 1-2 % of observations in a second track on these sequences). Single-frame
    # planes kept: by default one 16-pixel plane that only frame 5 of the first sequence has is dropped, its
    # neighbours seeing a surface less than 25% nearer where it would be (test below: the phantom plane)
    for seq in video_sequences:
        frames, args = in_memory(seq)
        oracle = OraclePredictor(*args, min_area=16)
        scene = reconstruct(frames, oracle, options)
        assert np.abs(scene.world_from_cam - gt_relative(seq.world_from_cam)).max() < 1e-6
        n = len(seq.frames)
        gt_ids = [oracle.frame_plane_ids(i) for i in range(n)]
        scores = track_scores(scene.tracks, gt_ids)
        assert scores["purity"] == 1.0 and scores["completeness"] == 1.0
        assert scores["num_tracks"] == scores["num_gt_planes"] == len(np.unique(np.concatenate(gt_ids)))
        for t in scene.tracks:
            (gid,) = {int(gt_ids[f][k]) for f, k in t.observations}
            # the track's world plane is the GT plane moved into camera 0's world
            n_gt, d_gt = geometry.transform_plane_oriented(geometry.invert(seq.world_from_cam[0]), *args[1][gid])
            sign = np.sign(n_gt @ t.normal)
            np.testing.assert_allclose(t.normal, sign * n_gt, atol=1e-9)
            assert t.offset == pytest.approx(sign * d_gt, abs=1e-9)
            if len(t.vertices):
                assert np.abs(t.vertices @ t.normal - t.offset).max() < 1e-9
        assert len(scene.pairs) == (n - 1) + (n - 2) + (n - 3)
        if options.refine.enabled:
            assert scene.info["refine"]["accepted"] == 0  # exact poses leave nothing to improve


def test_default_options_on_adjacent_pairs_only(video_sequences):
    frames, args = in_memory(video_sequences[0])
    oracle = OraclePredictor(*args, min_area=16)
    scene = reconstruct(frames, oracle, NetworkPoses())
    n = len(frames)
    assert len(scene.pairs) == n - 1 and [(p.a, p.b) for p in scene.pairs] == [(i, i + 1) for i in range(n - 1)]
    scores = track_scores(scene.tracks, [oracle.frame_plane_ids(i) for i in range(n)])
    assert scores["purity"] == 1.0 and scores["completeness"] > 0.98
    assert set(scene.timings) >= {"read", "encode", "pair", "chain", "tracks", "reassociate", "extents", "total"}
    assert len(scene.frame_planes) == n and scene.info["predictor"] == "OraclePredictor"


class DroppedPair:
    """The oracle with every match of one pair removed (a pair where the matcher found nothing)."""

    def __init__(self, oracle, dropped):
        self.oracle, self.dropped = oracle, dropped

    def encode(self, index, image, K):
        return self.oracle.encode(index, image, K)

    def pair(self, a, enc_a, b, enc_b, planes_a, planes_b):
        p = self.oracle.pair(a, enc_a, b, enc_b, planes_a, planes_b)
        if (a, b) == self.dropped:
            p = PairPrediction(a, b, p.cam_a_from_cam_b, np.zeros((0, 2), np.int64), np.zeros(0))
        return p


def test_reassociation_joins_tracks_a_matchless_pair_broke(video_sequences):
    frames, args = in_memory(video_sequences[0])
    oracle = OraclePredictor(*args, min_area=16)
    n = len(frames)
    gt_ids = [oracle.frame_plane_ids(i) for i in range(n)]
    broken = DroppedPair(oracle, (4, 5))
    off = track_scores(reconstruct(frames, broken, NetworkPoses(merge=MergeOptions(reassociate=False))).tracks, gt_ids)
    on_scene = reconstruct(frames, broken, NetworkPoses())
    on = track_scores(on_scene.tracks, gt_ids)
    # (planes whose pixels are only specks in every frame have no extent to compare and stay apart)
    assert off["completeness"] < 0.9 and off["purity"] == 1.0
    assert on["completeness"] > max(0.95, off["completeness"] + 0.05) and on["purity"] >= 0.98
    assert on_scene.info["tracks"]["reassociated"] > 0


class PhantomPlane:
    """The oracle with a phantom plane in one frame: a panel 0.4 m in front of the camera over a block of pixels,
    which no other frame has (a spurious mask of the kind a network predicts)."""

    def __init__(self, oracle, frame):
        self.oracle, self.frame = oracle, frame

    def encode(self, index, image, K):
        planes, enc = self.oracle.encode(index, image, K)
        if index != self.frame:
            return planes, enc
        P = planes.num_planes
        seg = planes.segmentation.copy()
        h, w = seg.shape
        seg[h // 6:h // 2, w // 4:3 * w // 4] = P
        depth = np.where(seg == P, 0.4, planes.depth).astype(np.float32)  # fronto-parallel: depth = offset
        return dataclasses.replace(
            planes, segmentation=seg, normals=np.vstack([planes.normals, [0.0, 0.0, 1.0]]),
            offsets=np.append(planes.offsets, 0.4), scores=np.append(planes.scores, 0.9), depth=depth,
            query_index=np.append(planes.query_index, planes.query_index.max(initial=-1) + 1), areas=None), enc

    def pair(self, a, enc_a, b, enc_b, planes_a, planes_b):
        return self.oracle.pair(a, enc_a, b, enc_b, planes_a, planes_b)


def test_a_phantom_plane_in_front_of_confirmed_surfaces_is_dropped(video_sequences):
    frames, args = in_memory(video_sequences[0])
    oracle = OraclePredictor(*args, min_area=16)
    n, phantom = len(frames), PhantomPlane(oracle, 5)
    P = oracle.encode(5, frames.images[5], frames.K)[0].num_planes
    kept = reconstruct(frames, phantom, NetworkPoses(merge=MergeOptions(drop_unconfirmed=False)))
    dropped = reconstruct(frames, phantom, NetworkPoses())  # the default
    assert ((5, P),) in [t.observations for t in kept.tracks]
    assert all((5, P) not in t.observations for t in dropped.tracks)
    assert dropped.info["tracks"]["unconfirmed_dropped"] >= 1 and "unconfirmed_dropped" not in kept.info["tracks"]
    # the ground-truth planes stay: each frame's planes are in tracks as before, but for the phantom
    gt_ids = [oracle.frame_plane_ids(i) for i in range(n)]
    scores = track_scores(dropped.tracks, gt_ids)
    assert scores["purity"] == 1.0 and scores["completeness"] > 0.98
    assert len(dropped.tracks) >= len(kept.tracks) - 1 - 2  # at most two ground-truth planes seen once are lost


def test_oracle_on_a_sequence_folder(tmp_path, video_sequences):
    seq = video_sequences[1]
    write_sequence(seq, tmp_path)
    frames = read_frames(tmp_path)
    oracle = OraclePredictor(tmp_path)
    scene = reconstruct(frames, oracle, NetworkPoses())
    assert np.abs(scene.world_from_cam - gt_relative(seq.world_from_cam)).max() < 1e-6
    # the matches are exactly the shared ids pairs.json lists
    listed = {(p["a"], p["b"]): p["plane_ids"] for p in json.loads((tmp_path / "pairs.json").read_text())["pairs"]}
    for p in scene.pairs:
        ids_a = oracle.frame_plane_ids(p.a)
        assert sorted(ids_a[p.matches[:, 0]].tolist()) == listed[(p.a, p.b)]
    assert OraclePredictor.from_frames(read_frames(tmp_path, stride=2)).world_from_cam.shape == (5, 4, 4)
    with pytest.raises(InputError, match="ground truth"):
        OraclePredictor.from_frames(Frames(images=[], names=(), K=np.eye(3), width=1, height=1, root=str(tmp_path)))


def pose_error(scene, seq):
    from seqplanes.eval.trajectory import compare_trajectories

    return compare_trajectories(scene.world_from_cam, seq.world_from_cam)["ate"]


@pytest.mark.slow
def test_noise_refinement_reduces_pose_error():
    """GT predictions with 1 deg / 3 cm pose noise per pair and 15 % wrong matches (report: -s)."""
    seq = render_sequence(0, 3, 20, "video", SIZE)
    frames, args = in_memory(seq)
    oracle = OraclePredictor(*args, min_area=16, pose_noise_m=0.03, pose_noise_deg=1.0, wrong_match_fraction=0.15,
                             seed=7)
    n = len(frames)
    gt_ids = [oracle.frame_plane_ids(i) for i in range(n)]
    results = {}
    for name, opts in [("chained", NetworkPoses()), ("refine", NetworkPoses(refine=RefineOptions(enabled=True)))]:
        scene = reconstruct(frames, oracle, opts)
        results[name] = (pose_error(scene, seq), track_scores(scene.tracks, gt_ids))
        for t in scene.tracks:  # the property, on real data: never two planes of one frame
            assert len({f for f, _ in t.observations}) == len(t.observations)
    print({k: (round(v[0], 4), round(v[1]["purity"], 3), round(v[1]["completeness"], 3)) for k, v in results.items()})
    base = results["chained"][0]
    assert results["refine"][0] < 0.5 * base
    # a wrong match joins two tracks; the robust merge splits the odd observations off again, except between
    # near-coplanar surfaces (a bed side beside its wall), so tracks stay mostly pure
    assert min(r[1]["purity"] for r in results.values()) > 0.85
    unsplit = reconstruct(frames, oracle, NetworkPoses(merge=MergeOptions(split_outliers=False, reassociate=False)))
    split = reconstruct(frames, oracle, NetworkPoses(merge=MergeOptions(reassociate=False)))
    assert track_scores(split.tracks, gt_ids)["purity"] > track_scores(unsplit.tracks, gt_ids)["purity"]


class CountingImages:
    """Lazy images that remember (weakly) every array they handed out."""

    def __init__(self, images):
        self.images = images
        self.handed: list[weakref.ref] = []

    def __len__(self):
        return len(self.images)

    def __getitem__(self, i):
        image = self.images[i].copy()
        self.handed.append(weakref.ref(image))
        return image

    def alive(self):
        gc.collect()
        return sum(r() is not None for r in self.handed)


class Encoding:
    """An encoding object that can be weakly referenced."""

    def __init__(self, payload):
        self.payload = payload


class CountingPredictor:
    """Wraps the oracle; at every encode records how many images and encodings of earlier frames are alive."""

    def __init__(self, oracle, images):
        self.oracle, self.images = oracle, images
        self.encodings: list[weakref.ref] = []
        self.max_images = self.max_encodings = 0

    def encode(self, index, image, K):
        self.max_images = max(self.max_images, self.images.alive())
        self.max_encodings = max(self.max_encodings, sum(r() is not None for r in self.encodings))
        planes, enc = self.oracle.encode(index, image, K)
        e = Encoding(enc)
        self.encodings.append(weakref.ref(e))
        return planes, e

    def pair(self, a, enc_a, b, enc_b, planes_a, planes_b):
        return self.oracle.pair(a, enc_a.payload, b, enc_b.payload, planes_a, planes_b)


@pytest.mark.parametrize("extra", [(), (3,)])
def test_streaming_keeps_no_old_images_or_encodings(video_sequences, extra):
    seq = video_sequences[0]
    frames, args = in_memory(seq)
    images = CountingImages(frames.images)
    frames = Frames(images=images, names=frames.names, K=frames.K, width=frames.width, height=frames.height)
    pred = CountingPredictor(OraclePredictor(*args), images)
    scene = reconstruct(frames, pred, NetworkPoses(extra_pairs=extra))
    assert len(images.handed) == len(frames)  # each frame read exactly once
    assert pred.max_images == 1  # only the frame being encoded
    assert pred.max_encodings == max((1, *extra))  # the frames a later pair still needs
    assert images.alive() == 0 and not any(r() is not None for r in pred.encodings)
    assert len(scene.pairs) == (len(frames) - 1) + (len(frames) - 3 if extra else 0)


def test_peak_memory_does_not_grow_with_sequence_length(video_sequences):
    """Peak traced memory of reconstruct() over 10 and 60 frames (without kept FramePlanes): flat."""
    seq = video_sequences[0]
    _, (ids, planes, poses, K) = in_memory(seq)
    palette = np.random.default_rng(0).integers(0, 255, (int(max(planes)) + 1, 3), dtype=np.uint8)

    class Cycled:
        def __init__(self, n):
            self.n = n

        def __len__(self):
            return self.n

        def __getitem__(self, i):
            return palette[ids[i % len(ids)]]

    def peak(n):
        frames = Frames(images=Cycled(n), names=tuple(str(i) for i in range(n)), K=K, width=SIZE[0], height=SIZE[1])
        oracle = OraclePredictor([ids[i % len(ids)] for i in range(n)], planes, np.stack([poses[i % 10]
                                 for i in range(n)]), K)
        tracemalloc.start()
        reconstruct(frames, oracle, NetworkPoses(keep_frame_planes=False, merge=MergeOptions(reassociate=False)))
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    p10, p60 = peak(10), peak(60)
    # one frame's image + id maps + depth at 128x96 is ~0.3 MB; 50 more frames held would add > 15 MB
    assert p60 < 1.5 * p10 + 1e6, (p10, p60)


def test_track_colours_come_from_the_frames(video_sequences):
    seq = video_sequences[0]
    _, (ids, planes, poses, K) = in_memory(seq)
    palette = np.random.default_rng(1).integers(0, 255, (int(max(planes)) + 1, 3), dtype=np.uint8)
    n = len(ids)
    frames = Frames(images=[palette[m] for m in ids], names=tuple(str(i) for i in range(n)), K=K, width=SIZE[0],
                    height=SIZE[1])
    oracle = OraclePredictor(ids, planes, poses, K)
    scene = reconstruct(frames, oracle, NetworkPoses())
    gt_ids = [oracle.frame_plane_ids(i) for i in range(n)]
    for t in scene.tracks:
        gid = int(gt_ids[t.observations[0][0]][t.observations[0][1]])
        np.testing.assert_array_equal(t.color, palette[gid])


def test_single_frame_empty_input_and_bad_options(video_sequences):
    frames, args = in_memory(video_sequences[0])
    one = Frames(images=frames.images[:1], names=frames.names[:1], K=frames.K, width=frames.width,
                 height=frames.height)
    scene = reconstruct(one, OraclePredictor(args[0][:1], args[1], args[2][:1], args[3]),
                        NetworkPoses(refine=RefineOptions(enabled=True)))
    np.testing.assert_array_equal(scene.world_from_cam, np.eye(4)[None])
    assert scene.pairs == () and all(len(t.observations) == 1 for t in scene.tracks) and scene.tracks
    # a frame that sees no plane at all (a camera facing a non-planar object) is fine too
    ids = [args[0][0], np.zeros_like(args[0][1]), args[0][2]]
    three = Frames(images=frames.images[:3], names=frames.names[:3], K=frames.K, width=frames.width,
                   height=frames.height)
    scene = reconstruct(three, OraclePredictor(ids, args[1], args[2][:3], args[3]),
                        NetworkPoses(refine=RefineOptions(enabled=True)))
    assert scene.frame_planes[1].num_planes == 0 and all(f != 1 for t in scene.tracks for f, _ in t.observations)
    assert np.abs(scene.world_from_cam - gt_relative(args[2][:3])).max() < 1e-6
    empty = Frames(images=[], names=(), K=frames.K, width=frames.width, height=frames.height)
    with pytest.raises(InputError, match="no frames"):
        reconstruct(empty, OraclePredictor(*args))
    for bad in (lambda: ReconstructOptions(extra_pairs=(1,)), lambda: ReconstructOptions(extra_pairs=(2.5,)),
                lambda: ReconstructOptions(merge=MergeOptions(max_angle_deg=0)),
                lambda: ReconstructOptions(simplify_px=-1), lambda: ReconstructOptions(refine=True),
                lambda: ReconstructOptions(bundle=False)):
        with pytest.raises(InputError):
            bad()
    assert ReconstructOptions(extra_pairs=(3, 2, 3)).extra_pairs == (2, 3)


def test_oracle_noise_is_seeded_and_wrong_matches_are_wrong(video_sequences):
    _, args = in_memory(video_sequences[0])
    a = OraclePredictor(*args, pose_noise_m=0.05, pose_noise_deg=2, wrong_match_fraction=1.0, seed=3)
    b = OraclePredictor(*args, pose_noise_m=0.05, pose_noise_deg=2, wrong_match_fraction=1.0, seed=3)
    pa0, ea0 = a.encode(0, None, None)
    pa1, ea1 = a.encode(1, None, None)
    p = a.pair(0, ea0, 1, ea1, pa0, pa1)
    q = b.pair(0, ea0, 1, ea1, pa0, pa1)
    np.testing.assert_array_equal(p.cam_a_from_cam_b, q.cam_a_from_cam_b)
    np.testing.assert_array_equal(p.matches, q.matches)
    ids0, ids1 = a.frame_plane_ids(0), a.frame_plane_ids(1)
    assert len(p.matches) and (ids0[p.matches[:, 0]] != ids1[p.matches[:, 1]]).all()
    gt = geometry.relative_pose(args[2][0], args[2][1])
    t_err, r_err = geometry.pose_errors(p.cam_a_from_cam_b, gt)
    assert 0 < t_err < 0.3 and 0 < r_err < 12
    with pytest.raises(ValueError, match="encodings"):
        a.pair(1, ea0, 2, ea1, pa0, pa1)


def test_presets_build_and_default_is_the_defaults():
    assert set(PRESETS) == {"fast", "default", "accurate"}
    assert ReconstructOptions.preset("default") == ReconstructOptions()
    fast, accurate = ReconstructOptions.preset("fast"), ReconstructOptions.preset("accurate")
    assert fast.verify.poses == "network" and not fast.refine.enabled and not fast.multiview.enabled
    assert accurate.extra_pairs == (2,) and accurate.refine.enabled and accurate.bundle.enabled
    assert accurate.verify.poses == "auto" and accurate.sift.first_octave == -1
    with pytest.raises(InputError, match="not one of fast, default, accurate"):
        ReconstructOptions.preset("best")
    for bad, field in ((lambda: MergeOptions(max_offset_m=float("nan")), "max_offset_m"),
                       (lambda: RefineOptions(enabled="yes"), "enabled"),
                       (lambda: ExtentOptions(simplify_m=-1), "simplify_m"),
                       (lambda: PointPlaneOptions(plane_votes=1), "plane_votes"),
                       (lambda: BundleOptions(min_plane_points=-1), "min_plane_points")):
        with pytest.raises(InputError, match=field):
            bad()


def _as_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))


def _same_scene(a, b):
    """Two Scenes hold the same reconstruction (timings aside; info compared as scene.json writes it)."""
    np.testing.assert_array_equal(a.world_from_cam, b.world_from_cam)
    np.testing.assert_array_equal(a.K, b.K)
    assert (a.names, a.width, a.height) == (b.names, b.width, b.height)
    assert_same_pairs(a, b)
    for p, q in zip(a.pairs, b.pairs):
        assert (p.evidence is None) == (q.evidence is None)
        if p.evidence is not None:
            np.testing.assert_equal(dataclasses.asdict(dataclasses.replace(p.evidence, inliers=None)),
                                    dataclasses.asdict(dataclasses.replace(q.evidence, inliers=None)))
            np.testing.assert_array_equal(p.evidence.inliers.xy_a, q.evidence.inliers.xy_a)
    assert len(a.tracks) == len(b.tracks)
    for s, t in zip(a.tracks, b.tracks):
        assert (s.track_id, s.observations, s.offset, s.area_m2) == (t.track_id, t.observations, t.offset, t.area_m2)
        for name in ("normal", "vertices", "faces", "color"):
            np.testing.assert_array_equal(getattr(s, name), getattr(t, name))
    assert len(a.frame_planes) == len(b.frame_planes)
    for f, g in zip(a.frame_planes, b.frame_planes):
        for name in ("segmentation", "normals", "offsets", "scores", "depth", "K", "query_index", "areas"):
            np.testing.assert_array_equal(getattr(f, name), getattr(g, name))
    assert _as_json(a.info) == _as_json(b.info)
    assert set(a.timings) == set(b.timings)


@pytest.mark.parametrize("options", [NetworkPoses(refine=RefineOptions(enabled=True)), ReconstructOptions(),
                                     ReconstructOptions.preset("accurate")], ids=["network+refine", "default",
                                                                                   "accurate"])
def test_fuse_of_saved_predictions_is_the_reconstruction(tmp_path, options):
    """fuse(read(write(predict(...)))) gives the Scene reconstruct gives (examples/room, oracle with noisy poses:
    keypoint verification, plane votes, refinement and the bundle adjustment all have something to do)."""
    from seqplanes.io.predictions import read_predictions, write_predictions

    frames = read_frames("examples/room", max_frames=4)
    noisy = OraclePredictor.from_frames(frames, pose_noise_deg=3.0, pose_noise_m=0.05, seed=2)
    direct = reconstruct(frames, noisy, options)
    predictions = predict(frames, noisy, options)
    path = write_predictions(predictions, tmp_path / "p.npz")
    again = read_predictions(path)
    assert again.num_frames == 4 and len(again.hits) == len(predictions.hits)
    _same_scene(fuse(again, options), direct)
    _same_scene(fuse(predictions, options), direct)
    if options.verify.poses != "network":
        assert predictions.hits and direct.info["pose_sources"]["keypoints"] > 0
    # other fusion options on the same predictions: no network needed
    other = fuse(again, dataclasses.replace(options, merge=MergeOptions(reassociate=False)))
    assert "reassociated" not in other.info["tracks"] and len(other.pairs) == len(direct.pairs)


def test_keypoints_beside_the_encoding_are_the_keypoints_after_it():
    """``SiftOptions.beside_encoding`` (default): a frame's keypoints extracted in a worker process while the network
    encodes it give the same predictions and the same scene as extracted one after the other."""
    frames = read_frames("examples/room", max_frames=4)
    noisy = OraclePredictor.from_frames(frames, pose_noise_deg=3.0, pose_noise_m=0.05, seed=2)
    base = ReconstructOptions(multiview=dataclasses.replace(ReconstructOptions().multiview, enabled=False))
    after = dataclasses.replace(base, sift=dataclasses.replace(base.sift, beside_encoding=False))
    a, b = predict(frames, noisy, base), predict(frames, noisy, after)
    assert base.sift.beside_encoding and a.timings["keypoints"] > 0
    assert [(p.a, p.b) for p in a.pairs] == [(p.a, p.b) for p in b.pairs]
    for p, q in zip(a.pairs, b.pairs, strict=True):
        np.testing.assert_array_equal(p.cam_a_from_cam_b, q.cam_a_from_cam_b)
        assert (p.evidence.source, p.evidence.num_matches, p.evidence.inliers_keypoints) == (
            q.evidence.source, q.evidence.num_matches, q.evidence.inliers_keypoints)
    assert [(t.a, t.b) for t in a.track_pairs] == [(t.a, t.b) for t in b.track_pairs]
    assert any(p.evidence.source == "keypoints" for p in a.pairs)
    _same_scene(fuse(a, base), fuse(dataclasses.replace(b, options=a.options), base))  # options: the flag itself


def test_a_bridge_posed_on_no_inliers_under_keypoint_poses_stores_no_plane_hits(video_sequences, tmp_path,
                                                                                  monkeypatch):
    """Regression (issue 27): under ``poses="keypoints"`` a bridge whose RANSAC pose explains none of the matches is
    kept (keypoint-posed), and its plane hits, ``None`` without inliers, were stored unguarded: ``hits`` then held a
    ``None`` that the bundle adjustment and the predictions file read as a PlaneHits (``reconstruct`` exit 1)."""
    import seqplanes.pipeline as pipeline
    from seqplanes.features.verify import choose_pose
    from seqplanes.io.predictions import read_predictions, write_predictions
    from seqplanes.types import MatchedPixels, PlaneHits, TwoViewHypotheses

    xy = np.column_stack([np.linspace(10, 110, 20), np.linspace(10, 80, 20)])
    matches = MatchedPixels(xy, xy + [0.0, 15.0])  # 15 px off every horizontal epipolar line below

    def verify_pair(pair, sift, *, feats_a, feats_b, planes_a, K_a, K_b, size_a, options):
        if pair.b - pair.a == 2:  # the bridge: RANSAC's pose (a sideways step) explains none of the matches
            hyp = TwoViewHypotheses(matches, essential=geometry.make_pose(np.eye(3), [1.0, 0.0, 0.0]),
                                    essential_inliers=np.zeros(len(matches), bool))
        else:  # an adjacent pair RANSAC finds no pose for: the network's stays, so a bridge is tried around it
            hyp = TwoViewHypotheses(matches)
        v = choose_pose(pair.cam_a_from_cam_b, hyp, K_a, K_b, planes_a, size_a, options)
        return dataclasses.replace(pair, cam_a_from_cam_b=v.cam_a_from_cam_b, evidence=v.evidence)

    monkeypatch.setattr(pipeline, "verify_pair", verify_pair)
    frames, args = in_memory(video_sequences[0])
    frames = dataclasses.replace(frames, images=frames.images[:3], names=frames.names[:3],
                                 gt_world_from_cam=frames.gt_world_from_cam[:3])
    options = ReconstructOptions(verify=VerifyOptions(poses="keypoints"), multiview=MultiviewOptions(enabled=False))
    predictions = predict(frames, OraclePredictor(*args), options)
    bridge = [p for p in predictions.pairs if (p.a, p.b) == (0, 2)]
    assert bridge and bridge[0].evidence.source == "keypoints" and bridge[0].evidence.inliers_keypoints == 0
    assert all(isinstance(h, PlaneHits) for h in predictions.hits.values()), predictions.hits
    scene = fuse(read_predictions(write_predictions(predictions, tmp_path / "p.npz")), options)
    assert len(scene.pairs) == 3 and np.isfinite(scene.world_from_cam).all()


def test_timings_sections_add_up(monkeypatch):
    """Each section's seconds are the sum of its blocks, one that raises included (a clock that ticks 1.5 s, 2 s,
    then 4 s per block)."""
    from types import SimpleNamespace

    import seqplanes.pipeline as pipeline

    ticks = iter([0.0, 1.5, 10.0, 12.0, 20.0, 24.0])
    monkeypatch.setattr(pipeline, "time", SimpleNamespace(perf_counter=lambda: next(ticks)))  # this module's clock
    t = Timings({"a": 0.25})  # a saved section goes on adding up
    for _ in range(2):
        with t.section("a"):
            pass
    with pytest.raises(KeyError):
        with t.section("b"):
            raise KeyError
    assert t.as_dict() == {"a": 0.25 + 1.5 + 2.0, "b": 4.0}


class OffsetPlanes:
    """The oracle with every plane's offset scaled by ``factor`` (a network's wrong metric depth)."""

    def __init__(self, oracle, factor):
        self.oracle, self.factor = oracle, factor

    def encode(self, index, image, K):
        planes, enc = self.oracle.encode(index, image, K)
        return dataclasses.replace(planes, offsets=planes.offsets * self.factor, depth=planes.depth * self.factor), enc

    def pair(self, a, enc_a, b, enc_b, planes_a, planes_b):
        return self.oracle.pair(a, enc_a, b, enc_b, planes_a, planes_b)


@pytest.fixture(scope="module")
def larger_video():
    """A video at 256 x 192: the 128 x 96 frames above are too blurred for patches to tell most surfaces apart."""
    return render_sequence(0, 0, 8, "video", (256, 192))


def test_multiview_planes_correct_wrong_offsets_in_the_pipeline(larger_video):
    """Planes 25% too far, exact poses: the pixels of the neighbouring frames bring the large ones back."""
    frames, args = in_memory(larger_video)
    oracle = OraclePredictor(*args, min_area=16)
    wrong = OffsetPlanes(oracle, 1.25)
    scene = reconstruct(frames, wrong, ReconstructOptions(verify=VerifyOptions(poses="network")))
    info = scene.info["multiview"]
    assert info["frames"] >= len(frames) - 2 and info["refined"] > 0  # an end frame may lack two source views
    errors, large = [], 0
    for i, s in enumerate(scene.frame_summaries):
        true = oracle.encode(i, frames.images[i], frames.K)[0]
        for k in np.flatnonzero(true.areas >= 0.1 * true.segmentation.size):
            large += 1
            if s.refined[k]:
                errors.append(abs(s.offsets[k] / true.offsets[k] - 1))
    assert len(errors) >= 0.5 * large and np.median(errors) < 0.05, (len(errors), large, np.median(errors))
    # the network-only path keeps them 25% off
    off = reconstruct(frames, wrong, NetworkPoses())
    assert "multiview" not in off.info and off.frame_summaries[0].refined is None
    assert np.allclose(off.frame_summaries[0].offsets, oracle.encode(0, frames.images[0], frames.K)[0].offsets * 1.25)


def test_the_recording_and_the_meshes_draw_the_same_fused_planes(larger_video):
    """What rerun logs per frame lies on the track planes the GLB's meshes are cut from; the frame summaries the
    tracks were merged from (bundle-scaled, refined by the pixels) are within the limits by which the merge takes an
    observation into its track's plane (the network's planes, unscaled, were off them by the bundle's per-frame
    factor). test_scene_consistency.py checks the same on the written .rrd and .glb."""
    from seqplanes.io.rerun_log import frame_planes_drawn

    frames, args = in_memory(larger_video)
    options = ReconstructOptions()  # keypoint-verified poses, the bundle adjustment, the multi-view planes
    scene = reconstruct(frames, OffsetPlanes(OraclePredictor(*args, min_area=16), 1.1), options)
    assert scene.info["bundle"]["frames_rescaled"] > 0
    checked = 0
    cos = np.cos(np.radians(options.merge.max_angle_deg))
    for t in scene.tracks:
        for f, k in t.observations:
            s = scene.frame_summaries[f]
            n, d = geometry.transform_plane(scene.world_from_cam[f], s.normals[k], np.array(s.offsets[k]))
            if n @ t.normal < 0:
                n, d = -n, -d
            _, _, centroids = frame_planes_drawn(scene, f)
            if np.all(np.isfinite(centroids[k])):  # what the recording draws of this plane lies on its track's plane
                X = geometry.transform_points(scene.world_from_cam[f], centroids[k][None])[0]
                assert abs(X @ t.normal - t.offset) < 1e-6
            assert n @ t.normal >= cos - 1e-9 and abs(d - t.offset) <= options.merge.max_offset_m + 1e-9
            checked += 1
    assert checked >= 10


def test_plane_sources_reach_scene_json(larger_video, tmp_path):
    from seqplanes.io.scene_json import read_scene_json, write_scene_json

    frames, args = in_memory(larger_video)
    scene = reconstruct(frames, OffsetPlanes(OraclePredictor(*args, min_area=16), 1.25),
                        ReconstructOptions(verify=VerifyOptions(poses="network")))
    sources = {t.source for t in scene.tracks}
    assert sources == {"pixels", "network"}  # textured walls refined, blank ones kept
    assert all((t.zncc is not None) == (t.source == "pixels") for t in scene.tracks)
    assert scene.info["multiview"]["tracks_from_pixels"] == sum(t.source == "pixels" for t in scene.tracks)
    back = read_scene_json(write_scene_json(scene, tmp_path / "scene.json"))
    assert [(t.source, t.zncc) for t in back.tracks] == [(t.source, t.zncc) for t in scene.tracks]


def test_the_point_layer_holds_the_surfaces_no_plane_explains(larger_video, tmp_path):
    """Points from the pixels no plane explains lie on the rendered surfaces and reach the GLB as their own node
    (that they are the non-planar ones: test_fusion_multiview.py, on a sphere before a wall)."""
    import trimesh

    from seqplanes.io.glb import write_glb

    frames, args = in_memory(larger_video)
    options = ReconstructOptions(verify=VerifyOptions(poses="network"), multiview=MultiviewOptions(points=True))
    scene = reconstruct(frames, OffsetPlanes(OraclePredictor(*args, min_area=16), 1.0), options)
    X = scene.points
    assert X is not None and len(X) >= 10 and scene.info["multiview"]["points"] == len(X)
    assert scene.point_colors.shape == (len(X), 3) and scene.point_colors.dtype == np.uint8
    on_surface = np.zeros(len(X), bool)
    gt = gt_relative(larger_video.world_from_cam)
    for i, f in enumerate(larger_video.frames):
        uv, z = geometry.project_points(frames.K, geometry.transform_points(geometry.invert(gt[i]), X))
        h, w = f.depth.shape
        u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (z > 0) & (u >= 0) & (v >= 0) & (u < w) & (v < h)
        d = np.zeros(len(X))
        d[inside] = f.depth[v[inside], u[inside]]
        hit = inside & (d > 0) & (np.abs(z / np.maximum(d, 1e-9) - 1) < 0.1)  # the sweep steps 6%
        on_surface |= hit
    assert on_surface.mean() >= 0.4, on_surface.mean()  # 0.5 here: blurred 256 x 192 frames, a 6% sweep step
    glb = trimesh.load_scene(write_glb(scene, tmp_path / "scene.glb"), file_type="glb")
    assert len(glb.geometry["points"].vertices) == len(X)


def _blank_stretch_verifier(gt, blank, inliers=40, rotation=()):
    """A ``verify_pair`` for :func:`predict` under which keypoints pose no pair that touches a frame of ``blank`` (a
    blank wall: the network's pose stays) and every other pair exactly, on ``inliers`` inliers; the adjacent pairs
    ``(a, a + 1)`` for ``a`` in ``rotation`` as near-pure rotations (slow motion: the keypoints' rotation, the
    network's translation)."""
    from seqplanes.types import PoseEvidence

    def verify_pair(pair, sift, *, feats_a, feats_b, planes_a, K_a, K_b, size_a, options):
        if {pair.a, pair.b} & set(blank):
            ev = PoseEvidence("network", "no keypoint pose", 3, 0, 0, float("nan"), 0.1, "network", 0)
            return dataclasses.replace(pair, evidence=ev)
        T = geometry.invert(gt[pair.a]) @ gt[pair.b]
        if pair.b == pair.a + 1 and pair.a in rotation:
            ev = PoseEvidence("keypoints-rotation", "test", inliers, inliers, 0, 0.3, 0.1, "network", 0)
            return dataclasses.replace(pair, cam_a_from_cam_b=geometry.make_pose(
                T[:3, :3], np.asarray(pair.cam_a_from_cam_b)[:3, 3]), evidence=ev)
        ev = PoseEvidence("keypoints", "test", inliers, inliers, 0, 5.0, float(np.linalg.norm(T[:3, 3])), "depth", 20)
        return dataclasses.replace(pair, cam_a_from_cam_b=T, evidence=ev)

    return verify_pair


@pytest.mark.parametrize("reach", [0, 8], ids=["off", "on"])
def test_a_run_of_network_posed_pairs_is_spanned_by_a_keypoint_pair_across_it(video_sequences, monkeypatch, reach):
    """Frames 5-7 face a blank wall: no keypoint pose touches them, so the pairs (4, 5) .. (7, 8) and the bridges
    (i - 2, i) keep the network's (noisy) poses. With ``gap_bridge_frames`` the run's first frame 4 is posed against
    frame 9, the first frame whose adjacent pair keypoints pose again, and the chain carries frames 8 and 9 on that
    pair: exact again, where without it they inherit the network's error."""
    import seqplanes.pipeline as pipeline

    frames, args = in_memory(video_sequences[0])
    gt = frames.gt_world_from_cam
    monkeypatch.setattr(pipeline, "verify_pair", _blank_stretch_verifier(gt, blank=(5, 6, 7)))
    noisy = OraclePredictor(*args, pose_noise_deg=4.0, pose_noise_m=0.05, seed=3)
    options = ReconstructOptions(verify=VerifyOptions(gap_bridge_frames=reach, gap_min_posed=4),
                                 bundle=BundleOptions(enabled=False), multiview=MultiviewOptions(enabled=False))
    predictions = predict(frames, noisy, options)
    long = [p for p in predictions.pairs if p.b - p.a > 2]
    poses = fuse(predictions, options).world_from_cam
    for a, b in ((4, 9), (4, 8)):
        rel = geometry.invert(poses[a]) @ poses[b]
        err = geometry.rotation_error_deg(rel[:3, :3], (geometry.invert(gt[a]) @ gt[b])[:3, :3])
        assert (err < 1e-6) if reach else (err > 0.5), (a, b, err)
    if reach:
        assert [(p.a, p.b) for p in long] == [(4, 9)] and long[0].evidence.source == "keypoints"
    else:
        assert long == []


@pytest.mark.parametrize("blank, rotation, share, reach, expected", [
    ((1, 3, 7), (), 0.8, 8, []), ((7,), (0, 1, 2, 4), 0.8, 8, []), ((7,), (0, 1, 2, 4), 0.0, 8, [(6, 9)]),
    ((1, 3, 7), (), 0.0, 8, [(6, 9)]), ((1, 3, 7), (), 0.0, 2, [])],
    ids=["sparse-input", "slow-motion", "slow-motion-any-input", "any-input", "beyond-reach"])
def test_a_run_is_spanned_only_on_video_and_within_its_reach(video_sequences, monkeypatch, blank, rotation, share,
                                                             reach, expected):
    """Frames 1, 3 and 7 blank: four of the first six adjacent pairs are the network's, so by the default share of
    pairs keypoints posed whole (0.8; four pairs seen at least, in this short test) the input is not video and the run
    at frames 6-8 opens nothing. Only frame 7 blank but four of the first six adjacent pairs near-pure rotations
    (slow motion): no run opens either. Allowed on any input, frame 9 (its pair (8, 9) posed again) is posed against
    the anchors 6, 5, 4, the nearest first, and the first pose kept; with a reach of 2 frames, frame 9 is too far past
    the run's start and nothing is tried."""
    import seqplanes.pipeline as pipeline

    frames, args = in_memory(video_sequences[0])
    monkeypatch.setattr(pipeline, "verify_pair", _blank_stretch_verifier(frames.gt_world_from_cam, blank=blank,
                                                                         rotation=rotation))
    tried = []
    real = pipeline._predict_pair

    def counting(j, frame_j, i, frame_i, *a, **kw):
        tried.append((j, i))
        return real(j, frame_j, i, frame_i, *a, **kw)

    monkeypatch.setattr(pipeline, "_predict_pair", counting)
    verify = VerifyOptions(gap_bridge_frames=reach, gap_posed_share=share, gap_min_posed=4)
    predictions = predict(frames, OraclePredictor(*args), ReconstructOptions(
        verify=verify, multiview=MultiviewOptions(enabled=False)))
    assert [(j, i) for j, i in tried if i - j > 2] == expected
    assert [(p.a, p.b) for p in predictions.pairs if p.b - p.a > 2] == expected
