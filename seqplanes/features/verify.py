"""Per-pair keypoint verification: two pose hypotheses (the network's and the essential matrix's), one choice.

The rule is numpy geometry on matched pixels (``features/sift.py`` matches and runs RANSAC); :func:`verify_pair`
runs both on one pair, with :class:`FrameFeatures` keeping each frame's keypoints while its pairs need them. For a
pair ``(a, b)`` with matched pixels ``xy_a``, ``xy_b``:

1. both hypotheses are scored on the same matches: inliers under a Sampson threshold (pixels);
2. the rule (:func:`choose_pose`, documented in docs/architecture.md, fitted by ``benchmarks/fit_pose_rule.py``)
   takes the keypoint pose only with enough inliers, at least as many as the network's, and not degenerate;
3. near-pure rotation (median parallax after rotation compensation under ``min_parallax_px``) keeps the keypoint
   rotation (refit on the rays) and the network's translation; a scene one homography explains (planar, where the
   essential-matrix decomposition is two-fold ambiguous) takes the candidate closest to the network's rotation;
4. the essential matrix has no scale: the inliers are triangulated with the unit baseline and compared with the
   network's planar depth at those pixels (median ratio), falling back to the network's ``|t|``.
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from seqplanes import geometry as g
from seqplanes import validate
from seqplanes.errors import InputError
from seqplanes.features.sift import FrameKeypoints, SiftMatcher, SiftOptions, grey_uint8
from seqplanes.types import FramePlanes, MatchedPixels, PairPrediction, PoseEvidence, TwoViewHypotheses

PoseMode = Literal["auto", "network", "keypoints"]
POSE_MODES: tuple[str, ...] = ("auto", "network", "keypoints")
POSE_SOURCES: tuple[str, ...] = ("keypoints", "keypoints-rotation", "network")  # PoseEvidence.source values
KEYPOINT_ROTATION_SOURCES: tuple[str, ...] = ("keypoints", "keypoints-rotation")  # sources with a keypoint rotation
KEYPOINT_TRANSLATION_SOURCES: tuple[str, ...] = ("keypoints",)  # ... and with a keypoint translation direction


@dataclass(frozen=True)
class VerifyOptions:
    """The choice rule and its thresholds (defaults fitted on synthetic pairs, docs/architecture.md)."""

    poses: PoseMode = "auto"  # auto: the rule below; network: never keypoints; keypoints: whenever RANSAC succeeds
    sampson_px: float = 1.0  # inlier threshold of both hypotheses (Sampson distance, pixels)
    # the rule's thresholds: fitted by benchmarks/fit_pose_rule.py on synthetic pairs (docs/model/pose_rule.json)
    min_inliers: int = 10  # a keypoint pose with fewer inliers is never taken
    min_inlier_ratio: float = 0.5  # ... nor one that explains a smaller share of the matches
    max_disagreement_deg: float = 180.0  # a keypoint rotation this far from the network's is not taken (off: fitted)
    network_share: float = 0.9  # the network's pose is kept when it explains this share of the keypoint inliers
    min_parallax_px: float = 1.0  # median parallax below this: near-pure rotation
    planar_share: float = 0.9  # homography inliers / essential inliers at or above this: planar scene
    min_scale_points: int = 8  # triangulated points needed to take the scale from the network's depth
    max_scale_ratio: float = float("inf")  # a depth scale further than this factor from the network's |t| is not
    # taken (off by default: measured, it rescued texture-poor sequences with wrong keypoint poses and broke correct
    # wider-baseline ones, where the network's |t| is what is wrong)
    min_triangulation_deg: float = 0.25  # points seen under a smaller angle give no scale
    # a pair whose keypoint pose rests on fewer inliers than this (or that the keypoints leave to the network) is
    # verified once more with the finer keypoints of SiftOptions.retry_first_octave, and the keypoint pose with more
    # inliers is kept (fitted with the rule: docs/model/pose_rule.json, "retry"; 0: retry only network-posed pairs)
    retry_below_inliers: int = 20
    # a weak keypoint pose (fewer inliers than weak_below_inliers) further than this from the network's rotation is
    # not taken: on few inliers a wrong essential matrix is likelier than a network that far off (fitted with the
    # rule and kept because it also won on the validation pairs: docs/model/pose_rule.json, "weak_veto_check")
    weak_below_inliers: int = 12
    max_weak_disagreement_deg: float = 30.0
    # a pair left to the network is bridged: the pipeline also poses (i - 2, i) around it, kept where keypoints pose
    # it, and chaining goes around the network's pose (fusion/poses.py)
    bridge: bool = True
    # a run of network-posed adjacent pairs on video (a blank wall, a fast turn) is spanned: once keypoints pose an
    # adjacent pair again, each new frame up to gap_bridge_frames past the run's first frame is also posed against
    # that frame and the gap_anchors - 1 before it, and the first pair keypoints pose on gap_bridge_min_inliers
    # inliers is kept (0 frames: never). Measured (docs/architecture.md, "Gap bridges"): held-out synthetic videos
    # 0.805 -> 0.909 with 16 (video 3 0.14 -> 0.97), pans and sparse sequences unchanged
    gap_bridge_frames: int = 16
    gap_anchors: int = 3
    gap_bridge_min_inliers: int = 30
    gap_min_posed: int = 8  # ... only on video: at least this many adjacent pairs before the run, ...
    gap_posed_share: float = 0.8  # ... this share of them posed whole by keypoints (not near-pure rotations)

    def __post_init__(self):
        validate.flag(self.bridge, "verification option bridge")
        validate.integer(self.gap_bridge_frames, "verification option gap_bridge_frames", low=0)
        validate.integer(self.gap_anchors, "verification option gap_anchors", low=1)
        validate.integer(self.gap_bridge_min_inliers, "verification option gap_bridge_min_inliers", low=5)
        validate.integer(self.gap_min_posed, "verification option gap_min_posed", low=0)
        validate.number(self.gap_posed_share, "verification option gap_posed_share", low=0.0, high=1.0)
        if self.poses not in POSE_MODES:
            raise InputError(f"pose source {self.poses!r} is not one of {', '.join(POSE_MODES)}")
        for name in ("sampson_px", "min_parallax_px", "min_triangulation_deg", "max_disagreement_deg",
                     "max_weak_disagreement_deg", "max_scale_ratio"):
            v = getattr(self, name)
            if np.isnan(v) or v <= 0 or (np.isinf(v) and name != "max_scale_ratio"):
                raise InputError(f"verification option {name} must be a positive number, got {getattr(self, name)!r}")
        for name in ("min_inliers", "min_scale_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 5:
                raise InputError(f"verification option {name} must be an integer >= 5, got {v!r}")
        for name in ("retry_below_inliers", "weak_below_inliers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
                raise InputError(f"verification option {name} must be an integer >= 0, got {v!r}")
        for name in ("min_inlier_ratio", "planar_share", "network_share"):
            if not 0 <= getattr(self, name) <= 1:
                raise InputError(f"verification option {name} must be in [0, 1], got {getattr(self, name)!r}")


@dataclass(frozen=True)
class VerifiedPose:
    """The chosen pose of a pair and the evidence behind it."""

    cam_a_from_cam_b: np.ndarray  # [4, 4] metric
    evidence: PoseEvidence


def keypoint_posed(pair: PairPrediction) -> bool:
    """Whether the pair's rotation was verified by keypoints (its evidence)."""
    return pair.evidence is not None and pair.evidence.source in KEYPOINT_ROTATION_SOURCES


