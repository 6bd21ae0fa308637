"""torch datasets of frames and frame pairs in the network's target form: generated on the fly from (seed, index)
by the synthetic engine, or read from sequence folders on disk.

Sample format: ``seqplanes.samples`` (docs/architecture.md, "Training / dataset samples").
"""

from __future__ import annotations

import os
from collections import OrderedDict

import numpy as np
import torch
from PIL import Image

from seqplanes.geometry import (
    intrinsics_from_fov,
    invert,
    nearest_resize,
    pair_overlap,
    relative_pose,
    scale_intrinsics,
    transform_plane,
)
from seqplanes.io.sequence_folder import (
    SequenceFolder,
    find_sequence_folders,
    read_pairs_json,
    read_planes_json,
    read_sequence_folder,
)
from seqplanes.samples import default_min_area, frame_sample, pair_sample
from seqplanes.synth.furnish import STYLES, build_room, resolve_style
from seqplanes.synth.render import CameraDrift, Exposure, RenderedFrame, RoomRenderer, Shutter
from seqplanes.synth.scenes import Room
from seqplanes.synth.trajectories import MODES, NoUsableView, TrajectoryTargets, make_trajectory, random_view
from seqplanes.synth.writer import texel_for

# --------------------------------------------------------------------------------------------------
# targets of rendered frames
# --------------------------------------------------------------------------------------------------


def rendered_sample(frame: RenderedFrame, max_planes: int, min_area: int | None = None) -> dict:
    """:func:`frame_sample` of a rendered frame."""
    params = {int(k): p for k, p in zip(frame.ids, frame.params)}
    return frame_sample(frame.image, frame.K, frame.depth, frame.plane_ids, frame.world_from_cam, params,
                        max_planes, min_area)


# --------------------------------------------------------------------------------------------------
# on-the-fly synthetic datasets
# --------------------------------------------------------------------------------------------------


class _RoomCache:
    """A few recently used rooms with their renderers (textures are built lazily and kept with them)."""

    def __init__(self, size: int, nthreads: int, style: str = "procedural", assets: str | None = None):
        self.size = size
        self.nthreads = nthreads
        self.style, self.assets = style, assets
        self._cache: OrderedDict[tuple, tuple[Room, RoomRenderer]] = OrderedDict()
        self._resolved: tuple | None = None  # (style, catalogue), looked up in the process that builds rooms

    def __getstate__(self):  # data-loader workers get no rooms and no catalogue: they build and look up their own
        state = dict(self.__dict__)
        state["_cache"], state["_resolved"] = OrderedDict(), None
        return state

    def get(self, room_seed: int, texel: float) -> tuple[Room, RoomRenderer]:
        key = (room_seed, texel)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        if self._resolved is None:  # the catalogue is loaded once per process, not pickled along
            self._resolved = resolve_style(self.style, self.assets)
        room = build_room(room_seed, *self._resolved)
        # coarse baked light (10 cm samples, soft shadows) keeps per-sample cost low
        value = (room, RoomRenderer(room, texel=texel, nthreads=self.nthreads, lightmap_texel=max(0.1, 3 * texel)))
        self._cache[key] = value
        while len(self._cache) > self.size:
            self._cache.popitem(last=False)
        return value


def _check_common(length: int, size, max_planes: int) -> tuple[int, int]:
    if length < 0:
        raise ValueError(f"length must be >= 0, got {length}")
    if len(size) != 2 or int(size[0]) < 8 or int(size[1]) < 8:
        raise ValueError(f"size must be (W, H) with both >= 8, got {size}")
    if max_planes < 1:
        raise ValueError(f"max_planes must be >= 1, got {max_planes}")
    return int(size[0]), int(size[1])


def _with_room_retries(make, attempts: int = 8):
    """``make(attempt)`` for attempt 0, 1, ...: a room whose view search fails is replaced by another
    (deterministic in the attempt), so one odd room never stops a training run."""
    for attempt in range(attempts - 1):
        try:
            return make(attempt)
        except NoUsableView:
            pass
    return make(attempts - 1)  # the last attempt's failure propagates


