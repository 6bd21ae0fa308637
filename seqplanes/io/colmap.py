"""COLMAP for seqplanes: the classical two-view peer of the evaluation (built on ``features/sift.py``, which owns the
feature, matching and two-view RANSAC calls) and, in its own section below, whole-sequence structure from motion and
COLMAP model files.

pycolmap 4.2 on CPU. Conventions converted here and nowhere else: pycolmap's ``cam2_from_cam1`` is our
``cam_b_from_cam_a``; COLMAP's pixel origin is the corner of the top-left pixel, so pixel centres sit at +0.5 as in
seqplanes and ``K`` passes through unchanged as a ``PINHOLE`` camera.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqplanes import geometry as g
from seqplanes.errors import InputError
from seqplanes.features.sift import SiftMatcher, SiftOptions, import_pycolmap, pinhole_camera
from seqplanes.io.atomic import atomic_dir
from seqplanes.progress import Progress, no_progress
from seqplanes.types import Frames, Scene

# --------------------------------------------------------------------------------------------------
# Two-view relative pose (the classical peer of the pair model, like the paper's SuperGlue row)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TwoViewPose:
    """Result of the classical two-view estimate for frames a then b.

    ``cam_a_from_cam_b`` has a unit-norm translation: a calibrated two-view geometry fixes its direction only.
    """

    success: bool
    cam_a_from_cam_b: np.ndarray | None  # [4, 4] or None on failure
    num_keypoints: tuple[int, int]
    num_matches: int
    num_inliers: int
    reason: str = ""  # why it failed; empty on success


class TwoViewEstimator:
    """SIFT (CPU) + brute-force matching (ratio test, cross check) + calibrated relative pose by LO-RANSAC.

    The pose comes from COLMAP's essential-matrix LO-RANSAC on the matched keypoints with the known ``K`` (five-point
    minimal solver, cheirality check), the protocol of the paper's SuperGlue row. COLMAP's full two-view geometry
    (``estimate_calibrated_two_view_geometry``) is not used: at indoor baselines it often prefers the homography
    and its decomposition was 100x less accurate on a rendered test pair (2.9 vs 0.03 degrees).
    A pair fails when there are fewer than ``min_inliers`` keypoints, matches or inliers. RANSAC is seeded, so a run
    is repeatable. The peer keeps COLMAP's own SIFT defaults (first octave -1, full resolution); the pipeline's
    verification uses :class:`seqplanes.features.sift.SiftMatcher` with its faster defaults.
    """

    def __init__(
        self, max_features: int = 4096, num_threads: int = 1, min_inliers: int = 15, max_error_px: float = 1.0,
        seed: int = 0,
    ):
        if max_features <= 0 or num_threads <= 0 or min_inliers <= 0 or max_error_px <= 0:
            raise ValueError(
                f"max_features ({max_features}), num_threads ({num_threads}), min_inliers ({min_inliers}) and "
                f"max_error_px ({max_error_px}) must be positive"
            )
        self._sift = SiftMatcher(SiftOptions(max_features=max_features, first_octave=-1, retry_first_octave=None,
                                             max_image_size=100_000,
                                             num_threads=num_threads))
        self._max_error_px, self._seed = max_error_px, seed
        self._min_inliers = min_inliers

    def estimate(self, image_a: np.ndarray, image_b: np.ndarray, K_a: np.ndarray, K_b: np.ndarray) -> TwoViewPose:
        """Relative pose of ``image_b`` in ``image_a``'s camera (``[H, W, 3]`` uint8 images, their ``K``)."""
        pinhole_camera(K_a, image_a.shape[1], image_a.shape[0])  # checks K (shape, no skew) before the work
        pinhole_camera(K_b, image_b.shape[1], image_b.shape[0])
        kp_a, kp_b = self._sift.extract(image_a), self._sift.extract(image_b)
        counts = (len(kp_a), len(kp_b))
        if min(counts) < self._min_inliers:
            return TwoViewPose(False, None, counts, 0, 0, f"too few SIFT keypoints {counts}")
        matches = self._sift.match(kp_a, kp_b)
        if len(matches) < self._min_inliers:
            return TwoViewPose(False, None, counts, len(matches), 0, f"only {len(matches)} matches")
        est = self._sift.relative_pose(kp_a.xy[matches[:, 0]], kp_b.xy[matches[:, 1]], K_a, K_b,
                                       (kp_a.width, kp_a.height), (kp_b.width, kp_b.height), self._max_error_px,
                                       self._seed)
        inliers = 0 if est is None else int(est.inliers.sum())
        if est is None or inliers < self._min_inliers:
            return TwoViewPose(False, None, counts, len(matches), inliers, f"no relative pose ({inliers} inliers)")
        return TwoViewPose(True, est.cam_a_from_cam_b, counts, len(matches), inliers)