def keypoint_posed_whole(pair: PairPrediction) -> bool:
    """Whether keypoints posed the pair whole, rotation and translation direction (not a near-pure rotation, whose
    translation is the network's)."""
    return pair.evidence is not None and pair.evidence.source in KEYPOINT_TRANSLATION_SOURCES


def needs_retry(v: VerifiedPose, options: VerifyOptions) -> bool:
    """Whether a pair verified with one set of keypoints is worth verifying again with finer ones: the keypoints
    left it to the network, or their pose rests on fewer than ``options.retry_below_inliers`` inliers."""
    if options.poses == "network":
        return False
    return v.evidence.source == "network" or v.evidence.inliers_keypoints < options.retry_below_inliers


def stronger(first: VerifiedPose, second: VerifiedPose) -> VerifiedPose:
    """Of two verifications of the same pair (two keypoint sets), the keypoint pose with more inliers (the first on
    a tie); a keypoint pose over the network's; the second when both fell back to the network (its reason names
    the last keypoints tried)."""
    if first.evidence.source == "network":
        return second
    if second.evidence.source == "network":
        return first
    return second if second.evidence.inliers_keypoints > first.evidence.inliers_keypoints else first


# --------------------------------------------------------------------------------------------------
# Two-view geometry
# --------------------------------------------------------------------------------------------------


