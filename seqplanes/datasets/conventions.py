"""The one place where the public plane datasets' conventions are converted into seqplanes' (CONVENTIONS.md).

Every reader in ``seqplanes.datasets`` goes through these functions; nothing else flips an axis or reorders a
quaternion. What the datasets store, as read from the authors' public code (IceTTTb/NopeSAC
``tools/generate_scannetv2_data_final.py``, jinlinyi/SparsePlanes ``data_preparation/render_plane.py`` and
``docs/data.md``, SJingjia/PlaneRecTR ``tools/generate_scannetv1_plane_dataset.py``, SJingjia/PlaneRecTR-PP
``sparseviews_plane_dataset_mapper.py`` / ``sparseviews_evaluation.py``):

* **Camera axes of poses.** ``rel_pose`` and the per-image ``camera`` of the two-view jsons (ScanNetv2 in the
  NOPE-SAC layout, Matterport3D in the SparsePlanes layout) use Habitat's camera axes: x right, y up, z
  backward (OpenGL). NOPE-SAC converts ScanNet's OpenCV poses into them with ``diag(1, -1, -1)``; we undo that
  with the same matrix. Ours are OpenCV's (x right, y down, z forward).
* **Camera axes of planes.** The per-image ``plane`` of both jsons is already in OpenCV camera axes
  (SparsePlanes multiplies Habitat-local planes by ``[1, -1, -1]``, "habitat2suncg"; NOPE-SAC builds
  ``(x, -z, y)`` from PlaneRCNN's x-right/y-forward/z-up frame). The ScanNetv1 npz planes are OpenCV too
  (PlaneRecTR swaps PlaneNet's y/z the same way). No plane axis flip is needed anywhere.
* **Plane parameter.** The jsons store ``n * d`` (the foot of the perpendicular from the camera onto the plane);
  the ScanNetv1 npz stores ``n / d`` already. Ours is ``p = n / d`` with ``d > 0``: ``p = v / |v|^2``.
* **Quaternions.** The jsons store ``(w, x, y, z)`` (numpy-quaternion's order); ours are ``(x, y, z, w)``.
* **Which view is the reference.** ``rel_pose`` is "A's pose in B's coordinate frame" (SparsePlanes
  docs/data.md) with A = view ``"0"`` and B = view ``"1"``: it maps points of camera ``"0"`` into camera
  ``"1"``. The published evaluation (SparsePlanes / NOPE-SAC ``merge_plane_params_from_local_params``, the
  PlaneRecTR++ pose evaluator) puts view ``"1"`` at the identity and view ``"0"`` at ``rel_pose``: view
  ``"1"`` is the reference frame. So our pair sample takes ``a`` = view ``"1"`` (the world, ``world_from_cam =
  I``) and ``b`` = view ``"0"``; then ``cam_a_from_cam_b`` *is* ``rel_pose`` (converted to OpenCV axes), the
  pose errors compare exactly the quantity the papers compare, and planes merged in frame ``a`` are merged in
  the papers' reference frame.
* **Pixel centres.** The authors compute rays at integer pixel coordinates, ``K^-1 [u, v, 1]`` (the OpenCV
  calibration convention); ours sit at ``+0.5``. For ScanNet (both versions) the stored planes, depth and
  ``K`` agree under their convention, so we shift the principal point by half a pixel. Matterport3D is
  rendered by Habitat (OpenGL: pixel centres at +0.5, principal point at the image centre, hfov 63.414969 deg
  so ``f = 517.97`` at 640 px), so its ``K`` is already ours and is not shifted.
* **Image channels and depth units.** The ScanNetv1 npz images are BGR (``"image_format": "CV2_BGR"`` in
  the json); ScanNet depth PNGs are millimetres; Habitat depth is metres. Ours: RGB, metres, 0 = invalid.
"""

from __future__ import annotations

import numpy as np

from seqplanes import geometry

# --------------------------------------------------------------------------------------------------
# Constants of the datasets
# --------------------------------------------------------------------------------------------------

#: Habitat / OpenGL camera axes (x right, y up, z back) <-> OpenCV (x right, y down, z forward): its own inverse.
OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0])

#: json view key that becomes our pair's ``a`` (the reference frame) and the one that becomes ``b``.
REFERENCE_VIEW = "1"
OTHER_VIEW = "0"

#: Intrinsics of the SparsePlanes Matterport3D renders (640 x 480, Habitat hfov 63.414969 deg), our convention.
MP3D_K = np.array([[517.97, 0.0, 320.0], [0.0, 517.97, 240.0], [0.0, 0.0, 1.0]])
MP3D_SIZE = (640, 480)

#: ScanNetv1 (PlaneNet / PlaneRecTR) segmentation label of non-plane pixels; planes are 0 .. num_planes - 1.
SCANNETV1_NON_PLANE = 20


# --------------------------------------------------------------------------------------------------
# Quaternions and poses
# --------------------------------------------------------------------------------------------------


def quat_xyzw_from_wxyz(q_wxyz) -> np.ndarray:
    """``(w, x, y, z)`` -> our ``(x, y, z, w)`` ``[..., 4]`` (no normalisation, no sign change)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"a quaternion needs 4 components, got shape {q.shape}")
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_wxyz_from_xyzw(q_xyzw) -> np.ndarray:
    """Our ``(x, y, z, w)`` -> ``(w, x, y, z)`` ``[..., 4]``."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"a quaternion needs 4 components, got shape {q.shape}")
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def pose_from_position_rotation(position, rotation_wxyz) -> np.ndarray:
    """4x4 ``[R t; 0 1]`` from a json ``{"position": t, "rotation": (w, x, y, z)}``, axes left as stored."""
    t = np.asarray(position, dtype=np.float64)
    if t.shape != (3,):
        raise ValueError(f"position must have 3 components, got shape {t.shape}")
    q = quat_xyzw_from_wxyz(rotation_wxyz)
    if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise ValueError(f"rotation must be a non-zero (w, x, y, z) quaternion, got {rotation_wxyz!r}")
    return geometry.make_pose(geometry.quat_to_matrix(q), t)


