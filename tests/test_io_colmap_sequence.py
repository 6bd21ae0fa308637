"""COLMAP sequence check: our poses exported as a COLMAP model read back exactly; COLMAP (fixed K) registers a
small textured synthetic sequence with small rotation error (compared by eval.trajectory); Sim(3) alignment."""

import numpy as np
import pytest
from _io_helpers import room

from seqplanes import geometry
from seqplanes.errors import InputError
from seqplanes.eval.trajectory import colmap_report
from seqplanes.io import colmap


def _random_pose(rng, scale=1.0):
    return geometry.make_pose(geometry.so3_exp(rng.normal(size=3)), rng.normal(size=3) * scale)


@pytest.mark.parametrize("text", [False, True])
def test_export_round_trip(tmp_path, text):
    import pycolmap

    scene, _ = room(n_frames=4)
    out = colmap.write_colmap_model(scene, tmp_path / "model", text=text)
    suffix = "txt" if text else "bin"
    assert (out / f"cameras.{suffix}").is_file() and (out / f"images.{suffix}").is_file()
    rec = pycolmap.Reconstruction(str(out))
    assert rec.num_images() == 4 and rec.num_cameras() == 1
    cam = rec.cameras[1]
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (scene.width, scene.height)
    np.testing.assert_allclose(cam.calibration_matrix(), scene.K, atol=1e-12)
    back = colmap.read_sequence_model(out, scene.names)
    assert back.registered.all()
    np.testing.assert_allclose(back.world_from_cam, scene.world_from_cam, atol=1e-9)


def test_export_refuses_a_non_empty_folder(tmp_path):
    scene, _ = room(n_frames=2)
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "keep.txt").write_text("user data")
    with pytest.raises(InputError, match="not an empty folder"):
        colmap.write_colmap_model(scene, tmp_path / "model")
    assert (tmp_path / "model" / "keep.txt").read_text() == "user data"


def test_colmap_registers_a_textured_synthetic_sequence(tmp_path):
    scene, frames = room(n_frames=6, width=256, height=192, textured=True)
    sfm = colmap.run_sequence_sfm(frames, tmp_path / "work")
    assert sfm.num_registered == 6 and sfm.unregistered == ()
    # intrinsics held fixed: exactly ours
    np.testing.assert_allclose(sfm.camera_params, [scene.K[0, 0], scene.K[1, 1], scene.K[0, 2], scene.K[1, 2]])
    report = colmap_report(scene, sfm)
    gt = report["vs_gt"]
    assert gt["frames"] == 6 and gt["pairs"] == 5
    assert gt["rel_rot_deg_max"] < 0.5 and gt["abs_rot_deg_median"] < 0.5 and gt["rel_tdir_deg_median"] < 2.0
    # GT centres span 1.6 m; after Sim(3) alignment COLMAP's are within a centimetre
    assert gt["ate"] < 0.01
    # our scene is exact here, so COLMAP vs ours equals COLMAP vs GT
    assert abs(report["vs_ours"]["ate"] - gt["ate"]) < 1e-6
    # the model it wrote reads back through --colmap-model
    again = colmap.read_sequence_model(tmp_path / "work" / "sparse", scene.names)
    assert again.num_registered == 6
    np.testing.assert_allclose(again.world_from_cam, sfm.world_from_cam, atol=1e-6)


def test_unregistered_frames_are_reported(tmp_path):
    scene, _ = room(n_frames=3)
    out = colmap.write_colmap_model(scene, tmp_path / "model")
    sfm = colmap.read_sequence_model(out, scene.names + ("extra.png",))
    assert sfm.unregistered == ("extra.png",) and sfm.num_registered == 3
    assert np.isnan(sfm.world_from_cam[3]).all()


@pytest.mark.parametrize("make, needle", [
    (lambda d: d / "absent", "does not exist"),
    (lambda d: (d / "empty").mkdir() or d / "empty", "holds no COLMAP model"),
])
def test_bad_model_folder(tmp_path, make, needle):
    with pytest.raises(InputError, match=needle):
        colmap.read_sequence_model(make(tmp_path), ("a.png",))


def test_model_of_other_images_is_an_error(tmp_path):
    scene, _ = room(n_frames=2)
    out = colmap.write_colmap_model(scene, tmp_path / "model")
    with pytest.raises(InputError, match="none of the input frames"):
        colmap.read_sequence_model(out, ("other.png",))


