"""seqplanes.eval.benchmark end to end: the ground truth as the prediction scores perfectly (synthetic samples and
sequence folders), known pose errors come out exactly, COLMAP failures count, and the JSON has the issue's layout."""

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from seqplanes import geometry as g
from seqplanes.eval import benchmark as eb
from seqplanes.eval import metrics as em
from seqplanes.predictors.ground_truth import GroundTruthPredictor, planes_from_gt
from seqplanes.types import PairPrediction

W, H = 64, 48
K = g.intrinsics_from_fov(70.0, W, H)
# a 6 x 3 x 5 m room (world origin inside): planes n . X = d with d > 0, ids 1..6
ROOM = {1: ([1, 0, 0], 3.0), 2: ([-1, 0, 0], 3.0), 3: ([0, 1, 0], 1.5), 4: ([0, -1, 0], 1.5),
        5: ([0, 0, 1], 2.5), 6: ([0, 0, -1], 2.5)}


def render_room(world_from_cam, hole=False, K=K, size=(W, H)):
    """(image [H, W, 3] uint8, depth [H, W], plane ids [H, W]) by intersecting pixel rays with the room walls.

    ``hole`` marks a small block as a non-plane object (id 0) to exercise the non-plane instance.
    """
    rays = g.pixel_rays(K, size[1], size[0]) @ world_from_cam[:3, :3].T  # world directions with camera z = 1
    c = world_from_cam[:3, 3]
    best_t = np.full(rays.shape[:2], np.inf)
    ids = np.zeros(rays.shape[:2], np.int64)
    for pid, (n, d) in ROOM.items():
        n = np.asarray(n, float)
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (d - n @ c) / denom
        hit = (denom > 1e-9) & (t > 0) & (t < best_t)
        best_t[hit] = t[hit]
        ids[hit] = pid
    X = c + rays * best_t[..., None]
    rng = np.random.default_rng(0)
    waves = rng.normal(size=(48, 3)) * 8.0
    v = np.sin(X @ waves.T).sum(-1)
    img = np.repeat(((v - v.min()) / np.ptp(v) * 255).astype(np.uint8)[..., None], 3, -1)
    if hole:
        ids[20:28, 30:40] = 0
    return img, best_t, ids


def camera_planes(world_from_cam, pids):
    n = np.array([ROOM[p][0] for p in pids], float).reshape(-1, 3)
    d = np.array([ROOM[p][1] for p in pids], float)
    return g.transform_plane(g.invert(world_from_cam), n, d)


def frame_sample(world_from_cam, hole=False):
    """A frame sample in the dataset's format (docs/architecture.md): planes by decreasing area, then non-plane."""
    img, depth, ids = render_room(world_from_cam, hole)
    pids, counts = np.unique(ids[ids > 0], return_counts=True)
    pids = pids[np.argsort(-counts, kind="stable")]
    masks = [ids == p for p in pids]
    n, d = camera_planes(world_from_cam, pids)
    params = list(g.plane_to_param(n, d))
    labels = [1] * len(pids)
    plane_ids = list(pids)
    if (ids == 0).any():
        masks.append(ids == 0)
        params.append(np.zeros(3))
        labels.append(0)
        plane_ids.append(0)
    return {
        "image": torch.from_numpy(img).permute(2, 0, 1).float() / 255.0,
        "K": torch.tensor(K, dtype=torch.float32),
        "depth": torch.tensor(depth, dtype=torch.float32),
        "masks": torch.from_numpy(np.stack(masks)),
        "labels": torch.tensor(labels, dtype=torch.int64),
        "params": torch.tensor(np.array(params), dtype=torch.float32),
        "plane_ids": torch.tensor(plane_ids, dtype=torch.int64),
        "world_from_cam": torch.tensor(world_from_cam, dtype=torch.float32),
    }


def pose(yaw_deg, t, pitch_deg=0.0):
    R = g.so3_exp(np.array([0.0, 1.0, 0.0]) * math.radians(yaw_deg)) @ g.so3_exp(
        np.array([1.0, 0.0, 0.0]) * math.radians(pitch_deg)
    )
    return g.make_pose(R, t)


POSES = [(pose(10, [0.2, 0.1, -0.5]), pose(40, [0.8, 0.0, -0.2], 8)),
         (pose(-30, [-0.5, 0.3, 0.4]), pose(-70, [-0.2, 0.2, 0.9], -5)),
         (pose(150, [0.0, -0.2, 0.0]), pose(120, [0.5, 0.0, 0.3]))]