def fundamental(K_a: np.ndarray, K_b: np.ndarray, cam_a_from_cam_b: np.ndarray) -> np.ndarray:
    """``F [3, 3]`` with ``x_a^T F x_b = 0`` for homogeneous pixels, from ``E = [t]x R`` of ``cam_a_from_cam_b``."""
    T = np.asarray(cam_a_from_cam_b, np.float64)
    t = T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ T[:3, :3]
    return np.linalg.inv(K_a).T @ E @ np.linalg.inv(K_b)


def sampson_distance(m: MatchedPixels, K_a: np.ndarray, K_b: np.ndarray, cam_a_from_cam_b: np.ndarray) -> np.ndarray:
    """``[M]`` Sampson distances in pixels of the matches under the pose's epipolar geometry (its ``|t|`` is
    irrelevant; a zero translation makes every distance 0 unless rotation alone is scored elsewhere)."""
    F = fundamental(K_a, K_b, cam_a_from_cam_b)
    xa = np.column_stack([m.xy_a, np.ones(len(m))])
    xb = np.column_stack([m.xy_b, np.ones(len(m))])
    Fxb = xb @ F.T  # [M, 3] = F x_b
    Ftxa = xa @ F  # [M, 3] = F^T x_a
    num = np.einsum("ij,ij->i", xa, Fxb) ** 2
    den = Fxb[:, 0] ** 2 + Fxb[:, 1] ** 2 + Ftxa[:, 0] ** 2 + Ftxa[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300))


