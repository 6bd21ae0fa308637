"""The scene protocol of ``seqplanes evaluate --data SEQ``: reconstruct a sequence folder that has ground-truth
depth and poses (synthetic, or a depth sensor such as the HoloLens frames) and score what users get from it.

Three figures, each from one run of ``pipeline.reconstruct`` on every ``stride``-th frame:

* scene depth (``eval.scene_depth``) on the used views and on the novel views the stride skipped;
* single-view planar depth: each used frame's ``FramePlanes.depth`` (the predictor's planes at its own working
  resolution, with its ``K``) against the ground-truth depth resampled to that resolution (nearest pixel centre,
  ``geometry.nearest_resize``); coverage, delta1 on the covered pixels (``delta1_covered``), AbsRel; and how much of
  the error is each view's scale (``eval.metrics.ScaleSummary``: the per-view factor, delta1 once it is taken out,
  and whether the predicted depth follows how far the view looks);
* pose errors of the trajectory against ground truth (``eval.trajectory.compare_trajectories``): ATE after the Sim(3)
  alignment, per adjacent pair rotation, translation (metres, the estimate's own scale) and translation direction;
* 3D metrics (``eval.mesh_metrics``): the fused meshes, moved into the ground-truth world by the alignment scene
  depth fitted, against the depth maps fused into a point cloud (accuracy, completeness, chamfer, precision /
  recall / F-score at 5 cm, AirPlanes' protocol) over the used views and over all views.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqplanes import geometry as g
from seqplanes.errors import InputError
from seqplanes.eval.mesh_metrics import MeshMetricOptions, MeshMetrics, mesh_metrics
from seqplanes.eval.metrics import (
    DepthScale,
    DepthScores,
    DepthSummary,
    ScaleSummary,
    depth_scale,
    depth_scores,
    summarize_depth,
    summarize_scale,
)
from seqplanes.eval.options import DEFAULT_ALIGNMENT
from seqplanes.eval.scene_depth import MIN_SPREAD_M, SceneDepth, align_scene, scene_depth
from seqplanes.eval.trajectory import compare_trajectories
from seqplanes.io.frames import read_frames
from seqplanes.pipeline import Predictor, ReconstructOptions, reconstruct
from seqplanes.progress import Progress
from seqplanes.types import FramePlanes, Frames

# --------------------------------------------------------------------------------------------------
# The sequence folder, split into the frames reconstructed and the ground-truth views scored
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SequenceViews:
    """A sequence folder read for the scene protocol."""

    used: Frames  # every stride-th frame (at most max_frames): what reconstruct sees
    views: Frames  # every frame from the first used one to the last one the stride skipped after the last used one
    used_index: tuple[int, ...]  # index into views of used frame j (= j * stride; a video's: its video_frame)
    stride: int | None  # None: the frames were chosen from a video of the folder (read_video_views)

    @property
    def novel_index(self) -> tuple[int, ...]:
        used = set(self.used_index)
        return tuple(i for i in range(len(self.views)) if i not in used)


def has_plane_ground_truth(path: str | Path) -> bool:
    """Whether ``path`` is a sequence folder with synthetic plane ground truth (``planes/`` and ``planes.json``),
    the input of the pair benchmark."""
    root = Path(path)
    return (root / "cameras.json").is_file() and (root / "planes").is_dir() and (root / "planes.json").is_file()


def read_sequence_views(path: str | Path, *, stride: int = 1, max_frames: int | None = None,
                        progress: Progress | None = None) -> SequenceViews:
    """Read ``path`` (a sequence folder with ``depth/`` and ``world_from_cam`` for every frame, docs/formats.md):
    every ``stride``-th frame, at most ``max_frames``, to reconstruct; and the frames of their span as views.

    Raises ``InputError`` naming what is missing."""
    used = read_frames(path, stride=stride, max_frames=max_frames, progress=progress)
    views = read_frames(path, max_frames=len(used) * stride, progress=progress)
    _check_ground_truth(path, views)
    used_index = tuple(j * stride for j in range(len(used)))
    if any(views.names[i] != used.names[j] for j, i in enumerate(used_index)):
        raise ValueError("the strided and the full reading of one folder disagree on the frame order")
    return SequenceViews(used=used, views=views, used_index=used_index, stride=int(stride))


def read_video_views(path: str | Path, video: str | Path, *, stride: int | None = None, fps: float | None = None,
                     max_frames: int | None = None, progress: Progress | None = None) -> SequenceViews:
    """The scene protocol on a video of the sequence folder ``path`` (decoded frame ``k`` = the folder's ``k``-th
    frame, e.g. ``io.video.write_video`` of its ``rgb/``): the frames ``reconstruct`` would choose from ``video``
    (by content, or ``stride`` / ``fps``, at most ``max_frames``; with the folder's K), matched to the folder's
    ground truth by ``video_frame``; the views are the folder's frames up to the last one used. The used frames
    carry the folder's names, poses, depth and plane ids. Close ``used.images`` when done (the frame cache)."""
    from seqplanes.io.keyframes import KeyframeOptions
    from seqplanes.io.video import read_video

    folder = read_frames(path, progress=progress)
    _check_ground_truth(path, folder)
    used = read_video(video, K=folder.K, keyframes=KeyframeOptions(stride=stride, fps=fps, max_frames=max_frames),
                      progress=progress)
    try:
        index = [s.video_frame for s in used.sources]
        if (used.width, used.height) != (folder.width, folder.height):
            raise InputError(f"{video} is {used.width}x{used.height} but the frames of {path} are {folder.width}x"
                             f"{folder.height}; give the video made from that folder")
        if index[-1] >= len(folder):
            raise InputError(f"{video} uses its frame {index[-1]} but {path} has {len(folder)} frames; give the video "
                             "made from that folder")
        views = read_frames(path, max_frames=index[-1] + 1, progress=progress)
        plane_ids = None if views.gt_plane_ids is None else _Picked(views.gt_plane_ids, index)
        used = dataclasses.replace(used, names=tuple(views.names[i] for i in index), root=views.root,
                                   gt_world_from_cam=views.gt_world_from_cam[index],
                                   gt_depth=_Picked(views.gt_depth, index), gt_plane_ids=plane_ids)
    except BaseException:
        used.images.close()
        raise
    return SequenceViews(used=used, views=views, used_index=tuple(index), stride=None)


def _check_ground_truth(path, views: Frames) -> None:
    missing = []
    if views.gt_depth is None:
        missing.append("depth/ maps (16-bit PNG, millimetres) for every frame")
    if views.gt_world_from_cam is None:
        missing.append("a world_from_cam for every frame in cameras.json")
    if missing:
        raise InputError(f"{path} lacks the ground truth the scene evaluation needs: {' and '.join(missing)} "
                         "(docs/formats.md)")


# --------------------------------------------------------------------------------------------------
# Single-view planar depth
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameDepth:
    """One frame's single-view planar depth against the ground-truth depth."""

    index: int  # frame index in the reconstruction
    name: str
    planes: int
    scores: DepthScores
    scale: DepthScale | None = None  # None: no covered pixel

    def as_dict(self) -> dict:
        scale = self.scale.as_dict() if self.scale is not None else {}
        return {"index": self.index, "name": self.name, "planes": self.planes, **self.scores.as_dict(), **scale}


@dataclass(frozen=True)
class SingleViewDepth:
    """Single-view planar depth over frames, at the predictor's resolution."""

    frames: tuple[FrameDepth, ...]
    resolution: tuple[int, int]  # (W, H) of the predictions

    @property
    def summary(self) -> DepthSummary:
        return summarize_depth(f.scores for f in self.frames)

    @property
    def scale(self) -> ScaleSummary:
        """How much of the disagreement is each view's scale (``eval.metrics.ScaleSummary``)."""
        return summarize_scale(f.scale for f in self.frames)

    def as_dict(self, per_frame: bool = True) -> dict:
        out = {**self.summary.as_dict(), "resolution": list(self.resolution), "scale": self.scale.as_dict()}
        if per_frame:
            out["per_frame"] = [f.as_dict() for f in self.frames]
        return out


def single_view_depth(frame_planes: Sequence[FramePlanes], gt_depth: Sequence[np.ndarray],
                      names: Sequence[str]) -> SingleViewDepth:
    """Each ``FramePlanes.depth`` (0 = no plane) against ``gt_depth[i]`` (metres, 0 = invalid, any resolution of
    the same field of view) resampled to it by nearest pixel centre."""
    if not (len(frame_planes) == len(gt_depth) == len(names)):
        raise ValueError(f"{len(frame_planes)} frame planes, {len(gt_depth)} depth maps and {len(names)} names")
    frames = []
    resolution = (0, 0)
    for i, planes in enumerate(frame_planes):
        pred = np.asarray(planes.depth)
        h, w = pred.shape
        resolution = (w, h)
        gt = g.nearest_resize(np.asarray(gt_depth[i]), w, h)
        frames.append(FrameDepth(index=i, name=names[i], planes=planes.num_planes, scores=depth_scores(pred, gt),
                                 scale=depth_scale(pred, gt)))
    return SingleViewDepth(frames=tuple(frames), resolution=resolution)


# --------------------------------------------------------------------------------------------------
# Pose errors and the whole evaluation
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseErrors:
    """The trajectory against ground truth (``eval.trajectory.compare_trajectories``, the estimate's scale for
    metres)."""

    frames: int
    pairs: int
    ate_m: float  # RMSE of the camera centres after the Sim(3) alignment
    sim3_scale: float
    rotation_median_deg: float  # per adjacent pair
    rotation_max_deg: float
    translation_median_m: float
    translation_direction_median_deg: float

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def pose_errors(est_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray) -> PoseErrors | None:
    """:class:`PoseErrors`, ``None`` with fewer than 2 frames."""
    r = compare_trajectories(est_world_from_cam, gt_world_from_cam, metric=True)
    if r is None:
        return None
    return PoseErrors(frames=r["frames"], pairs=r["pairs"], ate_m=r["ate"], sim3_scale=r["sim3_scale"],
                      rotation_median_deg=r["rel_rot_deg_median"], rotation_max_deg=r["rel_rot_deg_max"],
                      translation_median_m=r["rel_t_median"], translation_direction_median_deg=r["rel_tdir_deg_median"])


@dataclass(frozen=True)
class SequenceEvaluation:
    """What the scene protocol measured on one sequence folder."""

    root: str
    stride: int | None
    frames_used: int
    tracks: int
    scene_depth: SceneDepth
    single_view: SingleViewDepth
    poses: PoseErrors | None  # None with a single frame
    timing: dict  # "reconstruct_s", "scene_depth_s", "single_view_s", "mesh_3d_s"
    mesh_3d: MeshMetrics | None = None

    def as_dict(self, config: dict | None = None, per_view: bool = True) -> dict:
        """The JSON of ``seqplanes evaluate --scene``: shares as fractions in [0, 1], AbsRel as a fraction, metres,
        degrees; ``None`` where undefined."""
        out = {
            "protocol": "scene", "sequence": self.root, "stride": self.stride, "frames_used": self.frames_used,
            "views": len(self.scene_depth.views), "tracks": self.tracks,
            "scene_depth": self.scene_depth.as_dict(per_view=per_view),
            "single_view_depth": self.single_view.as_dict(per_frame=per_view),
            "poses": None if self.poses is None else self.poses.as_dict(),
            "mesh_3d": None if self.mesh_3d is None else self.mesh_3d.as_dict(),
            "timing": dict(self.timing),
        }
        if config is not None:
            out["config"] = config
        return out


class _Picked(Sequence):
    """``source[index[i]]`` on access (depth maps stay on disk until scored)."""

    def __init__(self, source: Sequence, index: Sequence[int]):
        self.source, self.index = source, tuple(index)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i):
        return self.source[self.index[i]]