def pair_sample(wa, wb, hole=False):
    fa, fb = frame_sample(wa, hole), frame_sample(wb)
    ia, ib = fa["plane_ids"].numpy(), fb["plane_ids"].numpy()
    corr = [(i, j) for i in range(len(ia)) for j in range(len(ib)) if ia[i] == ib[j] and ia[i] > 0]
    return {"a": fa, "b": fb, "cam_a_from_cam_b": torch.tensor(g.relative_pose(wa, wb), dtype=torch.float32),
            "corr": torch.tensor(corr, dtype=torch.int64).reshape(-1, 2), "overlap": 0.3}


@pytest.fixture(scope="module")
def pairs():
    return [eb.pair_from_sample(pair_sample(wa, wb, hole=(i == 0)), f"p{i}") for i, (wa, wb) in enumerate(POSES)]


def test_pair_from_sample_reindexes_planes_and_skips_the_non_plane_instance(pairs):
    p = pairs[0]
    assert (p.gt_a.segmentation[20:28, 30:40] == -1).all()
    assert p.gt_a.num_planes == len(np.unique(p.gt_a.segmentation[p.gt_a.segmentation >= 0]))
    assert len(p.corr) > 0 and p.corr.max() < min(p.gt_a.num_planes, p.gt_b.num_planes) + 10
    # corresponding GT planes agree once moved into view a (float32 sample precision)
    n_b, d_b = g.transform_plane(p.cam_a_from_cam_b, p.gt_b.normals[p.corr[:, 1]], p.gt_b.offsets[p.corr[:, 1]])
    np.testing.assert_allclose(n_b, p.gt_a.normals[p.corr[:, 0]], atol=1e-5)
    np.testing.assert_allclose(d_b, p.gt_a.offsets[p.corr[:, 0]], atol=1e-5)


def assert_perfect(summary, n):
    assert summary["pairs"] == n
    tr, rot = summary["pose"]["translation"], summary["pose"]["rotation"]
    assert tr["median_m"] < 1e-5 and tr["mean_m"] < 1e-5
    assert rot["median_deg"] < 1e-3 and rot["mean_deg"] < 1e-3
    assert tr["le_0.2m"] == 1.0 and rot["le_10deg"] == 1.0
    for setting in summary["ap"].values():
        for v in setting.values():
            assert v == pytest.approx(100.0)
    c = summary["correspondence"]
    assert c["precision"] == 1.0 and c["recall"] == 1.0 and c["f_score"] == 1.0 and c["tp"] == c["ground_truth"] > 0
    s = summary["segmentation"]
    assert s["vi"] == pytest.approx(0.0, abs=1e-9) and s["ri"] == pytest.approx(1.0) and s["sc"] == pytest.approx(1.0)
    for key in ("per_pixel_depth", "per_plane_depth", "per_pixel_normal", "per_plane_normal"):
        np.testing.assert_allclose(summary["recall"][key], 1.0)
    assert summary["plane_params"]["normal_error_deg"] < 0.05
    assert summary["plane_params"]["offset_error_mm"] < 0.1


def test_ground_truth_as_prediction_scores_perfectly(pairs):
    acc = eb.evaluate_pairs(GroundTruthPredictor(pairs), pairs)
    assert_perfect(acc.summary(), len(pairs))


class RotatedPredictor:
    """The ground truth with every relative rotation off by ``deg`` about x and translation off by ``dt``."""

    def __init__(self, pairs, deg, dt):
        self.gt = GroundTruthPredictor(pairs)
        self.dR = g.so3_exp(np.array([1.0, 0.0, 0.0]) * math.radians(deg))
        self.dt = np.asarray(dt, float)

    def encode(self, index, image, K):
        return self.gt.encode(index, image, K)

    def pair(self, a, enc_a, b, enc_b, planes_a, planes_b):
        p = self.gt.pair(a, enc_a, b, enc_b, planes_a, planes_b)
        T = p.cam_a_from_cam_b.copy()
        T[:3, :3] = T[:3, :3] @ self.dR
        T[:3, 3] += self.dt
        return PairPrediction(a, b, T, p.matches, p.match_scores)