def two_view_pose(image_a: np.ndarray, image_b: np.ndarray, K_a: np.ndarray, K_b: np.ndarray, **options) -> TwoViewPose:
    """One-off :meth:`TwoViewEstimator.estimate` (builds the estimator each call; reuse one for many pairs)."""
    return TwoViewEstimator(**options).estimate(image_a, image_b, K_a, K_b)


# --------------------------------------------------------------------------------------------------
# Whole-sequence structure from motion
# --------------------------------------------------------------------------------------------------
# (owned by the reconstruct CLI: run_sequence_sfm / read_sequence_model / write_colmap_model and the trajectory
# comparison used by `seqplanes reconstruct --colmap` and `seqplanes export-colmap`)


@dataclass(frozen=True)
class SequenceSfM:
    """COLMAP's poses for the frames of a sequence (incremental mapping, or an existing model).

    Frames COLMAP did not register have NaN poses and ``registered[i] = False``. Of several models, the one with
    the most registered frames is kept (``num_models`` says how many there were).
    """

    names: tuple[str, ...]
    world_from_cam: np.ndarray  # [n, 4, 4] in COLMAP's world (arbitrary frame and scale); NaN where unregistered
    registered: np.ndarray  # [n] bool
    camera_params: tuple[float, ...]  # fx, fy, cx, cy of the model's camera (fixed intrinsics: ours unchanged)
    num_points: int
    mean_reprojection_error_px: float
    num_models: int
    timings: dict  # stage -> seconds
    model_dir: str | None = None  # where the model was read from (``--colmap-model``), else None

    @property
    def num_registered(self) -> int:
        return int(self.registered.sum())

    @property
    def unregistered(self) -> tuple[str, ...]:
        return tuple(n for n, r in zip(self.names, self.registered) if not r)


def _poses_of(rec, names) -> tuple[np.ndarray, np.ndarray]:
    poses = np.full((len(names), 4, 4), np.nan)
    registered = np.zeros(len(names), bool)
    for i, name in enumerate(names):
        image = rec.find_image_with_name(name)
        if image is None or not image.has_pose:
            continue
        cam_from_world = np.eye(4)
        cam_from_world[:3, :] = image.cam_from_world().matrix()
        poses[i] = g.invert(cam_from_world)
        registered[i] = True
    return poses, registered


def _sfm_result(rec, names, num_models: int, timings: dict, model_dir: str | None) -> SequenceSfM:
    poses, registered = _poses_of(rec, names)
    camera_ids = {rec.images[i].camera_id for i in rec.reg_image_ids()} if rec.num_reg_images() else set()
    params = tuple(float(v) for v in rec.cameras[min(camera_ids)].params) if camera_ids else ()
    return SequenceSfM(
        names=tuple(names), world_from_cam=poses, registered=registered, camera_params=params,
        num_points=int(rec.num_points3D()),
        mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("nan"),
        num_models=num_models, timings=timings, model_dir=model_dir,
    )


