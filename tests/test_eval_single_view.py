"""Single-view evaluation (PlaneRecTR's ScanNetv1 protocol) on a tiny split in PlaneRecTR's layout: the ground truth
scores perfectly through the library and the CLI, and a known plane offset error lowers depth recall where it must."""

import dataclasses
import json

import numpy as np
import pytest
from _datasets_fixtures import SCANNETV1_K640, render_room, write_scannetv1

from seqplanes import geometry as g
from seqplanes.cli import main
from seqplanes.datasets import build_dataset
from seqplanes.datasets import conventions as conv
from seqplanes.errors import InputError
from seqplanes.eval import benchmark as eb
from seqplanes.eval import metrics as em
from seqplanes.predictors.ground_truth import GroundTruthPredictor

W, H = 64, 48
ANNOTATED = {1, 3, 4, 5, 6}  # the ceiling (2) is non-plane (label 20) in the files
FRAME_IDS = [f"scene0000_00_frame-{i:06d}" for i in range(3)]


@pytest.fixture
def v1root(tmp_path):
    K = conv.scannetv1_intrinsics(SCANNETV1_K640, W, H)
    poses = [g.make_pose(g.so3_exp(np.array([0.05, 0.35, 0.02])), [0.3, 0.1, -0.5]),
             g.make_pose(g.so3_exp(np.array([0.3, -1.2, 0.0])), [-0.4, 0.2, 0.9]),
             g.make_pose(g.so3_exp(np.array([-0.2, 2.4, 0.1])), [0.1, -0.1, 0.3])]
    root = tmp_path / "scannetv1"  # a sub-folder: the CLI refuses outputs inside a folder it reads
    write_scannetv1(root, "val", [render_room(P, K, H, W) for P in poses], ANNOTATED)
    return root


def _frames(root, max_frames=None):
    return eb.DatasetFrames(build_dataset("scannetv1", root, "test"), max_frames)


def _assert_perfect(summary, n_frames):
    assert summary["frames"] == n_frames
    assert all(summary[k] is None for k in ("pose", "ap", "correspondence", "colmap"))
    s = summary["segmentation"]
    assert s["frames"] == n_frames
    assert s["vi"] == pytest.approx(0.0, abs=1e-9) and s["ri"] == pytest.approx(1.0) and s["sc"] == pytest.approx(1.0)
    for key in ("per_pixel_depth", "per_plane_depth", "per_pixel_normal", "per_plane_normal"):
        np.testing.assert_allclose(summary["recall"][key], 1.0, err_msg=key)
    p = summary["plane_params"]
    assert p["frames"] == n_frames
    assert p["normal_error_deg"] == pytest.approx(0.0, abs=1e-4)
    assert p["offset_error_mm"] == pytest.approx(0.0, abs=1e-3)


def test_library_oracle_scores_perfectly(v1root):
    frames = _frames(v1root)
    assert len(frames) == 3 and frames[1].name == FRAME_IDS[1]
    # the ground truth of the files: planes 0 .. P-1 of the npz, label 20 (the ceiling) outside the planar region
    gt = frames[0].gt
    assert gt.segmentation.shape == (H, W) and gt.num_planes == len(np.unique(gt.segmentation[gt.segmentation >= 0]))
    summary = eb.evaluate_frames(GroundTruthPredictor(frames=frames), frames).summary()
    _assert_perfect(summary, 3)
    assert [r["name"] for r in summary["per_frame"]] == FRAME_IDS
    assert all(r["planes"] == r["gt_planes"] > 0 and r["vi"] == 0.0 for r in summary["per_frame"])
    assert summary["timing"]["predictor_s_per_frame"] >= 0.0


def test_jobs_evaluate_frames_is_what_the_cli_runs(v1root):
    """``jobs.evaluate_frames``: the single-view protocol as a library call (it was orchestrated in cli.py)."""
    from seqplanes import jobs

    summary = jobs.evaluate_frames("scannetv1", v1root, "test", max_frames=2, oracle=True, config={"run": 1})
    _assert_perfect(summary, 2)
    assert summary["config"] == {"predictor": "oracle (ground truth)", "run": 1, "dataset": "scannetv1",
                                 "root": str(v1root), "split": "test", "protocol": "single-view"}
    with pytest.raises(InputError, match="`root`"):
        jobs.evaluate_frames("scannetv1", None)
    with pytest.raises(InputError, match="pair split"):
        jobs.evaluate_frames("mp3d", v1root)


class OffsetShift:
    """The ground truth with every plane offset ``d`` moved by ``delta`` metres (normals and masks exact)."""

    def __init__(self, frames, delta: float):
        self.gt = GroundTruthPredictor(frames=frames)
        self.delta = delta

    def encode(self, index, image, K):
        planes, enc = self.gt.encode(index, image, K)
        offsets = planes.offsets + self.delta
        depth = em.planar_depth_map(planes.segmentation, g.plane_to_param(planes.normals, offsets), planes.K)
        return dataclasses.replace(planes, offsets=offsets, depth=depth.astype(np.float32), areas=None), enc


