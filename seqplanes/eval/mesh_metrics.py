"""3D metrics beside scene depth: a reconstruction's fused plane meshes against the ground-truth depth maps fused
into one world point cloud (accuracy, completeness, chamfer distance, precision / recall / F-score at 5 cm).

The figures follow AirPlanes' ScanNet meshing benchmark (Watson et al., CVPR 2024; nianticlabs/airplanes,
``benchmarks/meshing.py`` and ``meshing/meshing_tools.py``), which PlanarSplatting (Tan et al., CVPR 2025) reports
under as well, so seqplanes' figures can stand beside theirs:

* accuracy: mean distance from each predicted point to its nearest ground-truth point; completeness: mean distance
  from each ground-truth point to its nearest predicted point; chamfer: the mean of the two; precision and recall:
  the shares of those distances at most ``threshold_m`` (5 cm); F-score their harmonic mean (0 when both are 0).
  Every distance is clipped at ``max_dist_m`` (1 m), as AirPlanes' nearest-neighbour search is; an empty prediction
  scores ``max_dist_m`` on the distances and 0 on the shares.
* Visibility culling, AirPlanes' visibility volume: a predicted point counts towards accuracy and precision only
  where some ground-truth view sees it: in front of that camera, projecting into its depth map on a valid pixel
  and at most ``cull_margin_m`` (0.3 m, AirPlanes' ``additional_extent``) behind the depth there. Meshes extend
  wherever the frames saw planes, beyond what the ground truth covers (behind a wall, outside every view); those
  parts cannot be judged and are left out. Completeness and recall use every predicted point (AirPlanes does the
  same: a ground-truth point may find its neighbour anywhere). AirPlanes tests 2 cm voxels of a volume; here each
  point is tested against every view directly (the same rule without the voxel quantisation).

What differs from AirPlanes, and why:

* The ground truth is the views' depth maps, not a scanned mesh: every valid pixel of each view is back-projected
  with the view's ground-truth pose and ``K`` scaled to the depth map, and the points are voxel-downsampled on a
  ``voxel_m`` grid (2 cm: AirPlanes' visibility voxel, about the density of its 200 000 samples on a ScanNet room,
  and well under the 5 cm threshold, so the quantisation does not decide the shares), each occupied voxel giving
  the mean of its points (which stays on a planar surface, where a voxel centre would be up to 1.7 cm off it).
  AirPlanes squashes its ground-truth mesh onto the ground-truth planes and drops its non-planar parts; the depth
  maps keep them, as scene depth does (a planar reconstruction cannot score 1 where the scene is not planar: the
  oracle's completeness and recall pay for the curved objects of a room).
* The prediction is sampled at the same density instead of a fixed count: points uniformly by area on the fused
  meshes, ``4 / voxel_m**2`` per square metre (seeded: the same scene gives the same figures), then downsampled on
  the same grid, so both clouds hold one point per occupied voxel.
* Two ground truths: the used views (what the reconstruction saw) and all views of the span (``--stride`` leaves
  novel views out; a scene is complete only if it also covers what those saw). Each is culled with its own views.

The meshes must already be in the ground-truth world: ``eval.scene_depth.align_scene`` with the alignment scene
depth fitted.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from seqplanes import geometry as g
from seqplanes.progress import Progress
from seqplanes.types import Frames, PlaneTrack

VOXEL_M = 0.02
THRESHOLD_M = 0.05
MAX_DIST_M = 1.0
CULL_MARGIN_M = 0.3
SAMPLES_PER_VOXEL_AREA = 4  # mesh samples per voxel_m**2 of area before the voxel grid thins them
MAX_SAMPLES = 20_000_000  # a cap on the mesh samples (2000 m2 at 2 cm; a wrongly scaled scene is sampled sparser)
SAMPLE_CHUNK = 1_000_000  # mesh samples drawn and thinned at a time
BLOCK_M = 0.5  # side of the cubes a view's frustum test passes over whole (a speed-up only: the same figures)
_KEY_BITS = 21  # bits of each voxel index in the packed key: +-2**20 voxels, 21 km at 2 cm


@dataclass(frozen=True)
class MeshMetricOptions:
    """Parameters of the 3D metrics (module docstring)."""

    voxel_m: float = VOXEL_M
    threshold_m: float = THRESHOLD_M
    max_dist_m: float = MAX_DIST_M
    cull_margin_m: float = CULL_MARGIN_M
    seed: int = 0

    def __post_init__(self):
        for name in ("voxel_m", "threshold_m", "max_dist_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.cull_margin_m >= 0:
            raise ValueError(f"cull_margin_m must be >= 0, got {self.cull_margin_m}")


@dataclass(frozen=True)
class PointCloudScores:
    """A predicted point cloud against a ground-truth one (module docstring); distances in metres."""

    accuracy_m: float
    completeness_m: float
    chamfer_m: float
    precision: float
    recall: float
    fscore: float
    threshold_m: float
    points_gt: int
    points_pred: int  # every predicted point (completeness, recall)
    points_pred_visible: int  # those a ground-truth view sees (accuracy, precision)

    def as_dict(self) -> dict:
        return dict(vars(self))


# --------------------------------------------------------------------------------------------------
# Point clouds: voxel grid, fused depth maps, mesh samples, visibility
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VoxelSums:
    """Points binned on a voxel grid: per occupied voxel its packed key, the sum of its points and their count."""

    keys: np.ndarray  # [M] int64, sorted, unique
    sums: np.ndarray  # [M, 3] float64
    counts: np.ndarray  # [M] int64

    @staticmethod
    def empty() -> VoxelSums:
        return VoxelSums(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64))

    @property
    def points(self) -> np.ndarray:
        """``[M, 3]`` the mean point of each occupied voxel."""
        return self.sums / self.counts[:, None]


def _reduce(keys: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> VoxelSums:
    unique, inverse = np.unique(keys, return_inverse=True)
    out = np.stack([np.bincount(inverse, sums[:, k], len(unique)) for k in range(3)], axis=1)
    return VoxelSums(unique, out, np.bincount(inverse, counts, len(unique)).astype(np.int64))


def voxel_sums(points: np.ndarray, voxel_m: float) -> VoxelSums:
    """``points [N, 3]`` binned on the grid of cubes of side ``voxel_m`` with a corner at the origin."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    index = np.floor(points / voxel_m).astype(np.int64) + (1 << (_KEY_BITS - 1))
    if len(index) and (index.min() < 0 or index.max() >= 1 << _KEY_BITS):
        raise ValueError(f"points beyond {(1 << (_KEY_BITS - 1)) * voxel_m:.0f} m of the origin")
    keys = (index[:, 0] << (2 * _KEY_BITS)) | (index[:, 1] << _KEY_BITS) | index[:, 2]
    return _reduce(keys, points, np.ones(len(points), np.int64))


