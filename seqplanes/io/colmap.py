"""COLMAP for seqplanes: the classical two-view peer of the evaluation (built on ``features/sift.py``, which owns the
feature, matching and two-view RANSAC calls) and, in its own section below, whole-sequence structure from motion and
COLMAP model files.

pycolmap 4.2 on CPU. Conventions converted here and nowhere else: pycolmap's ``cam2_from_cam1`` is our
``cam_b_from_cam_a``; COLMAP's pixel origin is the corner of the top-left pixel, so pixel centres sit at +0.5 as in
seqplanes and ``K`` passes through unchanged as a ``PINHOLE`` camera.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from seqplanes import geometry as g
from seqplanes.colmap_runtime import import_pycolmap, pinhole_camera, write_database
from seqplanes.errors import InputError
from seqplanes.io.atomic import atomic_dir
from seqplanes.progress import Progress, no_progress
from seqplanes.types import Frames, Scene

# --------------------------------------------------------------------------------------------------
# Whole-sequence structure from motion
# --------------------------------------------------------------------------------------------------
# (run_sequence_sfm / read_sequence_model / write_colmap_model, used by `seqplanes reconstruct --colmap` and
# `seqplanes export-colmap`; eval/trajectory.py compares the trajectories; write_match_database, COLMAP's mapper on
# our own matches in benchmarks/bench_mapper_engine.py)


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
    seed: int | None = None  # the mapper's random seed (None: a model read from disk)
    # the mapper run again with other seeds on the same features and matches (run_sequence_sfm's more_seeds): its
    # result depends on the seed, and now and then one run breaks (docs/architecture.md, "COLMAP's mapper on our
    # matches"), so the runs are compared (eval.trajectory.colmap_report)
    other_runs: tuple[SequenceSfM, ...] = ()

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


def _sfm_result(rec, names, num_models: int, timings: dict, model_dir: str | None,
                seed: int | None = None) -> SequenceSfM:
    poses, registered = _poses_of(rec, names)
    camera_ids = {rec.images[i].camera_id for i in rec.reg_image_ids()} if rec.num_reg_images() else set()
    params = tuple(float(v) for v in rec.cameras[min(camera_ids)].params) if camera_ids else ()
    return SequenceSfM(
        names=tuple(names), world_from_cam=poses, registered=registered, camera_params=params,
        num_points=int(rec.num_points3D()),
        mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("nan"),
        num_models=num_models, timings=timings, model_dir=model_dir, seed=seed,
    )


def _no_model(names, timings: dict, seed: int | None) -> SequenceSfM:
    return SequenceSfM(
        names=tuple(names), world_from_cam=np.full((len(names), 4, 4), np.nan), registered=np.zeros(len(names), bool),
        camera_params=(), num_points=0, mean_reprojection_error_px=float("nan"), num_models=0, timings=timings,
        seed=seed,
    )


def run_sequence_sfm(
    frames: Frames,
    work_dir: str | Path,
    *,
    overlap: int = 10,
    max_features: int = 4096,
    num_threads: int = 1,
    seed: int = 0,
    more_seeds: Sequence[int] = (),
    progress: Progress | None = None,
) -> SequenceSfM:
    """COLMAP on ``frames`` with their fixed ``K`` (PINHOLE): SIFT on CPU, sequential matching (each frame with
    the next ``overlap``), incremental mapping with focal length and principal point held fixed, its random seed
    ``seed``; then the mapping again on the same features and matches once per seed of ``more_seeds``
    (``SequenceSfM.other_runs``).

    ``work_dir`` receives the database and the model (``work_dir/sparse/<k>``; another seed's in
    ``work_dir/sparse_seed<s>/<k>``); images that live in one folder on disk are read in place, in-memory frames are
    written to ``work_dir/images`` first.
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
    # short sequences are the point of the check: accept a model of 3+ frames (the default asks for 10)
    mapping.min_model_size = min(3, len(names))
    timings["colmap_prepare"] = time.perf_counter() - t0
    seeds = [int(seed), *(int(s) for s in more_seeds if int(s) != int(seed))]
    stages = ("features", "matching", *(("mapping", s) for s in seeds))
    runs = []
    for stage in progress(stages, desc="colmap", total=len(stages)):
        t = time.perf_counter()
        if stage == "features":
            pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
            timings["colmap_features"] = time.perf_counter() - t
        elif stage == "matching":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = max(1, int(overlap))
            pairing.loop_detection = False
            pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                      device=pycolmap.Device.cpu)
            timings["colmap_matching"] = time.perf_counter() - t
        else:
            run_seed = stage[1]
            mapping.random_seed = run_seed
            pycolmap.set_random_seed(run_seed)
            out = work / ("sparse" if run_seed == seeds[0] else f"sparse_seed{run_seed}")
            out.mkdir(exist_ok=True)
            models = pycolmap.incremental_mapping(database, image_dir, out, options=mapping)
            run_timings = {"colmap_mapping": time.perf_counter() - t}
            if not runs:  # the first run's timings are the whole job's
                run_timings = timings | run_timings
            runs.append(_sfm_result(max(models.values(), key=lambda r: r.num_reg_images()), names, len(models),
                                    run_timings, None, run_seed) if models else _no_model(names, run_timings, run_seed))
    first, *others = runs
    if others:
        first = replace(first, timings=first.timings | {
            "colmap_mapping_other_seeds": sum(r.timings["colmap_mapping"] for r in others)}, other_runs=tuple(others))
    return first


def write_match_database(path: str | Path, K: np.ndarray, size: tuple[int, int], names: Sequence[str],
                         matches: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]) -> None:
    """A COLMAP database at ``path`` (which must not exist: COLMAP appends to one) of matches made elsewhere, for
    ``pycolmap.incremental_mapping``: one PINHOLE camera of ``K`` and ``size`` (width, height), one image per name,
    and per pair ``(a, b)`` of frame indices its matched pixels ``(xy_a [M, 2], xy_b [M, 2])`` as the pair's
    matches and its verified (calibrated) two-view geometry. A frame's keypoints are the distinct pixels its matches
    use (COLMAP's default shape: no orientation, scale 1)."""
    pycolmap = import_pycolmap()

    path = Path(path)
    if path.exists():
        raise ValueError(f"{path} exists; COLMAP would add to it")
    keypoints: list[dict] = [{} for _ in names]

    def index(frame: int, xy) -> int:
        return keypoints[frame].setdefault((float(xy[0]), float(xy[1])), len(keypoints[frame]))

    pairs = []
    for (a, b), (xy_a, xy_b) in matches.items():
        geometry = pycolmap.TwoViewGeometry()
        geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        geometry.inlier_matches = np.array([(index(a, p), index(b, q)) for p, q in zip(xy_a, xy_b)],
                                           np.uint32).reshape(-1, 2)
        pairs.append((a, b, geometry.inlier_matches, geometry))
    write_database(path, pinhole_camera(K, *size), names, [np.array(list(k)).reshape(-1, 2) for k in keypoints],
                   pairs)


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