def test_known_pose_error_gives_known_stats_and_lowers_ap(pairs):
    summary = eb.evaluate_pairs(RotatedPredictor(pairs, 12.0, [0.0, 0.3, 0.0]), pairs).summary()
    rot, tr = summary["pose"]["rotation"], summary["pose"]["translation"]
    assert rot["median_deg"] == pytest.approx(12.0, abs=1e-3) and rot["mean_deg"] == pytest.approx(12.0, abs=1e-3)
    assert (rot["le_30deg"], rot["le_15deg"], rot["le_10deg"]) == (1.0, 1.0, 0.0)
    assert tr["median_m"] == pytest.approx(0.3, abs=1e-5)
    assert (tr["le_1m"], tr["le_0.5m"], tr["le_0.2m"]) == (1.0, 1.0, 0.0)
    # single-view metrics do not see the pose
    assert summary["segmentation"]["ri"] == pytest.approx(1.0)
    # merged planes of b are off by 12 degrees: the 5-degree setting loses them, the 30-degree one does not
    ap = summary["ap"]
    assert ap["0.2m_5deg"]["no_offset"] < 90.0
    for setting in ap.values():
        assert setting["all"] <= min(setting["no_offset"], setting["no_normal"]) + 1e-9
    assert ap["1m_30deg"]["no_offset"] == pytest.approx(100.0)


class FixedTwoView:
    """Stands in for the COLMAP estimator: fails on pair 0, returns the exact rotation on the others."""

    def __init__(self, pairs):
        self.pairs, self.i = pairs, 0

    def estimate(self, image_a, image_b, K_a, K_b):
        from seqplanes.features.two_view import TwoViewPose

        p = self.pairs[self.i]
        self.i += 1
        if self.i == 1:
            return TwoViewPose(False, None, (0, 0), 0, 0, "no keypoints")
        T = p.cam_a_from_cam_b.copy()
        T[:3, 3] /= np.linalg.norm(T[:3, 3])
        return TwoViewPose(True, T, (100, 100), 50, 40)


def test_colmap_failures_count_as_failures(pairs):
    summary = eb.evaluate_pairs(GroundTruthPredictor(pairs), pairs, colmap=FixedTwoView(pairs)).summary()
    c = summary["colmap"]
    assert c["failures"] == 1 and c["failure_rate"] == pytest.approx(1 / 3)
    assert c["rotation"]["le_30deg"] == pytest.approx(2 / 3)
    assert c["rotation"]["median_deg"] == pytest.approx(0.0, abs=1e-3)  # two exact pairs, one at 180
    assert c["rotation"]["mean_deg"] == pytest.approx(60.0, abs=1e-3)
    assert summary["per_pair"][0]["colmap_r_err_deg"] is None


def test_real_colmap_in_the_benchmark(pairs):
    """The COLMAP peer on the same pair re-rendered at 256x192 recovers the rotation; a flat pair fails."""
    from seqplanes.features.two_view import TwoViewEstimator

    K_big = g.scale_intrinsics(K, 4.0, 4.0)
    wa, wb = POSES[0]
    img_a = render_room(wa, K=K_big, size=(4 * W, 4 * H))[0]
    img_b = render_room(wb, K=K_big, size=(4 * W, 4 * H))[0]
    p = pairs[0]
    big = eb.EvalPair("big", img_a, img_b, K_big, K_big, p.gt_a, p.gt_b, p.cam_a_from_cam_b, p.corr)
    flat = eb.EvalPair("flat", np.full_like(img_a, 90), np.full_like(img_b, 90), K_big, K_big, p.gt_a, p.gt_b,
                       p.cam_a_from_cam_b, p.corr)
    two = [big, flat]
    summary = eb.evaluate_pairs(GroundTruthPredictor(two), two, colmap=TwoViewEstimator()).summary()
    assert summary["colmap"]["failures"] == 1
    assert summary["per_pair"][0]["colmap_r_err_deg"] < 1.0
    assert summary["per_pair"][1]["colmap_r_err_deg"] is None
    assert summary["colmap"]["rotation"]["le_10deg"] == 0.5
    assert summary["timing"]["colmap_s_per_pair"] > 0


def test_summary_json_layout_is_the_issues(pairs):
    summary = eb.evaluate_pairs(GroundTruthPredictor(pairs), pairs, colmap=FixedTwoView(pairs)).summary()
    text = json.dumps(summary, allow_nan=False)
    s = json.loads(text)
    assert set(s["pose"]) == {"translation", "rotation"}
    assert set(s["pose"]["translation"]) == {"median_m", "mean_m", "le_1m", "le_0.5m", "le_0.2m"}
    assert set(s["pose"]["rotation"]) == {"median_deg", "mean_deg", "le_30deg", "le_15deg", "le_10deg"}
    assert set(s["ap"]) == {"1m_30deg", "0.5m_15deg", "0.2m_5deg"}
    for v in s["ap"].values():
        assert set(v) == {"all", "no_offset", "no_normal"}
    assert {"precision", "recall", "f_score", "tp"} <= set(s["correspondence"])
    assert {"vi", "ri", "sc"} <= set(s["segmentation"])
    assert {"rotation", "failures"} <= set(s["colmap"])
    for share in ("le_1m", "le_0.5m", "le_0.2m"):
        assert 0.0 <= s["pose"]["translation"][share] <= 1.0