def opencv_from_opengl_relative(T_gl: np.ndarray) -> np.ndarray:
    """A camera-to-camera transform with both cameras in OpenGL axes -> the same motion in OpenCV axes.

    ``T_cv = F T_gl F`` with ``F = diag(1, -1, -1, 1)`` (``F`` is its own inverse, so the map is too).
    """
    T = np.asarray(T_gl, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"expected [..., 4, 4] poses, got shape {T.shape}")
    F = geometry.make_pose(OPENGL_FROM_OPENCV, np.zeros(3))
    return F @ T @ F


def world_from_cam_from_habitat(position, rotation_wxyz) -> np.ndarray:
    """A SparsePlanes per-image ``camera`` (Habitat agent pose, OpenGL camera axes) -> ``world_from_cam``
    with OpenCV camera axes. The world axes stay Habitat's (y up); only the camera side is flipped."""
    world_from_gl = pose_from_position_rotation(position, rotation_wxyz)
    return world_from_gl @ geometry.make_pose(OPENGL_FROM_OPENCV, np.zeros(3))


def cam_a_from_cam_b_from_rel_pose(rel_pose: dict) -> np.ndarray:
    """Their ``rel_pose`` (pose of view ``"0"`` in view ``"1"``'s camera, Habitat axes, quaternion w x y z)
    -> our ``cam_a_from_cam_b`` (``a`` = view ``"1"``, ``b`` = view ``"0"``, OpenCV axes), ``[4, 4]``."""
    try:
        position, rotation = rel_pose["position"], rel_pose["rotation"]
    except (KeyError, TypeError):
        raise ValueError(f"rel_pose needs 'position' and 'rotation', got {rel_pose!r}") from None
    return opencv_from_opengl_relative(pose_from_position_rotation(position, rotation))


def rel_pose_from_cam_a_from_cam_b(cam_a_from_cam_b: np.ndarray) -> dict:
    """Inverse of :func:`cam_a_from_cam_b_from_rel_pose`: our pose -> their ``rel_pose`` dict (w >= 0, as
    NOPE-SAC writes it). Used to write data in their layout."""
    T = opencv_from_opengl_relative(cam_a_from_cam_b)
    q = quat_wxyz_from_xyzw(geometry.matrix_to_quat(T[:3, :3]))  # canonical: w >= 0
    return {"position": T[:3, 3].tolist(), "rotation": q.tolist()}


# --------------------------------------------------------------------------------------------------
# Planes
# --------------------------------------------------------------------------------------------------


def param_from_nd(nd) -> np.ndarray:
    """Their ``n * d`` ``[..., 3]`` -> our ``p = n / d = v / |v|^2`` (``d = |v| > 0``, so ``n`` points from
    the camera to the plane as ours does). Raises ``ValueError`` for a zero (undefined) plane."""
    v = np.asarray(nd, dtype=np.float64)
    if v.shape[-1] != 3:
        raise ValueError(f"plane parameters must be [..., 3], got shape {v.shape}")
    sq = (v * v).sum(-1, keepdims=True)
    if (sq < 1e-18).any() or not np.isfinite(v).all():
        raise ValueError("a plane n*d vector is zero or not finite; the plane passes through the camera")
    return v / sq


def nd_from_param(p) -> np.ndarray:
    """Our ``p = n / d`` ``[..., 3]`` -> their ``n * d = p / |p|^2`` (the map is its own inverse)."""
    return param_from_nd(p)


# --------------------------------------------------------------------------------------------------
# Intrinsics, images, depth
# --------------------------------------------------------------------------------------------------


def intrinsics_from_integer_centres(K_integer) -> np.ndarray:
    """``K`` for rays ``K^-1 [u, v, 1]`` (pixel centre at the integer) -> ours (centre at ``u + 0.5``).

    The same ray needs ``(u + 0.5 - cx') = (u - cx)``: ``cx' = cx + 0.5``, ``cy' = cy + 0.5``.
    """
    K = np.array(K_integer, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got shape {K.shape}")
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


def integer_centre_intrinsics(K_ours) -> np.ndarray:
    """Inverse of :func:`intrinsics_from_integer_centres` (to write data in their convention)."""
    K = np.array(K_ours, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got shape {K.shape}")
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def scannetv1_intrinsics(K_640x480, width: int, height: int) -> np.ndarray:
    """Our ``K`` of a ScanNetv1 npz of ``width x height`` pixels from the json's 640x480 ``camera``.

    PlaneRecTR casts pixel (x, y) of the small image along ``K640^-1 [x * 640 / width, y * 480 / height, 1]``:
    a scaled ``K`` with integer pixel centres, which :func:`intrinsics_from_integer_centres` makes ours.
    """
    K = geometry.scale_intrinsics(np.asarray(K_640x480, dtype=np.float64), width / 640.0, height / 480.0)
    return intrinsics_from_integer_centres(K)


def rgb_from_bgr(image: np.ndarray) -> np.ndarray:
    """``[H, W, 3]`` BGR -> RGB (a copy)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an [H, W, 3] image, got shape {image.shape}")
    return np.ascontiguousarray(image[..., ::-1])


def metres_from_millimetres(depth_mm: np.ndarray) -> np.ndarray:
    """ScanNet 16-bit depth PNG values (mm, 0 = no reading) -> float32 metres (0 stays 0)."""
    return np.asarray(depth_mm, dtype=np.float32) / 1000.0
