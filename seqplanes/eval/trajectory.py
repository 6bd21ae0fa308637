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


# COLMAP's runs with different seeds agree on a working input to ~1% of the path (HoloLens windows: 0.018-0.020 m
# against the ground truth over ~1 m of path); a broken run is off by tens of percent (0.2-0.9 m)
RUNS_AGREE = 0.05


def run_disagreement(a: np.ndarray, b: np.ndarray) -> float:
    """How far trajectory ``a [n, 4, 4]`` is from ``b`` (NaN rows: frame missing) as a share of ``b``'s size: the
    ATE of ``a`` aligned onto ``b`` (Sim(3)) over the RMS distance of ``b``'s camera centres from their centroid, on
    the frames both have; inf with fewer than 3 of them (or a trajectory that does not move)."""
    both = np.isfinite(a).all(axis=(1, 2)) & np.isfinite(b).all(axis=(1, 2))
    if both.sum() < 3:
        return float("inf")
    centres = b[both, :3, 3]
    size = float(np.sqrt(np.mean(np.sum((centres - centres.mean(axis=0)) ** 2, axis=1))))
    errors = compare_trajectories(a, b, metric=False)
    return float(errors["ate"] / size) if size > 0 else float("inf")


def _run_report(scene: Scene, sfm: SequenceSfM) -> dict:
    """One COLMAP run against ours and against the ground truth (when the scene has it)."""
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


def best_run(runs) -> int:
    """Which of COLMAP's runs on one set of features and matches (``SequenceSfM``s of other seeds) to report: of
    those that registered the most frames, the one of the lowest mean reprojection error (ties: the first).

    The runs fit the same observations, so the error compares their minima of one cost: a run whose scale jumps or
    whose path folds fits them worse. On the HoloLens inputs (5 seeds each, docs/architecture.md, "Which of COLMAP's
    runs") the broken runs had 0.56 px against 0.45 px and 0.67 px against 0.54 px with every frame registered, and
    two broken runs of three agree with each other, so the run most like the others can be a broken one."""
    most = max(r.num_registered for r in runs)
    errors = [r.mean_reprojection_error_px if r.num_registered == most and np.isfinite(r.mean_reprojection_error_px)
              else np.inf for r in runs]
    return int(np.argmin(errors))  # all inf (no points): the first


def colmap_report(scene: Scene, sfm: SequenceSfM) -> dict:
    """COLMAP against ground truth (when the scene has it) and against our poses, plus what it registered.

    With runs of other seeds (``sfm.other_runs``) the report is of :func:`best_run`'s run, with ``seed`` (its seed),
    ``runs`` (each run's seed, frames registered, mean reprojection error, ATE against ours and the ground truth),
    ``runs_disagreement`` (the largest disagreement of the reported run with another, :func:`run_disagreement` both
    ways; None where a run shares fewer than 3 posed frames with it) and ``consistent`` (that disagreement at most
    ``RUNS_AGREE``: where it is not, COLMAP is no reliable reference on these frames)."""
    runs = (sfm, *sfm.other_runs)
    if len(runs) == 1:
        return _run_report(scene, sfm) | ({"seed": sfm.seed} if sfm.seed is not None else {})
    chosen = best_run(runs)
    report = _run_report(scene, runs[chosen])
    report["timings"] = dict(sfm.timings)  # the whole job's: features, matching and every mapping
    d = [0.5 * (run_disagreement(runs[chosen].world_from_cam, r.world_from_cam)
                + run_disagreement(r.world_from_cam, runs[chosen].world_from_cam))
         for i, r in enumerate(runs) if i != chosen]
    spread = float(max(d))  # inf: a run posed fewer than 3 of the frames it did
    report |= {"seed": runs[chosen].seed, "runs_disagreement": spread if np.isfinite(spread) else None,
               "consistent": bool(spread <= RUNS_AGREE), "runs": [_run_summary(scene, r) for r in runs]}
    return report


def _run_summary(scene: Scene, sfm: SequenceSfM) -> dict:
    """A run's seed, frames registered and ATE against ours (and the ground truth) for ``colmap_report``'s ``runs``."""
    def ate(reference: np.ndarray) -> float:
        errors = compare_trajectories(sfm.world_from_cam, reference, metric=False)
        return float(errors["ate"]) if errors else float("nan")

    out = {"seed": sfm.seed, "registered": sfm.num_registered,
           "mean_reprojection_error_px": sfm.mean_reprojection_error_px, "ate_vs_ours": ate(scene.world_from_cam)}
    return out | ({"ate_vs_gt": ate(scene.gt_world_from_cam)} if scene.gt_world_from_cam is not None else {})
