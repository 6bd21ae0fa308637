"""ScanNetv1 as converted by PlaneRecTR: npz frames and the json index written as their converter writes them, read
back as frame samples; the planar depth they computed with integer pixel centres is ours exactly."""

import json

import numpy as np
import pytest
from _datasets_fixtures import SCANNETV1_K640, render_room, write_scannetv1

from seqplanes import geometry as g
from seqplanes.datasets import build_dataset
from seqplanes.datasets import conventions as conv
from seqplanes.datasets.scannetv1 import ScanNetV1Frames
from seqplanes.errors import InputError

W, H = 64, 48
ANNOTATED = {1, 3, 4, 5, 6}


def _views():
    K = conv.scannetv1_intrinsics(SCANNETV1_K640, W, H)
    poses = [g.make_pose(g.so3_exp(np.array([0.05, 0.35, 0.02])), [0.3, 0.1, -0.5]),
             g.make_pose(g.so3_exp(np.array([0.3, -1.2, 0.0])), [-0.4, 0.2, 0.9])]
    return [render_room(P, K, H, W) for P in poses]


@pytest.fixture
def v1root(tmp_path):
    views = _views()
    write_scannetv1(tmp_path, "val", views, ANNOTATED)
    write_scannetv1(tmp_path, "train", views[:1], ANNOTATED)
    return tmp_path, views


def test_reads_frames_in_our_conventions(v1root):
    root, views = v1root
    ds = build_dataset("scannetv1", root, "val")
    assert isinstance(ds, ScanNetV1Frames) and len(ds) == 2 and ds.frame_id(1) == "scene0000_00_frame-000001"
    for i, view in enumerate(views):
        s = ds[i]
        assert set(s) == {"image", "K", "depth", "masks", "labels", "params", "plane_ids", "world_from_cam"}
        np.testing.assert_array_equal(s["image"].permute(1, 2, 0).numpy() * 255, view.image)  # BGR -> RGB
        np.testing.assert_allclose(s["K"].numpy(), conv.scannetv1_intrinsics(SCANNETV1_K640, W, H), atol=1e-5)
        np.testing.assert_allclose(s["world_from_cam"].numpy(), np.eye(4))
        labels = s["labels"].tolist()
        assert labels[-1] == 0 and set(labels[:-1]) == {1}
        # label 20 = non-plane; as in the synthetic datasets, only its pixels with a depth reading
        np.testing.assert_array_equal(s["masks"][-1].numpy(), (view.ids == 2) & (_holes() > 0))
        assert s["plane_ids"].tolist() == list(range(1, len(labels))) + [0]
        for m in range(len(labels) - 1):
            mask = s["masks"][m].numpy()
            wid = int(np.unique(view.ids[mask])[0])
            np.testing.assert_array_equal(mask, view.ids == wid)
            np.testing.assert_allclose(s["params"][m].double().numpy(), view.plane_params(wid), rtol=1e-6)
            # PlaneRecTR's planar depth (integer pixel centres, 640x480 K) equals ours with the converted K
            ours = g.planar_depth(s["params"][m].double().numpy(), s["K"].double().numpy(), H, W)
            np.testing.assert_allclose(s["depth"].numpy()[mask], ours[mask], rtol=1e-5)
        # off the planes, the "depth" key carries the sensor depth (with its holes as 0)
        off = view.ids == 2
        np.testing.assert_allclose(s["depth"].numpy()[off], (view.depth * _holes())[off], rtol=1e-6)


def _holes():
    keep = np.ones((H, W))
    keep[::7, ::5] = 0.0
    return keep


def test_raw_depth_test_alias_and_resize(v1root):
    root, views = v1root
    raw = build_dataset("scannetv1", root, "test", depth_key="raw_depth")[0]
    np.testing.assert_allclose(raw["depth"].numpy(), views[0].depth * _holes(), rtol=1e-6)
    small = build_dataset("scannetv1", root, "train", size=(32, 24), max_planes=2)[0]
    assert small["image"].shape == (3, 24, 32) and small["labels"].tolist() == [1, 1, 0]
    areas = small["masks"].flatten(1).sum(1)
    assert areas[0] >= areas[1]


def test_errors_name_the_problem(v1root, tmp_path):
    root, _ = v1root
    with pytest.raises(InputError, match="split 'dev'"):
        build_dataset("scannetv1", root, "dev")
    with pytest.raises(InputError, match="depth_key"):
        build_dataset("scannetv1", root, "val", depth_key="normal")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="scannetv1_plane_len<N>_val.json"):
        build_dataset("scannetv1", empty, "val")
    (root / "val" / "1_d2.npz").unlink()
    ds = build_dataset("scannetv1", root, "val")
    with pytest.raises(InputError, match="1_d2.npz is missing"):
        ds[1]
    np.savez(root / "val" / "1_d2.npz", image=np.zeros((H, W, 3), np.uint8))
    with pytest.raises(InputError, match="lacks"):
        ds[1]
    (root / "scannetv1_plane_len1_train.json").write_text(json.dumps({"annotations": []}))
    with pytest.raises(InputError, match="not a ScanNetv1 plane index"):
        build_dataset("scannetv1", root, "train")
