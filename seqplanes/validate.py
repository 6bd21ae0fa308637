"""Checks of numbers a user gives us (scalars, intrinsics, poses, devices, thread counts), shared by every reader and
sub-command; each raises ``InputError`` with a message that names the value, what was wrong and the fix.

The limits on images and intrinsics are documented in docs/formats.md ("Limits").
"""

from __future__ import annotations

import logging
import math
from numbers import Integral, Real

import numpy as np

from seqplanes import geometry
from seqplanes.errors import InputError

log = logging.getLogger("seqplanes")

# An image may have at most this many pixels (64 megapixels, e.g. 8000x8000): far above any camera frame we
# reconstruct at (the network sees 128x96 to 640x480), below Pillow's decompression-bomb warning (89 MP), and small
# enough (192 MB as RGB) that decoding one frame cannot exhaust memory.
MAX_IMAGE_PIXELS = 64_000_000
# An image side shorter than this holds too few pixels to segment planes in (synth's smallest size too).
MIN_IMAGE_SIDE = 8
# Focal lengths must give a field of view in this range (the range --fov accepts), on both axes.
FOV_RANGE_DEG = (1.0, 179.0)


def number(value, name: str, *, low: float | None = None, high: float | None = None, low_open: bool = False,
           high_open: bool = False) -> float:
    """``value`` as a finite float within ``[low, high]`` (an end ``*_open`` excludes it), else ``InputError``."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise InputError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"{name} must be a finite number, got {value!r}")
    if low is not None and (v < low or (low_open and v == low)):
        raise InputError(f"{name} must be {'>' if low_open else '>='} {low:g}, got {value!r}")
    if high is not None and (v > high or (high_open and v == high)):
        raise InputError(f"{name} must be {'<' if high_open else '<='} {high:g}, got {value!r}")
    return v


def integer(value, name: str, *, low: int | None = None, high: int | None = None) -> int:
    """``value`` as an int within ``[low, high]``, else ``InputError`` (a bool or float is not an integer)."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise InputError(f"{name} must be an integer, got {value!r}")
    if low is not None and value < low:
        raise InputError(f"{name} must be >= {low}, got {value}")
    if high is not None and value > high:
        raise InputError(f"{name} must be <= {high}, got {value}")
    return int(value)


def flag(value, name: str) -> bool:
    """``value`` as a bool (``True`` / ``False``, numpy's too), else ``InputError`` (``1`` or ``"yes"`` is no flag)."""
    if not isinstance(value, bool | np.bool_):
        raise InputError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def threads(n, name: str = "the thread count") -> int:
    """A torch thread count: a positive integer (torch itself raises a bare RuntimeError on 0 or below)."""
    return integer(n, name, low=1)


def image_size(width, height, where: str) -> tuple[int, int]:
    """``(width, height)`` of an image within the limits (``MIN_IMAGE_SIDE`` per side, ``MAX_IMAGE_PIXELS``)."""
    width, height = integer(width, f"{where}: the width"), integer(height, f"{where}: the height")
    if width < MIN_IMAGE_SIDE or height < MIN_IMAGE_SIDE:
        raise InputError(f"{where} is {width}x{height} pixels; seqplanes needs at least {MIN_IMAGE_SIDE} pixels on "
                         "each side (docs/formats.md, Limits)")
    if width * height > MAX_IMAGE_PIXELS:
        raise InputError(f"{where} is {width}x{height} = {width * height / 1e6:.0f} megapixels, above the limit of "
                         f"{MAX_IMAGE_PIXELS / 1e6:.0f} megapixels (e.g. 8000x8000); downscale it "
                         "(docs/formats.md, Limits)")
    return width, height


def finite_matrix(value, shape: tuple[int, ...], where: str, name: str, form: str) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape``, or ``InputError`` naming ``where`` and ``name`` and showing
    ``form`` (how to write it): a wrong shape and non-finite entries are told apart."""
    dims = "x".join(str(s) for s in shape)
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{where}: {name} is not a {dims} matrix of numbers; give {form}") from None
    if m.shape != tuple(shape):
        raise InputError(f"{where}: {name} must be a finite {dims} matrix {form}, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise InputError(f"{where}: {name} has non-finite values (NaN or inf); give a finite {dims} matrix {form}")
    return m


def intrinsics(K, where: str) -> np.ndarray:
    """``K`` as a float64 3x3 pinhole matrix (finite, positive focal lengths, no skew), or ``InputError``."""
    K = finite_matrix(K, (3, 3), where, "K", "[[fx,0,cx],[0,fy,cy],[0,0,1]]")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{where}: focal lengths must be positive, got fx={K[0, 0]:g} fy={K[1, 1]:g}")
    if not np.allclose(K[2], [0, 0, 1]) or abs(K[1, 0]) > 1e-9 or abs(K[0, 1]) > 1e-6 * K[0, 0]:
        raise InputError(f"{where}: K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew), got {K.tolist()}")
    return K


def intrinsics_for_image(K: np.ndarray, width: int, height: int, where: str) -> np.ndarray:
    """Refuse a ``K`` that no camera of this image size has; warn about an off-centre principal point.

    * the field of view must lie in ``FOV_RANGE_DEG`` on both axes (``fx = 1e12`` is a pinhole of no angle,
      ``fx = 1e-3`` wider than a fisheye): refused;
    * the principal point more than one image size outside the image: refused (a K for another resolution, or
      pixels and millimetres mixed up); outside the image but within one image size: a warning (crops of a wider
      frame do that).
    """
    lo, hi = FOV_RANGE_DEG
    for axis, f, size in (("horizontal", K[0, 0], width), ("vertical", K[1, 1], height)):
        fov = math.degrees(2.0 * math.atan(size / (2.0 * f)))
        if not lo <= fov <= hi:
            raise InputError(f"{where}: f{'x' if axis == 'horizontal' else 'y'}={f:g} gives a {axis} field of view of "
                             f"{fov:.3g} deg on {width}x{height} images; a camera has {lo:g}-{hi:g} deg "
                             "(is K for another resolution?)")
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
        raise InputError(f"{where}: the principal point ({cx:g}, {cy:g}) lies far outside the {width}x{height} "
                         "image (more than one image size away); give K for these images (cx ~ width/2, cy ~ "
                         "height/2)")
    if not (0 <= cx <= width and 0 <= cy <= height):
        log.warning("warning: %s: the principal point (%g, %g) lies outside the %dx%d image; using it as given",
                    where, cx, cy, width, height)
    return K


# R^T R of a pose's rotation equals the identity to RIGID_ATOL in every file seqplanes writes (the digits a file keeps).
RIGID_ATOL = 1e-4
# Poses a SLAM system wrote drift further off orthonormal (4e-4 in a public RGB-D dataset): a reader of such poses
# (cameras.json) accepts up to this, projects each rotation onto the nearest one and says so once per file.
MAX_REORTHONORMALIZE = 1e-2


def rotation_deviation(T: np.ndarray) -> np.ndarray:
    """``[n]`` (or a float for one ``[4, 4]``): the largest entry of ``|R^T R - I|`` of each finite transform."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    with np.errstate(all="ignore"):
        return np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-1, -2))