class _SynthBase(torch.utils.data.Dataset):
    def __init__(self, seed: int, length: int, size: tuple[int, int], views_per_room: int, max_planes: int,
                 min_area: int | None, photometric: bool, fov_range, nthreads, cache_rooms, probe_width,
                 style: str = "procedural", assets: str | None = None, shutter: Shutter | None = None,
                 near_views: float = 0.0):
        self.width, self.height = _check_common(length, size, max_planes)
        if views_per_room < 1:
            raise ValueError(f"views_per_room must be >= 1, got {views_per_room}")
        if style not in STYLES:
            raise ValueError(f"style must be one of {', '.join(STYLES)}, got {style!r}")
        # "auto" is resolved now, so every worker builds the same kind of room (and a missing catalogue fails early)
        self.style = resolve_style(style, assets)[0]
        self.assets = None if assets is None else str(assets)
        self.seed = int(seed)
        self.length = int(length)
        self.views_per_room = int(views_per_room)
        self.max_planes = int(max_planes)
        self.min_area = default_min_area(self.width, self.height) if min_area is None else int(min_area)
        self.photometric = bool(photometric)
        self.shutter = Shutter() if shutter is None else shutter
        self.fov_range = (float(fov_range[0]), float(fov_range[1]))
        self.targets = TrajectoryTargets(probe_width=probe_width, near_views=float(near_views))
        self._rooms = _RoomCache(cache_rooms, nthreads, self.style, self.assets)

    def __len__(self) -> int:
        return self.length

    def _check_index(self, index: int) -> int:
        if not -self.length <= index < self.length:
            raise IndexError(f"index {index} out of range for a dataset of length {self.length}")
        return index % self.length

    def _room_for(self, index: int, attempt: int = 0):
        """(room, renderer, K, room index) of sample ``index``: rooms are shared by ``views_per_room`` samples.
        ``attempt`` > 0 draws a replacement room (deterministically) when the view search fails in the first."""
        r = index // self.views_per_room
        ss = np.random.SeedSequence([self.seed, r, 0xD5] + ([attempt] if attempt else []))
        room_seed = int(ss.generate_state(1, np.uint32)[0])
        fov = float(np.random.default_rng(ss.spawn(1)[0]).uniform(*self.fov_range))
        K = intrinsics_from_fov(fov, self.width, self.height)
        # datasets trade a little texture detail (pixel footprint at 4 m) for generation speed
        room, renderer = self._rooms.get(room_seed, texel_for(K, distance=4.0))
        return room, renderer, K, r

    def _rng(self, index: int, stream: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, index, stream]))

    def _camera(self, rng: np.random.Generator | None) -> CameraDrift | None:
        """Catalogue rooms: one drifting camera per sample (a pair's two frames share it); procedural: None."""
        return CameraDrift(rng) if rng is not None and self.style == "catalogue" else None

    def _exposures(self, index: int, K: np.ndarray, n: int) -> list[Exposure | None]:
        """The shutter's exposure of each of the ``n`` frames of sample ``index`` (its own random stream, so the
        default single-ray shutter leaves every other draw, and so every earlier dataset, unchanged)."""
        return self.shutter.exposures(self._rng(index, 3), K, n)


