"""Frozen dataclasses that cross stage boundaries: input frames, per-frame planes, pair predictions, tracks, scenes.

Every array field states its shape and the frame it lives in. numpy float64 for geometry, as geometry.py says.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

Observation = tuple[int, int]  # (frame index, plane index k in that frame's FramePlanes)


@dataclass(frozen=True)
class FrameSource:
    """Where a frame of a video input came from (``io.video``; scene.json ``video_frame`` and ``time_s``)."""

    video_frame: int  # 0-based index in the decoded stream
    time_s: float  # presentation time in seconds: pts * time_base


@dataclass(frozen=True)
class VideoInput:
    """How the frames of a video input were chosen (``io.video.read_video``; scene.json ``info.video``)."""

    file: str
    rule: str  # content (keyframes.KeyframeOptions) | stride | fps
    decoded: int  # frames decoded
    kept: int
    dropped: dict  # reason (keyframes: moving, duplicate, blurred, skipped) -> frames
    rotation_deg: int  # counter-clockwise quarter turns applied to show the frames upright
    frame_rate: float | None  # the stream's average frame rate
    duration_s: float | None
    seconds: float  # decoding and selection
    options: dict = field(default_factory=dict)  # the selection's thresholds or stride / fps

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Frames:
    """An input image sequence as read and validated by ``io.frames``.

    ``images`` may be a list of arrays or a lazy loader (``ImageSource``) so long sequences stream.
    """

    images: object  # Sequence[np.ndarray [H, W, 3] uint8] or an ImageSource with __len__ / __getitem__
    names: tuple[str, ...]  # file names, in sequence order (natural sort)
    # [3, 3] intrinsics of the images as given; None only between io.frames.read_frames(..., intrinsics_required=
    # False) and calibration.with_intrinsics, for frames that carry none
    K: np.ndarray | None
    width: int
    height: int
    gt_world_from_cam: np.ndarray | None = None  # [n, 4, 4] ground truth, or None
    # how K was obtained: cameras.json | --intrinsics FILE | --fov DEG | exif FocalLengthIn35mmFilm=26 | estimated ...
    intrinsics_source: str = "cameras.json"
    root: str | None = None  # folder the frames came from
    gt_plane_ids: object | None = None  # optional lazy [n] of [H, W] uint16 ground-truth plane id maps (synthetic)
    # optional lazy [n] of [h, w] float32 ground-truth z-depth in metres, 0 = invalid (depth/*.png: synthetic or a
    # depth sensor); h x w may differ from the images' (then K scales with it)
    gt_depth: object | None = None
    sources: tuple[FrameSource, ...] = ()  # [n] for a video input (io.video), () for images (names are the files)
    video: VideoInput | None = None  # how a video input's frames were chosen

    def __len__(self) -> int:
        return len(self.names)


@dataclass(frozen=True)
class FramePlanes:
    """Planes detected in one frame (output of ``model.postprocess.frame_planes``), camera frame of that image.

    Plane index ``k`` runs over the kept queries, ``0 .. P-1``.
    """

    segmentation: np.ndarray  # [H, W] int32: plane index k per pixel, -1 = non-plane
    normals: np.ndarray  # [P, 3] unit normals in the camera frame (pointing away from the camera centre)
    offsets: np.ndarray  # [P] distances d > 0 (n . X = d)
    scores: np.ndarray  # [P] plane probabilities
    depth: np.ndarray  # [H, W] float32 planar depth (metres, 0 where undefined)
    K: np.ndarray  # [3, 3] intrinsics of the segmentation / depth resolution
    query_index: np.ndarray  # [P] int: index of the network query each plane came from
    areas: np.ndarray = field(default=None)  # [P] pixel counts of each plane in ``segmentation``

    def __post_init__(self):
        if self.areas is None:
            P = len(self.offsets)
            counts = np.bincount(self.segmentation[self.segmentation >= 0].ravel(), minlength=P)[:P]
            object.__setattr__(self, "areas", counts.astype(np.int64))

    @property
    def num_planes(self) -> int:
        return int(len(self.offsets))

    @property
    def params(self) -> np.ndarray:
        """``p = n / d`` ``[P, 3]``."""
        return self.normals / self.offsets[:, None]


@dataclass(frozen=True)
class MatchedPixels:
    """Keypoint matches of one pair: ``xy_a[i]`` in frame a matches ``xy_b[i]`` in frame b (image pixels)."""

    xy_a: np.ndarray  # [M, 2] float64 pixel positions in frame a's image (pixel centres at +0.5)
    xy_b: np.ndarray  # [M, 2] float64 in frame b's image

    def __post_init__(self):
        a = np.asarray(self.xy_a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(self.xy_b, dtype=np.float64).reshape(-1, 2)
        if len(a) != len(b):
            raise ValueError(f"matched pixels must pair up, got {a.shape} and {b.shape}")
        object.__setattr__(self, "xy_a", a)
        object.__setattr__(self, "xy_b", b)

    def __len__(self) -> int:
        return int(len(self.xy_a))

    def subset(self, mask: np.ndarray) -> MatchedPixels:
        return MatchedPixels(self.xy_a[mask], self.xy_b[mask])


@dataclass(frozen=True)
class TwoViewHypotheses:
    """What keypoints say about a pair (output of ``features.sift.SiftMatcher.hypotheses``), frames a then b.

    Poses have a unit-norm translation (a calibrated two-view geometry fixes its direction only); ``None`` where
    RANSAC found no model (too few matches, texture-less views).
    """

    matches: MatchedPixels
    essential: np.ndarray | None = None  # [4, 4] cam_a_from_cam_b of the essential matrix, |t| = 1
    essential_inliers: np.ndarray | None = None  # [M] bool
    homography: np.ndarray | None = None  # [4, 4] cam_a_from_cam_b from the homography's decomposition, |t| = 1
    homography_inliers: np.ndarray | None = None  # [M] bool


@dataclass(frozen=True)
class PoseEvidence:
    """Why a pair has the pose it has (``features.verify.choose_pose``); recorded per pair in scene.json."""

    source: str  # network | keypoints | keypoints-rotation (keypoint rotation, network translation)
    reason: str  # one short phrase
    num_matches: int  # keypoint matches scored
    inliers_keypoints: int  # Sampson inliers of the keypoint pose on those matches (0 without one)
    inliers_network: int  # Sampson inliers of the network's pose on the same matches
    parallax_px: float  # median parallax of the keypoint inliers after rotation compensation (nan without)
    scale_m: float  # |t| of the chosen pose
    scale_source: str  # network (its |t|) | depth (triangulated matches against the network's planar depth) |
    # chain (depth, made consistent with the neighbouring pairs through shared keypoints: fusion/scale.py)
    scale_points: int  # triangulated points behind a depth scale (0 otherwise)
    inliers: MatchedPixels | None = None  # matches consistent with the chosen pose (not written to scene.json)


@dataclass(frozen=True)
class PairPrediction:
    """What the pair model says about frames ``a`` then ``b`` (output of ``model.postprocess.pair_prediction``)."""

    a: int
    b: int
    cam_a_from_cam_b: np.ndarray  # [4, 4]
    matches: np.ndarray  # [M, 2] int: (k_a, k_b) plane indices of FramePlanes a and b
    match_scores: np.ndarray  # [M] float in [0, 1]: correspondence-matrix values of the matches (of a voted match:
    # the smaller share of its two planes' keypoint matches that voted for it)
    evidence: PoseEvidence | None = None  # how the pose was chosen (None: the predictor's pose, unverified)
    # [M] bool: the matches the pair's inlier keypoints voted for (fusion.point_planes.with_keypoint_matches), joined
    # into tracks ahead of every other match (fusion.tracks.match_ranks); None: no voted match
    match_voted: np.ndarray | None = None


@dataclass(frozen=True)
class FrameSummary:
    """What fusion keeps of one frame after its image and encoding are released (a few kB per frame; output of
    ``fusion.summary.summarize_frame``)."""

    K: np.ndarray  # [3, 3] intrinsics of the segmentation the outlines come from
    width: int  # segmentation size
    height: int
    normals: np.ndarray  # [P, 3] camera-frame unit normals
    offsets: np.ndarray  # [P] camera-frame offsets (> 0)
    weights: np.ndarray  # [P] merge weights: pixel area x plane score
    outlines: tuple  # P shapely (Multi)Polygons in pixel coordinates (corner of pixel (u, v) at (u, v))
    colors: np.ndarray  # [P, 3] float mean colour of each plane's pixels in the image (0-255)
    areas: np.ndarray | None = None  # [P] pixel counts of each plane (the plane-based refinement's weights)
    # the multi-view stage's evidence (fusion/multiview.py), None before it: [P] bool whether the pixels chose the
    # plane's parameters, [P] mean ZNCC of the plane on its patches (nan: not scored), and [h', w'] uint8 per-pixel
    # confidence at half the summary's resolution (0: no plane or no evidence, 1..255: the ZNCC -1..1 of its plane)
    refined: np.ndarray | None = None
    plane_zncc: np.ndarray | None = None
    confidence: np.ndarray | None = None

    @property
    def num_planes(self) -> int:
        return int(len(self.offsets))

    def rasterize(self, size: tuple[int, int]) -> np.ndarray:
        """``[h, w]`` int plane index of each pixel of a ``size = (w, h)`` grid over the frame, from the outlines
        (-1: none; the first outline holding a pixel centre wins)."""
        import shapely

        w, h = size
        sx, sy = self.width / w, self.height / h
        us, vs = (np.arange(w) + 0.5) * sx, (np.arange(h) + 0.5) * sy
        labels = np.full((h, w), -1, dtype=np.int64)
        for k, geom in enumerate(self.outlines):
            if geom is None or geom.is_empty:
                continue
            x0, y0, x1, y1 = geom.bounds  # only the centres in its bounding box are tested
            c0, c1 = np.searchsorted(us, x0), np.searchsorted(us, x1, side="right")
            r0, r1 = np.searchsorted(vs, y0), np.searchsorted(vs, y1, side="right")
            if c0 >= c1 or r0 >= r1:
                continue
            u, v = np.meshgrid(us[c0:c1], vs[r0:r1])
            inside = shapely.contains_xy(geom, u.ravel(), v.ravel()).reshape(u.shape)
            box = labels[r0:r1, c0:c1]
            box[inside & (box < 0)] = k
        return labels


@dataclass(frozen=True)
class PlaneHits:
    """A verified pair's inlier keypoint matches with the plane each end falls in (-1: no plane there); output of
    ``fusion.point_planes.plane_hits``."""

    a: int
    b: int
    matches: MatchedPixels  # [M] inlier matches, image pixels
    k_a: np.ndarray  # [M] int plane index in frame a's FramePlanes, -1 = none
    k_b: np.ndarray  # [M] int in frame b


@dataclass(frozen=True)
class TrackPlane:
    """A track while fusion works on it: its observations and its world plane (before its extent is made)."""

    observations: tuple[Observation, ...]  # (frame, k) sorted by frame, at most one per frame
    normal: np.ndarray  # [3] unit normal in the world frame
    offset: float  # n . X = offset in the world frame (world = camera 0)


@dataclass(frozen=True)
class SequencePredictions:
    """Everything fusion needs of a sequence, made by the network stage of ``pipeline.reconstruct`` (per-frame
    encodes, per-pair heads, keypoint verification): ``pipeline.fuse`` turns it into a :class:`Scene` without the
    network or the images. ``io.predictions`` writes and reads it (docs/formats.md)."""

    K: np.ndarray  # [3, 3] intrinsics of the frames as given
    width: int  # image size of the frames
    height: int
    names: tuple[str, ...]  # [n] frame names, in sequence order
    summaries: tuple[FrameSummary, ...]  # [n] one per frame
    pairs: tuple[PairPrediction, ...]  # sorted by (a, b); verified pairs carry their PoseEvidence (with inliers)
    hits: dict = field(default_factory=dict)  # (a, b) -> PlaneHits of the verified pairs with keypoint inliers
    frame_planes: tuple[FramePlanes, ...] = ()  # [n] or () (ReconstructOptions.keep_frame_planes)
    gt_world_from_cam: np.ndarray | None = None  # [n, 4, 4] ground truth if the input had it
    intrinsics_source: str = "cameras.json"  # Frames.intrinsics_source
    predictor: str = ""  # class name of the predictor
    verified: bool = False  # the pairs were verified by keypoints (VerifyOptions.poses != "network")
    options: dict = field(default_factory=dict)  # the prediction-stage options, as asdict gives them
    timings: dict = field(default_factory=dict)  # stage name -> seconds of the prediction stage ("total" of it too)
    # keypoint-only pairs (i - k, i), 2 <= k <= SiftOptions.track_window, that only feed the bundle adjustment's
    # tracks: the essential matrix's pose (|t| = 1) and its inliers as evidence (features.sift.SiftMatcher.track_pair)
    track_pairs: tuple[PairPrediction, ...] = ()

    @property
    def num_frames(self) -> int:
        return int(len(self.names))


PLANE_SOURCES = ("pixels", "network")  # what decided a plane's parameters (PlaneTrack.source)


@dataclass(frozen=True)
class PlaneTrack:
    """One global plane: the observations (frame, k) that see it and its merged world plane and extent."""

    track_id: int
    normal: np.ndarray  # [3] unit normal in the world frame
    offset: float  # n . X = offset in the world frame (may be negative: the world origin is one camera only)
    observations: tuple[tuple[int, int], ...]  # (frame index, plane index k) pairs, one per frame at most
    vertices: np.ndarray  # [V, 3] world-frame mesh vertices of the extent (on the plane)
    faces: np.ndarray  # [F, 3] int triangles
    color: np.ndarray  # [3] uint8 mean colour (or per-vertex colours in vertex_colors)
    area_m2: float
    vertex_colors: np.ndarray | None = None  # [V, 3] uint8 or None
    # what decided the plane (fusion/multiview.py): "pixels" when any observation's plane was chosen by the
    # neighbouring frames' pixels, else "network"; and the mean ZNCC of those observations (None: none scored)
    source: str = "network"
    zncc: float | None = None
    # [V, 2] float texture coordinates of each vertex in the scene's TextureAtlas ((0, 0) the atlas image's top-left
    # corner, (1, 1) its bottom-right; fusion/texture.py), or None (not textured)
    uv: np.ndarray | None = None


@dataclass(frozen=True)
class TextureAtlas:
    """The planes' textures packed into one image (output of ``fusion.texture.texture_planes``): track ``t``'s
    texture is the rectangle ``rects[t.track_id]`` of ``image``, and ``t.uv`` places its vertices in ``image``."""

    image: np.ndarray  # [H, W, 3] uint8, row 0 at the top
    rects: dict  # track_id -> (x, y, w, h) pixels of its texture in image (padding included)


@dataclass(frozen=True)
class RunReport:
    """How a :class:`Scene` was made and how the run went (scene.json ``"info"``, docs/formats.md).

    Written by ``pipeline.fuse`` (what fusion did) and ``jobs`` (where the input came from, the comparisons with
    ground truth and COLMAP). The nested diagnostics (``tracks``, ``scale``, ...) are plain JSON-like tables.
    """

    predictor_name: str = ""  # what predicted: a weights name or path, "oracle", or (from Python) the class name
    predictor_class: str = ""  # the predictor's class (NetworkPredictor, OraclePredictor, ...)
    intrinsics_source: str = ""  # where K came from (cameras.json, --intrinsics FILE, --fov DEG, exif ..., estimated)
    # K's source and values {source, fx, fy, cx, cy} and, when estimated from the frames, {estimate: {method, frames,
    # pairs, spread_percent, sweep_focal_px, registered, seconds}} (jobs.intrinsics_report)
    intrinsics: dict | None = None
    input: str | None = None  # the frames' folder (jobs.reconstruct_folder)
    stride: int | None = None  # frame stride of the input
    max_frames: int | None = None
    predictions_file: str | None = None  # the saved predictions a fuse_predictions run fused
    options: dict = field(default_factory=dict)  # the ReconstructOptions, as dataclasses.asdict gives them
    num_pairs: int = 0
    tracks: dict = field(default_factory=dict)  # track counts: from_matches, final, reassociated, ...
    pose_sources: dict | None = None  # pairs per pose source (network, keypoints, ...) when verified
    bridges: int | None = None  # keypoint-posed pairs (i - 2, i) added around network-posed pairs, when verified
    scale: dict | None = None  # the chain-scale fit (fusion/scale.py) when verified
    bundle: dict | None = None  # the keypoint bundle adjustment (fusion/bundle.py) when it ran
    multiview: dict | None = None  # the multi-view planes (fusion/multiview.py) when they ran
    texture: dict | None = None  # the plane textures (fusion/texture.py) when they were made
    planes_from_points: dict | None = None  # plane refits from triangulated keypoints (opt-in)
    refine: dict | None = None  # plane-based refinement: accepted count and per-pair log
    pose_errors: dict | None = None  # our trajectory against the ground truth (eval.trajectory.compare_trajectories)
    colmap: dict | None = None  # the COLMAP comparison (eval.trajectory.colmap_report), or {"error": ...}
    video: dict | None = None  # a video input: how its frames were chosen (VideoInput.as_dict)
    extra: dict = field(default_factory=dict)  # entries of other writers, kept as read

    # scene.json keys of fields whose names differ (the file keeps the names it has always had)
    _KEYS = {"predictor_class": "predictor", "predictions_file": "predictions"}

    def as_dict(self) -> dict:
        """The scene.json ``"info"`` object: every field that differs from its default, under its file key, then
        ``extra``."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
            if f.name != "extra" and not (type(value) is type(default) and value == default):
                out[self._KEYS.get(f.name, f.name)] = value
        return out | dict(self.extra)

    @classmethod
    def from_dict(cls, info: dict) -> RunReport:
        """Read scene.json's ``"info"`` (files of every version: unknown keys go to ``extra``)."""
        keys = {cls._KEYS.get(name, name): name for name in cls.__dataclass_fields__ if name != "extra"}
        known = {keys[k]: v for k, v in info.items() if k in keys}
        return cls(**known, extra={k: v for k, v in info.items() if k not in keys})

    def replace(self, **changes) -> RunReport:
        """A copy with ``changes`` (a shorthand of ``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class Scene:
    """A reconstruction: cameras, pairs with matches, plane tracks (scene.json is its serialised form)."""

    K: np.ndarray  # [3, 3] intrinsics of the frames as given by the user
    width: int
    height: int
    names: tuple[str, ...]
    world_from_cam: np.ndarray  # [n, 4, 4], world = camera 0
    pairs: tuple[PairPrediction, ...]
    tracks: tuple[PlaneTrack, ...]
    # the network's own per-frame planes (single-view scores; may be empty); what the scene draws of a frame is
    # fused_planes(i) on the segments of frame_summaries
    frame_planes: tuple[FramePlanes, ...] = ()
    gt_world_from_cam: np.ndarray | None = None  # [n, 4, 4] ground truth if the input had it
    timings: dict = field(default_factory=dict)  # stage name -> seconds
    # [n] the frame planes fusion used (offsets in the trajectory's units after the bundle adjustment, normals,
    # offsets and segments as the multi-view stage left them), or () (a Scene read back from scene.json)
    frame_summaries: tuple[FrameSummary, ...] = ()
    # surfaces no plane explains (``reconstruct --points``; fusion/multiview.py): [N, 3] float32 world points and
    # [N, 3] uint8 colours, or None
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None
    report: RunReport = field(default_factory=RunReport)  # how it was made (scene.json "info")
    texture: TextureAtlas | None = None  # the planes' texture atlas (tracks' uv index it), or None: flat colours
    frame_sources: tuple[FrameSource, ...] = ()  # [n] a video input's frame indices and times, or () (images)

    @property
    def info(self) -> dict:
        """The run report as scene.json's ``"info"`` object (a copy; read :attr:`report` for typed access)."""
        return self.report.as_dict()

    @property
    def num_frames(self) -> int:
        return int(len(self.names))

    def fused_planes(self, i: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``(normals [P, 3], offsets [P])`` of frame ``i``'s planes in its camera as the scene fused them: a plane in
        a track is its track's world plane seen from the frame (the plane the GLB's mesh is cut from), any other
        keeps the frame's own (``frame_summaries``: bundle-scaled, refined by the pixels; the network's
        ``frame_planes`` where the scene has no summaries). None when it has neither. What the recording draws."""
        own = self.frame_summaries if len(self.frame_summaries) == self.num_frames else (
            self.frame_planes if len(self.frame_planes) == self.num_frames else None)
        if own is None:
            return None
        from seqplanes import geometry  # (lazily: geometry imports torch, a reader of types need not)

        normals = np.array(own[i].normals, dtype=np.float64).reshape(-1, 3)
        offsets = np.array(own[i].offsets, dtype=np.float64).reshape(-1)
        cam_from_world = geometry.invert(np.asarray(self.world_from_cam[i], dtype=np.float64))
        for t in self.tracks:
            for f, k in t.observations:
                if f == i and 0 <= k < len(offsets):
                    n, d = geometry.transform_plane(cam_from_world, np.asarray(t.normal, np.float64),
                                                    np.asarray(t.offset, np.float64))
                    normals[k], offsets[k] = n, d
        return normals, offsets
