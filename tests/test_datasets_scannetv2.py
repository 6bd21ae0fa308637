"""ScanNetv2 in the NOPE-SAC layout: a rendered box-room pair written as NOPE-SAC's script writes it, read back in
our conventions; a pair sample round trip through the layout; ground truth evaluated as prediction scores perfectly."""

import json
import warnings

import numpy as np
import pytest
import torch
from _datasets_fixtures import (
    COLOURS,
    box_polygon,
    fake_detectron2,
    write_nopesac_json,
    write_nopesac_room,
    write_nopesac_view,
)

from seqplanes import geometry as g
from seqplanes.datasets import build_dataset
from seqplanes.datasets import conventions as conv
from seqplanes.datasets.scannetv2 import ScanNetV2Pairs
from seqplanes.errors import InputError

SCENE = "scene0707_00"
ANNOTATED = {1, 3, 4, 5, 6}  # the ceiling (2) is not annotated: its pixels are the non-plane instance


@pytest.fixture
def room(tmp_path, monkeypatch):
    v0, v1 = write_nopesac_room(tmp_path, monkeypatch, scene=SCENE, annotated=frozenset(ANNOTATED))
    return tmp_path, v0, v1


def _instance_world_ids(frame, view):
    """World plane id of each plane instance, identified by its mask (exact equality)."""
    out = []
    for m, label in zip(frame["masks"].numpy(), frame["labels"].tolist()):
        if label == 0:
            out.append(0)
            continue
        ids = np.unique(view.ids[m])
        assert len(ids) == 1 and np.array_equal(view.ids == ids[0], m), "instance mask is not one world plane"
        out.append(int(ids[0]))
    return out


def test_reads_the_pair_in_our_conventions(room):
    root, v0, v1 = room
    ds = build_dataset("scannetv2", root, "test")
    assert isinstance(ds, ScanNetV2Pairs) and len(ds) == 1
    assert ds.pair_id(0) == f"{SCENE}-60__{SCENE}-20"  # a = view "1", b = view "0"
    s = ds[0]
    assert set(s) == {"a", "b", "cam_a_from_cam_b", "corr", "overlap"}
    # a = view "1" (reference), b = view "0": cam_a_from_cam_b = inv(world_from_cam1) @ world_from_cam0
    np.testing.assert_allclose(s["cam_a_from_cam_b"].double().numpy(),
                               g.relative_pose(v1.world_from_cam, v0.world_from_cam), atol=1e-6)
    np.testing.assert_allclose(s["a"]["world_from_cam"].numpy(), np.eye(4), atol=0)
    np.testing.assert_allclose(s["b"]["world_from_cam"].numpy(), s["cam_a_from_cam_b"].numpy(), atol=0)
    for frame, view in ((s["a"], v1), (s["b"], v0)):
        np.testing.assert_allclose(frame["K"].numpy(), view.K, atol=1e-5)  # integer-centre K shifted back
        np.testing.assert_allclose(frame["depth"].numpy(), view.depth, atol=6e-4)  # mm PNG
        world = _instance_world_ids(frame, view)
        labels = frame["labels"].tolist()
        assert labels[-1] == 0 and set(labels[:-1]) == {1}
        assert sorted(world[:-1]) == sorted(int(i) for i in np.unique(view.ids) if i in ANNOTATED)
        np.testing.assert_array_equal(frame["masks"][-1].numpy(), view.ids == 2)  # ceiling = non-plane
        areas = frame["masks"].flatten(1).sum(1)[:-1]
        assert (areas[:-1] >= areas[1:]).all()  # largest first
        for m, wid in enumerate(world[:-1]):
            np.testing.assert_allclose(frame["params"][m].double().numpy(), view.plane_params(wid), atol=1e-6)
            # planar depth from p and our K reproduces the depth in the mask: checks the half-pixel shift
            pd = g.planar_depth(frame["params"][m].double().numpy(), frame["K"].double().numpy(), *view.depth.shape)
            mask = frame["masks"][m].numpy()
            np.testing.assert_allclose(pd[mask], view.depth[mask], rtol=2e-4, atol=6e-4)
        np.testing.assert_allclose(frame["params"][-1].numpy(), 0.0)
        # colours survive JPEG and the 2x downscale away from edges
        big = max(range(len(world) - 1), key=lambda m: int(areas[m]))
        inner = frame["masks"][big].numpy()
        for _ in range(2):  # erode twice
            inner = inner & np.roll(inner, 1, 0) & np.roll(inner, -1, 0) & np.roll(inner, 1, 1) & np.roll(inner, -1, 1)
        img = frame["image"].permute(1, 2, 0).numpy() * 255
        np.testing.assert_allclose(img[inner].mean(0), COLOURS[world[big]], atol=6)
    # correspondences: exactly the instance pairs showing the same world plane, with equal plane ids
    wa, wb = _instance_world_ids(s["a"], v1), _instance_world_ids(s["b"], v0)
    expected = sorted((i, j) for i, x in enumerate(wa) for j, y in enumerate(wb) if x == y and x != 0)
    assert s["corr"].dtype == torch.int64 and [tuple(c) for c in s["corr"].tolist()] == expected
    pa, pb = s["a"]["plane_ids"].tolist(), s["b"]["plane_ids"].tolist()
    for i, x in enumerate(wa):
        for j, y in enumerate(wb):
            if x and y:
                assert (pa[i] == pb[j]) == (x == y)
    assert 0.2 < s["overlap"] < 1.0


