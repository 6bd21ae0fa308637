"""Errors of a trajectory: the one place every pose error that users, tests and benchmarks see is computed.

:func:`compare_trajectories` (the ATE: RMSE of the camera centres after the Sim(3) alignment of
:func:`seqplanes.geometry.align_sim3_poses`; the rotation error after it and the errors of each adjacent pair:
scene.json ``info.pose_errors``, ``evaluate --scene``, the benchmarks) and :func:`colmap_report` (COLMAP's trajectory
against ours and against the ground truth: ``info.colmap``).
"""

from __future__ import annotations

import numpy as np

from seqplanes import geometry as g
from seqplanes.io.colmap import SequenceSfM
from seqplanes.types import Scene


def compare_trajectories(est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray, *,
                         metric: bool = True) -> dict | None:
    """Errors of a trajectory ``est`` against ``ref`` (``[n, 4, 4]`` each, NaN rows = frame missing).

    * ``ate``: RMSE of camera centres after the Sim(3) alignment of ``est`` onto ``ref``
      (:func:`seqplanes.geometry.align_sim3_poses`, rotation-aware for near-collinear centres), in ``ref``'s units;
      ``abs_rot_deg_median``: median rotation error after that alignment.
    * per adjacent pair (i, i+1) with both present: relative rotation error (deg), translation-direction error
      (deg, scale-free), and translation error in ``ref``'s units: ``est``'s own scale if ``metric``, else after
      the alignment's scale (for COLMAP, whose scale is arbitrary).

    Returns None when fewer than 2 frames are present in both.
    """
    est = np.asarray(est_world_from_cam, dtype=np.float64)
    ref = np.asarray(ref_world_from_cam, dtype=np.float64)
    if est.shape != ref.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise ValueError(f"compare_trajectories needs two [n, 4, 4] arrays, got {est.shape} and {ref.shape}")
    ok = np.all(np.isfinite(est), axis=(1, 2)) & np.all(np.isfinite(ref), axis=(1, 2))
    if ok.sum() < 2:
        return None
    s, R, t = g.align_sim3_poses(est[ok], ref[ok])
    aligned = g.apply_sim3_to_poses(s, R, t, est[ok])
    centre_err = np.linalg.norm(aligned[:, :3, 3] - ref[ok][:, :3, 3], axis=1)
    abs_rot = g.rotation_error_deg(aligned[:, :3, :3], ref[ok][:, :3, :3])
    scale = 1.0 if metric else s
    rot, tdir, tm = [], [], []
    for i in np.flatnonzero(ok[:-1] & ok[1:]):
        e = g.relative_pose(est[i], est[i + 1])
        r = g.relative_pose(ref[i], ref[i + 1])
        rot.append(float(g.rotation_error_deg(e[:3, :3], r[:3, :3])))
        tdir.append(float(g.translation_angle_error_deg(e[:3, 3], r[:3, 3])))
        tm.append(float(np.linalg.norm(scale * e[:3, 3] - r[:3, 3])))

    def med(v):
        v = np.asarray(v, dtype=np.float64)
        v = v[np.isfinite(v)]
        return float(np.median(v)) if len(v) else float("nan")

    return {
        "frames": int(ok.sum()),
        "pairs": len(rot),
        "ate": float(np.sqrt(np.mean(centre_err**2))),
        "sim3_scale": float(s),
        "abs_rot_deg_median": float(np.median(abs_rot)),
        "rel_rot_deg_median": med(rot),
        "rel_rot_deg_max": float(np.max(rot)) if rot else float("nan"),
        "rel_tdir_deg_median": med(tdir),
        "rel_t_median": med(tm),
        "rel_rot_deg": rot,
        "rel_tdir_deg": tdir,
    }


def colmap_report(scene: Scene, sfm: SequenceSfM) -> dict:
    """COLMAP against ground truth (when the scene has it) and against our poses, plus what it registered."""
    report = {
        "registered": sfm.num_registered,
        "frames": len(sfm.names),
        "unregistered": list(sfm.unregistered),
        "num_points": sfm.num_points,
        "mean_reprojection_error_px": sfm.mean_reprojection_error_px,
        "num_models": sfm.num_models,
        "camera_params": list(sfm.camera_params),
        "timings": dict(sfm.timings),
        "vs_ours": compare_trajectories(sfm.world_from_cam, scene.world_from_cam, metric=False),
    }
    if sfm.model_dir:
        report["model_dir"] = sfm.model_dir
    if scene.gt_world_from_cam is not None:
        report["vs_gt"] = compare_trajectories(sfm.world_from_cam, scene.gt_world_from_cam, metric=False)
    return report