def test_offset_error_lowers_depth_recall_at_the_expected_thresholds(v1root):
    delta = 0.15
    frames = _frames(v1root)
    summary = eb.evaluate_frames(OffsetShift(frames, delta), frames).summary()
    # depth scales with the offset (z = d / (n . ray)): plane m's mean depth error is delta / d_m * mean(z_gt),
    # taken here from the files' own planar depth
    errors, pixel_recall = [], np.zeros(len(em.DEPTH_RECALL_THRESHOLDS_M))
    for f in frames:
        gt = f.gt
        err = np.array([delta / gt.offsets[m] * gt.depth[gt.segmentation == m].mean() for m in range(gt.num_planes)])
        area = np.array([(gt.segmentation == m).sum() for m in range(gt.num_planes)])
        errors.append(err)
        t = np.array(em.DEPTH_RECALL_THRESHOLDS_M)[:, None]
        pixel_recall += ((err[None] <= t) * area).sum(1) / area.sum()
    errors = np.concatenate(errors)
    # the fixture spans the thresholds (errors 0.14 .. 0.46 m): every plane misses the paper's 0.10 m, every plane
    # is within 0.60 m, and recall climbs in between
    assert len(errors) == 7 and errors.min() > 0.10 and errors.max() < 0.60
    thresholds = np.array(summary["recall"]["depth_thresholds_m"])
    assert np.abs(errors[None] - thresholds[:, None]).min() > 1e-4  # no plane sits on a threshold
    expected_plane = (errors[None] <= thresholds[:, None]).mean(1)
    np.testing.assert_allclose(summary["recall"]["per_plane_depth"], expected_plane, atol=1e-12)
    np.testing.assert_allclose(summary["recall"]["per_pixel_depth"], pixel_recall / len(frames), atol=1e-9)
    plane_curve = summary["recall"]["per_plane_depth"]
    assert plane_curve[1] == 0.0 and plane_curve[-1] == 1.0 and len(set(plane_curve)) >= 4
    # normals, masks and segmentation are untouched; the offset error is exactly delta
    np.testing.assert_allclose(summary["recall"]["per_plane_normal"], 1.0)
    assert summary["segmentation"]["vi"] == pytest.approx(0.0, abs=1e-9)
    assert summary["plane_params"]["offset_error_mm"] == pytest.approx(1000.0 * delta, abs=1e-3)
    assert summary["plane_params"]["normal_error_deg"] == pytest.approx(0.0, abs=1e-4)


def test_cli_oracle_is_perfect_and_prints_the_single_view_tables(v1root, tmp_path, capsys):
    out = tmp_path / "eval.json"
    rc = main(["evaluate", "--dataset", "scannetv1", "--root", str(v1root), "--oracle", "--json", str(out),
               "--plots", str(tmp_path / "plots"), "-q"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "VI (lower)" in text and "@0.10m" in text and "Offset(mm)" in text
    assert "Relative camera pose" not in text and "Average precision" not in text and "3 frames" in text
    summary = json.loads(out.read_text())
    _assert_perfect(summary, 3)
    assert summary["config"] | {"root": None} == {"predictor": "oracle (ground truth)", "size": [256, 192],
                                                  "dataset": "scannetv1", "root": None, "split": "test",
                                                  "protocol": "single-view"}
    assert (tmp_path / "plots" / "depth_recall.png").is_file()
    assert main(["evaluate", "--dataset", "scannetv1", "--root", str(v1root), "--oracle", "--frames", "2",
                 "--json", str(out), "-q"]) == 0
    assert json.loads(out.read_text())["frames"] == 2


@pytest.mark.parametrize("argv, message", [
    (["--pairs", "2"], "--frames N, not --pairs"),
    (["--colmap"], "two-view peer"),
    (["--frames", "0"], "--frames must be positive"),
    (["--split", "train"], "scannetv1_plane_len<N>_train.json"),
])
def test_cli_single_view_errors(v1root, argv, message, capsys):
    assert main(["evaluate", "--dataset", "scannetv1", "--root", str(v1root), "--oracle", "-q", *argv]) == 2
    assert message in capsys.readouterr().err


def test_cli_frames_needs_a_single_view_split(capsys):
    assert main(["evaluate", "--oracle", "--frames", "3", "-q"]) == 2
    assert "--dataset scannetv1" in capsys.readouterr().err


def test_cli_network_on_frames_resamples_to_the_ground_truth(v1root, tmp_path, one_thread):
    """A tiny random network at another input size (64 x 64 against 64 x 48 ground truth): every number is in range."""
    import torch

    from seqplanes.model import weights
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network

    torch.manual_seed(0)
    weights.save(Network(ModelConfig.tiny()), tmp_path / "tiny.safetensors")
    out = tmp_path / "e.json"
    assert main(["evaluate", "--dataset", "scannetv1", "--root", str(v1root), "--weights",
                 str(tmp_path / "tiny.safetensors"), "--size", "64x64", "--json", str(out), "-q"]) == 0
    s = json.loads(out.read_text())
    assert s["frames"] == 3 and s["config"]["size"] == [64, 64] and s["timing"]["predictor_s_per_frame"] > 0
    assert s["segmentation"]["frames"] == 3 and s["segmentation"]["vi"] >= 0.0
    assert 0.0 <= s["segmentation"]["ri"] <= 1.0 and 0.0 <= s["segmentation"]["sc"] <= 1.0
    for key in ("per_pixel_depth", "per_plane_depth", "per_pixel_normal", "per_plane_normal"):
        curve = np.array(s["recall"][key])
        assert curve.shape == (12,) and (curve >= 0).all() and (curve <= 1).all() and (np.diff(curve) >= 0).all()
