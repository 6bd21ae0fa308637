"""COLMAP's bundle adjustment (Ceres) of cameras and points against their observations, for ``fusion/bundle.py``.

Conventions as in ``colmap_runtime``: one ``PINHOLE`` camera of ``K`` fixed (or one focal length refined), poses
``cam_from_world``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seqplanes.colmap_runtime import import_pycolmap, pinhole_camera


@dataclass(frozen=True)
class CeresBundle:
    """What :func:`ceres_bundle_adjust` returns: the refined poses and points, and how the solve ended."""

    cam_from_world: np.ndarray  # [n, 4, 4]
    points: np.ndarray  # [P, 3] world
    usable: bool  # Ceres' verdict on the solution
    iterations_report: str  # Ceres' one-line report
    K: np.ndarray  # [3, 3] the intrinsics of the solution: the input's, or with the focal length refined


def ceres_bundle_adjust(K: np.ndarray, cam_from_world: np.ndarray, points: np.ndarray, frame: np.ndarray,
                        point: np.ndarray, xy: np.ndarray, *, loss_scale_px: float = 1.0, max_iterations: int = 100,
                        function_tolerance: float = 0.0, gauge: str = "next", num_threads: int = 1,
                        refine_focal: bool = False) -> CeresBundle:
    """COLMAP's bundle adjustment (Ceres, robust soft-L1 loss of scale ``loss_scale_px``) of the cameras
    ``cam_from_world [n, 4, 4]`` and points ``[P, 3]`` against the observations (point ``point[o]`` seen in frame
    ``frame[o]`` at pixel ``xy[o]``), ``K`` fixed (one ``PINHOLE`` camera), or with ``refine_focal`` one focal
    length shared by both axes refined (a ``SIMPLE_PINHOLE`` camera from the mean of ``K``'s two, principal point
    held); frames without observations are left as they are. The gauge is COLMAP's ``TWO_CAMS_FROM_WORLD`` (one
    camera and one coordinate of a second camera's position held): the caller brings the result to its own frame and
    scale. COLMAP holds the camera of the lowest image id and the next one by id; with ``gauge`` "farthest" the ids
    are given so that these are the first observed frame and the observed frame farthest from it
    (:func:`gauge_order`; "next": the frames' order): the next frame of a video is often a centimetre away, and a
    scale held by that baseline leaves the solve drifting along it."""
    pycolmap = import_pycolmap()

    K = np.asarray(K, np.float64)
    n = len(cam_from_world)
    rec = pycolmap.Reconstruction()
    size = max(1, round(2 * K[0, 2])), max(1, round(2 * K[1, 2]))
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=size[0], height=size[1],
                             params=[0.5 * (K[0, 0] + K[1, 1]), K[0, 2], K[1, 2]]) if refine_focal \
        else pinhole_camera(K, *size)
    camera.camera_id = 1
    rec.add_camera_with_trivial_rig(camera)
    frame, point, xy = np.asarray(frame, np.int64), np.asarray(point, np.int64), np.asarray(xy, np.float64)
    order = np.argsort(frame, kind="stable")
    counts = np.bincount(frame, minlength=n)
    starts = np.cumsum(counts) - counts
    index_in_frame = np.empty(len(frame), np.int64)
    index_in_frame[order] = np.arange(len(frame)) - np.repeat(starts, counts)
    observed = np.flatnonzero(counts)
    ordered = gauge_order(cam_from_world, observed) if gauge == "farthest" else observed
    image_id = dict(zip(ordered.tolist(), range(1, len(observed) + 1)))
    for i in observed:
        image = pycolmap.Image(name=str(i), keypoints=xy[order[starts[i]:starts[i] + counts[i]]], camera_id=1,
                               image_id=image_id[int(i)])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.asarray(cam_from_world[i], np.float64)[:3, :4]))
    by_point = np.argsort(point, kind="stable")
    pcounts = np.bincount(point, minlength=len(points))
    pstarts = np.cumsum(pcounts) - pcounts
    ids = []
    for p in range(len(points)):
        obs = by_point[pstarts[p]:pstarts[p] + pcounts[p]]
        track = pycolmap.Track()
        track.add_elements([pycolmap.TrackElement(image_id[int(frame[o])], int(index_in_frame[o])) for o in obs])
        ids.append(rec.add_point3D(np.asarray(points[p], np.float64), track))
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = bool(refine_focal)
    options.refine_principal_point = options.refine_extra_params = False
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
    options.ceres.loss_function_scale = float(loss_scale_px)
    options.ceres.solver_options.max_num_iterations = int(max_iterations)
    options.ceres.solver_options.function_tolerance = float(function_tolerance)
    options.ceres.solver_options.num_threads = int(num_threads)
    config = pycolmap.BundleAdjustmentConfig()
    for i in observed:
        config.add_image(image_id[int(i)])
    if not refine_focal:
        config.set_constant_cam_intrinsics(1)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    summary = pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    out = np.array(cam_from_world, np.float64, copy=True)
    for i in observed:
        out[i, :3, :4] = rec.image(image_id[int(i)]).cam_from_world().matrix()
    X = np.array([rec.point3D(pid).xyz for pid in ids], np.float64).reshape(-1, 3)
    K_out = K.copy()
    if refine_focal:
        K_out[0, 0] = K_out[1, 1] = float(rec.camera(1).params[0])
    return CeresBundle(out, X, bool(summary.is_solution_usable()), str(summary.brief_report()), K_out)


def gauge_order(cam_from_world: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """``frames`` reordered for COLMAP's image ids: the first, then the one whose camera centre is farthest from the
    first's (in ``cam_from_world [n, 4, 4]``), then the rest in their order (the first two hold the gauge)."""
    frames = np.asarray(frames, np.int64)
    if len(frames) < 3:
        return frames
    R, t = cam_from_world[frames, :3, :3], cam_from_world[frames, :3, 3]
    centres = -np.einsum("nji,nj->ni", R, t)
    far = 1 + int(np.argmax(np.linalg.norm(centres[1:] - centres[0], axis=1)))
    return np.concatenate([frames[[0, far]], np.delete(frames, [0, far])])