def rotation_residual_px(m: MatchedPixels, K_a: np.ndarray, K_b: np.ndarray, R_ab: np.ndarray) -> np.ndarray:
    """``[M]`` pixel distance in frame a between ``x_a`` and ``x_b`` moved by the rotation alone: the parallax
    that the translation has to explain (0 for a pure rotation)."""
    ray = g.rays_through(K_b, m.xy_b) @ np.asarray(R_ab, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        p = ray @ np.asarray(K_a, np.float64).T
        uv = p[:, :2] / p[:, 2:3]
    d = np.linalg.norm(uv - m.xy_a, axis=1)
    return np.where(np.isfinite(d) & (p[:, 2] > 0), d, np.inf)


def rotation_from_rays(m: MatchedPixels, K_a: np.ndarray, K_b: np.ndarray) -> np.ndarray:
    """``R_ab [3, 3]`` best aligning frame b's unit rays onto frame a's (Kabsch): the pure-rotation pose."""
    ra = g.rays_through(K_a, m.xy_a)
    rb = g.rays_through(K_b, m.xy_b)
    ra /= np.linalg.norm(ra, axis=1, keepdims=True)
    rb /= np.linalg.norm(rb, axis=1, keepdims=True)
    return g.kabsch_rotation(rb, ra)


def triangulate(m: MatchedPixels, K_a: np.ndarray, K_b: np.ndarray, cam_a_from_cam_b: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Mid-point triangulation in camera a: ``(X_a [M, 3], angle_deg [M])``; points behind either camera (or with
    parallel rays) get NaN coordinates and angle 0."""
    T = np.asarray(cam_a_from_cam_b, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    ra = g.rays_through(K_a, m.xy_a)
    rb = g.rays_through(K_b, m.xy_b) @ R.T  # frame b's rays in camera a, from centre t
    # minimise |la ra - (t + lb rb)|: [ra, -rb] [la, lb]^T = t
    aa = np.einsum("ij,ij->i", ra, ra)
    bb = np.einsum("ij,ij->i", rb, rb)
    ab = np.einsum("ij,ij->i", ra, rb)
    at = ra @ t
    bt = rb @ t
    det = aa * bb - ab**2
    with np.errstate(divide="ignore", invalid="ignore"):
        la = (bb * at - ab * bt) / det
        lb = (ab * at - aa * bt) / det
        cos = ab / np.sqrt(aa * bb)
    X = 0.5 * (la[:, None] * ra + t + lb[:, None] * rb)
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    ok = (det > 1e-12 * aa * bb) & (la > 0) & (lb > 0) & np.isfinite(X).all(1)
    X[~ok] = np.nan
    return X, np.where(ok, angle, 0.0)


def depth_scale(m: MatchedPixels, K_a: np.ndarray, K_b: np.ndarray, unit_pose: np.ndarray, planes_a: FramePlanes,
                image_size_a: tuple[int, int], min_angle_deg: float = 0.25) -> tuple[float, int]:
    """Metric scale of a unit-baseline pose: median over the triangulated matches of the network's planar depth in
    frame a at the pixel over the triangulated depth. ``(scale, points used)``; ``(nan, n)`` with no usable point.

    ``image_size_a = (W, H)`` of the image the pixels are in; ``planes_a.depth`` is at the network's resolution.
    """
    X, angle = triangulate(m, K_a, K_b, unit_pose)
    depth = np.asarray(planes_a.depth)
    h, w = depth.shape
    u = np.floor(m.xy_a[:, 0] * w / image_size_a[0]).astype(np.int64)
    v = np.floor(m.xy_a[:, 1] * h / image_size_a[1]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d_net = np.zeros(len(m))
    d_net[inside] = depth[v[inside], u[inside]]
    ok = (angle >= min_angle_deg) & (d_net > 0) & np.isfinite(X[:, 2]) & (X[:, 2] > 0)
    if not ok.any():
        return float("nan"), 0
    return float(np.median(d_net[ok] / X[ok, 2])), int(ok.sum())


# --------------------------------------------------------------------------------------------------
# The choice
# --------------------------------------------------------------------------------------------------


def _closer_rotation(candidates: list[np.ndarray], R_ref: np.ndarray) -> np.ndarray:
    errs = [float(g.rotation_error_deg(T[:3, :3], R_ref)) for T in candidates]
    return candidates[int(np.argmin(errs))]


def choose_pose(network_pose: np.ndarray, hyp: TwoViewHypotheses, K_a: np.ndarray, K_b: np.ndarray,
                planes_a: FramePlanes, image_size_a: tuple[int, int], options: VerifyOptions | None = None
                ) -> VerifiedPose:
    """The pose of a pair from the network's ``cam_a_from_cam_b [4, 4]`` (metric) and the keypoint hypotheses.

    See the module docstring for the rule; ``options.poses = "network"`` returns the network's pose (still scored)
    and ``"keypoints"`` takes the keypoint pose whenever RANSAC produced one, degenerate cases included.
    """
    options = options or VerifyOptions()
    net = np.asarray(network_pose, np.float64)
    m = hyp.matches
    net_inl = sampson_distance(m, K_a, K_b, net) <= options.sampson_px if len(m) else np.zeros(0, bool)
    net_scale = float(np.linalg.norm(net[:3, 3]))

    def verified(T, source, reason, scale_source="network", scale_points=0, inliers=None) -> VerifiedPose:
        return VerifiedPose(T, PoseEvidence(
            source=source, reason=reason, num_matches=len(m), inliers_keypoints=kp_count,
            inliers_network=int(net_inl.sum()), parallax_px=parallax, scale_m=float(np.linalg.norm(T[:3, 3])),
            scale_source=scale_source, scale_points=scale_points,
            inliers=m.subset(net_inl) if inliers is None else inliers))

    def network(reason: str) -> VerifiedPose:
        return verified(net, "network", reason)

    kp_count, parallax = 0, float("nan")
    if hyp.essential is None:
        return network("no keypoint pose" if len(m) else "no matches")
    kp = np.asarray(hyp.essential, np.float64)
    if hyp.homography is not None and hyp.homography_inliers is not None and hyp.essential_inliers is not None:
        e_count = int(hyp.essential_inliers.sum())
        if e_count and int(hyp.homography_inliers.sum()) >= options.planar_share * e_count:
            kp = _closer_rotation([kp, np.asarray(hyp.homography, np.float64)], net[:3, :3])
    kp_inl = sampson_distance(m, K_a, K_b, kp) <= options.sampson_px
    kp_count = int(kp_inl.sum())
    inl = m.subset(kp_inl)
    # parallax: what is left of the inliers' motion once the best rotation alone is taken out
    R_rays = rotation_from_rays(inl, K_a, K_b) if kp_count >= 3 else kp[:3, :3]
    parallax = float(np.median(rotation_residual_px(inl, K_a, K_b, R_rays))) if kp_count else float("nan")
    if options.poses == "network":
        return network("network poses requested")
    if options.poses == "auto":
        if kp_count < options.min_inliers:
            return network(f"{kp_count} keypoint inliers < {options.min_inliers}")
        if kp_count < options.min_inlier_ratio * len(m):
            return network(f"keypoint inliers {kp_count}/{len(m)} below {options.min_inlier_ratio:.0%}")
        if int(net_inl.sum()) >= options.network_share * kp_count:
            return network(f"the network's pose explains {int(net_inl.sum())} of the {kp_count} matches")
        apart = float(g.rotation_error_deg(kp[:3, :3], net[:3, :3]))
        if apart > options.max_disagreement_deg:
            return network(f"keypoint rotation more than {options.max_disagreement_deg:g} deg from the network's")
        if kp_count < options.weak_below_inliers and apart > options.max_weak_disagreement_deg:
            return network(f"a weak keypoint pose ({kp_count} inliers < {options.weak_below_inliers}) "
                           f"{apart:.0f} deg from the network's")
    if kp_count and parallax < options.min_parallax_px:
        # near-pure rotation: the essential matrix's translation is noise; the rays fix the rotation
        T = g.make_pose(R_rays, net[:3, 3])
        return verified(T, "keypoints-rotation", f"parallax {parallax:.2f} px: near-pure rotation", inliers=inl)
    scale, used = depth_scale(inl, K_a, K_b, kp, planes_a, image_size_a, options.min_triangulation_deg)
    # a triangulation that puts the points at several times the network's depth comes from a wrong pose or wrong
    # matches (texture-poor views): its scale is not taken, the network's |t| is
    plausible = net_scale <= 0 or 1.0 / options.max_scale_ratio <= scale / net_scale <= options.max_scale_ratio
    if used >= options.min_scale_points and np.isfinite(scale) and scale > 0 and plausible:
        scale_source = "depth"
    else:
        scale, scale_source = net_scale, "network"
    T = kp.copy()
    T[:3, 3] = T[:3, 3] * scale
    return verified(T, "keypoints", f"{kp_count}/{len(m)} inliers (network {int(net_inl.sum())})", scale_source,
                    used if scale_source == "depth" else 0, inl)


# --------------------------------------------------------------------------------------------------
# Verifying a pair with keypoints (the pipeline's and the evaluation's one path)
# --------------------------------------------------------------------------------------------------


class FrameFeatures:
    """A frame's keypoints while later pairs need them: the default ones, and finer ones made on demand."""

    def __init__(self, sift: SiftMatcher, image: np.ndarray, keypoints: FrameKeypoints | None = None):
        """``keypoints``: the image's default keypoints where they were extracted already (:func:`default_keypoints`,
        e.g. in another process), else extracted here."""
        self._sift = sift
        self._image = grey_uint8(image)  # kept (grey) only while the frame is in the pairing window
        self.octave = sift.options.octave_for(self._image.shape[1], self._image.shape[0])  # the default keypoints'
        if keypoints is None:
            keypoints = sift.extract(self._image, first_octave=self.octave)
        self._by_octave = {self.octave: keypoints}

    def at(self, octave: int):
        if octave not in self._by_octave:
            self._by_octave[octave] = self._sift.extract(self._image, first_octave=octave)
        return self._by_octave[octave]

    @property
    def count(self) -> int:
        """How many default keypoints the frame gave."""
        return len(self._by_octave[self.octave])


@functools.cache
def _process_sift(pid: int, options: SiftOptions) -> SiftMatcher:
    """One SiftMatcher of ``options`` per process (``pid``: a forked child does not use its parent's)."""
    return SiftMatcher(options)


def default_keypoints(options: SiftOptions, grey: np.ndarray) -> tuple[FrameKeypoints, float]:
    """``(keypoints, seconds)``: the default keypoints of a grey uint8 image (as :class:`FrameFeatures` makes them),
    with a matcher of ``options`` made once per process; for a worker process beside the network's encoding."""
    start = time.perf_counter()
    keypoints = _process_sift(os.getpid(), options).extract(grey)
    return keypoints, time.perf_counter() - start


def verify_pair(pair: PairPrediction, sift: SiftMatcher, *, feats_a: FrameFeatures, feats_b: FrameFeatures,
                planes_a: FramePlanes, K_a: np.ndarray, K_b: np.ndarray, size_a: tuple[int, int],
                options: VerifyOptions) -> PairPrediction:
    """The pair with its pose chosen by :func:`choose_pose` (``size_a = (W, H)`` of frame
    a's image); a pair the default keypoints leave to the network or pose on few inliers
    (:func:`needs_retry`) is verified once more with the finer keypoints of
    ``SiftOptions.retry_first_octave`` and keeps the stronger result. The pipeline and ``seqplanes evaluate --poses``
    both verify through this."""
    octaves = [feats_a.octave]
    if sift.options.retry_first_octave is not None and sift.options.retry_first_octave != octaves[0]:
        octaves.append(sift.options.retry_first_octave)
    v = None
    for octave in octaves:
        hyp = sift.hypotheses(feats_a.at(octave), feats_b.at(octave), K_a, K_b, options.sampson_px, seed=pair.a)
        tried = choose_pose(pair.cam_a_from_cam_b, hyp, K_a, K_b, planes_a, size_a, options)
        v = tried if v is None else stronger(v, tried)
        if not needs_retry(v, options):
            break
    return replace(pair, cam_a_from_cam_b=v.cam_a_from_cam_b, evidence=v.evidence)
