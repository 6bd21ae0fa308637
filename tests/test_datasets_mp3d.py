"""Matterport3D in the SparsePlanes layout: a rendered box-room pair written as SparsePlanes' files are (Habitat
cameras, RLE segmentations, observation pickles with house-level plane ids), read back in our conventions."""

import json

import numpy as np
import pytest
from _datasets_fixtures import (
    habitat_camera,
    render_room,
    sparseplanes_rel_pose,
    write_mp3d_json,
    write_mp3d_view,
)

from seqplanes import geometry as g
from seqplanes.datasets import build_dataset
from seqplanes.datasets import conventions as conv
from seqplanes.datasets.mp3d import MP3DPairs, semantic_masks
from seqplanes.errors import InputError
from seqplanes.predictors.ground_truth import GroundTruthPredictor

HOUSE = "17DRP5sb8fy"
ANNOTATED = {1, 3, 4, 5, 6}
INSTANCE_IDS = {1: 412, 2: 7, 3: 95, 4: 230, 5: 18, 6: 301}  # house-level ids, not in world-id order
W, H = 64, 48
K = g.scale_intrinsics(conv.MP3D_K, W / 640, H / 480)


def _views():
    P0 = g.make_pose(g.so3_exp(np.array([0.05, 0.35, 0.02])), [0.3, 0.1, -0.5])
    P1 = g.make_pose(g.so3_exp(np.array([-0.04, -0.2, 0.03])), [-0.4, 0.0, 0.2])
    return render_room(P0, K, H, W), render_room(P1, K, H, W)


def _write(root, obs_dir="observations", write_rgb=True, color_in_obs=True):
    v0, v1 = _views()
    kw = {"obs_dir": obs_dir, "write_rgb": write_rgb, "color_in_obs": color_in_obs}
    e0, ids0 = write_mp3d_view(root, HOUSE, "0_3_12", v0, ANNOTATED, INSTANCE_IDS, **kw)
    e1, ids1 = write_mp3d_view(root, HOUSE, "0_3_40", v1, ANNOTATED, INSTANCE_IDS, **kw)
    corrs = [[i, j] for i, a in enumerate(ids0) for j, b in enumerate(ids1) if a == b]
    pair = {"0": e0, "1": e1, "gt_corrs": corrs, "rel_pose": sparseplanes_rel_pose(e0["camera"], e1["camera"])}
    write_mp3d_json(root, "test", [pair])
    return v0, v1


@pytest.mark.parametrize("mask_source", ["auto", "semantic", "annotations"])
def test_reads_the_pair_in_our_conventions(tmp_path, mask_source):
    v0, v1 = _write(tmp_path)
    ds = build_dataset("mp3d", tmp_path, "test", mask_source=mask_source)
    assert isinstance(ds, MP3DPairs) and len(ds) == 1 and ds.pair_id(0) == f"{HOUSE}_0_3_40__{HOUSE}_0_3_12"
    s = ds[0]
    np.testing.assert_allclose(s["cam_a_from_cam_b"].double().numpy(),
                               g.relative_pose(v1.world_from_cam, v0.world_from_cam), atol=1e-6)
    for frame, view in ((s["a"], v1), (s["b"], v0)):
        np.testing.assert_allclose(frame["K"].numpy(), K, atol=1e-5)  # MP3D_K is not shifted (Habitat)
        np.testing.assert_array_equal(frame["depth"].numpy(), view.depth)
        np.testing.assert_array_equal(frame["image"].permute(1, 2, 0).numpy() * 255, view.image)  # RGBA -> RGB
        planes = frame["labels"].numpy() == 1
        for m in np.flatnonzero(planes):
            mask = frame["masks"][m].numpy()
            wid = int(np.unique(view.ids[mask])[0])
            np.testing.assert_array_equal(mask, view.ids == wid)
            np.testing.assert_allclose(frame["params"][m].double().numpy(), view.plane_params(wid), atol=1e-6)
            pd = g.planar_depth(frame["params"][m].double().numpy(), frame["K"].double().numpy(), H, W)
            np.testing.assert_allclose(pd[mask], view.depth[mask], rtol=1e-5)
        np.testing.assert_array_equal(frame["masks"][-1].numpy(), view.ids == 2)  # unannotated ceiling
    wa = [int(np.unique(v1.ids[m])[0]) for m in s["a"]["masks"][:-1].numpy()]
    wb = [int(np.unique(v0.ids[m])[0]) for m in s["b"]["masks"][:-1].numpy()]
    expected = sorted((i, j) for i, x in enumerate(wa) for j, y in enumerate(wb) if x == y)
    assert [tuple(c) for c in s["corr"].tolist()] == expected


