"""The one owner of the sequence folder (docs/formats.md): ``rgb/`` + ``cameras.json`` and the optional ``depth/``,
``planes/``, ``planes.json`` and ``pairs.json``, read into a typed :class:`SequenceFolder` and validated once, plus
the writers ``seqplanes synth`` uses. Every reader of the format (frames, datasets, benchmark, oracle) goes through it.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from seqplanes import validate
from seqplanes.errors import InputError
from seqplanes.io.paths import read_input_text

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".heic", ".heif")  # HEIC/HEIF through pillow-heif
CAMERAS_JSON, PLANES_JSON, PAIRS_JSON = "cameras.json", "planes.json", "pairs.json"
RGB_DIR, DEPTH_DIR, PLANE_ID_DIR = "rgb", "depth", "planes"


def natural_key(name: str) -> list:
    """Sort key that orders ``frame2.png`` before ``frame10.png`` (digit runs compare as numbers)."""
    return [(0, int(part), part) if part.isdigit() else (1, 0, part.lower()) for part in re.split(r"(\d+)", name)]


def list_images(folder: Path) -> list[Path]:
    """PNG/JPEG/HEIC files of ``folder`` (not recursive, no hidden files) in natural order."""
    files = [
        p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")
    ]
    return sorted(files, key=lambda p: natural_key(p.name))


# --------------------------------------------------------------------------------------------------
# cameras.json
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cameras:
    """A validated cameras.json: one pinhole camera for every frame, the frames in file order, their poses."""

    width: int  # pixels of the rgb/ frames
    height: int
    K_as_written: Any  # the "K" entry, checked where it is used (``SequenceFolder.K``): --intrinsics may replace it
    frame_names: tuple[str, ...]  # the "frames" entries, in file order (pairs.json indexes them)
    poses: dict[str, np.ndarray] = field(default_factory=dict)  # name -> world_from_cam [4, 4] where given


def parse_cameras_json(data, where: str, images) -> Cameras:
    """Validate a cameras.json object (docs/formats.md) against the file names in ``rgb/`` (``images``).

    Refused, naming the entry: a missing or non-positive width/height, no K, frames that are not a list of objects
    with a string ``name``, a name that is not a plain file name in rgb/ (a path, ``..``), a name given twice, a name
    with no such file in rgb/, and a ``world_from_cam`` that is not a finite rigid transform: a rotation up to
    ``validate.MAX_REORTHONORMALIZE`` off orthonormal (a SLAM system's poses) is projected onto the nearest one, with
    one warning for the file naming the largest deviation.
    """
    if not isinstance(data, dict) or "K" not in data:
        raise InputError(f"{where} has no 'K'; it needs width, height, K and frames (see docs/formats.md)")
    for key in ("width", "height"):
        value = data.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise InputError(f"{where}: '{key}' must be a positive integer, got {value!r}")
    frames = data.get("frames", [])
    if not isinstance(frames, list) or not all(isinstance(f, dict) and isinstance(f.get("name"), str) for f in frames):
        raise InputError(f"{where}: 'frames' must be a list of {{\"name\": ..., \"world_from_cam\": ...}} objects")
    on_disk = set(images)
    poses: dict[str, np.ndarray] = {}
    deviations: list[float] = []  # of the rotations as written: a SLAM system's drift off orthonormal
    seen: dict[str, int] = {}
    for i, f in enumerate(frames):
        name = f["name"]
        tag = f"{where}: frames[{i}] {name!r}"
        if not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
            raise InputError(f"{tag} is not a file name in rgb/ (no folders, no '..'); name a frame of rgb/")
        if name in seen:
            raise InputError(f"{tag} repeats frames[{seen[name]}]; give each frame once")
        seen[name] = i
        if name not in on_disk:
            raise InputError(f"{tag} names no image in rgb/; fix the name or remove the entry")
        if "world_from_cam" in f:
            poses[name] = validate.rigid_pose(f["world_from_cam"], f"{where} frame {name}",
                                              max_deviation=validate.MAX_REORTHONORMALIZE)
            deviations.append(float(validate.rotation_deviation(np.asarray(f["world_from_cam"], dtype=np.float64))))
    validate.note_reorthonormalized(where, deviations)
    return Cameras(width=data["width"], height=data["height"], K_as_written=data["K"], frame_names=tuple(seen),
                   poses=poses)


def _load_json(path: Path, what: str, fix: str):
    """The JSON object of the user's file ``path`` (``what``: "cameras file"), or ``InputError`` naming it."""
    text = read_input_text(path, what, fix)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{path} is not valid JSON ({e}); fix it (see docs/formats.md)") from None
    except RecursionError:
        raise InputError(f"{path} is nested too deeply to be a {path.name} (see docs/formats.md)") from None


def read_cameras_json(path: Path, images) -> Cameras:
    """:func:`parse_cameras_json` of the file ``path``."""
    data = _load_json(path, "cameras file", "give a cameras.json (see docs/formats.md)")
    return parse_cameras_json(data, str(path), images)


# --------------------------------------------------------------------------------------------------
# the folder
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SequenceFolder:
    """A sequence folder whose cameras.json was read and validated (:func:`read_sequence_folder`); the optional
    parts are flagged here and read by :func:`read_planes_json` / :func:`read_pairs_json` when used."""

    root: Path
    cameras: Cameras
    has_depth: bool  # a depth/ folder (16-bit PNG, millimetres)
    has_plane_ids: bool  # a planes/ folder (16-bit PNG global plane ids)
    has_planes_json: bool
    has_pairs_json: bool

    @property
    def frame_names(self) -> tuple[str, ...]:
        return self.cameras.frame_names

    @property
    def width(self) -> int:
        return self.cameras.width

    @property
    def height(self) -> int:
        return self.cameras.height

    @property
    def cameras_path(self) -> Path:
        return self.root / CAMERAS_JSON

    @property
    def K(self) -> np.ndarray:
        """The validated ``[3, 3]`` intrinsics of cameras.json (``InputError`` naming the file)."""
        return validate.intrinsics(self.cameras.K_as_written, str(self.cameras_path))

    @property
    def has_all_poses(self) -> bool:
        """Whether every frame of cameras.json has a ``world_from_cam``."""
        return len(self.cameras.poses) == len(self.frame_names)

    def world_from_cam(self, name: str) -> np.ndarray | None:
        """Ground-truth ``[4, 4]`` pose of frame ``name``, or None where cameras.json gives none."""
        return self.cameras.poses.get(name)

    def rgb_path(self, name: str) -> Path:
        return self.root / RGB_DIR / name

    def depth_path(self, name: str) -> Path:
        return depth_path(self.root, name)

    def plane_id_path(self, name: str) -> Path:
        return plane_id_path(self.root, name)


def depth_path(root: str | os.PathLike, name: str) -> Path:
    """``root/depth/<stem>.png`` of frame ``name`` (a depth map is a PNG whatever the frame's format)."""
    return Path(root) / DEPTH_DIR / (Path(name).stem + ".png")


def plane_id_path(root: str | os.PathLike, name: str) -> Path:
    """``root/planes/<stem>.png``: the global plane-id map of frame ``name``."""
    return Path(root) / PLANE_ID_DIR / (Path(name).stem + ".png")


def is_sequence_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds a cameras.json (what makes a folder a sequence folder rather than a folder of them)."""
    return (Path(path) / CAMERAS_JSON).is_file()


def read_sequence_folder(path: str | os.PathLike) -> SequenceFolder:
    """Read and validate the sequence folder ``path``: ``rgb/`` and its ``cameras.json`` (every entry checked,
    :func:`parse_cameras_json`); which optional parts exist. ``InputError`` naming the file and the fix."""
    root = Path(path)
    if not root.is_dir():
        raise InputError(f"sequence folder {root} does not exist or is not a folder; give a folder with rgb/ and "
                         "cameras.json (docs/formats.md)")
    if not (root / RGB_DIR).is_dir():
        raise InputError(f"{root} has cameras.json but no rgb/ folder; put the frames in {root / RGB_DIR}")
    images = [p.name for p in list_images(root / RGB_DIR)]
    cameras = read_cameras_json(root / CAMERAS_JSON, images)
    return SequenceFolder(root=root, cameras=cameras, has_depth=(root / DEPTH_DIR).is_dir(),
                          has_plane_ids=(root / PLANE_ID_DIR).is_dir(),
                          has_planes_json=(root / PLANES_JSON).is_file(), has_pairs_json=(root / PAIRS_JSON).is_file())


def find_sequence_folders(root: str | os.PathLike) -> list[Path]:
    """``root`` itself if it is a sequence folder (has cameras.json), else its sub-folders that are, sorted;
    ``FileNotFoundError`` when there are none."""
    root = Path(root)
    if is_sequence_folder(root):
        return [root]
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a folder")
    seqs = sorted(p for p in root.iterdir() if is_sequence_folder(p))
    if not seqs:
        raise FileNotFoundError(f"no sequence folders (with cameras.json) in {root}")
    return seqs


# --------------------------------------------------------------------------------------------------
# planes.json and pairs.json
# --------------------------------------------------------------------------------------------------


def _float_of(x) -> float | None:
    """``x`` as a float when it is a JSON number a float holds (not a bool, not a 400-digit integer), else None."""
    if not isinstance(x, int | float) or isinstance(x, bool):
        return None
    try:
        return float(x)
    except OverflowError:
        return None


def _is_finite_number(x) -> bool:
    value = _float_of(x)
    return value is not None and math.isfinite(value)


def parse_planes_json(data, where: str) -> dict[int, tuple[np.ndarray, float]]:
    """``{id: (normal [3], offset)}`` in world coordinates (``normal . X = offset``) of a planes.json object;
    refused naming the entry: no ``planes`` list, an id that is not a positive integer or repeats, a normal that
    is not 3 finite numbers of unit length (within 1e-3), a non-finite offset."""
    def refuse(detail: str):
        return InputError(f"{where} is not a planes.json of FORMATS.md ({detail}); regenerate the sequence")

    planes = data.get("planes") if isinstance(data, dict) else None
    if not isinstance(planes, list):
        raise refuse("no 'planes' list")
    out: dict[int, tuple[np.ndarray, float]] = {}
    for i, p in enumerate(planes):
        if not isinstance(p, dict) or not {"id", "normal", "offset"} <= set(p):
            raise refuse(f"planes[{i}] needs 'id', 'normal' and 'offset'")
        pid, normal, offset = p["id"], p["normal"], p["offset"]
        if isinstance(pid, bool) or not isinstance(pid, int) or pid < 1:
            raise refuse(f"planes[{i}]: 'id' must be a positive integer, got {pid!r}")
        if pid in out:
            raise refuse(f"planes[{i}]: id {pid} is given twice")
        if not (isinstance(normal, list) and len(normal) == 3 and all(map(_is_finite_number, normal))):
            raise refuse(f"planes[{i}]: 'normal' must be 3 finite numbers")
        n = np.asarray([float(x) for x in normal], dtype=np.float64)
        norm = math.sqrt(sum(x * x for x in n)) if np.abs(n).max() < 1e6 else math.inf
        if abs(norm - 1.0) > 1e-3:
            raise refuse(f"planes[{i}]: 'normal' is not unit length (norm {norm:.4g})")
        if not _is_finite_number(offset):
            raise refuse(f"planes[{i}]: 'offset' must be a finite number, got {offset!r}")
        out[pid] = (n, float(offset))
    return out


def read_planes_json(root: str | os.PathLike) -> dict[int, tuple[np.ndarray, float]]:
    """:func:`parse_planes_json` of the planes.json of the sequence folder ``root``."""
    path = Path(root) / PLANES_JSON
    data = _load_json(path, "planes file", "regenerate the sequence with `seqplanes synth`")
    return parse_planes_json(data, str(path))


def parse_pairs_json(data, where: str, num_frames: int) -> dict[tuple[int, int], float]:
    """``{(a, b): overlap}`` of a pairs.json object, ``a`` and ``b`` indexing the frames of cameras.json; refused
    naming the entry: no ``pairs`` list, an entry without integer ``a``, ``b`` and a number ``overlap``, and a pair
    outside the ``num_frames`` frames or of a frame with itself."""
    pairs = data.get("pairs") if isinstance(data, dict) else None
    if not isinstance(pairs, list):
        raise InputError(f"{where} is malformed (no 'pairs' list); regenerate the sequences with `seqplanes synth`")
    out: dict[tuple[int, int], float] = {}
    for i, p in enumerate(pairs):
        ok = isinstance(p, dict) and all(isinstance(p.get(k), int) and not isinstance(p.get(k), bool)
                                         for k in ("a", "b")) and _float_of(p.get("overlap")) is not None
        if not ok:
            raise InputError(f"{where}: pairs[{i}] is malformed (it needs integer 'a' and 'b' and a number "
                             "'overlap'); regenerate the sequences with `seqplanes synth`")
        a, b = p["a"], p["b"]
        if not (0 <= a < num_frames and 0 <= b < num_frames and a != b):
            raise InputError(f"{where}: pair ({a}, {b}) is outside its {num_frames} frames")
        out[(a, b)] = float(p["overlap"])
    return out


def read_pairs_json(folder: SequenceFolder) -> dict[tuple[int, int], float]:
    """:func:`parse_pairs_json` of ``folder``'s pairs.json."""
    path = folder.root / PAIRS_JSON
    data = _load_json(path, "pairs file", "regenerate the sequence with `seqplanes synth`")
    return parse_pairs_json(data, str(path), len(folder.frame_names))


# --------------------------------------------------------------------------------------------------
# writing (seqplanes synth)
# --------------------------------------------------------------------------------------------------


def frame_name(index: int) -> str:
    """File name of frame ``index`` in a written sequence folder (``000000.png``)."""
    return f"{index:06d}.png"


def depth_to_png(depth: np.ndarray) -> np.ndarray:
    """Metres ``[H, W]`` -> uint16 millimetres (0 stays 0 = no depth; beyond 65.535 m saturates)."""
    return np.clip(np.round(np.asarray(depth, np.float64) * 1000.0), 0, 65535).astype(np.uint16)


def _save_png(arr: np.ndarray, path: Path) -> None:
    Image.fromarray(arr).save(path, format="PNG", compress_level=6)


def make_sequence_dirs(folder: str | os.PathLike) -> None:
    """``rgb/``, ``depth/`` and ``planes/`` inside the existing (empty) ``folder``."""
    for sub in (RGB_DIR, DEPTH_DIR, PLANE_ID_DIR):
        (Path(folder) / sub).mkdir()


def write_frame(folder: str | os.PathLike, name: str, *, image: np.ndarray, depth: np.ndarray,
                plane_ids: np.ndarray) -> None:
    """Frame ``name``: ``rgb/`` (``[H, W, 3]`` uint8), ``depth/`` (metres -> 16-bit millimetres) and ``planes/``
    (``[H, W]`` global plane ids -> 16-bit) PNGs."""
    folder = Path(folder)
    _save_png(image, folder / RGB_DIR / name)
    _save_png(depth_to_png(depth), folder / DEPTH_DIR / name)
    _save_png(plane_ids.astype(np.uint16), folder / PLANE_ID_DIR / name)


def write_json(folder: str | os.PathLike, name: str, obj: dict) -> None:
    """``folder/name`` (cameras.json, planes.json or pairs.json) as the synth writer lays it out (indent 1)."""
    if name not in (CAMERAS_JSON, PLANES_JSON, PAIRS_JSON):
        raise ValueError(f"{name} is not a json file of a sequence folder")
    (Path(folder) / name).write_text(json.dumps(obj, indent=1) + "\n")