def run_sequence_sfm(
    frames: Frames,
    work_dir: str | Path,
    *,
    overlap: int = 10,
    max_features: int = 4096,
    num_threads: int = 1,
    seed: int = 0,
    progress: Progress | None = None,
) -> SequenceSfM:
    """COLMAP on ``frames`` with their fixed ``K`` (PINHOLE): SIFT on CPU, sequential matching (each frame with
    the next ``overlap``), incremental mapping with focal length and principal point held fixed.

    ``work_dir`` receives the database and the model (``work_dir/sparse/<k>``); images that live in one folder on
    disk are read in place, in-memory frames are written to ``work_dir/images`` first.
    """
    pycolmap = import_pycolmap()

    progress = progress or no_progress
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    names = list(frames.names)
    paths = getattr(frames.images, "paths", None)
    timings = {}
    t0 = time.perf_counter()
    if paths is not None and len({Path(p).parent for p in paths}) == 1 and [Path(p).name for p in paths] == names:
        image_dir = Path(paths[0]).parent
    else:
        from PIL import Image

        image_dir = work / "images"
        image_dir.mkdir(exist_ok=True)
        for i in range(len(names)):
            Image.fromarray(np.asarray(frames.images[i])).save(image_dir / names[i])
    database = work / "database.db"
    if database.exists():
        database.unlink()  # COLMAP appends to an existing database
    K = np.asarray(frames.K, dtype=np.float64)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    extraction.num_threads = num_threads
    extraction.sift.max_num_features = max_features
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.num_threads = num_threads
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.ba_refine_focal_length = False
    mapping.ba_refine_principal_point = False
    mapping.ba_refine_extra_params = False
    mapping.mapper.abs_pose_refine_focal_length = False
    mapping.mapper.abs_pose_refine_extra_params = False
    mapping.num_threads = num_threads
    mapping.random_seed = seed
    # short sequences are the point of the check: accept a model of 3+ frames (the default asks for 10)
    mapping.min_model_size = min(3, len(names))
    pycolmap.set_random_seed(seed)
    timings["colmap_prepare"] = time.perf_counter() - t0
    models: dict = {}
    for stage in progress(("features", "matching", "mapping"), desc="colmap", total=3):
        t = time.perf_counter()
        if stage == "features":
            pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
        elif stage == "matching":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = max(1, int(overlap))
            pairing.loop_detection = False
            pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                      device=pycolmap.Device.cpu)
        else:
            (work / "sparse").mkdir(exist_ok=True)
            models = pycolmap.incremental_mapping(database, image_dir, work / "sparse", options=mapping)
        timings[f"colmap_{stage}"] = time.perf_counter() - t
    if not models:
        return SequenceSfM(
            names=tuple(names), world_from_cam=np.full((len(names), 4, 4), np.nan),
            registered=np.zeros(len(names), bool),
            camera_params=(), num_points=0, mean_reprojection_error_px=float("nan"), num_models=0, timings=timings,
        )
    best = max(models.values(), key=lambda r: r.num_reg_images())
    return _sfm_result(best, names, len(models), timings, None)


def read_sequence_model(model_dir: str | Path, names) -> SequenceSfM:
    """Poses for ``names`` from an existing COLMAP model: a folder with cameras/images(.bin|.txt), or a ``sparse/``
    folder of numbered models (the one with the most registered images is used). ``InputError`` if unreadable."""
    pycolmap = import_pycolmap()

    root = Path(model_dir)
    if not root.is_dir():
        raise InputError(f"COLMAP model folder {root} does not exist; give the folder with cameras.bin/images.bin")

    def is_model(d: Path) -> bool:
        return any((d / f"images.{ext}").is_file() for ext in ("bin", "txt"))

    candidates = [root] if is_model(root) else sorted(d for d in root.iterdir() if d.is_dir() and is_model(d))
    if not candidates:
        raise InputError(
            f"{root} holds no COLMAP model (no images.bin or images.txt, nor numbered sub-models); "
            "give the model folder, e.g. sparse/0"
        )
    recs = []
    for d in candidates:
        try:
            recs.append((d, pycolmap.Reconstruction(str(d))))
        except (ValueError, RuntimeError) as e:
            raise InputError(f"cannot read the COLMAP model in {d} ({e}); give a model COLMAP wrote") from None
    d, best = max(recs, key=lambda dr: dr[1].num_reg_images())
    result = _sfm_result(best, list(names), len(recs), {}, str(d))
    if result.num_registered == 0:
        raise InputError(
            f"the COLMAP model in {d} has none of the input frames by name (e.g. {names[0]}); "
            "give the model made from these images"
        )
    return result