def rigid_pose(T, where: str, name: str = "world_from_cam", *, max_deviation: float = RIGID_ATOL) -> np.ndarray:
    """``T`` as a finite rigid 4x4 transform ``[R t; 0 0 0 1]`` (R a rotation: ``R^T R = I`` to ``max_deviation``,
    :data:`RIGID_ATOL` by default), with R re-orthonormalised (SVD projection onto SO(3)), or ``InputError`` saying
    what is wrong."""
    T = finite_matrix(T, (4, 4), where, name, "[[R, t], [0, 0, 0, 1]]")
    if not are_rigid(T[None], max_deviation)[0]:
        deviation = float(rotation_deviation(T))
        if not deviation <= max_deviation:  # NaN too: entries so large that R^T R overflows
            why = f"R^T R is off the identity by {deviation:.1e}, more than the {max_deviation:g} accepted"
        elif np.linalg.det(T[:3, :3]) <= 0:
            why = "det R <= 0, a reflection"
        else:
            why = "the last row is not 0 0 0 1"
        raise InputError(f"{where}: {name} is not a rigid transform [R t; 0 0 0 1] with R a rotation ({why})")
    T = T.copy()
    T[:3, :3] = geometry.orthonormalize(T[:3, :3])
    return T


def note_reorthonormalized(where: str, deviations, what: str = "world_from_cam") -> None:
    """One warning for a file whose rotations (``deviations``: :func:`rotation_deviation` of each, as read) were
    projected onto SO(3) from further off than :data:`RIGID_ATOL`; nothing when none was."""
    deviations = np.asarray(deviations, dtype=np.float64).reshape(-1)
    off = deviations > RIGID_ATOL
    if off.any():
        log.warning("warning: %s: %d of %d %s rotations are off orthonormal by up to %.1e (largest |R^T R - I|; "
                    "files seqplanes writes are within %g): each was replaced by the nearest rotation (SVD)", where,
                    int(off.sum()), len(deviations), what, float(deviations.max()), RIGID_ATOL)


def are_rigid(T: np.ndarray, max_deviation: float = RIGID_ATOL) -> np.ndarray:
    """``[n]`` bool: which of the finite ``[n, 4, 4]`` transforms are rigid as :func:`rigid_pose` requires (``R^T R =
    I`` to ``max_deviation``, ``det R > 0``, last row ``0 0 0 1``); batched, for readers of many poses."""
    R = T[:, :3, :3]
    with np.errstate(all="ignore"):  # huge entries overflow to inf, which the tests below refuse
        orthonormal = np.isclose(np.swapaxes(R, 1, 2) @ R, np.eye(3), atol=max_deviation).all(axis=(1, 2))
        return orthonormal & (np.linalg.det(R) > 0) & np.isclose(T[:, 3], [0, 0, 0, 1]).all(axis=1)


def device(name: str, what: str = "the device") -> str:
    """A torch device string that this torch build can use (``cpu``, ``cuda``, ``cuda:N``, ``mps``), or
    ``InputError`` saying why not (unknown name, no CUDA in this build, no such GPU)."""
    import torch

    text = str(name).strip()
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        raise InputError(f"{what} {name!r} is not a torch device; use cpu or cuda (cuda:N for GPU N)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"{what} {name!r}: this torch build has no usable CUDA GPU (torch.cuda.is_available() "
                             "is False); use cpu, or install a CUDA build of torch")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(f"{what} {name!r}: there are only {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type == "mps":
        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            raise InputError(f"{what} {name!r}: MPS is not available here; use cpu")
    elif dev.type != "cpu":
        raise InputError(f"{what} {name!r}: seqplanes runs on cpu, cuda or mps")
    return text