def test_gt_as_prediction_scores_perfectly(room):
    from seqplanes.eval.benchmark import evaluate_pairs, pair_from_sample
    from seqplanes.predictors.ground_truth import GroundTruthPredictor

    root, _, _ = room
    ds = build_dataset("scannetv2", root, "test")
    pairs = [pair_from_sample(ds[i], ds.pair_id(i)) for i in range(len(ds))]
    summary = evaluate_pairs(GroundTruthPredictor(pairs), pairs).summary(per_pair=False)
    assert summary["pose"]["translation"]["median_m"] < 1e-6
    assert summary["pose"]["rotation"]["median_deg"] < 1e-3
    for setting in summary["ap"].values():
        for value in setting.values():
            assert value == pytest.approx(100.0)
    assert summary["correspondence"]["precision"] == 1.0 and summary["correspondence"]["recall"] == 1.0
    assert summary["segmentation"]["ri"] == pytest.approx(1.0) and summary["segmentation"]["vi"] == pytest.approx(0.0)


def write_pair_sample(root, BitMasks, sample, split="train", scene="scene0001_00"):
    """Write one of our pair samples in the NOPE-SAC layout (a -> view "1", b -> view "0")."""
    views = {}
    for key, frame_no, name in (("b", 0, "0"), ("a", 1, "1")):
        f = sample[key]
        plane = f["labels"].numpy() == 1
        image = (f["image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        views[name] = write_nopesac_view(root, BitMasks, scene, frame_no, image, f["depth"].numpy(),
                                         f["masks"].numpy()[plane], f["params"].double().numpy()[plane],
                                         f["K"].double().numpy())
    corr = sample["corr"].numpy()  # instances of a and b; planes come first, so indices are the same
    pair = {"0": views["0"], "1": views["1"],
            "rel_pose": conv.rel_pose_from_cam_a_from_cam_b(sample["cam_a_from_cam_b"].double().numpy()),
            "gt_corrs": [[int(j), int(i)] for i, j in corr]}
    write_nopesac_json(root, split, [pair])


def test_pair_sample_round_trip_through_the_layout(room, tmp_path, monkeypatch):
    root, _, _ = room
    first = build_dataset("scannetv2", root, "test")[0]
    BitMasks = fake_detectron2(monkeypatch)
    out = tmp_path / "round"
    write_pair_sample(out, BitMasks, first)
    again = build_dataset("scannetv2", out, "train")[0]
    np.testing.assert_allclose(again["cam_a_from_cam_b"].numpy(), first["cam_a_from_cam_b"].numpy(), atol=1e-6)
    for key in ("a", "b"):
        np.testing.assert_allclose(again[key]["params"].numpy(), first[key]["params"].numpy(), atol=1e-6)
        np.testing.assert_array_equal(again[key]["masks"].numpy(), first[key]["masks"].numpy())
        np.testing.assert_array_equal(again[key]["labels"].numpy(), first[key]["labels"].numpy())
        np.testing.assert_allclose(again[key]["K"].numpy(), first[key]["K"].numpy(), atol=1e-5)
    assert again["corr"].tolist() == first["corr"].tolist()


def test_polygon_masks_and_frames_layout(tmp_path, monkeypatch):
    BitMasks = fake_detectron2(monkeypatch)
    H, W = 24, 32
    K = np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]])
    masks = np.zeros((2, H, W), bool)
    masks[0, 2:10, 3:20] = True
    masks[1, 12:22, 5:30] = True
    params = np.array([[0.0, 0.0, 0.5], [0.0, 0.4, 0.3]])
    depth = np.full((H, W), 2.0, np.float32)
    image = np.full((H, W, 3), 90, np.uint8)
    polys = [box_polygon(m) for m in masks]
    views = [write_nopesac_view(tmp_path, BitMasks, "scene0002_01", n, image, depth, masks, params, K, polys,
                                frames_dir=True) for n in (5, 9)]
    write_nopesac_json(tmp_path, "train", [{"0": views[0], "1": views[1], "gt_corrs": [[0, 0], [1, 1]],
                                            "rel_pose": {"position": [0.1, 0, 0], "rotation": [1, 0, 0, 0]}}])
    by_pickle = build_dataset("scannetv2", tmp_path, "train")[0]
    by_polygon = build_dataset("scannetv2", tmp_path, "train", mask_source="polygons")[0]
    for key in ("a", "b"):
        np.testing.assert_array_equal(by_polygon[key]["masks"].numpy(), by_pickle[key]["masks"].numpy())
        np.testing.assert_array_equal(by_pickle[key]["masks"][:2].numpy(), masks[[1, 0]])  # larger first
    # a 0.1 m move along Habitat x is a 0.1 m move along our x; view "0" sits +0.1 m in view "1"'s frame
    np.testing.assert_allclose(by_pickle["cam_a_from_cam_b"][:3, 3].numpy(), [0.1, 0, 0], atol=1e-7)
    small = build_dataset("scannetv2", tmp_path, "train", size=(16, 12), max_planes=1)[0]
    assert small["a"]["image"].shape == (3, 12, 16) and small["a"]["labels"].tolist() == [1, 0]
    np.testing.assert_allclose(small["a"]["K"].numpy(), g.scale_intrinsics(K, 0.5, 0.5), atol=1e-5)
    assert small["corr"].tolist() == [[0, 0]]


