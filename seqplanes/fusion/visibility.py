"""Free-space consistency of plane tracks: a track that other frames see through is not there, and the part of a
track's extent that they see through is cut from it.

A frame that looks at a place and sees a surface at depth ``z`` says the space in front of it is empty. A track
whose plane, moved into that frame, lies well in front of what the frame sees there (nearer than ``z / ratio``)
contradicts it. Each track's observations are sampled on their masks and their planes, moved into the frames
around them that do not observe the track, and compared with those frames' own fused planar depth; a track that
most of those looks contradict, from at least as many frames as observe it, is dropped (:func:`drop_see_through`).
And a plane that only one frame has, where the multi-view stage compared that frame's planes with the pixels of its
neighbours, is one that the neighbours saw and did not confirm: it is dropped too (:func:`drop_single_frame`). The
first-hit rendering of a scene lets one such plane hide every correct surface behind it, so this is where a wrong
frame plane costs the most (depth-map fusion's visibility test, e.g. Merrell et al., ICCV 2007, applied to planes).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import shapely

from seqplanes import geometry, validate
from seqplanes.fusion.summary import sample_outline
from seqplanes.types import FrameSummary, PlaneTrack, TrackPlane


@dataclass(frozen=True)
class VisibilityOptions:
    """Options of :func:`drop_see_through` (``ReconstructOptions.visibility``)."""

    enabled: bool = True
    window: int = 8  # frames either side of an observation that judge it
    ratio: float = 1.25  # a sample nearer than the frame's depth / ratio is seen through
    max_share: float = 0.6  # a track with at least this share of its judged samples seen through is dropped (0.4
    # before the carving, which now cuts what is seen through cell by cell: 0.6 measured best, docs/architecture.md)
    min_samples: int = 30  # ... when at least this many samples were judged
    # ... and when the frames that see through it (each at least max_share of the samples it judged) number at least
    # this times the frames that observe it: a wall that ten frames agree on is not dropped because two frames put
    # it too far (0: the samples alone decide, before session 26; HoloLens frames 90-149 0.686 -> 0.738 over 3 runs,
    # held-out synthetic videos 0.881 -> 0.908; docs/architecture.md, "Counting frames")
    through_frames: float = 1.0
    samples: int = 60  # samples per observation
    grid: int = 4  # the frames' depth maps at 1/grid of their summary's resolution
    # a track of one observation is dropped when the multi-view stage scored its frame against neighbouring frames
    drop_single_frame: bool = True
    # ... and when it could not score that frame but scored the frames on both sides of it (a blurred frame in a fast
    # turn, whose few source views the baseline and turn limits left out; session 30, docs/architecture.md)
    single_frame_between_scored: bool = True
    # the free-space test judges only the observations of frames the multi-view stage scored: where it found no
    # source views, the poses are too uncertain to condemn a plane (HoloLens stride 10: 0.155 -> 0.172)
    scored_only: bool = True
    # cut from each track's extent the parts the frames around it see through (:class:`Carver`): cells of
    # ``carve_cell_m`` on the plane, cut where at least ``carve_min_views`` frames see through a cell and more see
    # through it than see it there (session 17: HoloLens stride 2 / 1 scene delta1 0.651 / 0.606 -> 0.736 / 0.747,
    # examples/room 0.912 -> 0.944, held-out synthetic videos 0.745 -> 0.798; docs/architecture.md)
    carve: bool = True
    carve_cell_m: float = 0.05
    # three votes since session 22 (two before): with the join of one surface's tracks and the wider source views,
    # 6 of 6 runs gained on HoloLens stride 2 and its first 60 frames (means +0.006), the room +0.0004, the held-out
    # videos the same (docs/architecture.md, "Carving the extents by free space")
    carve_min_views: int = 3
    carve_ratio: float = 1.1  # a cell nearer than a frame's depth / this is seen through by it (1.25-1.05 measured)
    # frames either side of an observation that judge its track's cells; None: every frame joined to it by trusted
    # links (session 20, same predictions, means over 6 perturbed runs: HoloLens stride 1 / 2 0.764 / 0.731 with 8 ->
    # 0.789 / 0.748, examples/room and the held-out synthetic videos unchanged within 0.002; docs/architecture.md)
    carve_window: int | None = None
    carve_drop_share: float = 1.0  # a track with at least this share of its extent cut is dropped whole

    def __post_init__(self):
        validate.flag(self.enabled, "option visibility.enabled")
        validate.flag(self.drop_single_frame, "option visibility.drop_single_frame")
        validate.flag(self.single_frame_between_scored, "option visibility.single_frame_between_scored")
        validate.flag(self.scored_only, "option visibility.scored_only")
        validate.flag(self.carve, "option visibility.carve")
        validate.number(self.carve_cell_m, "option visibility.carve_cell_m", low=0, low_open=True)
        validate.integer(self.carve_min_views, "option visibility.carve_min_views", low=1)
        validate.number(self.carve_ratio, "option visibility.carve_ratio", low=1.0)
        if self.carve_window is not None:
            validate.integer(self.carve_window, "option visibility.carve_window", low=1)
        validate.number(self.carve_drop_share, "option visibility.carve_drop_share", low=0, high=1, low_open=True)
        for name in ("window", "min_samples", "samples", "grid"):
            validate.integer(getattr(self, name), f"option visibility.{name}", low=1)
        validate.number(self.ratio, "option visibility.ratio", low=1.0)
        validate.number(self.max_share, "option visibility.max_share", low=0, high=1, low_open=True)
        validate.number(self.through_frames, "option visibility.through_frames", low=0)


def depth_map(summary: FrameSummary, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """``(depth [h, w], K)`` of a frame's fused planes on a coarse grid (0: no plane there)."""
    w, h = max(1, summary.width // grid), max(1, summary.height // grid)
    labels = summary.rasterize((w, h))
    K = geometry.scale_intrinsics(summary.K, w / summary.width, h / summary.height)
    rays = geometry.pixel_rays(K, h, w)
    depth = np.zeros((h, w))
    for k in range(summary.num_planes):
        m = labels == k
        if m.any():
            depth[m] = geometry.plane_depth_along_rays(rays[m], summary.normals[k], float(summary.offsets[k]))
    return np.nan_to_num(depth, nan=0.0, posinf=0.0), K


def _judge(points_world: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
           ratio: float) -> tuple[int, int]:
    """``(judged, seen through)`` counts of world points against one frame's depth map."""
    X = geometry.transform_points(cam_from_world, points_world)
    front = X[:, 2] > 1e-6
    if not front.any():
        return 0, 0
    uv = (X[front] / X[front, 2:3]) @ K.T
    h, w = depth.shape
    u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    inside = (u >= 0) & (v >= 0) & (u < w) & (v < h)
    z_frame = depth[v[inside], u[inside]]
    z = X[front][inside, 2]
    seen = z_frame > 0
    return int(seen.sum()), int(np.count_nonzero(seen & (z * ratio < z_frame)))


def _observation_points(summary: FrameSummary, k: int, world_from_cam: np.ndarray, samples: int) -> np.ndarray:
    """``[m, 3]`` world points sampled on plane ``k``'s mask of one frame, on its plane."""
    rays = geometry.rays_through(summary.K, sample_outline(summary.outlines[k], samples))
    z = geometry.plane_depth_along_rays(rays, summary.normals[k], float(summary.offsets[k]))
    ok = np.isfinite(z) & (z > 0)
    return geometry.transform_points(world_from_cam, rays[ok] * z[ok, None])


def drop_see_through(merged: Sequence[TrackPlane], summaries: Sequence[FrameSummary], world_from_cam: np.ndarray,
                     options: VisibilityOptions, trusted: np.ndarray | None = None, maps=None
                     ) -> tuple[list[TrackPlane], int]:
    """The tracks without those that the frames around them see through (module docstring): ``(kept, dropped)``.
    Only frames joined to the observation by ``trusted`` links (``multiview.trusted_links``; default all) judge.
    ``maps``: the frames' :func:`depth_map` at ``options.grid`` when the caller has them (the carving uses them too).

    The judgement is per track, over the samples of all its observations (per observation, dropping only the
    seen-through ones, measured worse: HoloLens stride 2 scene delta1 0.685 against 0.705), and it also counts the
    judging frames: a track goes only when the frames that see through it number ``through_frames`` times the frames
    that observe it, so a few frames that put the same surface too far do not outvote the frames that agree on it."""
    n = len(summaries)
    if options.scored_only:
        scored = np.array([_scored(s) for s in summaries])
    maps = maps if maps is not None else [depth_map(s, options.grid) for s in summaries]
    cam_from_world = [geometry.invert(T) for T in world_from_cam]
    kept, dropped = [], 0
    for t in merged:
        frames = {f for f, _ in t.observations}
        votes: dict[int, np.ndarray] = {}  # judging frame -> (samples judged, seen through)
        for f, k in t.observations:
            if options.scored_only and not scored[f]:
                continue
            X = _observation_points(summaries[f], k, world_from_cam[f], options.samples)
            for g in range(max(0, f - options.window), min(n, f + options.window + 1)):
                if g not in frames and len(X) and (trusted is None or trusted[min(f, g):max(f, g)].all()):
                    votes[g] = votes.get(g, 0) + np.array(_judge(X, *maps[g], cam_from_world[g], options.ratio))
        judged, through = (int(v) for v in sum(votes.values(), np.zeros(2, np.int64)))
        through_frames = sum(1 for a, b in votes.values() if a > 0 and b >= options.max_share * a)
        if (judged >= options.min_samples and through >= options.max_share * judged
                and through_frames >= options.through_frames * len(frames)):
            dropped += 1
        else:
            kept.append(t)
    return kept, dropped


def _scored(summary: FrameSummary) -> bool:
    """Whether the multi-view stage scored any of the frame's planes against neighbouring frames."""
    return summary.plane_zncc is not None and bool(np.isfinite(np.asarray(summary.plane_zncc, np.float64)).any())


def drop_single_frame(merged: Sequence[TrackPlane], summaries: Sequence[FrameSummary], *,
                      between_scored: bool = False) -> tuple[list[TrackPlane], int]:
    """The tracks without those of a single observation in a frame that the multi-view stage scored against its
    neighbours (module docstring): ``(kept, dropped)``. A frame the stage could not pair with a neighbour (no
    trusted link, too short or too long a baseline) keeps its single-frame planes: nothing judged them, unless
    (``between_scored``) the frames before and after it were scored. Then the frame is one left out inside a
    stretch the stage judged (on HoloLens stride 2, a frame blurred in a turn of 25 deg a frame, whose only source
    view within the limits was 8 frames away), its neighbours saw the place, and a plane of its own that no
    neighbour's matches is unconfirmed.

    Measured (session 16, v8, Ceres bundle adjustment; scene delta1 of the used views / tracks): HoloLens stride 2
    0.596 / 599 -> 0.608 / 198 (dropping every single-frame track: 0.611 / 166), stride 10 0.155 / 174 unchanged
    (no frame there is scored; dropping every single-frame track: 0.089), ``examples/room`` 0.917 / 43 ->
    0.917 / 37."""
    scored = [_scored(s) for s in summaries]
    judged = [scored[i] or (between_scored and 0 < i < len(scored) - 1 and scored[i - 1] and scored[i + 1])
              for i in range(len(scored))]
    kept = [t for t in merged if len(t.observations) > 1 or not judged[t.observations[0][0]]]
    return kept, len(merged) - len(kept)


def drop_small(tracks: Sequence[PlaneTrack], summaries: Sequence[FrameSummary], min_area_m2: float,
               min_area_unscored_m2: float = 0.0) -> tuple[list[PlaneTrack], int]:
    """The tracks (with their extents, after the carving) without those smaller than ``min_area_m2`` that have an
    observation in a frame the multi-view stage scored: fragments its pixels were compared with and left that small
    were mostly wrong surfaces in front of others (docs/architecture.md). Where no frame was scored (poses too
    uncertain) nothing judged them, and they stay unless smaller than ``min_area_unscored_m2``. ``(kept,
    dropped)``, the kept renumbered."""
    kept = [t for t in tracks if t.area_m2 >= min_area_m2
            or (t.area_m2 >= min_area_unscored_m2 and not any(_scored(summaries[f]) for f, _ in t.observations))]
    return [replace(t, track_id=i) for i, t in enumerate(kept)], len(tracks) - len(kept)


_JUDGES_PER_BATCH = 32  # frames whose votes on one track's cells are computed together (memory: 32 x cells x 3)
# judges further than _NEAR_FRAMES from every observation of a track (a wide carve_window) vote only when one of
# _PROBES of its cells lies in their view: most of them look elsewhere
_NEAR_FRAMES = 8
_PROBES = 64


class Carver:
    """Cuts from a track's extent (an outline on its plane) the cells that the frames around its observations see
    through: the per-region form of :func:`drop_see_through`. A track's extent is the union of its observations'
    outlines moved onto the track's plane, so a segment that strays over another surface, or a frame plane off the
    track's, leaves a piece of the plane in front of what other frames see; the first-hit rendering lets that piece
    hide the true surface behind it."""

    def __init__(self, summaries: Sequence[FrameSummary], world_from_cam: np.ndarray, options: VisibilityOptions,
                 trusted: np.ndarray | None = None, maps=None):
        self.options = options
        maps = maps if maps is not None else [depth_map(s, options.grid) for s in summaries]
        shapes = {depth.shape for depth, _ in maps}
        if len(shapes) > 1:
            raise ValueError(f"Carver: the frames' depth maps differ in size ({sorted(shapes)}); one sequence has one")
        # stacked, so that one track's cells are judged by all its frames in a few batched look-ups
        self.depth = np.stack([depth for depth, _ in maps]) if maps else np.zeros((0, 1, 1))
        self.K = np.stack([K for _, K in maps]) if maps else np.zeros((0, 3, 3))
        self.cam_from_world = np.array([geometry.invert(T) for T in world_from_cam])
        self.scored = np.array([_scored(s) for s in summaries]) if options.scored_only else None
        # untrusted links before each frame: frames f < g are joined by trusted links when the counts agree
        self.untrusted_before = None if trusted is None else np.concatenate(
            [[0], np.cumsum(~np.asarray(trusted, dtype=bool))])
        self.n = len(summaries)
        self.cut = 0  # tracks with cells cut
        self.emptied: set = set()  # observations of the tracks whose whole extent was cut
        self.area = [0.0, 0.0]  # extent area before / after, summed over the tracks judged

    def report(self) -> dict:
        """What was cut (scene.json ``info.tracks``)."""
        before, after = self.area
        return {"carved": self.cut, "carved_away": len(self.emptied),
                "carved_area_share": round(1.0 - after / before, 4) if before > 0 else 0.0}

    def judges(self, observations) -> list[int]:
        """The frames that judge a track of these observations: within ``carve_window`` of a (scored) observation (any
        frame where it is None), joined to it by trusted links."""
        out = set()
        for f, _ in observations:
            if self.scored is not None and not self.scored[f]:
                continue
            window = self.n if self.options.carve_window is None else self.options.carve_window
            g = np.arange(max(0, f - window), min(self.n, f + window + 1))
            if self.untrusted_before is not None:  # no untrusted link between f and g
                g = g[self.untrusted_before[np.maximum(f, g)] == self.untrusted_before[np.minimum(f, g)]]
            out.update(g.tolist())
        return sorted(out)

    def _project(self, X: np.ndarray, frames: np.ndarray):
        """``(z, u, v, inside)``, each ``[J, N]``: the world points ``X [N, 3]`` in the depth maps of ``frames``."""
        T = self.cam_from_world[frames]
        Xc = X[None] @ np.swapaxes(T[:, :3, :3], 1, 2) + T[:, None, :3, 3]  # [J, N, 3]
        z = Xc[..., 2]
        front = z > 1e-6
        pix = (Xc / np.where(front, z, 1.0)[..., None]) @ np.swapaxes(self.K[frames], 1, 2)
        u, v = np.floor(pix[..., 0]).astype(np.int64), np.floor(pix[..., 1]).astype(np.int64)
        _, h, w = self.depth.shape
        return z, u, v, front & (u >= 0) & (v >= 0) & (u < w) & (v < h)

    def _votes(self, X: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(seen through, seen)`` counts ``[N]`` of the world points ``X [N, 3]`` over the judging ``frames``."""
        z, u, v, inside = self._project(X, frames)
        zf = np.zeros_like(z)
        j, n = np.nonzero(inside)
        zf[j, n] = self.depth[frames[j], v[j, n], u[j, n]]
        has = zf > 0  # inside the frame, on one of its planes
        ratio = self.options.carve_ratio
        through = has & (z * ratio < zf)
        seen = has & (z * ratio >= zf) & (z <= zf * ratio)
        return through.sum(0), seen.sum(0)

    def _looking(self, X: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """The ``frames`` that see any of up to ``_PROBES`` of the points ``X`` (a cheap test before the votes)."""
        probes = X[:: max(1, len(X) // _PROBES)]
        return np.concatenate([frames[c:c + _JUDGES_PER_BATCH][
            self._project(probes, frames[c:c + _JUDGES_PER_BATCH])[3].any(axis=1)]
            for c in range(0, len(frames), _JUDGES_PER_BATCH)])

    def __call__(self, observations, outline, basis):
        """``outline`` (plane coordinates of ``basis``) without the cells seen through."""
        frames = self.judges(observations)
        if outline.is_empty or not frames:
            return outline
        cell = self.options.carve_cell_m
        x0, y0, x1, y1 = outline.bounds
        xs, ys = np.meshgrid(np.arange(x0 + cell / 2, x1, cell), np.arange(y0 + cell / 2, y1, cell))
        uv = np.column_stack([xs.ravel(), ys.ravel()])
        uv = uv[shapely.contains_xy(outline, uv[:, 0], uv[:, 1])]
        if not len(uv):
            return outline
        origin, e1, e2 = basis
        X = origin + uv[:, :1] * e1 + uv[:, 1:] * e2
        through = np.zeros(len(X), int)
        seen = np.zeros(len(X), int)
        frames = np.asarray(frames)
        seen_at = np.array([f for f, _ in observations])
        far = np.abs(frames[:, None] - seen_at[None, :]).min(axis=1) > _NEAR_FRAMES
        if far.any():  # a wide window: most far frames look elsewhere
            frames = np.concatenate([frames[~far], self._looking(X, frames[far])])
        for chunk in range(0, len(frames), _JUDGES_PER_BATCH):
            t, s = self._votes(X, frames[chunk:chunk + _JUDGES_PER_BATCH])
            through += t
            seen += s
        cut = (through >= self.options.carve_min_views) & (through > seen)
        self.area[0] += outline.area
        if not cut.any():
            self.area[1] += outline.area
            return outline
        half = cell / 2
        boxes = shapely.box(uv[cut, 0] - half, uv[cut, 1] - half, uv[cut, 0] + half, uv[cut, 1] + half)
        carved = outline.difference(shapely.union_all(boxes))
        self.cut += 1
        self.area[1] += carved.area
        if carved.area <= 1e-9 or carved.area <= (1.0 - self.options.carve_drop_share) * outline.area:
            self.emptied.add(tuple(observations))
        return carved
