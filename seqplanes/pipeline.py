"""``reconstruct(frames, predictor, options) -> Scene``: the one place the stages are chained.

Two steps: :func:`predict` streams the sequence (each frame read, encoded, summarised, paired with its predecessors
and released; every pair's pose verified by keypoints as it arrives) into :class:`~seqplanes.types.SequencePredictions`;
:func:`fuse`, a pure function of those (no network, no images), refines pair poses, chains them, adjusts the
cameras to the keypoint tracks (Ceres bundle adjustment), builds plane tracks, and fuses every track into a world
plane with a mesh. ``io/predictions.py`` saves the predictions, so fusion can be re-run with other options
(``seqplanes fuse``).
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from concurrent.futures import Executor
from contextlib import contextmanager, nullcontext
from dataclasses import asdict, dataclass, field, replace
from typing import Protocol

import numpy as np

from seqplanes import parallel, validate
from seqplanes.errors import InputError
from seqplanes.features.sift import SiftMatcher, SiftOptions, grey_uint8
from seqplanes.features.verify import (
    POSE_SOURCES,
    FrameFeatures,
    VerifyOptions,
    default_keypoints,
    keypoint_posed,
    keypoint_posed_whole,
    verify_pair,
)
from seqplanes.fusion.bundle import (
    BundleOptions,
    bundle_adjust,
    frame_depth_scales,
    rescale_offsets,
)
from seqplanes.fusion.confirm import drop_unconfirmed
from seqplanes.fusion.extents import DepthClip, ExtentOptions, drawable, track_extents
from seqplanes.fusion.merge import MergeOptions, join_coplanar, merge_track_planes, reassociate_tracks
from seqplanes.fusion.multiview import MultiviewOptions, multiview_planes, track_sources, trusted_links
from seqplanes.fusion.point_planes import (
    PointPlaneOptions,
    frame_points,
    plane_hits,
    refit_frame_offsets,
    refit_track_planes,
    with_keypoint_matches,
)
from seqplanes.fusion.poses import chain_poses
from seqplanes.fusion.refine import RefineOptions, refine_pair_pose
from seqplanes.fusion.scale import consistent_scales
from seqplanes.fusion.summary import summarize_frame
from seqplanes.fusion.texture import TextureOptions, texture_planes
from seqplanes.fusion.tracks import build_tracks, pair_partners
from seqplanes.fusion.visibility import (
    Carver,
    VisibilityOptions,
    depth_map,
    drop_see_through,
    drop_single_frame,
    drop_small,
)
from seqplanes.progress import Progress, no_progress
from seqplanes.types import (
    FramePlanes,
    Frames,
    FrameSummary,
    PairPrediction,
    PlaneHits,
    RunReport,
    Scene,
    SequencePredictions,
    TrackPlane,
)

log = logging.getLogger("seqplanes")
# an input of more frames than this gets a warning with its expected time, measured on its first _RATE_FRAMES frames
LONG_INPUT_FRAMES = 2000
_RATE_FRAMES = 20


class Predictor(Protocol):
    """What the pipeline runs (docs/architecture.md): a per-frame encoder and a pair head."""

    def encode(self, index: int, image: np.ndarray, K: np.ndarray) -> tuple[FramePlanes, object]: ...

    def pair(self, a: int, enc_a: object, b: int, enc_b: object, planes_a: FramePlanes,
             planes_b: FramePlanes) -> PairPrediction: ...


# predictors whose planes are the ground truth: the multi-view planes leave them as they are (the pixels can only
# move exact planes by the noise of their own scores)
GROUND_TRUTH_PREDICTORS = ("OraclePredictor", "GroundTruthPredictor")

# the fields of ReconstructOptions that :func:`predict` uses; :func:`fuse` uses the others
PREDICTION_FIELDS = ("extra_pairs", "verify", "sift", "simplify_px", "min_outline_px", "keep_frame_planes")


@dataclass(frozen=True)
class ReconstructOptions:
    """Options of :func:`reconstruct`, one frozen dataclass per stage, each validated where it is defined.

    Defaults: adjacent pairs, every pair's pose verified by keypoints (``verify``) and keypoint votes for plane
    correspondences (``point_planes``), the keypoint bundle adjustment (``bundle``), no plane-based refinement
    (``refine``). Named sets: :data:`PRESETS` / :meth:`preset` (``reconstruct --preset``). The fields in
    :data:`PREDICTION_FIELDS` shape the predictions (:func:`predict`); the nested fusion options only :func:`fuse`.
    """

    # prediction stage (:func:`predict`)
    extra_pairs: tuple[int, ...] = ()  # offsets k >= 2: pair (i, i + k) as extra edges besides (i, i + 1)
    verify: VerifyOptions = field(default_factory=VerifyOptions)  # per-pair keypoint verification (features/verify.py)
    sift: SiftOptions = field(default_factory=SiftOptions)  # keypoints of every frame (features/sift.py)
    simplify_px: float = 1.0  # mask outline tolerance, pixels of the segmentation
    min_outline_px: float = 4.0  # mask parts and holes smaller than this are dropped
    keep_frame_planes: bool = True  # keep every frame's FramePlanes in Scene.frame_planes (rerun, previews)
    # fusion (:func:`fuse`)
    point_planes: PointPlaneOptions = field(default_factory=PointPlaneOptions)  # keypoints -> planes (with verify)
    refine: RefineOptions = field(default_factory=RefineOptions)  # per-pair plane-based refinement (fusion/refine.py)
    merge: MergeOptions = field(default_factory=MergeOptions)  # track planes, re-association (fusion/merge.py)
    bundle: BundleOptions = field(default_factory=BundleOptions)  # keypoint bundle adjustment (fusion/bundle.py)
    extent: ExtentOptions = field(default_factory=ExtentOptions)  # track outlines and meshes (fusion/extents.py)
    # frame planes and segments decided by the pixels of neighbouring frames (fusion/multiview.py; needs the frames)
    multiview: MultiviewOptions = field(default_factory=MultiviewOptions)
    # tracks that the frames around them see through are dropped (fusion/visibility.py; after the multi-view planes)
    visibility: VisibilityOptions = field(default_factory=VisibilityOptions)
    # the planes' textures from the frames (fusion/texture.py; :func:`texture`, run by the jobs that write a scene)
    texture: TextureOptions = field(default_factory=TextureOptions)

    def __post_init__(self):
        kinds = {"verify": VerifyOptions, "sift": SiftOptions, "point_planes": PointPlaneOptions,
                 "refine": RefineOptions, "merge": MergeOptions, "bundle": BundleOptions, "extent": ExtentOptions,
                 "multiview": MultiviewOptions, "visibility": VisibilityOptions, "texture": TextureOptions}
        for name, kind in kinds.items():
            if not isinstance(getattr(self, name), kind):
                raise InputError(f"option {name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        ks = tuple(self.extra_pairs)
        if any(isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 2 for k in ks):
            raise InputError(f"extra pairs must be frame offsets >= 2 (e.g. 2 for pairs (i, i+2)), got {ks}")
        object.__setattr__(self, "extra_pairs", tuple(sorted({int(k) for k in ks})))
        for name in ("simplify_px", "min_outline_px"):
            validate.number(getattr(self, name), f"option {name}", low=0)
        validate.flag(self.keep_frame_planes, "option keep_frame_planes")

    @classmethod
    def preset(cls, name: str) -> ReconstructOptions:
        """The named option set ``name`` of :data:`PRESETS`."""
        if name not in PRESETS:
            raise InputError(f"option set {name!r} is not one of {', '.join(PRESETS)}")
        return PRESETS[name]


# named option sets (``reconstruct --preset NAME``; hloc's ``confs``):
# - fast: the network's poses only, no keypoints at all (the paper's pipeline; the fastest);
# - default: ReconstructOptions() (keypoint-verified poses, adjacent pairs);
# - accurate: the defaults plus pairs (i, i + 2), SIFT from octave -1 at every image size, plane-based refinement of
#   the network-posed pairs (slower: twice the pair heads, 3-4x the keypoint work; measured in docs/architecture.md,
#   "Named option sets")
PRESETS: dict[str, ReconstructOptions] = {
    "fast": ReconstructOptions(verify=VerifyOptions(poses="network"), multiview=MultiviewOptions(enabled=False)),
    "default": ReconstructOptions(),
    "accurate": ReconstructOptions(extra_pairs=(2,), sift=SiftOptions(first_octave=-1),
                                   refine=RefineOptions(enabled=True)),
}


class Timings:
    """Seconds per named stage, summed over every ``with timings.section(name):`` block (the Scene.timings keys)."""

    def __init__(self, seconds: dict | None = None):
        self.seconds: dict[str, float] = defaultdict(float, seconds or {})

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t

    def as_dict(self) -> dict[str, float]:
        return dict(self.seconds)


def _check_finite(what: str, **arrays) -> None:
    """Predictions entering fusion must be finite: a NaN here (broken weights) would surface as an SVD failure deep in
    fusion; name the culprit instead."""
    for name, a in arrays.items():
        if not np.all(np.isfinite(np.asarray(a, dtype=np.float64))):
            raise InputError(f"the predictor gave non-finite values (NaN or inf) for {what} ({name}): the weights are "
                             "probably broken (a diverged training run?); use other weights")


@dataclass
class _Encoded:
    """A frame while later pairs need it: its planes, its encoding and its keypoints (None without verification)."""

    planes: FramePlanes
    encoding: object
    keypoints: FrameFeatures | None


def _keypoints(sift: SiftMatcher, image: np.ndarray, timings: Timings) -> FrameFeatures:
    with timings.section("keypoints"):
        return FrameFeatures(sift, image)


def _beside(sift: SiftMatcher, image: np.ndarray, pool) -> Callable[[Timings], FrameFeatures]:
    """The frame's keypoints extracted in ``pool`` (a worker process, or a thread where it cannot fork)
    while the caller goes on: call the result for them (the time the worker took goes to ``keypoints``)."""
    grey = grey_uint8(image)  # made once: the worker's input and what FrameFeatures keeps
    job = pool.submit(default_keypoints, sift.options, grey)

    def result(timings: Timings) -> FrameFeatures:
        keypoints, seconds = job.result()
        timings.seconds["keypoints"] += seconds
        return FrameFeatures(sift, grey, keypoints=keypoints)

    return result


def _encode_frame(i: int, frames: Frames, predictor: Predictor, *, K: np.ndarray, sift: SiftMatcher | None,
                  options: ReconstructOptions, timings: Timings, keypoint_pool: Executor | None = None
                  ) -> tuple[_Encoded, FrameSummary]:
    """Read, encode, summarise frame ``i`` and extract its keypoints (in ``keypoint_pool``, a worker process, while
    the network encodes, when given); the image is released on return."""
    with timings.section("read"):
        image = frames.images[i]
    pending = _beside(sift, image, keypoint_pool) if sift is not None and keypoint_pool is not None else None
    with timings.section("encode"):
        planes, enc = predictor.encode(i, image, K)
        _check_finite(f"frame {i}", normals=planes.normals, offsets=planes.offsets, depth=planes.depth,
                      scores=planes.scores)
    with timings.section("summarize"):
        summary = summarize_frame(planes, image, options.simplify_px, options.min_outline_px)
    keypoints = None if sift is None else pending(timings) if pending is not None else _keypoints(sift, image, timings)
    return _Encoded(planes, enc, keypoints), summary


def _predict_pair(j: int, frame_j: _Encoded, i: int, frame_i: _Encoded, predictor: Predictor, *,
                  sift: SiftMatcher | None, K: np.ndarray, size: tuple[int, int], verify: VerifyOptions,
                  timings: Timings) -> tuple[PairPrediction, PlaneHits | None]:
    """The pair head on frames ``(j, i)``, its pose verified by keypoints (with ``sift``), and its plane hits."""
    with timings.section("pair"):
        pair = predictor.pair(j, frame_j.encoding, i, frame_i.encoding, frame_j.planes, frame_i.planes)
        _check_finite(f"pair ({j}, {i})", pose=pair.cam_a_from_cam_b, match_scores=pair.match_scores)
    if sift is None:
        return pair, None
    with timings.section("verify"):
        pair = verify_pair(pair, sift, feats_a=frame_j.keypoints, feats_b=frame_i.keypoints, planes_a=frame_j.planes,
                           K_a=K, K_b=K, size_a=size, options=verify)
        return pair, plane_hits(pair, frame_j.planes, frame_i.planes, size)


def _duration(seconds: float) -> str:
    if seconds >= 5400:
        return f"{seconds / 3600:.1f} hours"
    return f"{seconds / 60:.0f} minutes" if seconds >= 90 else f"{seconds:.0f} s"


class _StreamNotes:
    """What :func:`predict` tells the user as it streams (log warnings): the expected time of a very long input,
    measured on its first frames, and the frames keypoints give nothing for (their planes are the network's alone)."""

    def __init__(self, names, verified: bool):
        self.names, self.verified = names, verified
        self.no_keypoints = np.zeros(len(names), dtype=bool)
        self.paired = np.zeros(len(names), dtype=bool)
        self.matched = np.zeros(len(names), dtype=bool)
        self.t_first = 0.0

    def frame(self, i: int, encoded: _Encoded) -> None:
        if encoded.keypoints is not None and encoded.keypoints.count == 0:
            self.no_keypoints[i] = True
        n = len(self.names)
        if i == 0:
            self.t_first = time.perf_counter()
        elif i == _RATE_FRAMES and n > LONG_INPUT_FRAMES:
            rate = _RATE_FRAMES / max(time.perf_counter() - self.t_first, 1e-9)
            log.warning("warning: %d frames: at the %.1f frames/s of its first frames the network and keypoint stage "
                        "alone takes about %s (fusion comes after it); `stride` or `max_frames` shorten the run", n,
                        rate, _duration(n / rate))

    def pair(self, pair: PairPrediction) -> None:
        self.paired[[pair.a, pair.b]] = True
        if pair.evidence is not None and pair.evidence.num_matches > 0:
            self.matched[[pair.a, pair.b]] = True

    def finish(self) -> None:
        if not self.verified:
            return  # no keypoints were asked for: nothing to say about them
        alone = np.flatnonzero(self.no_keypoints | (self.paired & ~self.matched))
        if len(alone):
            names = ", ".join(self.names[i] for i in alone[:5]) + (", ..." if len(alone) > 5 else "")
            log.warning("warning: %d of %d frames give no keypoints, or none that match a neighbour's (%s: black, "
                        "flat-colour, blurred or noise frames?); their planes and poses are the network's alone, "
                        "unconfirmed", len(alone), len(self.names), names)


class _Gap:
    """A run of network-posed adjacent pairs while :func:`predict` streams the frames (``VerifyOptions.gap_*``).

    A run opens where keypoints posed the adjacent pair before it, on video (at least ``gap_min_posed`` adjacent pairs
    so far, ``gap_posed_share`` of them posed whole by keypoints, rotation and translation): the frames before the run
    are kept (anchors).
    Once keypoints pose an adjacent pair again, each new frame is offered as the far end of a pair from the anchors,
    until keypoints pose one on enough inliers or the run is ``gap_bridge_frames`` long. On sparse input, where
    keypoints leave many adjacent pairs to the network, no run opens, nor on slow motion, where most adjacent pairs
    are near-pure rotations (their translation the network's), whose poses the bundle adjustment's slow stretches
    solve from their tracks.
    """

    def __init__(self, options: VerifyOptions):
        self.options = options
        self.start: int | None = None  # the first frame of the open run: its pair (start, start + 1) is the network's
        self.anchors: dict[int, _Encoded] = {}
        self.last_posed = False  # keypoints posed the last adjacent pair (in an open run: its far side is posed again)
        self.whole = self.seen = 0  # adjacent pairs so far, and how many of them keypoints posed whole

    def adjacent(self, pair: PairPrediction, recent: dict) -> None:
        """The adjacent pair ``(i - 1, i)`` was predicted (``recent``: the frames still held)."""
        posed = keypoint_posed(pair)
        video = self.seen >= self.options.gap_min_posed and self.whole >= self.options.gap_posed_share * self.seen
        self.seen, self.whole = self.seen + 1, self.whole + keypoint_posed_whole(pair)
        if self.start is None and not posed and self.last_posed and video:
            self.start = pair.a
            self.anchors = {j: recent[j] for j in range(pair.a - self.options.gap_anchors + 1, pair.a + 1)
                            if j in recent}
        self.last_posed = posed

    def _close(self) -> None:
        self.start, self.anchors = None, {}

    def candidates(self, i: int) -> list[tuple[int, _Encoded]]:
        """The anchors to pose frame ``i`` against, nearest first: none while the run goes on or beyond its reach
        (the pair ``(i - 2, i)`` is the short bridge's)."""
        if self.start is not None and i - self.start > self.options.gap_bridge_frames:
            self._close()
        if self.start is None or not self.last_posed:
            return []
        return [(j, a) for j, a in sorted(self.anchors.items(), reverse=True) if i - j > 2]

    def spans(self, pair: PairPrediction) -> bool:
        """Whether ``pair`` (from an anchor) has the keypoints' whole pose on enough inliers; if so, the run is
        closed."""
        ok = keypoint_posed_whole(pair) and pair.evidence.inliers_keypoints >= self.options.gap_bridge_min_inliers
        if ok:
            self._close()
        return ok


def predict(frames: Frames, predictor: Predictor, options: ReconstructOptions | None = None, progress=None
            ) -> SequencePredictions:
    """The network stage of :func:`reconstruct`: per-frame encodes, per-pair heads and keypoint verification.

    Frame ``i`` is paired with ``i - 1`` and with ``i - k`` for each ``k`` in ``extra_pairs``; with verification and
    ``verify.bridge`` also with ``i - 2`` where the adjacent pair before or after frame ``i - 1`` kept the network's
    pose (a bridge, kept only when keypoints pose it: ``fusion/poses.py`` chains around the network's pose).

    Streams: a frame's image is dropped once its planes, outline summary and keypoints are made; encodings,
    keypoints (and FramePlanes when ``keep_frame_planes`` is off) are kept only as long as a later pair needs them,
    so memory grows with ``n`` only by the per-frame summaries (and the FramePlanes when kept). Uses only the
    :data:`PREDICTION_FIELDS` of ``options``.
    """
    options = options or ReconstructOptions()
    progress = progress or no_progress
    n = len(frames)
    if n == 0:
        raise InputError("there are no frames to reconstruct; give a folder with at least one image")
    start = time.perf_counter()
    K = np.asarray(frames.K, dtype=np.float64)
    size = (int(frames.width), int(frames.height))
    offsets = (1, *options.extra_pairs)
    timings = Timings()
    sift = SiftMatcher(options.sift) if options.verify.poses != "network" else None
    summaries: list[FrameSummary] = []
    kept_planes: list[FramePlanes] = []
    pairs: list[PairPrediction] = []
    hits: dict[tuple[int, int], PlaneHits] = {}
    bridging = sift is not None and options.verify.bridge and 2 not in offsets
    # offsets k of the keypoint-only pairs (i - k, i) that feed the bundle adjustment's tracks (SiftOptions)
    track_offsets = [k for k in range(2, options.sift.track_window + 1) if k not in offsets] if sift else []
    track_pairs: list[PairPrediction] = []
    window = max(*offsets, 2 if bridging else 1, *track_offsets)
    network_posed: set[int] = set()  # a such that the adjacent pair (a, a + 1) kept the network's pose
    gap = _Gap(options.verify) if sift is not None and options.verify.gap_bridge_frames > 0 else None
    recent: dict[int, _Encoded] = {}  # the last `window` frames
    notes = _StreamNotes(tuple(frames.names), verified=sift is not None)
    # a frame's keypoints are extracted in a worker process while the network encodes it (SiftOptions.beside_encoding)

    def keep(pair: PairPrediction, hit: PlaneHits | None) -> None:
        """A bridge keypoints posed joins the pairs (its hits: None where it was posed on no inliers, as `poses`
        keypoints takes any RANSAC pose)."""
        pairs.append(pair)
        notes.pair(pair)
        if hit is not None:
            hits[(pair.a, pair.b)] = hit

    keypoint_pool = parallel.executor(1) if sift is not None and options.sift.beside_encoding else nullcontext()
    with keypoint_pool as keypoint_worker:
        for i in progress(range(n), desc="frames", total=n):
            current, summary = _encode_frame(i, frames, predictor, K=K, sift=sift, options=options, timings=timings,
                                             keypoint_pool=keypoint_worker)
            summaries.append(summary)
            notes.frame(i, current)
            for j in (i - k for k in offsets if i - k >= 0):
                pair, hit = _predict_pair(j, recent[j], i, current, predictor, sift=sift, K=K, size=size,
                                          verify=options.verify, timings=timings)
                pairs.append(pair)
                notes.pair(pair)
                if hit is not None:
                    hits[(j, i)] = hit
                if bridging and j == i - 1 and not keypoint_posed(pair):
                    network_posed.add(j)
                if gap is not None and j == i - 1:
                    gap.adjacent(pair, recent)
            if bridging and i >= 2 and network_posed & {i - 2, i - 1}:
                # a bridge (i - 2, i) around a network-posed neighbour pair of frame i - 1, kept where keypoints pose it
                pair, hit = _predict_pair(i - 2, recent[i - 2], i, current, predictor, sift=sift, K=K, size=size,
                                          verify=options.verify, timings=timings)
                if keypoint_posed(pair):
                    keep(pair, hit)
            for j, anchor in gap.candidates(i) if gap is not None else ():
                # a pair across a run of network-posed pairs, kept where keypoints pose it on enough inliers
                pair, hit = _predict_pair(j, anchor, i, current, predictor, sift=sift, K=K, size=size,
                                          verify=options.verify, timings=timings)
                if gap.spans(pair):
                    keep(pair, hit)
                    break
            for j in (i - k for k in track_offsets if i - k >= 0):
                with timings.section("track_pairs"):
                    track = sift.track_pair(j, recent[j].keypoints.at(recent[j].keypoints.octave), i,
                                            current.keypoints.at(current.keypoints.octave), K, K,
                                            options.verify.sampson_px)
                if track is not None:
                    track_pairs.append(track)
            recent[i] = current
            recent.pop(i - window, None)  # frame i - window is paired with nothing after i
            if options.keep_frame_planes:
                kept_planes.append(current.planes)
            del current  # the only references left are in `recent`
    recent.clear()
    notes.finish()
    timings.seconds["total"] = time.perf_counter() - start
    return SequencePredictions(
        K=K, width=size[0], height=size[1], names=tuple(frames.names), summaries=tuple(summaries),
        pairs=tuple(sorted(pairs, key=lambda p: (p.a, p.b))), hits=hits, frame_planes=tuple(kept_planes),
        gt_world_from_cam=frames.gt_world_from_cam, intrinsics_source=frames.intrinsics_source,
        predictor=type(predictor).__name__, verified=sift is not None,
        options={name: _plain_option(getattr(options, name)) for name in PREDICTION_FIELDS},
        timings=timings.as_dict(), track_pairs=tuple(track_pairs),
    )


def _plain_option(value):
    return asdict(value) if hasattr(value, "__dataclass_fields__") else value


def _refine_pairs(pairs: list[PairPrediction], summaries, options: RefineOptions, timings: Timings
                  ) -> tuple[list[PairPrediction], list[dict]]:
    """Plane-based refinement of the pairs whose pose is the network's, in the order they were predicted."""
    log = []
    out = list(pairs)
    for idx in sorted(range(len(pairs)), key=lambda q: (pairs[q].b, pairs[q].b - pairs[q].a)):
        pair = pairs[idx]
        if pair.evidence is not None and pair.evidence.source != "network":
            continue
        with timings.section("refine"):
            r = refine_pair_pose(pair, summaries[pair.a], summaries[pair.b], sigma_angle_deg=options.sigma_angle_deg,
                                 sigma_offset=options.sigma_offset_m)
            if r.accepted:
                out[idx] = replace(pair, cam_a_from_cam_b=r.cam_a_from_cam_b)
            log.append({"a": pair.a, "b": pair.b, "accepted": r.accepted, "reason": r.reason,
                        "residual_before": r.residual_before, "residual_after": r.residual_after,
                        "inliers": r.num_inliers})
    return out, log


class _Tracks:
    """Merging and re-association of the tracks with one set of options, counting the joins."""

    def __init__(self, summaries, options: MergeOptions, clip: DepthClip, timings: Timings):
        self.summaries, self.options, self.clip, self.timings = summaries, options, clip, timings
        self.joined = 0

    def merge(self, tracks, world_from_cam) -> list[TrackPlane]:
        o = self.options
        return merge_track_planes(tracks, self.summaries, world_from_cam, max_angle_deg=o.max_angle_deg,
                                  max_offset=o.max_offset_m, split_outliers=o.split_outliers)

    def reassociate(self, merged, world_from_cam) -> list[TrackPlane]:
        o = self.options
        with self.timings.section("reassociate"):
            merged, stats = reassociate_tracks(
                merged, self.summaries, world_from_cam, max_angle_deg=o.reassociate_max_angle_deg,
                max_offset=o.reassociate_max_offset_m, min_overlap=o.reassociate_min_overlap,
                clip=self.clip,
                merge_max_angle_deg=o.max_angle_deg, merge_max_offset=o.max_offset_m, split_outliers=o.split_outliers,
            )
        self.joined += stats["joined"]
        return merged


def _bundle(world_from_cam, pairs, predictions: SequencePredictions, summaries, options: BundleOptions):
    """The keypoint bundle adjustment and (``rescale_planes``) each frame's plane offsets brought to its points:
    ``(world_from_cam, summaries, report, K, solved_links)``, ``K`` with the focal length refined where the options
    refine it for where the predictions' K came from, ``solved_links`` the links solved together
    (``BundleResult.solved_links``)."""
    result = bundle_adjust(world_from_cam, pairs, np.asarray(predictions.K, dtype=np.float64), options,
                           track_pairs=predictions.track_pairs,
                           refine_focal=options.refines_focal(predictions.intrinsics_source),
                           hits=predictions.hits, summaries=summaries)
    report, K = result.report, result.K
    if options.rescale_planes and predictions.hits and result.report.tracks:
        scales = frame_depth_scales(result, predictions.hits, summaries, K, options.min_scale_points,
                                    options.min_plane_points)
        summaries = rescale_offsets(summaries, scales)
        moved = np.array([np.median(s) for s in scales if len(s) and np.any(s != 1.0)])
        report = replace(report, frames_rescaled=int(len(moved)), frame_scale_quartiles=tuple(
            float(q) for q in np.percentile(moved, [25, 50, 75])) if len(moved) else (1.0, 1.0, 1.0))
    return result.world_from_cam, summaries, report, K, result.solved_links


def fuse(predictions: SequencePredictions, options: ReconstructOptions | None = None, progress=None,
         frames: Frames | None = None) -> Scene:
    """The fusion stage of :func:`reconstruct`, a function of the predictions (no network) and, for the
    multi-view planes (``multiview``), of the frames' pixels (skipped when ``frames`` is None).

    Refine the network-posed pairs (``refine``) -> one scale along the keypoint-posed chain -> chain poses ->
    (``bundle``, on) keypoint bundle adjustment, frame planes brought to its points -> keypoint plane votes -> frame
    planes refit to points -> build tracks -> merge track planes -> re-associate -> track planes refit to points ->
    extents and meshes. Uses the fusion fields of ``options``; ``Scene.report.options`` records them with the
    prediction fields the predictions were made with. ``Scene.timings`` holds the predictions' timings and
    fusion's, ``total`` both together.
    """
    options = options or ReconstructOptions()
    progress = progress or no_progress
    start = time.perf_counter()
    timings = Timings({k: v for k, v in predictions.timings.items() if k != "total"})
    n = predictions.num_frames
    K = np.asarray(predictions.K, dtype=np.float64)
    summaries = list(predictions.summaries)
    pairs = list(predictions.pairs)
    extra: dict = {}  # the RunReport's optional entries
    refine_info = None
    if options.refine.enabled:
        pairs, refine_log = _refine_pairs(pairs, summaries, options.refine, timings)
        refine_info = {"accepted": sum(r["accepted"] for r in refine_log), "pairs": refine_log}
    if predictions.verified:
        with timings.section("verify"):
            pairs, scale_report = consistent_scales(pairs, K)
        sources = [p.evidence.source for p in pairs if p.evidence is not None]
        extra["pose_sources"] = {src: sources.count(src) for src in POSE_SOURCES}
        asked = (1, *predictions.options.get("extra_pairs", ()))
        extra["bridges"] = sum(p.b - p.a not in asked for p in pairs)
        extra["scale"] = asdict(scale_report)
    with timings.section("chain"):
        world_from_cam = chain_poses(pairs, n)
    solved_links = None  # links the bundle adjustment solved (trusted by the multi-view stage and the free space)
    if options.bundle.enabled and predictions.verified:
        with timings.section("bundle"):
            world_from_cam, summaries, bundle_report, K, solved_links = _bundle(world_from_cam, pairs, predictions,
                                                                                summaries, options.bundle)
        extra["bundle"] = asdict(bundle_report)
    # the links whose relative pose rests on keypoints (the multi-view stage's source views and the free space's judges)
    trusted = trusted_links(pairs, n, predictions.verified, solved_links)
    rematched: frozenset = frozenset()
    points_layer = (None, None)
    if options.multiview.enabled and frames is not None and predictions.predictor not in GROUND_TRUTH_PREDICTORS:
        with timings.section("multiview"):
            mv = multiview_planes(
                summaries, world_from_cam, lambda i: frames.images[i], K, predictions.width,
                predictions.height, options.multiview, pairs=pairs, verified=predictions.verified,
                simplify_px=predictions.options.get("simplify_px", 1.0),
                min_area_px=predictions.options.get("min_outline_px", 4.0), progress=progress, trusted=trusted)
        summaries, pairs, rematched = mv.summaries, mv.pairs, mv.rematched
        points_layer = (mv.points, mv.point_colors)
        extra["multiview"] = asdict(mv.report)
    points = None
    if predictions.hits and (options.point_planes.plane_votes or options.point_planes.planes_from_points):
        with timings.section("planes"):
            if options.point_planes.plane_votes:  # not where the pixels re-drew the matches
                pairs = [p if idx in rematched else with_keypoint_matches(p, predictions.hits.get((p.a, p.b)))
                         for idx, p in enumerate(pairs)]
            if options.point_planes.planes_from_points:
                points = frame_points(pairs, predictions.hits, K, n)
                summaries, frame_refits = refit_frame_offsets(summaries, points)
    # the grazing clip of the outlines only where the planes were estimated and judged by the pixels (exact planes'
    # extents are right at any angle; the network-only path stays as it was)
    clip = options.extent.clip if "multiview" in extra else replace(options.extent.clip, max_ratio=0.0)
    tracks = _Tracks(summaries, options.merge, clip, timings)
    with timings.section("tracks"):
        matched, track_stats = build_tracks([s.num_planes for s in summaries], pairs)
        merged = tracks.merge(matched, world_from_cam)
    if options.merge.reassociate:
        merged = tracks.reassociate(merged, world_from_cam)
    unconfirmed = None
    if options.merge.drop_unconfirmed:
        with timings.section("tracks"):
            merged, unconfirmed = drop_unconfirmed(merged, summaries, world_from_cam, pair_partners(pairs),
                                                   min_share=options.merge.unconfirmed_min_share,
                                                   depth_ratio=options.merge.unconfirmed_depth_ratio)
    see_through = single_dropped = None
    free_space = options.visibility.enabled and "multiview" in extra
    if free_space:  # the frames' depth maps, for the free-space test and the carving
        maps = [depth_map(s, options.visibility.grid) for s in summaries]
        with timings.section("tracks"):
            merged, see_through = drop_see_through(merged, summaries, world_from_cam, options.visibility, trusted,
                                                   maps=maps)
            if options.visibility.drop_single_frame:
                merged, single_dropped = drop_single_frame(
                    merged, summaries, between_scored=options.visibility.single_frame_between_scored)
    if points is not None:
        with timings.section("planes"):
            merged, track_refits = refit_track_planes(merged, points, world_from_cam)
        extra["planes_from_points"] = {"points": int(sum(len(p.k) for p in points)),
                                      "frame_planes_refit": frame_refits} | track_refits
    with timings.section("extents"):
        carve = Carver(summaries, world_from_cam, options.visibility, trusted, maps=maps) \
            if free_space and options.visibility.carve else None
        plane_tracks = track_extents(merged, summaries, world_from_cam, clip=clip,
                                     simplify_m=options.extent.simplify_m, progress=progress, carve=carve)
        # seen through wherever it was, or nothing to draw: not a plane of the scene
        plane_tracks, no_extent = drawable(plane_tracks, carve.emptied if carve is not None else frozenset())
    small_dropped = None
    if "multiview" in extra and options.extent.min_area_m2 > 0:  # fragments the pixels left too small to trust
        plane_tracks, small_dropped = drop_small(plane_tracks, summaries, options.extent.min_area_m2,
                                                 options.extent.min_area_unscored_m2)
    coplanar_joined = None
    if "multiview" in extra and options.merge.join_max_angle_deg > 0:  # one surface's tracks side by side
        with timings.section("extents"):
            plane_tracks, coplanar_joined = join_coplanar(
                plane_tracks, summaries, max_angle_deg=options.merge.join_max_angle_deg,
                max_offset=options.merge.join_max_offset_m, max_gap=options.merge.join_max_gap_m,
                simplify_m=options.extent.simplify_m)
    if "multiview" in extra:
        plane_tracks = track_sources(plane_tracks, summaries)
        extra["multiview"]["tracks_from_pixels"] = sum(t.source == "pixels" for t in plane_tracks)
    timings.seconds["total"] = predictions.timings.get("total", 0.0) + time.perf_counter() - start
    report = RunReport(
        predictor_class=predictions.predictor, intrinsics_source=predictions.intrinsics_source,
        options=asdict(options) | predictions.options, num_pairs=len(pairs),
        tracks=track_stats | {"from_matches": len(matched), "final": len(plane_tracks)}
        | (carve.report() if carve is not None else {})
        | ({"reassociated": tracks.joined} if options.merge.reassociate else {})
        | ({"unconfirmed_dropped": unconfirmed} if unconfirmed is not None else {})
        | ({"seen_through_dropped": see_through} if see_through is not None else {})
        | ({"single_frame_dropped": single_dropped} if single_dropped is not None else {})
        | ({"small_dropped": small_dropped} if small_dropped is not None else {})
        | ({"no_extent_dropped": no_extent} if no_extent else {})
        | ({"coplanar_joined": coplanar_joined} if coplanar_joined is not None else {}),
        refine=refine_info, **extra,
    )
    return Scene(
        K=K, width=predictions.width, height=predictions.height, names=predictions.names,
        world_from_cam=world_from_cam, pairs=tuple(pairs), tracks=tuple(plane_tracks),
        frame_planes=predictions.frame_planes, gt_world_from_cam=predictions.gt_world_from_cam,
        timings=timings.as_dict(), frame_summaries=tuple(summaries), points=points_layer[0],
        point_colors=points_layer[1], report=report,
    )


def texture(scene: Scene, frames: Frames, options: TextureOptions | None = None, progress=None) -> Scene:
    """``scene`` with its planes textured from ``frames`` (the frames it was reconstructed from): ``Scene.texture``
    the atlas, each track's ``uv``, ``report.texture`` what was done and ``timings["texture"]`` (fusion/texture.py).
    The geometry is left as it is, so it runs after :func:`fuse` on what is written (``jobs.reconstruct_folder``);
    with ``options.enabled`` False the scene is returned as it is (flat colours)."""
    options = options or TextureOptions()
    if not options.enabled:
        return scene
    if len(frames) != scene.num_frames:
        raise ValueError(f"texture: {len(frames)} frames for a scene of {scene.num_frames}")
    start = time.perf_counter()
    tracks, atlas, report = texture_planes(scene.tracks, scene.world_from_cam, scene.K, scene.width, scene.height,
                                           frames.images, options, summaries=scene.frame_summaries or None,
                                           progress=progress)
    timings = dict(scene.timings) | {"texture": time.perf_counter() - start}
    return replace(scene, tracks=tuple(tracks), texture=atlas, timings=timings,
                   report=scene.report.replace(texture=asdict(report)))


def reconstruct(
    frames: Frames, predictor: Predictor, options: ReconstructOptions | None = None, progress: Progress | None = None
) -> Scene:
    """Reconstruct a planar scene from a frame sequence: :func:`fuse` of :func:`predict`.

    Args:
        frames: the input (``frames.images[i]`` is ``[H, W, 3]`` uint8, read lazily), ``frames.K`` its intrinsics.
        predictor: per-frame ``encode`` and per-pair ``pair`` (``predictors.network.NetworkPredictor``, or
            ``predictors.oracle.OraclePredictor`` for ground truth).
        options: :class:`ReconstructOptions` (or one of :data:`PRESETS`).
        progress: optional ``progress(iterable, desc=, total=)`` wrapper (the CLI passes tqdm).

    Returns:
        a :class:`~seqplanes.types.Scene`: ``world_from_cam [n, 4, 4]`` (world = camera 0), the pairs (with
        refined poses where refinement was accepted), the plane tracks with meshes and colours, per-stage
        ``timings`` (seconds) and ``info`` (options, track / refinement / bundle adjustment statistics).

    Memory: see :func:`predict`; fusion keeps the per-frame summaries and the pairs only.
    """
    options = options or ReconstructOptions()
    return fuse(predict(frames, predictor, options, progress), options, progress, frames=frames)