def test_zero_plane_is_ignored_with_a_warning(room):
    root, _, _ = room
    path = root / "scannet_json" / "cached_set_testV2.json"
    data = json.loads(path.read_text())
    data["data"][0]["1"]["annotations"][0]["plane"] = [0.0, 0.0, 0.0]
    path.write_text(json.dumps(data))
    ds = build_dataset("scannetv2", root, "test")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = ds[0]
    assert any("zero n*d" in str(w.message) for w in caught)
    n_annotated = len(data["data"][0]["1"]["annotations"])
    assert int((s["a"]["labels"] == 1).sum()) == n_annotated - 1


def test_errors_name_the_problem(room, tmp_path):
    root, _, _ = room
    with pytest.raises(InputError, match="cached_set_trainV2.json"):
        build_dataset("scannetv2", root, "train")
    with pytest.raises(InputError, match="split 'val'"):
        build_dataset("scannetv2", root, "val")
    with pytest.raises(InputError, match="mask_source"):
        build_dataset("scannetv2", root, "test", mask_source="rle")
    with pytest.raises(InputError, match="unknown dataset"):
        build_dataset("scannet", root, "test")
    with pytest.raises(InputError, match="not a folder"):
        build_dataset("scannetv2", tmp_path / "nope", "test")
    (root / "scans" / SCENE / "color" / "60.jpg").unlink()
    with pytest.raises(InputError, match="60.jpg is missing"):
        build_dataset("scannetv2", root, "test")[0]
    bad = tmp_path / "bad" / "scannet_json"
    bad.mkdir(parents=True)
    (bad / "cached_set_testV2.json").write_text("{\"info\": 1}")
    with pytest.raises(InputError, match="no 'data' list"):
        build_dataset("scannetv2", bad.parent, "test")


