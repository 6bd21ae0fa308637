"""Synthetic sequences end to end: room + trajectory + renders in memory, and the on-disk sequence folder
(rgb/, depth/, planes/, cameras.json, planes.json, pairs.json) of docs/formats.md.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqplanes import validate
from seqplanes.errors import InputError
from seqplanes.geometry import intrinsics_from_fov, pair_overlap, relative_pose, rotation_angle
from seqplanes.io.atomic import atomic_dir
from seqplanes.io.sequence_folder import (
    CAMERAS_JSON,
    PAIRS_JSON,
    PLANES_JSON,
    frame_name,
    make_sequence_dirs,
    write_frame,
    write_json,
)
from seqplanes.progress import Progress, no_progress
from seqplanes.synth.assets import Catalog
from seqplanes.synth.furnish import STYLES, build_room, resolve_style
from seqplanes.synth.options import Mode, Style
from seqplanes.synth.render import CameraDrift, RenderedFrame, RoomRenderer, Shutter
from seqplanes.synth.scenes import Room
from seqplanes.synth.trajectories import DEFAULT_TARGETS, MODES, NoUsableView, TrajectoryTargets, make_trajectory

FORMAT = "seqplanes.synth/1"


@dataclass(frozen=True)
class Sequence:
    """A rendered sequence in memory: the room, intrinsics and every frame with its ground truth."""

    room: Room
    K: np.ndarray  # [3, 3]
    width: int
    height: int
    fov_deg: float
    mode: str
    frames: tuple[RenderedFrame, ...]
    overlaps: tuple[float, ...]  # adjacent pairs (i, i + 1), measured at full resolution
    shutter: Shutter = Shutter()  # how the frames integrated light (default: one ray per pixel, no motion blur)
    near_views: float = 0.0  # the path's TrajectoryTargets.near_views (share of paths starting close to a top)

    @property
    def world_from_cam(self) -> np.ndarray:
        """``[n, 4, 4]``."""
        return np.stack([f.world_from_cam for f in self.frames])


def texel_for(K: np.ndarray, distance: float = 2.0) -> float:
    """Texture detail that matches the pixel footprint at ``distance`` metres (clipped to 0.8-4 cm)."""
    return float(np.clip(distance / float(K[0, 0]), 0.008, 0.04))


def sequence_rngs(seed: int, index: int) -> tuple[int, np.random.Generator, np.random.Generator]:
    """(room seed, trajectory generator, photometric generator) of sequence ``index`` of a run with ``seed``."""
    ss = np.random.SeedSequence([int(seed), int(index), 0x51AB])
    room_ss, traj_ss, photo_ss = ss.spawn(3)
    room_seed = int(room_ss.generate_state(1, np.uint32)[0])
    return room_seed, np.random.default_rng(traj_ss), np.random.default_rng(photo_ss)


def render_sequence(seed: int, index: int, n_frames: int, mode: str, size: tuple[int, int],
                    fov_deg: float | None = None, targets: TrajectoryTargets = DEFAULT_TARGETS,
                    progress: Progress = no_progress, style: str = "procedural", catalog: Catalog | None = None,
                    room_attempts: int = 4, shutter: Shutter | None = None) -> Sequence:
    """Sequence ``index`` of a run with ``seed``: ``n_frames`` views of one room at ``size = (W, H)``.

    The field of view is drawn from 55-75 degrees unless given. ``style``: ``procedural`` rooms
    (``scenes.make_room``, per-frame camera jitter) or ``catalogue`` rooms furnished from ``catalog``
    (``furnish.make_furnished_room``, a camera whose exposure drifts along the video). A room where no usable
    camera path exists is replaced by another, at most ``room_attempts - 1`` times. Deterministic in (seed, index,
    n_frames, mode, size, fov_deg, style, catalogue).
    """
    width, height = int(size[0]), int(size[1])
    if width <= 0 or height <= 0 or n_frames < 1:
        raise ValueError(f"need a positive size and n_frames >= 1, got {size} and {n_frames}")
    room_seed, traj_rng, photo_rng = sequence_rngs(seed, index)
    if fov_deg is None:
        fov_deg = float(traj_rng.uniform(55.0, 75.0))
    K = intrinsics_from_fov(fov_deg, width, height)
    for attempt in range(room_attempts):
        if attempt:  # a replacement room and path, drawn from (room seed, attempt) only
            ss = np.random.SeedSequence([room_seed, attempt, 0x2E])
            room_seed, traj_rng = int(ss.generate_state(1, np.uint32)[0]), np.random.default_rng(ss.spawn(1)[0])
        room = build_room(room_seed, style, catalog)
        renderer = RoomRenderer(room, texel=texel_for(K))
        try:
            poses = make_trajectory(mode, room, renderer, K, width, height, n_frames, traj_rng, targets)
            break
        except NoUsableView:
            if attempt == room_attempts - 1:
                raise
    camera = CameraDrift(photo_rng) if style == "catalogue" else None
    shutter = shutter or Shutter()
    shutter_rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index), 0x5407]))
    exposures = shutter.exposures(shutter_rng, K, len(poses))
    frames = tuple(renderer.render(T, K, width, height, photo_rng, camera=camera, exposure=e)
                   for T, e in progress(zip(poses, exposures), desc=f"seq {index:04d}", total=len(poses)))
    overlaps = tuple(pair_overlap(a.depth, b.depth, K, relative_pose(a.world_from_cam, b.world_from_cam))
                     for a, b in zip(frames[:-1], frames[1:]))
    return Sequence(room=room, K=K, width=width, height=height, fov_deg=float(fov_deg), mode=mode, frames=frames,
                    overlaps=overlaps, shutter=shutter, near_views=targets.near_views)


def _matrix(T: np.ndarray) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(T)]


def _info_value(v):
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, str):
        return v
    return int(v)


def write_sequence(seq: Sequence, folder: str | os.PathLike) -> None:
    """Write ``seq`` into the existing (empty) ``folder`` as a sequence folder (docs/formats.md)."""
    make_sequence_dirs(folder)
    frames_json = []
    for i, f in enumerate(seq.frames):
        name = frame_name(i)
        write_frame(folder, name, image=f.image, depth=f.depth, plane_ids=f.plane_ids)
        frames_json.append({
            "name": name,
            "world_from_cam": _matrix(f.world_from_cam),
            # the planes this frame sees, in its camera frame (n . X = d, d > 0), with pixel counts
            "planes": [{"id": int(k), "normal": [float(x) for x in n], "offset": float(d), "area": int(a)}
                       for k, n, d, a in zip(f.ids, f.normals, f.offsets, f.areas)],
        })
    cameras = {"width": seq.width, "height": seq.height, "K": _matrix(seq.K), "fov_deg": seq.fov_deg,
               "frames": frames_json}
    if not seq.shutter.is_default:  # only when asked for: earlier folders stay byte-identical
        cameras["shutter"] = dataclasses.asdict(seq.shutter)
    if seq.near_views:  # likewise
        cameras["near_views"] = seq.near_views
    room = seq.room
    planes = {"format": FORMAT, "planes": room.plane_table(),
              "room": {"seed": room.seed, "manhattan": room.manhattan, "height": room.height,
                       "floor_polygon": [[float(x), float(y)] for x, y in room.floor_polygon],
                       "style": "procedural", **{k: _info_value(v) for k, v in room.info.items()}}}
    pairs = []
    for i, ov in enumerate(seq.overlaps):
        a, b = seq.frames[i], seq.frames[i + 1]
        rel = relative_pose(a.world_from_cam, b.world_from_cam)
        pairs.append({"a": i, "b": i + 1, "overlap": float(ov),
                      "rotation_deg": float(math.degrees(rotation_angle(rel[:3, :3]))),
                      "translation_m": float(np.linalg.norm(rel[:3, 3])),
                      "cam_a_from_cam_b": _matrix(rel),
                      "plane_ids": [int(k) for k in np.intersect1d(a.ids, b.ids)]})
    for name, obj in ((CAMERAS_JSON, cameras), (PLANES_JSON, planes), (PAIRS_JSON, {"mode": seq.mode, "pairs": pairs})):
        write_json(folder, name, obj)


def check_synth_args(sequences: int, frames: int, mode: Mode, size: tuple[int, int], style: Style = "auto",
                     seed: int = 0) -> None:
    """Raise ``InputError`` naming the bad argument and the fix."""
    if style not in STYLES:
        raise InputError(f"`style` must be one of {', '.join(STYLES)}, got {style!r}")
    if sequences < 1:
        raise InputError(f"`sequences` must be at least 1, got {sequences}")
    if frames < 1:
        raise InputError(f"`frames` must be at least 1, got {frames}")
    if mode not in MODES:
        raise InputError(f"`mode` must be one of {', '.join(MODES)}, got {mode!r}")
    w, h = size
    if w < validate.MIN_IMAGE_SIDE or h < validate.MIN_IMAGE_SIDE:
        raise InputError(f"`size` must be at least {validate.MIN_IMAGE_SIDE}x{validate.MIN_IMAGE_SIDE} pixels, got "
                         f"{w}x{h} (e.g. 256x192 or 640x480)")
    validate.image_size(w, h, "`size`")
    validate.integer(seed, "`seed`", low=0)


def synth_dataset(out: str | os.PathLike, sequences: int, frames: int, mode: str, size: tuple[int, int],
                  seed: int = 0, fov_deg: float | None = None, progress: Progress = no_progress, style: str = "auto",
                  assets: str | os.PathLike | None = None, shutter: Shutter | None = None,
                  near_views: float = 0.0) -> list[Path]:
    """Write ``out/seq_0000 ...``: ``sequences`` sequences of ``frames`` frames each. ``out`` must not exist or be
    an empty folder; it appears only when every sequence is written (atomically), so a failure leaves nothing.
    ``style`` / ``assets``: see ``furnish.resolve_style`` (``auto``: furnished catalogue rooms when a catalogue is
    installed, else procedural ones); ``shutter``: see ``render_sequence``; ``near_views``: share of the paths that
    start close to a table, desk or shelf top (``trajectories.TrajectoryTargets.near_views``)."""
    check_synth_args(sequences, frames, mode, size, style, seed)
    try:
        style, catalog = resolve_style(style, assets)
    except FileNotFoundError as e:
        raise InputError(f"{e}; run `make assets` or give `assets` DIR (a folder holding sweethome3d.jar)") from None
    out = Path(out)
    with atomic_dir(out, "synth output folder") as tmp:
        for i in progress(range(sequences), desc="sequences", total=sequences):
            seq = render_sequence(seed, i, frames, mode, size, fov_deg=fov_deg, style=style, catalog=catalog,
                                  shutter=shutter, targets=TrajectoryTargets(near_views=near_views))
            d = Path(tmp) / f"seq_{i:04d}"
            d.mkdir()
            write_sequence(seq, d)
    return [out / f"seq_{i:04d}" for i in range(sequences)]