def test_resampled_prediction_keeps_scores(pairs):
    """A predictor at half resolution: labels upsampled by nearest neighbour, depth recomputed with the GT K."""
    p = pairs[1]
    planes = planes_from_gt(p.gt_a)
    K_half = g.scale_intrinsics(p.K_a, 0.5, 0.5)
    half = em.resample_planes(planes, K_half, H // 2, W // 2)
    assert half.segmentation.shape == (H // 2, W // 2)
    back = em.resample_planes(half, p.K_a, H, W)
    iou = em.mask_iou(back.segmentation, back.num_planes, p.gt_a.segmentation, p.gt_a.num_planes)
    assert (iou.diagonal() > 0.8).all()
    on = back.segmentation == p.gt_a.segmentation
    np.testing.assert_allclose(back.depth[on & (p.gt_a.segmentation >= 0)],
                               p.gt_a.depth[on & (p.gt_a.segmentation >= 0)], rtol=1e-5)
    assert em.resample_planes(planes, p.K_a, H, W) is planes


# ------------------------------------------------------------------------------------------------
# sequence folders on disk
# ------------------------------------------------------------------------------------------------


def write_sequence(root, world_from_cams, with_pairs_json=True):
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    (root / "planes").mkdir()
    frames = []
    for i, T in enumerate(world_from_cams):
        img, depth, ids = render_room(T)
        name = f"{i:06d}.png"
        Image.fromarray(img).save(root / "rgb" / name)
        Image.fromarray(np.rint(depth * 1000).astype(np.uint16)).save(root / "depth" / name)
        Image.fromarray(ids.astype(np.uint16)).save(root / "planes" / name)
        frames.append({"name": name, "world_from_cam": T.tolist()})
    (root / "cameras.json").write_text(json.dumps({"width": W, "height": H, "K": K.tolist(), "frames": frames}))
    planes = [{"id": pid, "normal": n, "offset": d, "kind": "wall"} for pid, (n, d) in ROOM.items()]
    (root / "planes.json").write_text(json.dumps({"planes": planes}))
    if with_pairs_json:
        pairs = [{"a": i, "b": i + 1, "overlap": 0.5} for i in range(len(world_from_cams) - 1)]
        (root / "pairs.json").write_text(json.dumps({"pairs": pairs}))


def test_folder_pairs_ground_truth_scores_perfectly(tmp_path):
    write_sequence(tmp_path / "seq_a", [POSES[0][0], POSES[0][1], POSES[1][0]])
    write_sequence(tmp_path / "seq_b", [POSES[2][0], POSES[2][1]], with_pairs_json=False)
    pairs = eb.FolderPairs(tmp_path)
    assert len(pairs) == 3
    summary = eb.evaluate_pairs(GroundTruthPredictor(pairs), pairs).summary()
    # mm depth PNGs: depth errors stay below a millimetre, poses are exact
    assert_perfect(summary, 3)


def test_folder_pairs_bad_inputs(tmp_path):
    from seqplanes.errors import InputError

    with pytest.raises(InputError, match="does not exist"):
        eb.FolderPairs(tmp_path / "nope")
    with pytest.raises(InputError, match="sequence folder"):
        eb.FolderPairs(tmp_path)
    write_sequence(tmp_path / "s", [POSES[0][0], POSES[0][1]])
    (tmp_path / "s" / "pairs.json").write_text(json.dumps({"pairs": [{"a": 0, "b": 5, "overlap": 0.2}]}))
    with pytest.raises(InputError, match="outside"):
        eb.FolderPairs(tmp_path / "s")
    (tmp_path / "s" / "pairs.json").write_text(json.dumps({"pairs": [{"a": 0}]}))
    with pytest.raises(InputError, match="malformed"):
        eb.FolderPairs(tmp_path / "s")
    (tmp_path / "s" / "pairs.json").unlink()
    (tmp_path / "s" / "planes.json").unlink()
    with pytest.raises(InputError, match="planes.json"):
        eb.FolderPairs(tmp_path / "s")


# ------------------------------------------------------------------------------------------------
# the `seqplanes evaluate` command
# ------------------------------------------------------------------------------------------------


def test_cli_evaluate_oracle_on_folders_writes_json_and_plots(tmp_path, capsys):
    from seqplanes.cli import main

    write_sequence(tmp_path / "data" / "s0", [POSES[0][0], POSES[0][1], POSES[1][0]])
    out = tmp_path / "out"
    rc = main(["evaluate", "--oracle", "--data", str(tmp_path / "data"), "--size", f"{W}x{H}", "--json",
               str(out / "eval.json"), "--plots", str(out / "plots"), "-q"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Relative camera pose (2 pairs)" in text and "Average precision" in text and "VI" in text
    summary = json.loads((out / "eval.json").read_text())
    assert_perfect(summary, 2)
    assert summary["config"]["data"] == str(tmp_path / "data") and summary["colmap"] is None
    assert len(summary["per_pair"]) == 2
    assert sorted(p.name for p in (out / "plots").iterdir()) == ["depth_recall.png", "normal_recall.png"]


def test_cli_evaluate_network_weights(tmp_path):
    """A tiny random network through NetworkPredictor: every number of the layout is present and in range."""
    from seqplanes.cli import main
    from seqplanes.model import weights
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network

    torch.manual_seed(0)
    weights.save(Network(ModelConfig.tiny()), tmp_path / "tiny.safetensors")
    write_sequence(tmp_path / "s", [POSES[0][0], POSES[0][1], POSES[1][0]])
    rc = main(["evaluate", "--weights", str(tmp_path / "tiny.safetensors"), "--data", str(tmp_path / "s"),
               "--size", "64x64", "--json", str(tmp_path / "e.json"), "-q"])
    assert rc == 0
    s = json.loads((tmp_path / "e.json").read_text())
    assert s["pairs"] == 2 and s["config"]["size"] == [64, 64]
    for share in ("le_1m", "le_0.5m", "le_0.2m"):
        assert 0.0 <= s["pose"]["translation"][share] <= 1.0
    for setting in s["ap"].values():
        for v in setting.values():
            assert 0.0 <= v <= 100.0
    assert 0.0 <= s["correspondence"]["precision"] <= 1.0
    assert s["timing"]["predictor_s_per_pair"] > 0


def test_cli_evaluate_input_size_decouples_network_from_evaluation_resolution(tmp_path, capsys):
    """--input-size runs the network at its own size on images evaluated (and given to COLMAP) at --size."""
    from seqplanes.cli import main
    from seqplanes.model import weights
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network

    torch.manual_seed(0)
    weights.save(Network(ModelConfig.tiny()), tmp_path / "tiny.safetensors")
    write_sequence(tmp_path / "s", [POSES[0][0], POSES[0][1]])
    base = ["evaluate", "--weights", str(tmp_path / "tiny.safetensors"), "--data", str(tmp_path / "s"), "--size",
            "64x64", "-q"]
    assert main(base + ["--input-size", "32x32", "--json", str(tmp_path / "e.json")]) == 0
    s = json.loads((tmp_path / "e.json").read_text())
    assert s["config"]["size"] == [64, 64] and s["config"]["input_size"] == [32, 32]
    assert main(base + ["--json", str(tmp_path / "f.json")]) == 0
    assert json.loads((tmp_path / "f.json").read_text())["config"]["input_size"] == [64, 64]
    capsys.readouterr()
    assert main(base + ["--input-size", "50x50", "--json", str(tmp_path / "g.json")]) == 2
    assert "multiples of 32" in capsys.readouterr().err
    assert not (tmp_path / "g.json").exists()


@pytest.mark.parametrize("argv, message", [
    (["--pairs", "0"], "--pairs"),
    (["--data", "/nonexistent/seqplanes"], "does not exist"),
    (["--size", "64"], "WxH"),
])
def test_cli_evaluate_bad_arguments_exit_2(argv, message, capsys):
    from seqplanes.cli import main

    assert main(["evaluate", "--oracle", *argv]) == 2
    assert message in capsys.readouterr().err


def test_ground_truth_on_the_synthetic_pair_dataset_scores_perfectly():
    pairs = eb.SynthPairs(seed=12345, num_pairs=3, size=(128, 96), mode="sparse")
    summary = eb.evaluate_pairs(GroundTruthPredictor(pairs), pairs).summary()
    assert_perfect(summary, 3)
    assert all(0.05 <= p["overlap"] <= 0.6 for p in summary["per_pair"])


def test_cli_evaluate_oracle_synthetic(tmp_path, capsys):
    from seqplanes.cli import main

    rc = main(["evaluate", "--oracle", "--synth-seed", "77", "--pairs", "2", "--size", "96x64", "--json",
               str(tmp_path / "e.json"), "-q"])
    assert rc == 0
    s = json.loads((tmp_path / "e.json").read_text())
    assert_perfect(s, 2)
    assert s["config"]["synth_seed"] == 77 and s["config"]["mode"] == "sparse"