def test_rel_pose_agrees_with_the_json_cameras(tmp_path):
    _write(tmp_path)
    pair = json.loads((tmp_path / "mp3d_planercnn_json" / "cached_set_test.json").read_text())["data"][0]
    W0 = conv.world_from_cam_from_habitat(pair["0"]["camera"]["position"], pair["0"]["camera"]["rotation"])
    W1 = conv.world_from_cam_from_habitat(pair["1"]["camera"]["position"], pair["1"]["camera"]["rotation"])
    s = build_dataset("mp3d", tmp_path, "test")[0]
    np.testing.assert_allclose(s["cam_a_from_cam_b"].double().numpy(), g.relative_pose(W1, W0), atol=1e-6)
    v0, _ = _views()
    np.testing.assert_allclose(W0, v0.world_from_cam, atol=1e-9)  # the camera written is the one rendered
    np.testing.assert_allclose(habitat_camera(W0)["rotation"], pair["0"]["camera"]["rotation"], atol=1e-12)


def test_semantic_masks_follow_sorted_instance_ids():
    sem = np.array([[0, 95, 95], [412, 412, 7]], np.uint32)
    masks, ids = semantic_masks(sem)
    assert ids.tolist() == [7, 95, 412]
    assert masks[1].tolist() == [[False, True, True], [False, False, False]]


def test_plane_count_mismatch(tmp_path):
    _write(tmp_path)
    path = tmp_path / "mp3d_planercnn_json" / "cached_set_test.json"
    data = json.loads(path.read_text())
    data["data"][0]["1"]["annotations"].pop(0)  # the semantic map now has one plane more than the json
    data["data"][0]["gt_corrs"] = []
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match="plane ids but the json"):
        build_dataset("mp3d", tmp_path, "test", mask_source="semantic")[0]
    auto = build_dataset("mp3d", tmp_path, "test")[0]  # falls back to the json's segmentations
    ref = build_dataset("mp3d", tmp_path, "test", mask_source="annotations")[0]
    np.testing.assert_array_equal(auto["a"]["masks"].numpy(), ref["a"]["masks"].numpy())
    assert int((auto["a"]["labels"] == 1).sum()) == len(data["data"][0]["1"]["annotations"])


def test_obversions_folder_and_colour_from_observation(tmp_path):
    v0, v1 = _write(tmp_path, obs_dir="obversions", write_rgb=False)
    s = build_dataset("mp3d", tmp_path, "test", size=(32, 24))[0]
    assert s["a"]["image"].shape == (3, 24, 32)
    np.testing.assert_allclose(s["a"]["K"].numpy(), g.scale_intrinsics(K, 0.5, 0.5), atol=1e-5)


def test_errors_name_the_problem(tmp_path):
    _write(tmp_path, write_rgb=False, color_in_obs=False)
    with pytest.raises(InputError, match="extract rgb.zip"):
        build_dataset("mp3d", tmp_path, "test")[0]
    with pytest.raises(InputError, match="cached_set_val.json"):
        build_dataset("mp3d", tmp_path, "val")
    with pytest.raises(InputError, match="split 'dev'"):
        build_dataset("mp3d", tmp_path, "dev")
    with pytest.raises(InputError, match="mask_source"):
        build_dataset("mp3d", tmp_path, "test", mask_source="pickle")
    for p in (tmp_path / "observations" / HOUSE).iterdir():
        p.write_bytes(b"\x80\x04cos\nsystem\n.")  # a pickle that names os.system
    with pytest.raises(InputError, match="os.system.*not allowed"):
        build_dataset("mp3d", tmp_path, "test")[0]


def test_the_library_evaluates_mp3d_at_its_own_theta(tmp_path, monkeypatch):
    """Regression (issue 27): Matterport3D's correspondence threshold (0.08, the paper's) was set in cli.py alone,
    so ``jobs.evaluate_pairs`` on its pairs ran the network at ScanNetv2's 0.17. The split's pairs now carry it."""
    from seqplanes import jobs

    _write(tmp_path)
    pairs = jobs.public_pairs("mp3d", tmp_path, "test")
    assert len(pairs) == 1 and pairs[0].name == f"{HOUSE}_0_3_40__{HOUSE}_0_3_12"
    thetas = []

    def load_predictor(weights=None, *, theta=None, **kwargs):  # the network, as the ground truth answers
        thetas.append(theta)
        return GroundTruthPredictor(pairs), "network"

    monkeypatch.setattr(jobs, "load_predictor", load_predictor)
    assert jobs.evaluate_pairs(pairs)["config"]["theta"] == 0.08 and thetas == [0.08]
    assert jobs.evaluate_pairs(pairs, theta=0.3)["config"]["theta"] == 0.3 and thetas[-1] == 0.3  # given: it wins
    assert jobs.evaluate_pairs(list(pairs))["config"]["theta"] == 0.17  # pairs of no public split
    with pytest.raises(InputError, match="`root`"):
        jobs.public_pairs("mp3d", None)
    with pytest.raises(InputError, match="single-view"):
        jobs.public_pairs("scannetv1", tmp_path)