class SynthFrameDataset(_SynthBase):
    """Single frames generated on the fly, deterministic in ``(seed, index)`` (whatever the access order).

    Samples ``views_per_room`` consecutive indices share one room (cached, so sequential or block-shuffled
    access is fastest). ``mode``: ``"random"`` independent views of the room, ``"video"`` / ``"sparse"``
    consecutive frames of one trajectory of that mode. ``min_area`` in pixels (default 1% of the image).
    ``style`` / ``assets``: which rooms (``furnish.resolve_style``: procedural, catalogue, or auto). ``shutter``
    (``render.Shutter``): rays per pixel and motion blur of each frame (default: one ray through the pixel centre).
    ``near_views``: share of the views (random mode) or paths (video, sparse) that start close to a table, desk or
    shelf top, looking down at it (``trajectories.TrajectoryTargets.near_views``; default 0).
    """

    def __init__(self, seed: int, length: int, size: tuple[int, int] = (256, 192), max_planes: int = 20,
                 min_area: int | None = None, mode: str = "random", views_per_room: int = 8,
                 fov_range: tuple[float, float] = (55.0, 75.0), photometric: bool = True, nthreads: int = 1,
                 cache_rooms: int = 2, probe_width: int = 64, style: str = "procedural", assets: str | None = None,
                 shutter: Shutter | None = None, near_views: float = 0.0):
        super().__init__(seed, length, size, views_per_room, max_planes, min_area, photometric, fov_range, nthreads,
                         cache_rooms, probe_width, style, assets, shutter, near_views)
        if mode not in ("random",) + MODES:
            raise ValueError(f"mode must be 'random', 'video' or 'sparse', got {mode!r}")
        self.mode = mode
        self._traj: OrderedDict[int, np.ndarray] = OrderedDict()

    def pose(self, index: int) -> tuple[np.ndarray, np.ndarray, RoomRenderer]:
        """``(world_from_cam, K, renderer)`` of sample ``index``."""
        return _with_room_retries(lambda attempt: self._pose(index, attempt))

    def _pose(self, index: int, attempt: int) -> tuple[np.ndarray, np.ndarray, RoomRenderer]:
        room, renderer, K, r = self._room_for(index, attempt)
        view = index % self.views_per_room
        extra = [attempt] if attempt else []  # attempt 0 keeps the original streams
        if self.mode == "random":
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, index, 1] + extra))
            T, _ = random_view(room, renderer, K, self.width, self.height, rng, self.targets)
            return T, K, renderer
        poses = self._traj.get((r, attempt))
        if poses is None:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, r, 0x7A] + extra))
            poses = make_trajectory(self.mode, room, renderer, K, self.width, self.height, self.views_per_room,
                                    rng, self.targets)
            self._traj[(r, attempt)] = poses
            while len(self._traj) > 4:
                self._traj.popitem(last=False)
        return poses[view], K, renderer

    def render(self, index: int) -> RenderedFrame:
        """The rendered frame (with full ground truth) behind sample ``index``."""
        index = self._check_index(index)
        T, K, renderer = self.pose(index)
        rng = self._rng(index, 2) if self.photometric else None
        return renderer.render(T, K, self.width, self.height, rng, camera=self._camera(rng),
                               exposure=self._exposures(index, K, 1)[0])

    def __getitem__(self, index: int) -> dict:
        return rendered_sample(self.render(index), self.max_planes, self.min_area)


