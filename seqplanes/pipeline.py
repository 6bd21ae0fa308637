"""``reconstruct(frames, predictor, options) -> Scene``: the one place the stages are chained.

Streams the sequence (each frame read, encoded, paired with its predecessors and released), chains the pair
poses, builds plane tracks, optionally refines and adjusts, and fuses every track into a world plane with a mesh.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field, replace
from typing import Protocol

import numpy as np

from seqplanes.errors import InputError
from seqplanes.fusion.adjust import adjust_poses_and_planes
from seqplanes.fusion.merge import (
    FrameSummary,
    merge_track_planes,
    reassociate_tracks,
    summarize_frame,
    track_extents,
)
from seqplanes.fusion.point_planes import (
    frame_points,
    plane_hits,
    refit_frame_offsets,
    refit_track_planes,
    with_keypoint_matches,
)
from seqplanes.fusion.poses import chain_poses
from seqplanes.fusion.refine import refine_pair_pose
from seqplanes.fusion.scale import consistent_scales
from seqplanes.fusion.tracks import build_tracks
from seqplanes.fusion.verify import POSE_SOURCES, VerifyOptions, choose_pose
from seqplanes.io.keypoints import SiftMatcher, SiftOptions, grey_uint8
from seqplanes.progress import Progress, no_progress
from seqplanes.types import FramePlanes, Frames, PairPrediction, Scene


class Predictor(Protocol):
    """What the pipeline runs (docs/architecture.md): a per-frame encoder and a pair head."""

    def encode(self, index: int, image: np.ndarray, K: np.ndarray) -> tuple[FramePlanes, object]: ...

    def pair(self, a: int, enc_a: object, b: int, enc_b: object, planes_a: FramePlanes,
             planes_b: FramePlanes) -> PairPrediction: ...


@dataclass(frozen=True)
class ReconstructOptions:
    """Options of :func:`reconstruct`: adjacent pairs, every pair's pose verified by keypoints (``verify``), no
    plane-based refinement and no global adjustment. ``verify=VerifyOptions(poses="network")`` is the paper's
    pipeline (the network's poses only)."""

    extra_pairs: tuple[int, ...] = ()  # offsets k >= 2: pair (i, i + k) as extra edges besides (i, i + 1)
    verify: VerifyOptions = field(default_factory=VerifyOptions)  # per-pair keypoint verification (fusion/verify.py)
    sift: SiftOptions = field(default_factory=SiftOptions)  # keypoints of every frame (io/keypoints.py)
    # with verification (fusion/point_planes.py): keypoint matches vote for plane correspondences; planes refit to
    # triangulated keypoints is opt-in: on synthetic video it helped where the keypoint poses were right and hurt
    # where they were not, and lost on average (scene depth, docs/architecture.md)
    plane_votes: bool = True
    planes_from_points: bool = False
    refine_poses: bool = False  # per-pair plane-based pose refinement (fusion/refine.py)
    global_adjust: bool = False  # joint least squares over poses and track planes (fusion/adjust.py)
    # track planes (fusion/merge.py): an observation within both limits of the consensus is an inlier
    merge_max_angle_deg: float = 20.0
    merge_max_offset_m: float = 0.3
    split_outliers: bool = True  # rejected observations leave the track and form their own
    # joining tracks of one plane that the matches left apart (same world plane, overlapping extents)
    reassociate: bool = True
    reassociate_max_angle_deg: float = 10.0
    reassociate_max_offset_m: float = 0.15
    reassociate_min_overlap: float = 0.5  # share of the smaller extent
    # extents
    max_depth_m: float = 10.0  # outlines are clipped where the plane is farther than this from the camera
    simplify_px: float = 1.0  # mask outline tolerance, pixels of the segmentation
    min_outline_px: float = 4.0  # mask parts and holes smaller than this are dropped
    simplify_m: float = 0.01  # tolerance of the fused world outline, metres
    keep_frame_planes: bool = True  # keep every frame's FramePlanes in Scene.frame_planes (rerun, previews)
    # refinement
    refine_sigma_angle_deg: float = 2.0
    refine_sigma_offset_m: float = 0.05
    # global adjustment
    adjust_sigma_normal: float = 0.02  # about 1.1 degrees
    adjust_sigma_offset_m: float = 0.03
    adjust_sigma_rel_translation_m: float = 0.1
    adjust_sigma_rel_rotation_deg: float = 3.0
    adjust_max_nfev: int = 50
    adjust_rounds: int = 3  # adjust -> re-merge -> re-associate, repeated while re-association joins tracks

    def __post_init__(self):
        if not isinstance(self.verify, VerifyOptions) or not isinstance(self.sift, SiftOptions):
            raise InputError("options verify and sift must be VerifyOptions and SiftOptions "
                             f"(got {type(self.verify).__name__}, {type(self.sift).__name__})")
        ks = tuple(self.extra_pairs)
        if any(isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 2 for k in ks):
            raise InputError(f"extra pairs must be frame offsets >= 2 (e.g. 2 for pairs (i, i+2)), got {ks}")
        object.__setattr__(self, "extra_pairs", tuple(sorted({int(k) for k in ks})))
        positive = ("merge_max_angle_deg", "merge_max_offset_m", "reassociate_max_angle_deg",
                    "reassociate_max_offset_m", "reassociate_min_overlap",
                    "max_depth_m", "refine_sigma_angle_deg", "refine_sigma_offset_m", "adjust_sigma_normal",
                    "adjust_sigma_offset_m", "adjust_sigma_rel_translation_m", "adjust_sigma_rel_rotation_deg",
                    "adjust_max_nfev", "adjust_rounds")
        for name in positive:
            if not getattr(self, name) > 0:
                raise InputError(f"option {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("simplify_px", "min_outline_px", "simplify_m"):
            if not getattr(self, name) >= 0:
                raise InputError(f"option {name} must be >= 0, got {getattr(self, name)!r}")


class FrameFeatures:
    """A frame's keypoints while later pairs need them: the default ones, and finer ones made on demand."""

    def __init__(self, sift: SiftMatcher, image: np.ndarray):
        self._sift = sift
        self._image = grey_uint8(image)  # kept (grey) only while the frame is in the pairing window
        self._by_octave = {sift.options.first_octave: sift.extract(self._image)}

    def at(self, octave: int):
        if octave not in self._by_octave:
            self._by_octave[octave] = self._sift.extract(self._image, first_octave=octave)
        return self._by_octave[octave]


def verify_pair(pair: PairPrediction, sift: SiftMatcher, feats_a: FrameFeatures, feats_b: FrameFeatures,
                planes_a: FramePlanes, K_a: np.ndarray, K_b: np.ndarray, size_a: tuple[int, int],
                options: VerifyOptions) -> PairPrediction:
    """The pair with its pose chosen by :func:`~seqplanes.fusion.verify.choose_pose` (``size_a = (W, H)`` of frame
    a's image); a pair the default keypoints leave to the network is tried once more with the finer keypoints of
    ``SiftOptions.retry_first_octave``. The pipeline and ``seqplanes evaluate --poses`` both verify through this."""
    octaves = [sift.options.first_octave]
    if sift.options.retry_first_octave is not None and sift.options.retry_first_octave != octaves[0]:
        octaves.append(sift.options.retry_first_octave)
    v = None
    for octave in octaves:
        hyp = sift.hypotheses(feats_a.at(octave), feats_b.at(octave), K_a, K_b, options.sampson_px, seed=pair.a)
        v = choose_pose(pair.cam_a_from_cam_b, hyp, K_a, K_b, planes_a, size_a, options)
        if v.evidence.source != "network" or options.poses == "network":
            break
    return replace(pair, cam_a_from_cam_b=v.cam_a_from_cam_b, evidence=v.evidence)


def _check_finite(what: str, **arrays) -> None:
    """Predictions entering fusion must be finite: a NaN here (broken weights) would surface as an SVD failure deep in
    fusion; name the culprit instead."""
    for name, a in arrays.items():
        if not np.all(np.isfinite(np.asarray(a, dtype=np.float64))):
            raise InputError(f"the predictor gave non-finite values (NaN or inf) for {what} ({name}): the weights are "
                             "probably broken (a diverged training run?); use other weights")


def _adjust(world_from_cam, merged, summaries, pairs, options: ReconstructOptions):
    """Global adjustment over the tracks seen at least twice (single observations cannot move a pose)."""
    multi = [(obs, n, d) for obs, n, d in merged if len(obs) >= 2]
    if not multi:
        return world_from_cam, {"skipped": "no track seen twice"}
    obs_ft, obs_n, obs_d, obs_w = [], [], [], []
    for t, (obs, _, _) in enumerate(multi):
        for f, k in obs:
            s = summaries[f]
            obs_ft.append((f, t))
            obs_n.append(s.normals[k])
            obs_d.append(s.offsets[k])
            # a plane covering 2% of the image counts fully; smaller ones (noisier parameters) less
            obs_w.append(np.clip(s.weights[k] / (0.02 * s.width * s.height), 0.05, 1.0))
    res = adjust_poses_and_planes(
        world_from_cam, np.array(obs_ft), np.array(obs_n), np.array(obs_d), np.array(obs_w),
        np.stack([n for _, n, _ in multi]), np.array([d for _, _, d in multi]), pairs,
        sigma_normal=options.adjust_sigma_normal, sigma_offset=options.adjust_sigma_offset_m,
        sigma_rel_translation=options.adjust_sigma_rel_translation_m,
        sigma_rel_rotation_deg=options.adjust_sigma_rel_rotation_deg, max_nfev=options.adjust_max_nfev,
    )
    info = {"cost_before": res.cost_before, "cost_after": res.cost_after, "nfev": res.nfev,
            "residuals": res.num_residuals, "params": res.num_params, "tracks": len(multi)}
    return res.world_from_cam, info


def reconstruct(
    frames: Frames, predictor: Predictor, options: ReconstructOptions | None = None, progress: Progress | None = None
) -> Scene:
    """Reconstruct a planar scene from a frame sequence.

    Args:
        frames: the input (``frames.images[i]`` is ``[H, W, 3]`` uint8, read lazily), ``frames.K`` its intrinsics.
        predictor: per-frame ``encode`` and per-pair ``pair`` (``model.predictor.NetworkPredictor``, or
            ``synth.oracle.OraclePredictor`` for ground truth).
        options: :class:`ReconstructOptions`.
        progress: optional ``progress(iterable, desc=, total=)`` wrapper (the CLI passes tqdm).

    Returns:
        a :class:`~seqplanes.types.Scene`: ``world_from_cam [n, 4, 4]`` (world = camera 0), the pairs (with
        refined poses where refinement was accepted), the plane tracks with meshes and colours, per-stage
        ``timings`` (seconds) and ``info`` (options, track / refinement / adjustment statistics).

    Memory: a frame's image is dropped once its planes and outline summary are computed; encodings (and
    FramePlanes when ``keep_frame_planes`` is off) are kept only as long as a later pair needs them, so memory
    grows with ``n`` only by the per-frame summaries (and the FramePlanes when kept).
    """
    options = options or ReconstructOptions()
    progress = progress or no_progress
    n = len(frames)
    if n == 0:
        raise InputError("there are no frames to reconstruct; give a folder with at least one image")
    K = np.asarray(frames.K, dtype=np.float64)
    offsets = (1, *options.extra_pairs)
    window = max(offsets)
    timings: dict[str, float] = defaultdict(float)
    t_start = time.perf_counter()

    summaries: list[FrameSummary] = []
    kept_planes: list[FramePlanes] = []
    recent: dict[int, tuple] = {}  # the last `window` frames: planes, encoding, keypoints
    pairs: list[PairPrediction] = []
    refine_log = []
    sift = SiftMatcher(options.sift) if options.verify.poses != "network" else None
    hits = {}  # (a, b) -> PlaneHits of the verified pairs
    size = (int(frames.width), int(frames.height))
    for i in progress(range(n), desc="frames", total=n):
        t0 = time.perf_counter()
        image = frames.images[i]
        t1 = time.perf_counter()
        planes, enc = predictor.encode(i, image, K)
        _check_finite(f"frame {i}", normals=planes.normals, offsets=planes.offsets, depth=planes.depth,
                      scores=planes.scores)
        t2 = time.perf_counter()
        summaries.append(summarize_frame(planes, image, options.simplify_px, options.min_outline_px))
        t3 = time.perf_counter()
        keypoints = FrameFeatures(sift, image) if sift is not None else None
        del image  # the only reference: the image is released here
        timings["read"] += t1 - t0
        timings["encode"] += t2 - t1
        timings["summarize"] += t3 - t2
        if sift is not None:
            timings["keypoints"] += time.perf_counter() - t3
        for k in offsets:
            j = i - k
            if j < 0:
                continue
            planes_j, enc_j, keypoints_j = recent[j]
            t4 = time.perf_counter()
            pair = predictor.pair(j, enc_j, i, enc, planes_j, planes)
            _check_finite(f"pair ({j}, {i})", pose=pair.cam_a_from_cam_b, match_scores=pair.match_scores)
            del enc_j  # a stale local would keep frame j's encoding alive into the next frame
            t5 = time.perf_counter()
            timings["pair"] += t5 - t4
            if sift is not None:
                pair = verify_pair(pair, sift, keypoints_j, keypoints, planes_j, K, K, size, options.verify)
                if options.plane_votes or options.planes_from_points:
                    hits[(j, i)] = plane_hits(pair, planes_j, planes, size)
                t6 = time.perf_counter()
                timings["verify"] += t6 - t5
                t5 = t6
            if options.refine_poses and (pair.evidence is None or pair.evidence.source == "network"):
                r = refine_pair_pose(pair, planes_j, planes, sigma_angle_deg=options.refine_sigma_angle_deg,
                                     sigma_offset=options.refine_sigma_offset_m)
                if r.accepted:
                    pair = replace(pair, cam_a_from_cam_b=r.cam_a_from_cam_b)
                refine_log.append({"a": j, "b": i, "accepted": r.accepted, "reason": r.reason,
                                   "residual_before": r.residual_before, "residual_after": r.residual_after,
                                   "inliers": r.num_inliers})
                timings["refine"] += time.perf_counter() - t5
            pairs.append(pair)
            del planes_j
        recent[i] = (planes, enc, keypoints)
        recent.pop(i - window, None)  # frame i - window is paired with nothing after i
        if options.keep_frame_planes:
            kept_planes.append(planes)
        del planes, enc, keypoints
    recent.clear()
    pairs.sort(key=lambda p: (p.a, p.b))
    scale_report = None
    if sift is not None:
        t0 = time.perf_counter()
        pairs, scale_report = consistent_scales(pairs, K)
        timings["verify"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    world_from_cam = chain_poses(pairs, n)
    timings["chain"] += time.perf_counter() - t0
    points = None
    if hits:
        t0 = time.perf_counter()
        if options.plane_votes:
            pairs = [with_keypoint_matches(p, hits.get((p.a, p.b))) for p in pairs]
        if options.planes_from_points:
            points = frame_points(pairs, hits, K, n)
            summaries, frame_refits = refit_frame_offsets(summaries, points)
        timings["planes"] += time.perf_counter() - t0
    t1 = time.perf_counter()
    tracks, track_stats = build_tracks([s.num_planes for s in summaries], pairs)
    merge_kw = dict(max_angle_deg=options.merge_max_angle_deg, max_offset=options.merge_max_offset_m,
                    split_outliers=options.split_outliers)
    merged = merge_track_planes(tracks, summaries, world_from_cam, **merge_kw)
    t2 = time.perf_counter()
    timings["tracks"] += t2 - t1
    joined = 0

    def reassociate(merged):
        nonlocal joined
        t = time.perf_counter()
        merged, stats = reassociate_tracks(
            merged, summaries, world_from_cam, options.reassociate_max_angle_deg, options.reassociate_max_offset_m,
            options.reassociate_min_overlap, options.max_depth_m, options.merge_max_angle_deg,
            options.merge_max_offset_m, split_outliers=options.split_outliers,
        )
        joined += stats["joined"]
        timings["reassociate"] += time.perf_counter() - t
        return merged

    if options.reassociate:
        merged = reassociate(merged)
    adjust_info = None
    if options.global_adjust:
        adjust_info = []
        for _ in range(options.adjust_rounds):
            t2 = time.perf_counter()
            world_from_cam, info = _adjust(world_from_cam, merged, summaries, pairs, options)
            adjust_info.append(info)
            merged = merge_track_planes([obs for obs, _, _ in merged], summaries, world_from_cam, **merge_kw)
            timings["adjust"] += time.perf_counter() - t2
            if not options.reassociate:
                break
            # adjusted poses bring the pieces of a plane that drift had split closer together: join them, and
            # adjust again only if that changed the tracks
            before = joined
            merged = reassociate(merged)
            if joined == before:
                break
    track_refits = None
    if points is not None:
        t_p = time.perf_counter()
        merged, track_refits = refit_track_planes(merged, points, world_from_cam)
        timings["planes"] += time.perf_counter() - t_p
    t3 = time.perf_counter()
    plane_tracks = track_extents(merged, summaries, world_from_cam, options.max_depth_m, options.simplify_m,
                                 progress)
    timings["extents"] += time.perf_counter() - t3
    timings["total"] = time.perf_counter() - t_start

    info = {
        "options": asdict(options),
        "predictor": type(predictor).__name__,
        "num_pairs": len(pairs),
        "tracks": track_stats | {"from_matches": len(tracks), "final": len(merged)}
        | ({"reassociated": joined} if options.reassociate else {}),
        "intrinsics_source": frames.intrinsics_source,
    }
    if sift is not None:
        sources = [p.evidence.source for p in pairs if p.evidence is not None]
        info["pose_sources"] = {src: sources.count(src) for src in POSE_SOURCES}
        info["scale"] = asdict(scale_report)
    if points is not None:
        info["planes_from_points"] = {"points": int(sum(len(p.k) for p in points)), "frame_planes_refit": frame_refits}
        info["planes_from_points"] |= track_refits
    if options.refine_poses:
        info["refine"] = {"accepted": sum(r["accepted"] for r in refine_log), "pairs": refine_log}
    if adjust_info is not None:
        info["adjust"] = adjust_info
    return Scene(
        K=K,
        width=int(frames.width),
        height=int(frames.height),
        names=tuple(frames.names),
        world_from_cam=world_from_cam,
        pairs=tuple(pairs),
        tracks=tuple(plane_tracks),
        frame_planes=tuple(kept_planes),
        gt_world_from_cam=frames.gt_world_from_cam,
        timings=dict(timings),
        info=info,
    )