def test_mask_count_mismatch_is_an_error(room):
    root, _, _ = room
    path = root / "scannet_json" / "cached_set_testV2.json"
    data = json.loads(path.read_text())
    data["data"][0]["0"]["annotations"].pop()
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match="do not belong together"):
        build_dataset("scannetv2", root, "test")[0]


def test_single_views_equal_the_pair_sample_frames(room):
    root, _, _ = room
    pair = build_dataset("scannetv2", root, "test")[0]
    views = build_dataset("scannetv2", root, "test", frames=True)
    assert len(views) == 2
    for i, key in enumerate(("a", "b")):
        frame = views[i]
        assert set(frame) == set(pair[key])
        for k in frame:
            assert torch.equal(frame[k], pair[key][k]), k
    with pytest.raises(IndexError):
        views[2]


def test_synthetic_pair_round_trip_through_the_nopesac_layout(tmp_path, monkeypatch):
    from seqplanes.synth.dataset import SynthPairDataset

    synth = SynthPairDataset(seed=5, length=1, size=(128, 96))[0]
    write_pair_sample(tmp_path, fake_detectron2(monkeypatch), synth, split="test")
    back = build_dataset("scannetv2", tmp_path, "test")[0]
    np.testing.assert_allclose(back["cam_a_from_cam_b"].double().numpy(),
                               synth["cam_a_from_cam_b"].double().numpy(), atol=1e-6)
    for key in ("a", "b"):
        src, got = synth[key], back[key]
        src_planes = {tuple(np.flatnonzero(m).tolist()): (p, i) for m, p, i, lab in zip(
            src["masks"].flatten(1).numpy(), src["params"].double().numpy(), src["plane_ids"].tolist(),
            src["labels"].tolist()) if lab == 1}
        got_planes = [(tuple(np.flatnonzero(m).tolist()), p) for m, p, lab in zip(
            got["masks"].flatten(1).numpy(), got["params"].double().numpy(), got["labels"].tolist()) if lab == 1]
        assert len(got_planes) == len(src_planes)
        for pixels, p in got_planes:
            np.testing.assert_allclose(p, src_planes[pixels][0], atol=1e-6)  # same mask -> same plane
        np.testing.assert_allclose(got["K"].numpy(), src["K"].numpy(), atol=1e-4)
        np.testing.assert_allclose(got["depth"].numpy(), src["depth"].numpy(), atol=6e-4)
    # correspondences: the same pairs of planes (compared through their masks)
    def pairs_of(s):
        ma, mb = s["a"]["masks"].flatten(1).numpy(), s["b"]["masks"].flatten(1).numpy()
        return {(tuple(np.flatnonzero(ma[i])), tuple(np.flatnonzero(mb[j]))) for i, j in s["corr"].tolist()}
    assert pairs_of(back) == pairs_of(synth) and len(pairs_of(synth)) > 0