def merge_voxel_sums(parts: Sequence[VoxelSums]) -> VoxelSums:
    """One :class:`VoxelSums` of several on the same grid."""
    if not parts:
        return VoxelSums.empty()
    return _reduce(np.concatenate([p.keys for p in parts]), np.concatenate([p.sums for p in parts]),
                   np.concatenate([p.counts for p in parts]))


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """``[M, 3]``: the mean of the points in each occupied cube of side ``voxel_m`` (open3d's
    ``voxel_down_sample``), in the order of the packed voxel keys."""
    return voxel_sums(points, voxel_m).points


def depth_points_world(depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """``[N, 3]`` world points of the valid (> 0) pixels of the z-depth map ``depth [H, W]`` (``K`` of its
    resolution; pixel centres at ``u + 0.5``, as ``geometry.pixel_rays``)."""
    depth = np.asarray(depth, np.float64)
    K = np.asarray(K, np.float64)
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    x = (u + 0.5 - K[0, 2]) * (z / K[0, 0])  # elementwise: ~3x faster than a ray table and a 3 x 3 product
    y = (v + 0.5 - K[1, 2]) * (z / K[1, 1])
    T = np.asarray(world_from_cam, np.float64)
    return np.stack([T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3] for r in range(3)], axis=1)