_COLMAP_INT_MAX = 2**31 - 1  # COLMAP keeps a camera's width and height in a C int
_TEXT_NAME_BREAKS = " \t\n\r\v\f"  # COLMAP's images.txt ends a name at ASCII white space (its reader splits there)


def check_colmap_names(names, *, text: bool, where: str = "the COLMAP model") -> None:
    """``InputError`` naming the first frame whose name COLMAP's files cannot hold as it is: a NUL (the binary
    files end a name there), a character UTF-8 cannot encode (a lone surrogate), or, in the text files, ASCII white
    space (``images.txt`` would give it back cut at the first space, tab or newline: ``frame one.png`` as ``frame``)."""
    for i, name in enumerate(names):
        problem = None
        if "\0" in name:
            problem = "holds a NUL character, where COLMAP's files end a name; rename the frame"
        elif not _utf8(name):
            problem = "is not valid Unicode (a lone surrogate), which UTF-8 names cannot hold; rename the frame"
        elif text and any(c in _TEXT_NAME_BREAKS for c in name):
            problem = ("holds white space, where COLMAP's images.txt ends a name (it would be read back as "
                       f"{name.split()[0] if name.split() else ''!r}); write the binary model (not text) or rename "
                       "the frame")
        if problem:
            raise InputError(f"cannot write {where}: frame {i}'s name {name!r} {problem}")


def _utf8(name: str) -> bool:
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _check_camera_size(width: int, height: int, where: str) -> None:
    for what, v in (("width", width), ("height", height)):
        if not 1 <= int(v) <= _COLMAP_INT_MAX:
            raise InputError(f"cannot write {where}: the image {what} {v:.4g} is not in COLMAP's range "
                             f"1 .. {_COLMAP_INT_MAX}")


def write_colmap_model(scene: Scene, out_dir: str | Path, *, text: bool = False, source: str | None = None) -> Path:
    """Our cameras and poses as a COLMAP model in ``out_dir`` (created atomically; it must not hold files):
    one ``PINHOLE`` camera from ``scene.K``, one image per frame (``image_id = index + 1``) with
    ``cam_from_world = inverse(world_from_cam)``, no 3D points. Binary files, or text with ``text=True``.
    Every name is written as it is or refused (``InputError``, :func:`check_colmap_names`); ``source`` (the scene
    file) is named in the message."""
    pycolmap = import_pycolmap()

    where = f"the COLMAP model {out_dir}" + (f" from {source}" if source else "")
    check_colmap_names(scene.names, text=text, where=where)
    _check_camera_size(scene.width, scene.height, where)
    rec = pycolmap.Reconstruction()
    camera = pinhole_camera(scene.K, scene.width, scene.height)
    camera.camera_id = 1
    rec.add_camera_with_trivial_rig(camera)
    for i, (name, world_from_cam) in enumerate(zip(scene.names, np.asarray(scene.world_from_cam))):
        cam_from_world = g.invert(world_from_cam)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1),
                                         pycolmap.Rigid3d(cam_from_world[:3, :4]))
    with atomic_dir(out_dir, "COLMAP model folder") as tmp:
        rec.write_text(str(tmp)) if text else rec.write(str(tmp))
    return Path(out_dir)


# --- comparing trajectories ------------------------------------------------------------------------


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