def test_align_sim3_poses_fixes_the_roll_of_collinear_centres():
    rng = np.random.default_rng(5)
    # centres on a line (x axis), rotations varied: the centres alone leave the roll about x free
    ref = np.stack([geometry.make_pose(geometry.so3_exp(rng.normal(size=3) * 0.3), [i * 0.5, 0, 0]) for i in range(5)])
    s, R, t = 0.7, geometry.so3_exp(np.array([0.4, -0.2, 1.1])), np.array([1.0, 2.0, 3.0])
    est = geometry.apply_sim3_to_poses(s, R, t, ref)
    s2, R2, t2 = geometry.align_sim3_poses(est, ref)
    aligned = geometry.apply_sim3_to_poses(s2, R2, t2, est)
    np.testing.assert_allclose(aligned, ref, atol=1e-9)
    # and with well-spread centres it is Umeyama's answer
    ref2 = np.stack([_random_pose(rng) for _ in range(5)])
    est2 = geometry.apply_sim3_to_poses(s, R, t, ref2)
    np.testing.assert_allclose(geometry.apply_sim3_to_poses(*geometry.align_sim3_poses(est2, ref2), est2), ref2,
                               atol=1e-9)


def test_colmap_runs_of_other_seeds_agree_on_a_textured_sequence(tmp_path):
    scene, frames = room(n_frames=6, width=256, height=192, textured=True)
    sfm = colmap.run_sequence_sfm(frames, tmp_path / "work", more_seeds=(1, 2))
    assert sfm.seed == 0 and [r.seed for r in sfm.other_runs] == [1, 2]
    assert all(r.num_registered == 6 for r in sfm.other_runs)
    assert (tmp_path / "work" / "sparse_seed2").is_dir()
    assert "colmap_mapping_other_seeds" in sfm.timings and "colmap_features" in sfm.timings
    report = colmap_report(scene, sfm)
    assert [r["seed"] for r in report["runs"]] == [0, 1, 2]
    assert report["consistent"] and report["runs_disagreement"] < 0.01
    assert all(r["ate_vs_gt"] < 0.01 for r in report["runs"])
    assert report["vs_gt"]["ate"] < 0.01


def _sfm(world_from_cam, seed, reprojection_px=float("nan")):
    n = len(world_from_cam)
    return colmap.SequenceSfM(names=tuple(f"{i}.png" for i in range(n)), world_from_cam=world_from_cam,
                              registered=np.isfinite(world_from_cam).all(axis=(1, 2)), camera_params=(),
                              num_points=0 if np.isnan(reprojection_px) else 100,
                              mean_reprojection_error_px=reprojection_px, num_models=1, timings={}, seed=seed)


def _walk(n=12, seed=0):
    rng = np.random.default_rng(seed)
    centres = np.cumsum(rng.normal(scale=0.1, size=(n, 3)) + [0.1, 0, 0], axis=0)
    return np.stack([geometry.make_pose(geometry.so3_exp(rng.normal(scale=0.05, size=3)), c) for c in centres])


def test_colmap_report_flags_runs_that_disagree():
    from dataclasses import replace

    scene, _ = room(n_frames=2)
    W = _walk()
    scene = replace(scene, names=tuple(f"{i}.png" for i in range(len(W))), world_from_cam=W, gt_world_from_cam=W)
    similar = geometry.make_pose(geometry.so3_exp(np.array([0.3, -0.2, 0.1])), np.array([1.0, 2.0, 3.0]))
    moved = similar @ W  # the same trajectory in another world frame, scaled below
    moved[:, :3, 3] *= 2.5
    broken = W.copy()
    broken[6:, :3, 3] = W[6, :3, 3] + 4.0 * (W[6:, :3, 3] - W[6, :3, 3])  # the scale jumps halfway
    good = colmap_report(scene, replace(_sfm(moved, 0), other_runs=(_sfm(W, 1),)))
    assert good["consistent"] and good["runs_disagreement"] < 1e-6
    bad = colmap_report(scene, replace(_sfm(broken, 0, 0.56), other_runs=(_sfm(moved, 1, 0.45), _sfm(W, 2, 0.46))))
    assert not bad["consistent"] and bad["runs_disagreement"] > 0.2
    assert bad["seed"] == 1  # the broken run, the first one here, fits the matches worse
    assert bad["vs_gt"]["ate"] < 1e-6
    assert [r["seed"] for r in bad["runs"]] == [0, 1, 2] and bad["runs"][0]["ate_vs_gt"] > 0.05
    assert [r["mean_reprojection_error_px"] for r in bad["runs"]] == [0.56, 0.45, 0.46]