class SynthPairDataset(_SynthBase):
    """Frame pairs generated on the fly, deterministic in ``(seed, index)``: each pair is two views of a ``mode``
    trajectory (``sparse``: adjacent views, overlap 10-50%, rotations up to 60 deg; ``video``: frames 0 and ``d``
    of a smooth scan, ``d`` uniform in ``1 .. max_offset``, adjacent overlap >= 70%; ``mix``: a room's pairs are
    video pairs for a fraction ``video_fraction`` of the rooms, sparse pairs otherwise). ``pairs_per_room``
    consecutive indices share a room; ``style`` / ``assets`` / ``shutter`` / ``near_views`` as for
    ``SynthFrameDataset``."""

    def __init__(self, seed: int, length: int, size: tuple[int, int] = (256, 192), mode: str = "sparse",
                 max_planes: int = 30, min_area: int | None = None, pairs_per_room: int = 4,
                 fov_range: tuple[float, float] = (55.0, 75.0), photometric: bool = True, nthreads: int = 1,
                 cache_rooms: int = 2, probe_width: int = 64, style: str = "procedural", assets: str | None = None,
                 video_fraction: float | None = None, max_offset: int = 1, shutter: Shutter | None = None,
                 near_views: float = 0.0):
        super().__init__(seed, length, size, pairs_per_room, max_planes, min_area, photometric, fov_range, nthreads,
                         cache_rooms, probe_width, style, assets, shutter, near_views)
        if mode not in MODES + ("mix",):
            raise ValueError(f"mode must be one of {MODES + ('mix',)}, got {mode!r}")
        if (mode == "mix") != (video_fraction is not None):
            raise ValueError("video_fraction is needed with mode 'mix' and only there")
        if video_fraction is not None and not 0.0 <= video_fraction <= 1.0:
            raise ValueError(f"video_fraction must be in [0, 1], got {video_fraction}")
        if max_offset < 1:
            raise ValueError(f"max_offset must be >= 1, got {max_offset}")
        self.mode = mode
        self.video_fraction = None if video_fraction is None else float(video_fraction)
        self.max_offset = int(max_offset)

    def pair_mode(self, index: int) -> str:
        """``video`` or ``sparse``: the kind of pair ``index`` is. In ``mix`` mode room ``r`` is a video room when
        ``frac(u0 + r * golden)`` is below ``video_fraction`` (``u0`` from the seed): a low-discrepancy sequence,
        so every run of rooms holds the fraction closely, and a room that is video at one fraction stays video at
        every larger one (arms of a fraction sweep differ only in the rooms they must)."""
        if self.mode != "mix":
            return self.mode
        u0 = np.random.default_rng(np.random.SeedSequence([self.seed, 0x319])).random()
        u = (u0 + (index // self.views_per_room) * 0.6180339887498949) % 1.0
        return "video" if u < self.video_fraction else "sparse"

    def render(self, index: int) -> tuple[RenderedFrame, RenderedFrame, float]:
        """The two rendered frames of pair ``index`` and their overlap (full resolution)."""
        index = self._check_index(index)
        mode = self.pair_mode(index)

        def trajectory(attempt: int):
            room, renderer, K, _ = self._room_for(index, attempt)
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, index, 1] + ([attempt] if attempt else [])))
            # offsets > 1 only draw when asked for, so max_offset 1 keeps the pairs of earlier versions
            n = 1 + (int(rng.integers(1, self.max_offset + 1)) if mode == "video" and self.max_offset > 1 else 1)
            poses = make_trajectory(mode, room, renderer, K, self.width, self.height, n, rng, self.targets)
            return poses[[0, -1]], renderer, K

        poses, renderer, K = _with_room_retries(trajectory)
        rng = self._rng(index, 2) if self.photometric else None
        camera = self._camera(rng)
        ea, eb = self._exposures(index, K, 2)
        fa = renderer.render(poses[0], K, self.width, self.height, rng, camera=camera, exposure=ea)
        fb = renderer.render(poses[1], K, self.width, self.height, rng, camera=camera, exposure=eb)
        ov = pair_overlap(fa.depth, fb.depth, K, relative_pose(poses[0], poses[1]))
        return fa, fb, ov

    def __getitem__(self, index: int) -> dict:
        fa, fb, ov = self.render(index)
        return pair_sample(rendered_sample(fa, self.max_planes, self.min_area),
                           rendered_sample(fb, self.max_planes, self.min_area), ov,
                           relative_pose(fa.world_from_cam, fb.world_from_cam))


# --------------------------------------------------------------------------------------------------
# sequence folders on disk
# --------------------------------------------------------------------------------------------------


