"""Read and validate the input of ``seqplanes reconstruct``: a sequence folder (``rgb/`` + ``cameras.json``) or a
bare folder of images (PNG, JPEG, HEIC), with intrinsics (given, or the focal length a camera wrote in EXIF),
optional ground-truth poses and plane-id maps, as lazy ``types.Frames``.

Every image header is checked up front (cheap: no pixel decoding), so a bad input fails before anything is written.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqplanes import geometry, validate
from seqplanes.errors import InputError
from seqplanes.io.paths import read_input_text
from seqplanes.io.sequence_folder import (
    CAMERAS_JSON,
    DEPTH_DIR,
    PLANE_ID_DIR,
    RGB_DIR,
    depth_path,
    list_images,
    plane_id_path,
    read_sequence_folder,
)
from seqplanes.progress import Progress, no_progress
from seqplanes.types import Frames

_EXIF_ORIENTATION = 0x0112
# EXIF tags of the focal length (CIPA DC-008): the Exif sub-IFD and what it holds
_EXIF_IFD = 0x8769
_FOCAL_LENGTH, _FOCAL_35MM = 0x920A, 0xA405
_FOCAL_PLANE_X, _FOCAL_PLANE_Y, _FOCAL_PLANE_UNIT = 0xA20E, 0xA20F, 0xA210
_PIXEL_X, _PIXEL_Y = 0xA002, 0xA003
# FocalPlaneResolutionUnit -> millimetres per unit (2 inch, 3 cm; 4 mm and 5 um are written by some cameras)
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)  # 43.27 mm: the 35 mm film frame (36 x 24 mm)
# Pillow modes we turn into 8-bit RGB; anything else (16-bit, float) is not a colour frame.
_COLOUR_MODES = {"RGB", "RGBA", "RGBX", "L", "LA", "P", "PA", "CMYK", "YCbCr"}
_FORMATS = ("PNG", "JPEG", "MPO", "HEIF")

log = logging.getLogger("seqplanes")


@functools.cache
def _register_heif() -> None:
    """Let Pillow open HEIC/HEIF (pillow-heif), once, when the first image is opened (not at import: importing the
    package fills no registries)."""
    from pillow_heif import register_heif_opener

    register_heif_opener()


# --------------------------------------------------------------------------------------------------
# lazy image access
# --------------------------------------------------------------------------------------------------


def _decode_rgb(path: Path) -> np.ndarray:
    from PIL import Image, ImageOps

    _register_heif()
    try:
        with warnings.catch_warnings(), Image.open(path) as im:
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # sizes were checked with the header
            im.load()
            # phone JPEGs store portrait shots sideways plus an EXIF orientation: show them as people see them
            rgb = ImageOps.exif_transpose(im).convert("RGB")
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:  # truncated / corrupt / bomb
        why = " ".join(str(e).split())  # one line (libheif ends its messages with a newline)
        raise InputError(f"cannot decode image {path} ({why}); re-export it as an 8-bit PNG or JPEG or remove "
                         "it") from e
    return np.array(rgb, dtype=np.uint8)  # a writable copy (np.asarray of a Pillow image is read-only)


class _FileSource(Sequence):
    """Lazy, read-only sequence over files of one size ``width x height``: ``source[i]`` decodes file ``i`` on
    demand (``_load``). Keeps only paths, so a long sequence streams with constant memory."""

    def __init__(self, paths: Sequence[str | Path], width: int, height: int):
        self.paths = tuple(Path(p) for p in paths)
        self.width = int(width)
        self.height = int(height)

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        return self._load(self.paths[i])

    def _load(self, path: Path) -> np.ndarray:
        raise NotImplementedError


class ImageSource(_FileSource):
    """Lazy ``[H, W, 3]`` uint8 frames: ``source[i]`` decodes file ``i`` on demand."""

    def _load(self, path: Path) -> np.ndarray:
        image = _decode_rgb(path)
        if image.shape[:2] != (self.height, self.width):
            raise InputError(
                f"{path} is {image.shape[1]}x{image.shape[0]} but the sequence is {self.width}x{self.height}; "
                "resize it to match or remove it"
            )
        return image

    def __repr__(self) -> str:
        return f"ImageSource({len(self)} images, {self.width}x{self.height})"


class PlaneIdSource(Sequence):
    """Lazy ``[H, W]`` uint16 ground-truth plane-id maps (``planes/*.png`` of a synthetic sequence)."""

    def __init__(self, paths: Sequence[str | Path]):
        self.paths = tuple(Path(p) for p in paths)

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        from PIL import Image

        try:
            with warnings.catch_warnings(), Image.open(self.paths[i]) as im:
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                if im.width * im.height > validate.MAX_IMAGE_PIXELS:
                    raise Image.DecompressionBombError(f"{im.width}x{im.height}")
                return np.asarray(im).astype(np.uint16)
        except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
            raise InputError(f"cannot read the plane-id map {self.paths[i]} ({e}); regenerate the sequence") from e


class DepthSource(_FileSource):
    """Lazy ``[h, w]`` float32 depth maps in metres, 0 = invalid (``depth/*.png``: 16-bit PNG in millimetres)."""

    def _load(self, path: Path) -> np.ndarray:
        from PIL import Image

        try:
            with Image.open(path) as im:
                mm = np.asarray(im)
        except (OSError, ValueError) as e:
            raise InputError(f"cannot decode depth map {path} ({e}); re-export it as a 16-bit PNG") from e
        if mm.dtype.kind not in "ui" or mm.shape != (self.height, self.width):
            raise InputError(f"{path} is {mm.shape[::-1]} {mm.dtype}, not a {self.width}x{self.height} 16-bit PNG "
                             "like the other depth maps; fix or remove it")
        return mm.astype(np.float32) / 1000.0

    def __repr__(self) -> str:
        return f"DepthSource({len(self)} depth maps, {self.width}x{self.height})"


def _depth_source(root: Path, names: Sequence[str]) -> DepthSource | None:
    """Depth maps of ``names`` (``root/depth/<stem>.png``) when every one exists, headers checked; else None."""
    depth_dir = root / DEPTH_DIR
    paths = [depth_path(root, n) for n in names]
    if not depth_dir.is_dir() or not all(p.is_file() for p in paths):
        return None
    from PIL import Image

    sizes = set()
    for p in paths:
        try:
            with Image.open(p) as im:
                mode, size = im.mode, im.size
        except (OSError, ValueError) as e:
            raise InputError(f"cannot read depth map {p} ({e}); re-export it as a 16-bit PNG or remove depth/") from e
        if mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise InputError(f"{p} has pixel mode {mode}; depth maps are 16-bit PNGs in millimetres (docs/formats.md)")
        sizes.add(size)
    if len(sizes) > 1:
        raise InputError(f"the depth maps in {depth_dir} have mixed sizes {sorted(sizes)}; give them one size")
    (width, height), = sizes
    return DepthSource(paths, width, height)


@dataclass(frozen=True)
class ExifFocal:
    """The focal length in pixels an image's EXIF gives, in the image as shown (after its EXIF orientation)."""

    fx: float
    fy: float
    tags: str  # what gave it, for Frames.intrinsics_source: "FocalLengthIn35mmFilm=26"


def _positive(value) -> float | None:
    """An EXIF number (int or rational) as a positive finite float, else None (0 means 'unknown' in EXIF)."""
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def exif_focal(exif, width: int, height: int, turned: bool) -> ExifFocal | None:
    """The focal length in pixels that an image's EXIF (a Pillow ``Image.Exif``) gives for a ``width x height``
    image as shown (``turned``: its orientation turns the stored image by 90 degrees), or None.

    ``FocalLengthIn35mmFilm`` first, with the diagonal convention: the 35 mm-equivalent focal length is the one that
    gives a 36 x 24 mm frame (diagonal 43.27 mm) the image's diagonal field of view, so
    ``f_px = f35 * hypot(W, H) / 43.27``. Phones write it so (an iPhone 8 at 4032 x 3024: 3.99 mm on a 4.92 x 3.69
    mm sensor, 28 written; the 36 mm width convention would give 29), and the two conventions agree on 3:2 images.
    The tag is whole millimetres, so K is exact only to +-0.5 / f35 (2% at 26 mm). Else ``FocalLength`` with
    ``FocalPlaneX/YResolution`` (pixels per ``FocalPlaneResolutionUnit`` on the sensor, for an image of
    ``PixelX/YDimension``; rescaled to this image's size)."""
    ifd = exif.get_ifd(_EXIF_IFD)
    f35 = _positive(ifd.get(_FOCAL_35MM))
    if f35 is not None:
        f = f35 * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM
        return ExifFocal(f, f, f"FocalLengthIn35mmFilm={f35:g}")
    f_mm = _positive(ifd.get(_FOCAL_LENGTH))
    res_x, res_y = _positive(ifd.get(_FOCAL_PLANE_X)), _positive(ifd.get(_FOCAL_PLANE_Y))
    unit = _UNIT_MM.get(ifd.get(_FOCAL_PLANE_UNIT, 2))  # the tag's default unit is the inch
    if f_mm is None or res_x is None or unit is None:
        return None
    res_y = res_y or res_x
    stored_w, stored_h = (height, width) if turned else (width, height)
    # the resolutions are of the sensor's full image; a resized copy says its original size in PixelX/YDimension
    scale_x = stored_w / (_positive(ifd.get(_PIXEL_X)) or stored_w)
    scale_y = stored_h / (_positive(ifd.get(_PIXEL_Y)) or stored_h)
    fx, fy = f_mm * res_x / unit * scale_x, f_mm * res_y / unit * scale_y
    if turned:
        fx, fy = fy, fx
    unit_name = {2: "inch", 3: "cm", 4: "mm", 5: "um"}[ifd.get(_FOCAL_PLANE_UNIT, 2)]
    return ExifFocal(fx, fy, f"FocalLength={f_mm:g}mm FocalPlaneXResolution={res_x:g}/{unit_name}")


@dataclass(frozen=True)
class _Header:
    size: tuple[int, int]  # (width, height) as shown, after the EXIF orientation
    focal: ExifFocal | None  # what the image's EXIF says of the focal length


def _check_header(path: Path) -> _Header:
    """An image's size (reading the header only: PNG chunks are CRC-checked, JPEG markers parsed) and EXIF focal
    length."""
    from PIL import Image, UnidentifiedImageError

    _register_heif()
    focal = None
    try:
        with warnings.catch_warnings(), Image.open(path) as im:
            # our pixel limit is below Pillow's bomb warning (89 MP); its error (179 MP) is reported as ours below
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            size, mode, fmt = im.size, im.mode, im.format
            if fmt in ("JPEG", "MPO", "HEIF"):
                warnings.simplefilter("ignore", UserWarning)  # Pillow's "Corrupt EXIF data": then it holds no focal
                exif = im.getexif()
                # JPEG EXIF orientation 5-8 turns the picture by 90 degrees when decoded (pillow-heif has applied
                # a HEIF's rotation already and reports the size as shown)
                turned = fmt != "HEIF" and exif.get(_EXIF_ORIENTATION, 1) in (5, 6, 7, 8)
                if turned:
                    size = size[::-1]
                focal = exif_focal(exif, size[0], size[1], turned)
            if fmt == "PNG":
                im.verify()  # walks the chunk CRCs without inflating pixels: catches truncation and corruption
    except UnidentifiedImageError as e:
        raise InputError(f"{path} is not a readable PNG or JPEG image (nor HEIC); replace or remove it") from e
    except Image.DecompressionBombError:
        raise InputError(f"{path} claims more than {2 * Image.MAX_IMAGE_PIXELS / 1e6:.0f} megapixels, far above the "
                         f"limit of {validate.MAX_IMAGE_PIXELS / 1e6:.0f} megapixels; downscale it or remove it "
                         "(docs/formats.md, Limits)") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise InputError(f"{path} is corrupt or truncated ({e}); re-export it or remove it") from e
    if fmt not in _FORMATS:
        raise InputError(f"{path} is a {fmt} file with an image suffix; convert it to PNG or JPEG")
    if mode not in _COLOUR_MODES:
        raise InputError(
            f"{path} has pixel mode {mode} (not 8-bit colour; a depth or id map?); give 8-bit RGB frames"
        )
    if size[0] <= 0 or size[1] <= 0:
        raise InputError(f"{path} has an empty image size {size}; replace or remove it")
    return _Header(validate.image_size(int(size[0]), int(size[1]), str(path)), focal)


def _exif_intrinsics(paths: Sequence[Path], headers: Sequence[_Header], width: int,
                     height: int) -> tuple[np.ndarray, str] | None:
    """``(K, source)`` from the frames' EXIF focal length (principal point at the centre), or None when no frame
    carries one. Frames whose focal lengths differ by more than 1% (a zoom between shots) are refused; frames
    without one beside frames with one are used with a warning; a focal length no camera has (field of view outside
    the limits) is ignored with a warning."""
    known = [(p, h.focal) for p, h in zip(paths, headers) if h.focal is not None]
    if not known:
        return None
    p0, f0 = known[0]
    for p, f in known[1:]:
        if abs(math.log(f.fx / f0.fx)) > 0.01 or abs(math.log(f.fy / f0.fy)) > 0.01:
            raise InputError(f"the frames' EXIF focal lengths differ: {p0.name} says {f0.tags} ({f0.fx:.1f} px), "
                             f"{p.name} {f.tags} ({f.fx:.1f} px): zoomed between shots? Give frames of one camera "
                             "setting, or the intrinsics (`intrinsics` K.txt or `fov_deg`)")
    if len(known) < len(paths):
        log.warning("warning: %d of the %d frames carry an EXIF focal length (%s); it is used for all of them",
                    len(known), len(paths), f0.tags)
    K = np.array([[f0.fx, 0.0, width / 2.0], [0.0, f0.fy, height / 2.0], [0.0, 0.0, 1.0]])
    try:
        validate.intrinsics_for_image(K, width, height, f"the EXIF focal length of {p0.name}")
    except InputError as e:
        log.warning("warning: ignoring it: %s", e)
        return None
    return K, f"exif {f0.tags}"


# --------------------------------------------------------------------------------------------------
# intrinsics and poses
# --------------------------------------------------------------------------------------------------


def check_intrinsics(K, where: str) -> np.ndarray:
    """``K`` as a float64 3x3 pinhole matrix, or ``InputError`` naming ``where`` (``validate.intrinsics``)."""
    return validate.intrinsics(K, where)


def _intrinsics_rows(text: str) -> list[list[str]]:
    """The number tokens of an intrinsics file by row: innermost ``[...]`` groups when the file is written with
    brackets on one line (``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``), else its lines. ``#`` starts a comment."""
    lines = [line.split("#", 1)[0] for line in text.splitlines()]
    lines = [line for line in lines if line.strip()]
    split = lambda part: [t for t in re.split(r"[\s,;\[\]()]+", part) if t]  # noqa: E731
    if len(lines) == 1 and re.search(r"[\[(][^\[\]()]*[\])]\s*,?\s*[\[(]", lines[0]):
        return [split(group) for group in re.findall(r"[\[(]([^\[\]()]*)[\])]", lines[0]) if split(group)]
    return [split(line) for line in lines if split(line)]


def parse_intrinsics_text(text: str, where: str) -> np.ndarray:
    """``K`` from the text of an intrinsics file: a 3x3 matrix (3 rows of 3, or 9 numbers on one line) or
    ``fx fy cx cy`` (4 numbers on one line, or one per line). Any other layout is refused, so a 2x2 matrix is
    never read as ``fx fy cx cy``."""
    rows = _intrinsics_rows(text)
    tokens = [t for row in rows for t in row]
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        raise InputError(
            f"{where} holds non-numbers ({tokens[:6]}...); write 'fx fy cx cy' or a 3x3 matrix"
        ) from None
    lengths = [len(row) for row in rows]
    if len(values) == 4 and lengths in ([4], [1, 1, 1, 1]):
        fx, fy, cx, cy = values
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif len(values) == 9 and lengths in ([3, 3, 3], [9], [1] * 9):
        K = np.array(values).reshape(3, 3)
    elif len(values) in (4, 9):
        raise InputError(
            f"{where} holds {len(values)} numbers in rows of {', '.join(map(str, lengths))}; write 'fx fy cx cy' on "
            "one line or a 3x3 matrix as 3 rows of 3 (a 2x2 matrix is not an intrinsics matrix)"
        )
    else:
        raise InputError(
            f"{where} holds {len(values)} numbers; write 4 ('fx fy cx cy') or 9 (a 3x3 matrix)"
        )
    return check_intrinsics(K, where)


def read_intrinsics_file(path: str | Path) -> np.ndarray:
    """``K`` from a text file holding a 3x3 matrix (9 numbers) or ``fx fy cx cy`` (4 numbers), see
    :func:`parse_intrinsics_text`. Numbers may be separated by spaces, commas, brackets or newlines; ``#`` starts a
    comment."""
    text = read_input_text(path, "intrinsics file", "give a text file with fx fy cx cy or a 3x3 K")
    return parse_intrinsics_text(text, f"intrinsics file {path}")


def user_intrinsics(intrinsics: str | Path | None, fov_deg: float | None, width: int,
                    height: int) -> tuple[np.ndarray, str] | None:
    """``(K, source)`` from what the user gave for images of ``width x height``: an intrinsics file, else a
    horizontal field of view in degrees (principal point at the centre); None when neither was given. ``source`` is
    what ``Frames.intrinsics_source`` records (``--intrinsics FILE``, ``--fov DEG``)."""
    if intrinsics is not None and fov_deg is not None:
        raise InputError("give either `intrinsics` or `fov_deg`, not both")
    if intrinsics is not None:
        K = read_intrinsics_file(intrinsics)
        source, k_where = f"--intrinsics {intrinsics}", f"intrinsics file {intrinsics}"
    elif fov_deg is not None:
        if not (isinstance(fov_deg, int | float) and 1.0 <= float(fov_deg) <= 179.0):
            raise InputError(f"`fov_deg` must be a horizontal field of view in degrees between 1 and 179, "
                             f"got {fov_deg!r}")
        K = geometry.intrinsics_from_fov(float(fov_deg), width, height)
        source = f"--fov {float(fov_deg):g}"  # Frames.intrinsics_source, recorded in scene.json
        k_where = f"`fov_deg` {float(fov_deg):g}"
    else:
        return None
    validate.intrinsics_for_image(K, width, height, k_where)
    return K, source


def _check_pose(T, where: str) -> np.ndarray:
    """``T`` as a finite rigid ``world_from_cam`` (:func:`seqplanes.validate.rigid_pose`)."""
    return validate.rigid_pose(T, where)


def parse_tum_poses(text: str, where: str) -> dict[float, np.ndarray]:
    """``{timestamp: world_from_cam [4, 4]}`` from the text of a TUM trajectory (``t tx ty tz qx qy qz qw`` per
    line, ``#`` comments); a line that is not 8 finite numbers with a unit quaternion, or a repeated timestamp, is
    refused naming ``where:line``."""
    poses: dict[float, np.ndarray] = {}
    first_line: dict[float, int] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        try:
            values = [float(v) for v in parts]
        except ValueError:
            values = []
        if len(values) != 8 or not all(map(math.isfinite, values)):
            raise InputError(f"{where}:{lineno}: expected 'timestamp tx ty tz qx qy qz qw' (8 finite numbers), "
                             f"got {line[:120]!r}")
        t, tx, ty, tz, qx, qy, qz, qw = values
        norm = math.sqrt(sum(v * v for v in (qx, qy, qz, qw))) if max(map(abs, (qx, qy, qz, qw))) < 1e6 else math.inf
        if abs(norm - 1.0) > 1e-2:
            raise InputError(f"{where}:{lineno}: the quaternion (qx qy qz qw) is not unit length (norm {norm:.4g})")
        if t in poses:
            raise InputError(f"{where}:{lineno}: timestamp {t!r} repeats line {first_line[t]}; give one pose per "
                             "timestamp")
        first_line[t] = lineno
        poses[t] = geometry.make_pose(geometry.quat_to_matrix([qx, qy, qz, qw]), [tx, ty, tz])
    if not poses:
        raise InputError(f"pose file {where} holds no poses; expected lines 'timestamp tx ty tz qx qy qz qw'")
    return poses


def read_tum_poses(path: str | Path) -> dict[float, np.ndarray]:
    """``{timestamp: world_from_cam [4, 4]}`` from a TUM trajectory file (``t tx ty tz qx qy qz qw`` per line).

    TUM poses are camera-to-world (the camera centre and orientation in the world), i.e. ``world_from_cam``.
    """
    text = read_input_text(path, "pose file", "give a TUM file 'timestamp tx ty tz qx qy qz qw'")
    return parse_tum_poses(text, str(path))


def _tum_poses_for(names: Sequence[str], path: Path, tolerance_s: float = 0.02) -> np.ndarray:
    """Poses for frames whose file stem is a timestamp, matched to the nearest line within ``tolerance_s``."""
    times = []
    for name in names:
        try:
            t = float(Path(name).stem)
            if not math.isfinite(t):
                raise ValueError(t)
        except ValueError:
            raise InputError(
                f"frame {name}: `gt_poses_tum` matches frames by timestamp, but the file name is not one "
                "(expected e.g. 1341847980.722988.png)"
            ) from None
        times.append(t)
    return _tum_poses_at(names, times, path, tolerance_s)


def _tum_poses_at(names: Sequence[str], times: Sequence[float], path: Path, tolerance_s: float = 0.02) -> np.ndarray:
    """Poses at the frames' ``times`` (seconds), each the nearest line of the TUM file within ``tolerance_s``."""
    poses = read_tum_poses(path)
    stamps = np.array(sorted(poses))
    out = []
    for name, t in zip(names, times):
        j = int(np.argmin(np.abs(stamps - t)))
        if abs(stamps[j] - t) > tolerance_s:
            raise InputError(
                f"{path} has no pose within {tolerance_s * 1000:.0f} ms of frame {name} (nearest {stamps[j]:.6f}); "
                "give the poses at the frame timestamps"
            )
        out.append(poses[float(stamps[j])])
    return np.stack(out)


# --------------------------------------------------------------------------------------------------
# the reader
# --------------------------------------------------------------------------------------------------


def read_frames(
    path: str | Path,
    *,
    intrinsics: str | Path | None = None,
    fov_deg: float | None = None,
    stride: int | None = None,
    max_frames: int | None = None,
    gt_poses_tum: str | Path | None = None,
    fps: float | None = None,
    intrinsics_required: bool = True,
    progress: Progress | None = None,
) -> Frames:
    """Read a sequence folder, a bare folder of images or a video file into lazy :class:`~seqplanes.types.Frames`.

    ``path`` is a sequence folder (``rgb/`` + ``cameras.json``, docs/formats.md) or a folder of PNG/JPEG/HEIC
    files, or a video (``io.video.read_video``: frames chosen by content, or every ``stride``-th, or ``fps`` per
    second). Intrinsics come from ``intrinsics`` (a file: 3x3 or ``fx fy cx cy``), else ``fov_deg`` (horizontal field
    of view), else ``cameras.json``, else the focal length in the images' EXIF (:func:`exif_focal`; principal point
    at the centre); ``Frames.intrinsics_source`` records which. With none of them the frames are refused, unless
    ``intrinsics_required`` is False: then ``Frames.K`` is None and ``intrinsics_source`` empty, for
    ``calibration.with_intrinsics`` to estimate (a video carries no focal length: it is given or estimated). Frames
    are taken in natural order,
    every ``stride``-th, at most ``max_frames``. Ground-truth poses come from ``cameras.json`` (when every kept
    frame has one) or ``gt_poses_tum`` (TUM file, frames matched by timestamp = file stem). Every kept image's
    header is verified here; pixels are decoded lazily by ``Frames.images[i]``.

    Raises ``InputError`` naming the file and the fix for every problem a user can correct.
    """
    progress = progress or no_progress
    root = Path(path)
    if intrinsics is not None and fov_deg is not None:
        raise InputError("give either `intrinsics` or `fov_deg`, not both")
    if not root.is_dir():
        from seqplanes.io.video import is_video_file

        if is_video_file(root):
            return _read_video(root, intrinsics=intrinsics, fov_deg=fov_deg, stride=stride, max_frames=max_frames,
                               gt_poses_tum=gt_poses_tum, fps=fps, intrinsics_required=intrinsics_required,
                               progress=progress)
    stride = _check_folder_selection(root, stride, max_frames, fps)
    image_dir, paths = _select_images(root, stride, max_frames)
    names = tuple(p.name for p in paths)

    # headers first: nothing is decoded and nothing written before every file is known to be sound
    headers = [_check_header(p) for p in progress(paths, desc="reading", total=len(paths))]
    width, height = _one_size(paths, headers)
    cameras_path = root / CAMERAS_JSON
    cameras = read_sequence_folder(root).cameras if cameras_path.exists() else None
    K, source = _folder_intrinsics(intrinsics, fov_deg, cameras, cameras_path, image_dir, paths, headers, width,
                                   height, intrinsics_required)
    gt = _folder_gt_poses(names, gt_poses_tum, cameras, cameras_path)
    with_ground_truth = image_dir != root  # a sequence folder (rgb/): planes/ and depth/ may sit beside it
    return Frames(
        images=ImageSource(paths, width, height),
        names=names,
        K=K,
        width=width,
        height=height,
        gt_world_from_cam=gt,
        intrinsics_source=source,
        root=str(root),
        gt_plane_ids=_plane_id_source(root, names) if with_ground_truth else None,
        gt_depth=_depth_source(root, names) if with_ground_truth else None,
    )


def _check_folder_selection(root: Path, stride, max_frames, fps) -> int:
    """The stride (default 1) of a folder input, with ``max_frames`` checked and ``fps`` refused; ``InputError``
    for a folder that does not exist or a path that is neither a folder nor a video."""
    if fps is not None:
        raise InputError(f"`fps` chooses frames of a video by their timestamps; {root} is not a video (give `stride`)")
    stride = 1 if stride is None else stride
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise InputError(f"`stride` must be a positive integer, got {stride!r}")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1):
        raise InputError(f"`max_frames` must be a positive integer, got {max_frames!r}")
    if not root.exists():
        raise InputError(f"input folder {root} does not exist; give a sequence folder or a folder of images")
    if not root.is_dir():
        raise InputError(f"input {root} is not a folder or a video; give the folder holding the images (or rgb/ + "
                         "cameras.json), or a video file (mp4, mov, mkv, webm)")
    return stride


def _select_images(root: Path, stride: int, max_frames: int | None) -> tuple[Path, list[Path]]:
    """``(image folder, kept image paths)``: ``rgb/`` of a sequence folder or the folder itself, every ``stride``-th
    image in natural order, at most ``max_frames``."""
    cameras_path = root / CAMERAS_JSON
    image_dir = root / RGB_DIR if (root / RGB_DIR).is_dir() else root
    if cameras_path.exists() and image_dir == root:
        raise InputError(f"{root} has cameras.json but no rgb/ folder; put the frames in {root / RGB_DIR}")
    all_paths = list_images(image_dir)
    if not all_paths:
        raise InputError(f"no PNG or JPEG images (nor HEIC) in {image_dir}; give a folder of frames (or a sequence "
                         "folder)")
    paths = all_paths[::stride]
    if max_frames is not None:
        paths = paths[:max_frames]
    return image_dir, paths


def _one_size(paths: list[Path], headers: list) -> tuple[int, int]:
    """The ``(width, height)`` every image has; ``InputError`` naming the first that differs."""
    sizes = [h.size for h in headers]
    width, height = sizes[0]
    for p, size in zip(paths, sizes):
        if size != (width, height):
            raise InputError(
                f"mixed resolutions: {p} is {size[0]}x{size[1]} but {paths[0].name} is {width}x{height}; "
                "resize the frames to one size"
            )
    return width, height


def _folder_intrinsics(intrinsics, fov_deg, cameras, cameras_path: Path, image_dir: Path, paths: list[Path],
                       headers: list, width: int, height: int,
                       intrinsics_required: bool) -> tuple[np.ndarray | None, str]:
    """``(K, source)`` of a folder input: ``intrinsics`` / ``fov_deg``, else ``cameras.json``, else the EXIF focal
    length, else ``(None, "")`` where none is required; ``InputError`` otherwise."""
    given = user_intrinsics(intrinsics, fov_deg, width, height)
    if given is not None:
        return given
    if cameras is not None:
        K = check_intrinsics(cameras.K_as_written, str(cameras_path))
        if (cameras.width, cameras.height) != (width, height):
            raise InputError(
                f"{cameras_path} says {cameras.width}x{cameras.height} but the frames are {width}x{height}; "
                "fix width/height and K there"
            )
        validate.intrinsics_for_image(K, width, height, str(cameras_path))
        return K, "cameras.json"
    if (from_exif := _exif_intrinsics(paths, headers, width, height)) is not None:
        K, source = from_exif
        validate.intrinsics_for_image(K, width, height, "the EXIF focal length")
        return K, source
    if not intrinsics_required:
        return None, ""
    raise InputError(
        f"no intrinsics for the images in {image_dir} (and no focal length in their EXIF): add cameras.json (a "
        "sequence folder), or pass `intrinsics` K.txt (3x3 or 'fx fy cx cy') or `fov_deg` DEGREES"
    )


def _folder_gt_poses(names: tuple[str, ...], gt_poses_tum, cameras, cameras_path: Path) -> np.ndarray | None:
    """Ground-truth ``world_from_cam`` of the kept frames: from the TUM file ``gt_poses_tum``, else from
    ``cameras.json`` when it gives every kept frame one (a warning when it gives only some), else None."""
    if gt_poses_tum is not None:
        return _tum_poses_for(names, Path(gt_poses_tum))
    if cameras is None or not cameras.poses:
        return None
    known = [n for n in names if n in cameras.poses]
    if len(known) == len(names):
        return np.stack([cameras.poses[n] for n in names])
    log.warning("warning: %s gives world_from_cam for %d of the %d frames used; no ground-truth pose errors "
                "are reported (give a pose for every frame, or none)", cameras_path, len(known), len(names))
    return None


def _plane_id_source(root: Path, names: tuple[str, ...]) -> PlaneIdSource | None:
    """The ``planes/`` maps of a sequence folder when every kept frame has one."""
    if not (root / PLANE_ID_DIR).is_dir():
        return None
    plane_paths = [plane_id_path(root, n) for n in names]
    return PlaneIdSource(plane_paths) if all(p.is_file() for p in plane_paths) else None


def _read_video(path: Path, *, intrinsics, fov_deg, stride, max_frames, gt_poses_tum, fps, intrinsics_required,
                progress) -> Frames:
    """A video input (``io.video``); ground-truth poses from a TUM file are matched to the frames' timestamps."""
    from seqplanes.io.keyframes import KeyframeOptions
    from seqplanes.io.video import read_video

    frames = read_video(path, intrinsics=intrinsics, fov_deg=fov_deg, intrinsics_required=intrinsics_required,
                        progress=progress, keyframes=KeyframeOptions(stride=stride, fps=fps, max_frames=max_frames))
    if gt_poses_tum is None:
        return frames
    try:
        gt = _tum_poses_at(frames.names, [s.time_s for s in frames.sources], Path(gt_poses_tum))
    except BaseException:
        frames.images.close()
        raise
    return dataclasses.replace(frames, gt_world_from_cam=gt)