def test_colmap_report_shows_the_good_run_where_two_broken_runs_agree():
    """The first 60 HoloLens frames: seeds 1 and 2 break alike (0.87 m against the ground truth, 0.56 px), seed 0
    does not (0.025 m, 0.45 px). The two broken runs are the most like each other; the reprojection error picks seed
    0, and the disagreement still warns."""
    from dataclasses import replace

    scene, _ = room(n_frames=2)
    W = _walk()
    scene = replace(scene, names=tuple(f"{i}.png" for i in range(len(W))), world_from_cam=W, gt_world_from_cam=W)
    broken = W.copy()
    broken[6:, :3, 3] = W[6, :3, 3] + 4.0 * (W[6:, :3, 3] - W[6, :3, 3])
    alike = broken.copy()
    alike[:, :3, 3] += 1e-4
    report = colmap_report(scene, replace(_sfm(broken, 0, 0.557), other_runs=(_sfm(W, 1, 0.451),
                                                                            _sfm(alike, 2, 0.559))))
    assert report["seed"] == 1 and report["vs_gt"]["ate"] < 1e-6 and not report["consistent"]
    # a run that registered fewer frames is not shown, however well it fits what it has
    fewer = W.copy()
    fewer[:2] = np.nan
    report = colmap_report(scene, replace(_sfm(broken, 0, 0.557), other_runs=(_sfm(fewer, 1, 0.3),)))
    assert report["seed"] == 0


def test_run_disagreement_needs_three_common_frames():
    from seqplanes.eval.trajectory import run_disagreement

    W = _walk()
    assert run_disagreement(W, W) < 1e-9
    few = np.full_like(W, np.nan)
    few[:2] = W[:2]
    assert run_disagreement(few, W) == float("inf")


def test_colmap_runs_line_warns_when_the_runs_disagree():
    from seqplanes.cli import _colmap_runs_line

    col = {"seed": 2, "runs_disagreement": 0.31, "consistent": False,
           "runs": [{"seed": 0, "registered": 9, "ate_vs_ours": 0.9},
                    {"seed": 1, "registered": 9, "ate_vs_ours": 0.02, "mean_reprojection_error_px": 0.451},
                    {"seed": 2, "registered": 9, "ate_vs_ours": 0.2}]}
    text = _colmap_runs_line(col)
    assert "seeds 0, 1, 2" in text and "seed 2 is shown" in text and "31.0%" in text
    assert "no reliable reference" in text and "seed 1 0.02 (0.45 px)" in text and "seed 0 0.9," in text
    assert "warning" not in _colmap_runs_line(col | {"consistent": True, "runs_disagreement": 0.01})
    assert "too few posed frames" in _colmap_runs_line(col | {"runs_disagreement": None})
    assert "under 0.1%" in _colmap_runs_line(col | {"consistent": True, "runs_disagreement": 0.0004})
    nothing = [dict(r, registered=0, ate_vs_ours=float("nan")) for r in col["runs"]]
    assert _colmap_runs_line(col | {"runs": nothing, "runs_disagreement": None}) == (
        "  COLMAP's mapper with seeds 0, 1, 2: no run posed 3 frames or more")


def test_colmap_report_with_a_run_that_posed_nothing():
    import json
    from dataclasses import replace

    scene, _ = room(n_frames=2)
    W = _walk()
    scene = replace(scene, names=tuple(f"{i}.png" for i in range(len(W))), world_from_cam=W, gt_world_from_cam=None)
    report = colmap_report(scene, replace(_sfm(W, 0), other_runs=(_sfm(np.full_like(W, np.nan), 1), _sfm(W, 2))))
    assert report["seed"] in (0, 2) and not report["consistent"] and report["runs_disagreement"] is None
    assert report["runs"][1]["registered"] == 0
    json.dumps(report, allow_nan=True)  # scene.json takes it (no infinity)
    assert "Infinity" not in json.dumps(report)


def test_match_database_is_written_once(tmp_path):
    import pycolmap

    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    xy = np.random.default_rng(0).uniform(0, 200, (40, 2))
    path = tmp_path / "database.db"
    colmap.write_match_database(path, K, (320, 240), ("a.png", "b.png", "c.png"),
                                {(0, 1): (xy, xy + 1), (1, 2): (xy + 1, xy + 2)})
    db = pycolmap.Database.open(str(path))
    try:
        assert db.num_images() == 3 and db.num_verified_image_pairs() == 2
        assert db.num_keypoints_for_image(2) == 40  # frame b's keypoints: the pixels both its pairs use, once
        np.testing.assert_allclose(db.read_keypoints(2)[:, :2], xy + 1, atol=1e-4)
    finally:
        db.close()
    with pytest.raises(ValueError, match="exists"):
        colmap.write_match_database(path, K, (320, 240), ("a.png",), {})