class SequenceFolderDataset(torch.utils.data.Dataset):
    """Frames (``pairs=False``) or adjacent frame pairs (``pairs=True``, the pairs of pairs.json when present)
    of sequence folders (docs/formats.md) under ``root``, in the same sample format as the synthetic datasets.

    ``size=(W, H)`` resizes (colour bilinear, depth and plane ids nearest, ``K`` scaled); frames without
    depth/ or planes/ get zero depth and no plane targets. Per-frame planes come from planes.json and the
    frame's ground-truth ``world_from_cam`` (identity where cameras.json gives none). Every folder is read and
    validated by ``io.sequence_folder`` (``InputError`` naming the file); ``FileNotFoundError`` when ``root`` holds
    no sequence folder.
    """

    def __init__(self, root: str | os.PathLike, pairs: bool = True, size: tuple[int, int] | None = None,
                 max_planes: int = 30, min_area: int | None = None):
        self.sequences = find_sequence_folders(root)
        self.pairs = bool(pairs)
        self.size = None if size is None else (int(size[0]), int(size[1]))
        if self.size is not None:
            _check_common(0, self.size, max_planes)
        self.max_planes = int(max_planes)
        self.min_area = min_area
        self._meta: list[tuple[SequenceFolder, dict]] = []
        self.items: list[tuple] = []
        for s, seq in enumerate(self.sequences):
            folder = read_sequence_folder(seq)
            planes = read_planes_json(folder.root) if folder.has_planes_json else {}
            overlaps = read_pairs_json(folder) if folder.has_pairs_json else {}
            self._meta.append((folder, planes))
            n = len(folder.frame_names)
            if self.pairs:
                keys = sorted(overlaps) if overlaps else [(i, i + 1) for i in range(n - 1)]
                self.items += [(s, a, b, overlaps.get((a, b))) for a, b in keys]
            else:
                self.items += [(s, i) for i in range(n)]

    @property
    def folders(self) -> tuple[SequenceFolder, ...]:
        """The validated sequence folders, in the order of ``sequences``."""
        return tuple(folder for folder, _ in self._meta)

    def __len__(self) -> int:
        return len(self.items)

    def _frame(self, s: int, i: int) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
        folder, planes = self._meta[s]
        name = folder.frame_names[i]
        image = np.asarray(Image.open(folder.rgb_path(name)).convert("RGB"))
        H, W = image.shape[:2]
        K = folder.K
        dpath, ppath = folder.depth_path(name), folder.plane_id_path(name)
        depth = np.asarray(Image.open(dpath), np.float64) / 1000.0 if dpath.is_file() else np.zeros((H, W))
        ids = np.asarray(Image.open(ppath)).astype(np.int64) if ppath.is_file() else np.zeros((H, W), np.int64)
        pose = folder.world_from_cam(name)
        world_from_cam = np.eye(4) if pose is None else pose
        if self.size is not None and self.size != (W, H):
            w, h = self.size
            image = np.asarray(Image.fromarray(image).resize((w, h), Image.BILINEAR))
            depth = nearest_resize(depth, w, h)
            ids = nearest_resize(ids, w, h)
            K = scale_intrinsics(K, w / W, h / H)
        present = [k for k in np.unique(ids) if k > 0 and int(k) in planes]
        params = {}
        if present:
            n_w = np.stack([planes[int(k)][0] for k in present])
            d_w = np.array([planes[int(k)][1] for k in present])
            n_c, d_c = transform_plane(invert(world_from_cam), n_w, d_w)
            params = {int(k): n / d for k, n, d in zip(present, n_c, d_c)}
        min_area = default_min_area(image.shape[1], image.shape[0]) if self.min_area is None else self.min_area
        sample = frame_sample(image, K, depth.astype(np.float32), ids, world_from_cam, params, self.max_planes,
                              min_area)
        return sample, depth, K, world_from_cam

    def __getitem__(self, index: int) -> dict:
        item = self.items[index]
        if not self.pairs:
            return self._frame(*item)[0]
        s, a, b, ov = item
        fa, da, K, Ta = self._frame(s, a)
        fb, db, _, Tb = self._frame(s, b)
        if ov is None or self.size is not None:
            ov = pair_overlap(da, db, K, relative_pose(Ta, Tb)) if (da > 0).any() else float("nan")
        return pair_sample(fa, fb, ov, relative_pose(Ta, Tb))
