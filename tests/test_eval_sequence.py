"""The scene protocol of ``evaluate --data SEQ``: a sequence folder's depth maps read lazily, single-view planar
depth against them (exact for the oracle, analytic for a known offset error, through a resolution change), the
whole evaluation on a synthetic folder and on a depth-only copy of it, and the CLI's checks before any work."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from seqplanes import geometry as g
from seqplanes.cli import main
from seqplanes.errors import InputError
from seqplanes.eval import metrics as em
from seqplanes.eval import sequence as es
from seqplanes.features.verify import VerifyOptions
from seqplanes.io.frames import read_frames
from seqplanes.pipeline import ReconstructOptions
from seqplanes.predictors.oracle import OraclePredictor
from seqplanes.synth.writer import render_sequence, write_sequence

SIZE = (128, 96)
N = 6
# the oracle's exact poses, unverified (keypoint verification has its own tests)
EXACT = ReconstructOptions(verify=VerifyOptions(poses="network"))


@pytest.fixture(scope="module")
def rendered():
    return render_sequence(0, 2, N, "video", SIZE)


@pytest.fixture(scope="module")
def folder(rendered, tmp_path_factory):
    path = tmp_path_factory.mktemp("seq") / "room"
    path.mkdir()
    write_sequence(rendered, path)
    return path


@pytest.fixture(scope="module")
def depth_only(folder, tmp_path_factory):
    """The same sequence without plane ground truth (as a depth sensor's recording would be)."""
    path = tmp_path_factory.mktemp("real") / "rgbd"
    shutil.copytree(folder, path)
    shutil.rmtree(path / "planes")
    (path / "planes.json").unlink()
    return path


def test_read_frames_exposes_depth_maps_lazily(folder, rendered, tmp_path):
    frames = read_frames(folder, stride=2)
    assert len(frames.gt_depth) == 3 and (frames.gt_depth.width, frames.gt_depth.height) == SIZE
    np.testing.assert_allclose(frames.gt_depth[1], rendered.frames[2].depth, atol=5e-4)  # millimetre PNG
    assert read_frames(folder / "rgb", fov_deg=60).gt_depth is None  # a bare folder of images has none
    bad = tmp_path / "bad"
    shutil.copytree(folder, bad)
    Image.fromarray(np.zeros((SIZE[1], SIZE[0]), np.uint8)).save(bad / "depth" / "000003.png")
    with pytest.raises(InputError, match="16-bit"):
        read_frames(bad)
    Image.fromarray(np.zeros((10, 10), np.uint16)).save(bad / "depth" / "000003.png")
    with pytest.raises(InputError, match="mixed sizes"):
        read_frames(bad)
    (bad / "depth" / "000003.png").unlink()
    assert read_frames(bad).gt_depth is None  # depth maps for only some frames: no depth ground truth


def test_sequence_views_split_used_and_novel_frames(folder):
    seq = es.read_sequence_views(folder, stride=2)
    assert seq.used_index == (0, 2, 4) and seq.novel_index == (1, 3, 5)
    assert seq.used.names == ("000000.png", "000002.png", "000004.png") and len(seq.views) == N
    capped = es.read_sequence_views(folder, stride=2, max_frames=2)
    assert capped.used_index == (0, 2) and len(capped.views) == 4  # the frames the stride skipped after the last
    assert es.has_plane_ground_truth(folder)


def test_sequence_without_depth_or_poses_is_refused(folder, tmp_path):
    no_depth = tmp_path / "no_depth"
    shutil.copytree(folder, no_depth)
    shutil.rmtree(no_depth / "depth")
    with pytest.raises(InputError, match="depth/"):
        es.read_sequence_views(no_depth)
    cams = json.loads((folder / "cameras.json").read_text())
    for f in cams["frames"]:
        f.pop("world_from_cam")
    no_poses = tmp_path / "no_poses"
    shutil.copytree(folder, no_poses)
    (no_poses / "cameras.json").write_text(json.dumps(cams))
    with pytest.raises(InputError, match="world_from_cam"):
        es.read_sequence_views(no_poses)


class PlaneScale:
    """The oracle with every plane ``factor`` times as far (offsets scaled, normals exact), optionally at a lower
    resolution (labels nearest, planar depth recomputed with the scaled K)."""

    def __init__(self, oracle, factor: float, shrink: int = 1):
        self.oracle, self.factor, self.shrink = oracle, factor, shrink

    def encode(self, index, image, K):
        planes, enc = self.oracle.encode(index, image, K)
        offsets = planes.offsets * self.factor
        H, W = planes.segmentation.shape
        K_out = g.scale_intrinsics(planes.K, 1 / self.shrink, 1 / self.shrink)
        seg = g.nearest_resize(planes.segmentation, W // self.shrink, H // self.shrink)
        depth = em.planar_depth_map(seg, g.plane_to_param(planes.normals, offsets), K_out).astype(np.float32)
        return dataclasses.replace(planes, offsets=offsets, segmentation=seg, depth=depth, K=K_out, areas=None), enc

    def pair(self, *args):
        return self.oracle.pair(*args)


def test_oracle_sequence_evaluation_is_perfect(folder, rendered):
    seq = es.read_sequence_views(folder, stride=2)
    ev = es.evaluate_sequence(seq, OraclePredictor.from_frames(seq.used), EXACT)
    assert ev.frames_used == 3 and ev.stride == 2
    planar = np.mean([((f.plane_ids > 0) & (f.depth > 0)).sum() / (f.depth > 0).sum() for f in rendered.frames[::2]])
    sdepth = ev.scene_depth
    # the oracle misses the non-planar surfaces (4% here), a little at mesh outlines and, in novel views, what no
    # used frame saw
    assert sdepth.used.delta1 > planar - 0.02 and sdepth.novel.delta1 > 0.9 and sdepth.novel.views == 3
    assert sdepth.used.abs_rel < 0.01
    sv = ev.single_view.summary
    assert sv.delta1_covered == pytest.approx(1.0) and sv.abs_rel < 1e-3  # millimetre quantisation only
    assert sv.coverage == pytest.approx(planar, abs=1e-3)  # the oracle covers exactly the planar pixels
    assert ev.poses.ate_m < 1e-6 and ev.poses.rotation_median_deg < 1e-6 and ev.poses.pairs == 2
    d = ev.as_dict(config={"x": 1})
    assert d["protocol"] == "scene" and d["config"] == {"x": 1} and len(d["scene_depth"]["per_view"]) == N
    json.dumps(d)  # serialisable as it is


@pytest.mark.parametrize("factor, shrink", [(1.2, 1), (1.2, 2), (0.7, 1)])
def test_single_view_depth_of_a_known_offset_error(folder, factor, shrink):
    """Planes ``factor`` times as far: AbsRel = |factor - 1|, delta1 on the covered pixels 1 within 1.25, else 0;
    the same at half the resolution (ground-truth depth resampled to the predictions)."""
    seq = es.read_sequence_views(folder)
    ev = es.evaluate_sequence(seq, PlaneScale(OraclePredictor.from_frames(seq.used), factor, shrink), EXACT)
    sv = ev.single_view
    assert sv.resolution == (SIZE[0] // shrink, SIZE[1] // shrink)
    tol = 0.002 if shrink == 1 else 0.01
    assert sv.summary.abs_rel == pytest.approx(abs(factor - 1), abs=tol)
    assert sv.summary.delta1_covered == pytest.approx(1.0 if max(factor, 1 / factor) < 1.25 else 0.0, abs=tol)
    # all of that error is the scale: the per-view factor undoes it, and scaled the views agree again
    sc = sv.scale
    assert sc.views == len(sv.frames) and sc.ratio_median == pytest.approx(1 / factor, rel=tol)
    assert sc.ratio_p25 == pytest.approx(1 / factor, rel=tol) and sc.ratio_p75 == pytest.approx(1 / factor, rel=tol)
    assert sc.delta1_scaled == pytest.approx(1.0, abs=tol)
    assert sv.as_dict()["scale"]["delta1_scaled"] == sc.delta1_scaled


def test_depth_scale_separates_the_factor_from_the_shape():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1.0, 4.0, (40, 50))
    gt[:5] = 0  # invalid ground truth is never scored
    pred = gt * 0.8
    pred[:, :10] = 0  # uncovered
    s = em.depth_scale(pred, gt)
    assert s.ratio == pytest.approx(1.25) and s.delta1_scaled == 1.0 and s.covered == 35 * 40
    assert s.pred_median_m == pytest.approx(0.8 * s.gt_median_m)
    bumpy = pred * np.where(rng.random(pred.shape) < 0.3, 1.6, 1.0)  # 30% of the pixels 1.6x off: shape, not scale
    assert em.depth_scale(bumpy, gt).delta1_scaled == pytest.approx(0.7, abs=0.03)
    assert em.depth_scale(np.zeros_like(gt), gt) is None
    with pytest.raises(ValueError, match="one size"):
        em.depth_scale(pred[:3], gt)


def test_depth_slope_tells_a_prediction_that_follows_the_view_from_one_that_does_not():
    def view(true_m, pred_m):
        gt = np.full((8, 8), true_m)
        return em.depth_scale(np.full((8, 8), pred_m), gt)
    true = [1.0, 1.5, 2.0, 3.0, 4.0]
    follows = em.summarize_scale([view(t, 0.9 * t) for t in true])
    constant = em.summarize_scale([view(t, 2.0) for t in true])
    assert follows.depth_slope == pytest.approx(1.0) and follows.ratio_median == pytest.approx(1 / 0.9)
    assert constant.depth_slope == pytest.approx(0.0, abs=1e-9) and constant.delta1_scaled == 1.0
    assert em.summarize_scale([None]).views == 0 and em.summarize_scale([view(2, 2), view(3, 3)]).depth_slope is None


def test_single_view_depth_refuses_mismatched_inputs():
    with pytest.raises(ValueError, match="names"):
        es.single_view_depth([], [np.zeros((2, 2))], [])


# --- the CLI -------------------------------------------------------------------------------------


def test_cli_scene_protocol_on_a_synthetic_folder(folder, tmp_path, capsys):
    out = tmp_path / "out" / "scene.json"
    assert main(["evaluate", "--data", str(folder), "--scene", "--oracle", "--stride", "2", "--json", str(out),
                 "-q"]) == 0
    text = capsys.readouterr().out
    assert "Scene depth" in text and "novel" in text and "Single-view planar depth" in text and "ATE" in text
    assert "Single-view scale" in text and "depth slope" in text
    s = json.loads(out.read_text())
    assert s["protocol"] == "scene" and s["stride"] == 2 and s["views"] == N
    assert s["scene_depth"]["novel"]["delta1"] > 0.9 and s["single_view_depth"]["delta1_covered"] == 1.0
    assert s["config"]["predictor"].startswith("oracle") and s["scene_depth"]["alignment"]["method"] == "views"
    # without --scene the same folder still gets the pair benchmark
    assert main(["evaluate", "--data", str(folder), "--oracle", "--size", "128x96", "--json",
                 str(tmp_path / "pairs.json"), "-q"]) == 0
    assert json.loads((tmp_path / "pairs.json").read_text())["pairs"] == N - 1


def test_cli_depth_only_folder_gets_the_scene_protocol(depth_only, tmp_path, capsys):
    """No planes/: the scene protocol without --scene; a tiny random network end to end."""
    from seqplanes.model import weights
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network

    torch.manual_seed(0)
    weights.save(Network(ModelConfig.tiny()), tmp_path / "tiny.safetensors")
    out = tmp_path / "e.json"
    assert main(["evaluate", "--data", str(depth_only), "--weights", str(tmp_path / "tiny.safetensors"), "--size",
                 "64x64", "--stride", "3", "--align", "centres", "--json", str(out), "-q"]) == 0
    s = json.loads(out.read_text())
    assert s["protocol"] == "scene" and s["frames_used"] == 2 and s["views"] == N
    assert s["single_view_depth"]["resolution"] == [64, 64] and s["config"]["input_size"] == [64, 64]
    assert s["scene_depth"]["alignment"]["method"] == "centres"
    for block in (s["scene_depth"]["used"], s["scene_depth"]["novel"], s["single_view_depth"]):
        assert 0.0 <= block["coverage"] <= 1.0 and 0.0 <= block["delta1"] <= block["coverage"]
    assert s["poses"]["pairs"] == 1
    capsys.readouterr()
    assert main(["evaluate", "--data", str(depth_only), "--oracle", "-q"]) == 2
    assert "--oracle needs a synthetic sequence" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--scene", "--pairs", "3"], "--pairs belong to the pair benchmark"),
    (["--scene", "--stride", "0"], "--stride must be a positive integer"),
    (["--stride", "2"], "--stride belong to the scene protocol"),
    (["--align", "centres"], "--align belong to the scene protocol"),
])
def test_cli_scene_protocol_bad_arguments_exit_2(folder, extra, message, capsys):
    assert main(["evaluate", "--data", str(folder), "--oracle", *extra, "-q"]) == 2
    assert message in capsys.readouterr().err


def test_cli_checks_the_json_path_before_any_work(tmp_path, capsys):
    # a folder as --json is refused before the (here missing) data is even looked at
    assert main(["evaluate", "--data", str(tmp_path / "missing"), "--scene", "--oracle", "--json",
                 str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert main(["evaluate", "--data", str(tmp_path / "missing"), "--scene", "--oracle", "-q"]) == 2
    assert "does not exist" in capsys.readouterr().err
