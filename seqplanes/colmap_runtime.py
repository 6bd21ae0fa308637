"""pycolmap for seqplanes: its one import (signals kept, its log quiet) and the one conversion of ``K`` to its camera.

Every module that calls pycolmap (``features/sift.py``: SIFT, matching, two-view RANSAC; ``features/calibration.py``;
``fusion/ceres.py``: the bundle adjuster; ``io/colmap.py``: COLMAP models and whole-sequence SfM) gets it from
:func:`import_pycolmap`; :func:`write_database` writes the one kind of COLMAP database that both the focal-length
estimate and ``io.colmap.write_match_database`` hand to COLMAP's mapper. Layer 0, so the stages and the readers use
pycolmap without importing each other. COLMAP's pixel origin is the corner of the top-left pixel, as seqplanes', so
``K`` passes through unchanged as a ``PINHOLE`` camera.
"""

from __future__ import annotations

import numpy as np


def import_pycolmap():
    """``pycolmap``, imported without letting it take over the process' signals, its log set to errors only.

    pycolmap's glog installs a failure-signal handler when it loads, which answers SIGTERM with a stack dump instead
    of the handler the command installed (clean up, exit 143); the handlers in place before the import are put back.
    Its INFO lines on stderr ("Creating SIFT CPU feature extractor", ...) are noise to a user of seqplanes, library
    or CLI: the first call keeps COLMAP's log to errors (:func:`set_colmap_log` changes that). Every module of
    seqplanes imports pycolmap through this function.
    """
    import signal
    import sys

    pycolmap = sys.modules.get("pycolmap")
    if pycolmap is None:
        kept = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGSEGV, signal.SIGABRT)}
        import pycolmap

        for sig, handler in kept.items():
            if handler is not None:
                try:
                    signal.signal(sig, handler)
                except (ValueError, OSError):  # not the main thread: signals cannot be set here, nor were they changed
                    pass
    if _colmap_log is None:
        set_colmap_log("errors")
    return pycolmap


COLMAP_LOG_LEVELS = {"all": 0, "errors": 2, "none": 3}  # glog's minloglevel: INFO, ERROR, FATAL only
_colmap_log: str | None = None  # the level set_colmap_log last set; None: not set yet


def set_colmap_log(level: str = "errors") -> None:
    """Which of COLMAP's own log lines reach stderr: ``"errors"`` (what seqplanes sets when it first uses pycolmap),
    ``"none"`` (only a fatal error, which ends the process) or ``"all"`` (its INFO lines too). The CLI passes
    ``none`` with ``--quiet`` and ``all`` with ``--verbose``."""
    global _colmap_log
    if level not in COLMAP_LOG_LEVELS:
        raise ValueError(f"COLMAP log level {level!r} is not one of {', '.join(COLMAP_LOG_LEVELS)}")
    _colmap_log = level
    import_pycolmap().logging.minloglevel = COLMAP_LOG_LEVELS[level]


def pinhole_camera(K: np.ndarray, width: int, height: int):
    """A pycolmap ``PINHOLE`` camera from ``K [3, 3]`` (skew must be 0) and the image size."""
    pycolmap = import_pycolmap()

    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be [3, 3], got {K.shape}")
    if abs(K[0, 1]) > 1e-9:
        raise ValueError(f"K has skew {K[0, 1]}; COLMAP's PINHOLE model has none")
    return pycolmap.Camera(
        model="PINHOLE", width=int(width), height=int(height), params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    )


def write_database(path, camera, names, keypoints, pairs) -> None:
    """A COLMAP database at ``path`` for COLMAP's mapper: ``camera`` (a pycolmap camera) under one trivial rig, one
    image (and frame) per name with its keypoints (``keypoints[i]``: ``[K, 2]``, or ``[K, 6]`` with the affine
    shape), and per pair ``(a, b, matches [M, 2] uint32, geometry)`` of image indices its matches and its verified
    ``TwoViewGeometry``."""
    pycolmap = import_pycolmap()

    db = pycolmap.Database.open(str(path))
    try:
        camera_id = db.write_camera(camera)
        sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id)
        rig = pycolmap.Rig()
        rig.add_ref_sensor(sensor)
        rig_id = db.write_rig(rig)
        ids = []
        for name, xy in zip(names, keypoints):
            image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(pycolmap.data_t(sensor, image_id))
            image = db.read_image(image_id)
            image.frame_id = db.write_frame(frame)
            db.update_image(image)
            db.write_keypoints(image_id, np.asarray(xy, np.float32))
            ids.append(image_id)
        for a, b, matches, geometry in pairs:
            db.write_matches(ids[a], ids[b], matches)
            db.write_two_view_geometry(ids[a], ids[b], geometry)
    finally:
        db.close()