def _triangles(tracks: Sequence[PlaneTrack]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tracks' mesh triangles ``[F, 3, 3]``, the track index of each ``[F]`` and their areas ``[F]``."""
    triangles, owner = [np.zeros((0, 3, 3))], [np.zeros(0, np.int64)]
    for i, track in enumerate(tracks):
        faces = np.asarray(track.faces, np.int64).reshape(-1, 3)
        triangles.append(np.asarray(track.vertices, np.float64).reshape(-1, 3)[faces])
        owner.append(np.full(len(faces), i, np.int64))
    tri = np.concatenate(triangles)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return tri, np.concatenate(owner), area


def _draw(tri: np.ndarray, p: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniformly on the triangles ``tri`` picked with probabilities ``p``: (points, triangle index)."""
    pick = rng.choice(len(tri), size=n, p=p)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)  # uniform on a triangle (Osada et al. 2002)
    t = tri[pick]
    return (1 - r1)[:, None] * t[:, 0] + (r1 * (1 - r2))[:, None] * t[:, 1] + (r1 * r2)[:, None] * t[:, 2], pick


def _sample_count(area: np.ndarray, density: float, rng: np.random.Generator, max_samples: int) -> int:
    total = float(area.sum())
    return int(min(max_samples, rng.poisson(total * density))) if total > 0 else 0


def sample_tracks(tracks: Sequence[PlaneTrack], density: float, seed: int = 0,
                  max_samples: int = MAX_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """Points uniformly by area on the tracks' meshes, ``density`` per square metre in expectation (lower when
    that would exceed ``max_samples``): ``([N, 3] points, [N] index of the track each lies on)``."""
    tri, owner, area = _triangles(tracks)
    rng = np.random.default_rng(seed)
    n = _sample_count(area, density, rng, max_samples)
    if n == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    points, pick = _draw(tri, area / area.sum(), n, rng)
    return points, owner[pick]


def sampled_voxels(tracks: Sequence[PlaneTrack], voxel_m: float, seed: int = 0,
                   max_samples: int = MAX_SAMPLES, chunk: int = SAMPLE_CHUNK) -> np.ndarray:
    """``[M, 3]`` the tracks' meshes sampled by area at ``SAMPLES_PER_VOXEL_AREA / voxel_m**2`` points per square
    metre and thinned on the voxel grid (the mean sample of each occupied voxel), drawn ``chunk`` samples at a
    time so memory stays bounded."""
    tri, _, area = _triangles(tracks)
    rng = np.random.default_rng(seed)
    n = _sample_count(area, SAMPLES_PER_VOXEL_AREA / voxel_m ** 2, rng, max_samples)
    reach = 0.99 * (1 << (_KEY_BITS - 1)) * voxel_m  # samples beyond the grid's keys (km away) are never judged
    parts = []
    for start in range(0, n, chunk):
        points = _draw(tri, area / area.sum(), min(chunk, n - start), rng)[0]
        parts.append(voxel_sums(points[np.abs(points).max(axis=1) < reach], voxel_m))
    return merge_voxel_sums(parts).points


def seen_in_view(points_3n: np.ndarray, depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
                 margin_m: float) -> np.ndarray:
    """``[N]`` bool: which world points ``points_3n [3, N]`` the view sees: in front of the camera, on a valid pixel
    of its depth map ``[H, W]`` (``K`` of that resolution), at most ``margin_m`` behind the depth there."""
    depth = np.asarray(depth)
    h, w = depth.shape
    cam_from_world = g.invert(np.asarray(world_from_cam, np.float64))
    P = np.asarray(K, np.float64) @ cam_from_world[:3]  # [3, 4] projection
    uvz = P[:, :3] @ np.asarray(points_3n, np.float64) + P[:, 3:]
    z = uvz[2]
    seen = np.zeros(len(z), bool)
    front = np.flatnonzero(z > 0)
    u, v = uvz[0, front] / z[front], uvz[1, front] / z[front]
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    front, u, v = front[inside], u[inside].astype(np.int64), v[inside].astype(np.int64)
    d = depth[v, u]
    seen[front] = (d > 0) & (z[front] <= d + margin_m)
    return seen


@dataclass(frozen=True)
class PointBlocks:
    """Points grouped in cubes of side ``side_m``, so a view can pass over the cubes outside its frustum whole."""

    of_point: np.ndarray  # [N] index of each point's cube
    centres: np.ndarray  # [B, 3] cube centres
    radius: float  # of the sphere about a centre that holds its cube

    @staticmethod
    def of(points: np.ndarray, side_m: float) -> PointBlocks:
        keys = np.floor(np.asarray(points, np.float64).reshape(-1, 3) / side_m).astype(np.int64)
        unique, inverse = np.unique(keys, axis=0, return_inverse=True)
        return PointBlocks(inverse.reshape(-1), (unique + 0.5) * side_m, float(side_m * np.sqrt(3) / 2))

    def in_frustum(self, K: np.ndarray, world_from_cam: np.ndarray, width: int, height: int,
                   far_m: float) -> np.ndarray:
        """``[N]`` bool, conservative: False only for points whose cube lies wholly outside the view's frustum
        (the image's four side planes, in front of the camera, nearer than ``far_m``)."""
        c = g.transform_points(g.invert(np.asarray(world_from_cam, np.float64)), self.centres)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        sides = np.array([[1, 0, cx / fx], [-1, 0, (width - cx) / fx], [0, 1, cy / fy], [0, -1, (height - cy) / fy]])
        sides /= np.linalg.norm(sides, axis=1, keepdims=True)  # inward unit normals through the camera centre
        r = self.radius
        inside = (c[:, 2] > -r) & (c[:, 2] < far_m + r) & np.all(c @ sides.T > -r, axis=1)
        return inside[self.of_point]


# --------------------------------------------------------------------------------------------------
# The metrics
# --------------------------------------------------------------------------------------------------


def nearest_distances(source: np.ndarray, target: np.ndarray, max_dist_m: float) -> np.ndarray:
    """``[N]`` distance of each ``source`` point to its nearest ``target`` point, clipped at ``max_dist_m``."""
    if len(source) == 0:
        return np.zeros(0)
    if len(target) == 0:
        return np.full(len(source), float(max_dist_m))
    # the sliding-midpoint tree (unbalanced) queries these surface samples ~3x faster than the median split
    d, _ = cKDTree(target, balanced_tree=False, compact_nodes=False).query(source, k=1,
                                                                           distance_upper_bound=max_dist_m)
    return np.minimum(d, max_dist_m)


def point_cloud_scores(pred: np.ndarray, gt: np.ndarray, visible: np.ndarray | None = None, *,
                       threshold_m: float = THRESHOLD_M, max_dist_m: float = MAX_DIST_M) -> PointCloudScores:
    """``pred [N, 3]`` against ``gt [M, 3]`` (module docstring); ``visible [N]`` marks the predicted points that
    count towards accuracy and precision (default all). Raises ``ValueError`` when ``gt`` is empty."""
    pred = np.asarray(pred, np.float64).reshape(-1, 3)
    gt = np.asarray(gt, np.float64).reshape(-1, 3)
    if len(gt) == 0:
        raise ValueError("point_cloud_scores needs ground-truth points")
    visible = np.ones(len(pred), bool) if visible is None else np.asarray(visible, bool)
    if visible.shape != (len(pred),):
        raise ValueError(f"visible must be [{len(pred)}] bool, got shape {visible.shape}")
    to_gt = nearest_distances(pred[visible], gt, max_dist_m)
    to_pred = nearest_distances(gt, pred, max_dist_m)
    accuracy = float(to_gt.mean()) if len(to_gt) else float(max_dist_m)
    precision = float((to_gt <= threshold_m).mean()) if len(to_gt) else 0.0
    recall = float((to_pred <= threshold_m).mean())
    completeness = float(to_pred.mean())
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return PointCloudScores(accuracy_m=accuracy, completeness_m=completeness, chamfer_m=0.5 * (accuracy + completeness),
                            precision=precision, recall=recall, fscore=float(fscore), threshold_m=float(threshold_m),
                            points_gt=len(gt), points_pred=len(pred), points_pred_visible=int(visible.sum()))


@dataclass(frozen=True)
class MeshMetrics:
    """The 3D metrics of a scene over the used views' ground truth and over every view's (module docstring)."""

    used: PointCloudScores | None  # None when the used views have no valid depth pixel
    all: PointCloudScores | None  # None when every view was used (the same figures), or no valid depth pixel
    options: MeshMetricOptions

    def as_dict(self) -> dict:
        return {"used_views": None if self.used is None else self.used.as_dict(),
                "all_views": None if self.all is None else self.all.as_dict(),
                "threshold_m": self.options.threshold_m, "voxel_m": self.options.voxel_m,
                "max_dist_m": self.options.max_dist_m, "cull_margin_m": self.options.cull_margin_m}


def mesh_metrics(tracks: Sequence[PlaneTrack], views: Frames, used: Sequence[int] | None = None,
                 options: MeshMetricOptions | None = None, progress: Progress | None = None) -> MeshMetrics:
    """Score the meshes of ``tracks`` (already in the ground-truth world: ``eval.scene_depth.align_scene``) against
    the depth maps of ``views`` (``Frames`` with ``gt_depth`` and ``gt_world_from_cam``): over the views ``used``
    (indices into ``views``, default all) and over all views. One pass over the depth maps fuses both ground truths
    and culls the predicted points."""
    options = options or MeshMetricOptions()
    if views.gt_depth is None or views.gt_world_from_cam is None:
        raise ValueError("mesh_metrics needs views with ground-truth depth and poses (Frames.gt_depth, "
                         "Frames.gt_world_from_cam)")
    used_set = set(range(len(views)) if used is None else (int(i) for i in used))
    if not used_set or not all(0 <= i < len(views) for i in used_set):
        raise ValueError(f"used must name views of the {len(views)} given, got {sorted(used_set)}")
    pred = sampled_voxels(tracks, options.voxel_m, options.seed)
    pred_3n = np.ascontiguousarray(pred.T)
    blocks = PointBlocks.of(pred, BLOCK_M)
    seen_used, seen_all = np.zeros(len(pred), bool), np.zeros(len(pred), bool)
    gt_used, gt_all = [], []
    poses = np.asarray(views.gt_world_from_cam, np.float64)
    index = range(len(views))
    if progress is not None:
        index = progress(index, desc="3D metrics", total=len(views))
    for i in index:
        depth = np.asarray(views.gt_depth[i], np.float64)
        h, w = depth.shape
        K = g.scale_intrinsics(views.K, w / views.width, h / views.height)
        fused = voxel_sums(depth_points_world(depth, K, poses[i]), options.voxel_m)
        gt_all.append(fused)
        # only the points no view (no used view) has seen yet are tested; seen_used implies seen_all, so a used
        # view's test covers every point all views still lack
        if i in used_set:
            gt_used.append(fused)
        seen = seen_used if i in used_set else seen_all
        far = float(depth.max()) + options.cull_margin_m
        todo = np.flatnonzero(~seen & blocks.in_frustum(K, poses[i], w, h, far))
        hit = todo[seen_in_view(pred_3n[:, todo], depth, K, poses[i], options.cull_margin_m)]
        seen[hit] = seen_all[hit] = True

    def scores(parts, seen) -> PointCloudScores | None:
        gt = merge_voxel_sums(parts).points
        return point_cloud_scores(pred, gt, seen, threshold_m=options.threshold_m,
                                  max_dist_m=options.max_dist_m) if len(gt) else None

    every = len(used_set) == len(views)
    return MeshMetrics(used=scores(gt_used, seen_used), all=None if every else scores(gt_all, seen_all),
                       options=options)