def evaluate_sequence(seq: SequenceViews, predictor: Predictor, options: ReconstructOptions | None = None, *,
                      alignment: str = DEFAULT_ALIGNMENT, min_spread_m: float = MIN_SPREAD_M,
                      mesh_options: MeshMetricOptions | None = None,
                      progress: Progress | None = None) -> SequenceEvaluation:
    """Reconstruct ``seq.used`` with ``predictor`` and ``options`` (``keep_frame_planes`` is forced on: the single-view
    figure needs each frame's planes) and score it (module docstring; ``alignment`` and ``min_spread_m`` as in
    ``eval.scene_depth.scene_depth``, ``mesh_options`` as in ``eval.mesh_metrics.mesh_metrics``)."""
    options = dataclasses.replace(options or ReconstructOptions(), keep_frame_planes=True)
    t0 = time.perf_counter()
    scene = reconstruct(seq.used, predictor, options, progress)
    t1 = time.perf_counter()
    depth = scene_depth(scene, seq.views, seq.used_index, alignment=alignment, min_spread_m=min_spread_m,
                        progress=progress)
    t2 = time.perf_counter()
    single = single_view_depth(scene.frame_planes, _Picked(seq.views.gt_depth, seq.used_index), scene.names)
    t3 = time.perf_counter()
    aligned = align_scene(scene, depth.alignment)
    mesh_3d = mesh_metrics(aligned.tracks, seq.views, seq.used_index, mesh_options, progress=progress)
    return SequenceEvaluation(
        root=str(seq.used.root), stride=seq.stride, frames_used=scene.num_frames, tracks=len(scene.tracks),
        scene_depth=depth, single_view=single, poses=pose_errors(scene.world_from_cam, seq.used.gt_world_from_cam),
        timing={"reconstruct_s": t1 - t0, "scene_depth_s": t2 - t1, "single_view_s": t3 - t2,
                "mesh_3d_s": time.perf_counter() - t3},
        mesh_3d=mesh_3d,
    )
