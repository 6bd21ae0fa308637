"""Keypoints of seqplanes: SIFT per frame, descriptor matching, calibrated relative pose and homography by LO-RANSAC.

The pycolmap feature calls of the whole package (pycolmap itself comes through ``colmap_runtime``; ``io/colmap.py``
keeps COLMAP models and whole-sequence SfM, ``features/two_view.py`` builds the evaluation's two-view peer on this
module). Layer 1, the stage after reading: the pipeline verifies every pair with it (``features/verify.py``).

Conventions converted here and nowhere else: pycolmap's ``cam2_from_cam1`` is our ``cam_b_from_cam_a``; COLMAP's
pixel origin is the corner of the top-left pixel, so keypoint coordinates use seqplanes' pixel centres at +0.5 and
``K`` passes through unchanged as a ``PINHOLE`` camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seqplanes import geometry as g
from seqplanes.colmap_runtime import import_pycolmap, pinhole_camera
from seqplanes.errors import InputError
from seqplanes.types import MatchedPixels, PairPrediction, PoseEvidence, TwoViewHypotheses

COLMAP_PEAK_THRESHOLD = 0.02 / 3  # COLMAP's own SIFT contrast threshold (its peers and calibration keep it)


@dataclass(frozen=True)
class SiftOptions:
    """SIFT extraction and matching settings (defaults chosen by ``benchmarks/bench_keypoints.py``).

    ``first_octave = 0`` starts SIFT at the image's own resolution (COLMAP's default ``-1`` first doubles the image:
    2-4x slower here for features at a scale the pose does not need); ``max_image_size`` downsizes larger images
    before extraction (keypoints are reported in the input image's pixels). Small images are the exception: one
    whose longer side is under ``upsample_below_px`` starts at octave -1 (:meth:`octave_for`), as its octave-0
    features are too few and too coarse to pose a short baseline (docs/architecture.md, "Small images").
    """

    max_features: int = 4096
    first_octave: int = 0
    retry_first_octave: int | None = -1  # a pair these keypoints cannot pose is retried with this octave's (or None)
    max_image_size: int = 1024  # the longer image side SIFT runs at; larger images are resized first
    upsample_below_px: int = 512  # images with a shorter longer side start at octave -1 (0: never)
    # SIFT's contrast threshold on the difference of Gaussians: a third of COLMAP's 0.02 / 3 since session 25 (more
    # keypoints at octave 0: the HoloLens ATE 15-20% lower on every subset, the scenes within their spread;
    # docs/architecture.md, "SIFT's contrast threshold")
    peak_threshold: float = 2.22e-3
    domain_size_pooling: bool = False  # DSP-SIFT descriptors (COLMAP's option for wider baselines; slower)
    max_ratio: float = 0.8  # Lowe's ratio test
    max_distance: float = 0.7  # descriptor distance limit (normalised descriptors)
    cross_check: bool = True
    num_threads: int = 1
    # a frame's keypoints are extracted in a worker process of their own (seqplanes/parallel.py; a thread where the
    # process cannot fork: parallel.can_fork) while the network encodes the frame (the same keypoints; off: one after
    # the other)
    beside_encoding: bool = True
    # frame i is also matched with frames i - 2 .. i - track_window for the tracks of the bundle adjustment (matches
    # and an essential matrix only, no pose choice: fusion/bundle.py); 1: adjacent pairs only
    track_window: int = 2
    track_min_inliers: int = 15  # a track pair with fewer essential-matrix inliers gives no matches

    def __post_init__(self):
        for name in ("max_features", "max_image_size", "num_threads", "track_window", "track_min_inliers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v <= 0:
                raise InputError(f"SIFT option {name} must be a positive integer, got {v!r}")
        if not isinstance(self.beside_encoding, bool):
            raise InputError(f"SIFT option beside_encoding must be true or false, got {self.beside_encoding!r}")
        v = self.upsample_below_px
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
            raise InputError(f"SIFT option upsample_below_px must be an integer >= 0 (0: never), got {v!r}")
        for name in ("first_octave", "retry_first_octave"):
            v = getattr(self, name)
            if (v is not None or name == "first_octave") and (
                    isinstance(v, bool) or not isinstance(v, int | np.integer) or not -1 <= v <= 3):
                raise InputError(f"SIFT option {name} must be an integer in -1 .. 3, got {v!r}")
        if not 0 < self.peak_threshold < 1:
            raise InputError(f"SIFT option peak_threshold must be in (0, 1), got {self.peak_threshold!r}")
        for name in ("max_ratio", "max_distance"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise InputError(f"SIFT option {name} must be in (0, 1], got {v!r}")

    def octave_for(self, width: int, height: int) -> int:
        """The first octave SIFT starts from on a ``width x height`` image: ``first_octave``, or -1 (at most) when
        the longer side SIFT runs at (after ``max_image_size``) is under ``upsample_below_px``."""
        longer = min(max(int(width), int(height)), self.max_image_size)
        return min(self.first_octave, -1) if longer < self.upsample_below_px else self.first_octave


@dataclass(frozen=True)
class FrameKeypoints:
    """One frame's SIFT keypoints: pixel positions in the input image and the descriptors (opaque to callers)."""

    xy: np.ndarray  # [N, 2] float64 pixel coordinates of the input image (pixel centres at +0.5)
    width: int  # input image size
    height: int
    # pycolmap's descriptors, for matching (its brute-force matcher needs no keypoints: the same matches without them;
    # kept so, the keypoints pickle, e.g. from the worker process that extracts them beside the encoding)
    native: object = None

    def __len__(self) -> int:
        return int(len(self.xy))


@dataclass(frozen=True)
class EssentialPose:
    """A calibrated two-view pose from LO-RANSAC on matches: frames a then b, unit-norm translation."""

    cam_a_from_cam_b: np.ndarray  # [4, 4], |t| = 1 (direction only)
    inliers: np.ndarray  # [M] bool over the matches it was estimated from


def grey_uint8(image: np.ndarray) -> np.ndarray:
    """``[H, W]`` uint8 luminance of an ``[H, W, 3]`` uint8 (or already grey) image; SIFT runs on grey."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"image must be [H, W, 3] or [H, W] uint8, got {image.shape} {image.dtype}")
    if image.ndim == 2:
        return np.ascontiguousarray(image)
    grey = image.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    return np.ascontiguousarray(np.clip(np.rint(grey), 0, 255).astype(np.uint8))


def _ransac(max_error_px: float, seed: int, min_trials: int | None = None):
    """pycolmap's RANSAC options; ``min_trials`` lowers its floor of 1000 hypotheses (77 ms a pair of 50 matches,
    7.5 ms at 100: the dynamic stopping rule at 99.99% confidence still decides how many are drawn)."""
    pycolmap = import_pycolmap()

    ransac = pycolmap.RANSACOptions()
    ransac.max_error = float(max_error_px)
    ransac.random_seed = int(seed)
    if min_trials is not None:
        ransac.min_num_trials = int(min_trials)
    return ransac


class SiftMatcher:
    """SIFT on CPU, brute-force matching (ratio test, cross check), relative pose and homography by LO-RANSAC.

    Build one and reuse it: creating pycolmap's extractor and matcher is the slow part. RANSAC is seeded, so a run
    is repeatable.
    """

    def __init__(self, options: SiftOptions | None = None):
        pycolmap = import_pycolmap()

        self.options = options = options or SiftOptions()
        self._extractors = {}  # first octave -> pycolmap extractor, made when first used
        mo = pycolmap.FeatureMatchingOptions()
        mo.use_gpu = False
        mo.num_threads = options.num_threads
        mo.sift.max_ratio = options.max_ratio
        mo.sift.max_distance = options.max_distance
        mo.sift.cross_check = options.cross_check
        self._matcher = pycolmap.FeatureMatcher.create(mo, pycolmap.Device.cpu)

    def _extractor(self, first_octave: int):
        pycolmap = import_pycolmap()

        if first_octave not in self._extractors:
            ext = pycolmap.FeatureExtractionOptions()
            ext.use_gpu = False
            ext.num_threads = self.options.num_threads
            ext.sift.max_num_features = self.options.max_features
            ext.sift.first_octave = int(first_octave)
            ext.sift.peak_threshold = float(self.options.peak_threshold)
            ext.sift.domain_size_pooling = bool(self.options.domain_size_pooling)
            self._extractors[first_octave] = pycolmap.FeatureExtractor.create(ext, pycolmap.Device.cpu)
        return self._extractors[first_octave]

    def extract(self, image: np.ndarray, first_octave: int | None = None) -> FrameKeypoints:
        """SIFT keypoints of an ``[H, W, 3]`` (or ``[H, W]``) uint8 image, positions in its own pixels; from
        ``first_octave`` (default: ``options.octave_for`` its size; -1 doubles the image first: finer, slower)."""
        grey = grey_uint8(image)
        H, W = grey.shape
        octave = self.options.octave_for(W, H) if first_octave is None else first_octave
        scale = min(1.0, self.options.max_image_size / max(H, W))
        if scale < 1.0:
            from PIL import Image

            w, h = max(1, round(W * scale)), max(1, round(H * scale))
            grey = np.asarray(Image.fromarray(grey).resize((w, h), Image.Resampling.BILINEAR, reducing_gap=None))
            sx, sy = W / w, H / h
        else:
            sx = sy = 1.0
        keypoints, descriptors = self._extractor(octave).extract_from_uint8_array(np.ascontiguousarray(grey))
        xy = np.array([[k.x, k.y] for k in keypoints], dtype=np.float64).reshape(-1, 2) * [sx, sy]
        return FrameKeypoints(xy=xy, width=int(W), height=int(H), native=descriptors)

    def match(self, kp_a: FrameKeypoints, kp_b: FrameKeypoints) -> np.ndarray:
        """``[M, 2]`` int64 index pairs (into ``kp_a.xy``, ``kp_b.xy``) of mutually consistent descriptor matches."""
        if len(kp_a) == 0 or len(kp_b) == 0:
            return np.zeros((0, 2), np.int64)
        return np.asarray(self._matcher.match(None, kp_a.native, None, kp_b.native), dtype=np.int64).reshape(-1, 2)

    @staticmethod
    def relative_pose(xy_a: np.ndarray, xy_b: np.ndarray, K_a: np.ndarray, K_b: np.ndarray, size_a: tuple[int, int],
                      size_b: tuple[int, int], max_error_px: float = 1.0, seed: int = 0,
                      min_trials: int | None = None) -> EssentialPose | None:
        """Calibrated relative pose of b in a from matched pixels ``[M, 2]`` (five-point LO-RANSAC, cheirality).

        ``size_*`` are ``(width, height)``. ``None`` when RANSAC finds no model.
        """
        pycolmap = import_pycolmap()

        if len(xy_a) < 5:
            return None
        est = pycolmap.estimate_relative_pose(pinhole_camera(K_a, *size_a), np.asarray(xy_a, np.float64),
                                              pinhole_camera(K_b, *size_b), np.asarray(xy_b, np.float64),
                                              _ransac(max_error_px, seed, min_trials))
        if est is None:
            return None
        b_from_a = np.eye(4)
        b_from_a[:3, :] = est["cam2_from_cam1"].matrix()
        a_from_b = g.invert(b_from_a)
        norm = np.linalg.norm(a_from_b[:3, 3])
        if norm > 0:
            a_from_b[:3, 3] /= norm
        return EssentialPose(cam_a_from_cam_b=a_from_b, inliers=np.asarray(est["inlier_mask"], bool).reshape(-1))

    @staticmethod
    def homography_inliers(xy_a: np.ndarray, xy_b: np.ndarray, max_error_px: float = 1.0, seed: int = 0) -> np.ndarray:
        """``[M] bool``: the matches one homography explains (LO-RANSAC); all False when none is found."""
        pycolmap = import_pycolmap()

        if len(xy_a) < 4:
            return np.zeros(len(xy_a), bool)
        est = pycolmap.estimate_homography_matrix(np.asarray(xy_a, np.float64), np.asarray(xy_b, np.float64),
                                                  _ransac(max_error_px, seed))
        if est is None:
            return np.zeros(len(xy_a), bool)
        return np.asarray(est["inlier_mask"], bool).reshape(-1)

    @staticmethod
    def homography_pose(xy_a: np.ndarray, xy_b: np.ndarray, K_a: np.ndarray, K_b: np.ndarray,
                        max_error_px: float = 1.0, seed: int = 0) -> tuple[np.ndarray | None, np.ndarray]:
        """``(cam_a_from_cam_b [4, 4] with |t| = 1 or None, inliers [M] bool)`` of the homography LO-RANSAC finds,
        decomposed by pycolmap (the most probable of its solutions by cheirality)."""
        pycolmap = import_pycolmap()

        inliers = np.zeros(len(xy_a), bool)
        if len(xy_a) < 4:
            return None, inliers
        xy_a, xy_b = np.asarray(xy_a, np.float64), np.asarray(xy_b, np.float64)
        est = pycolmap.estimate_homography_matrix(xy_a, xy_b, _ransac(max_error_px, seed))
        if est is None:
            return None, inliers
        inliers = np.asarray(est["inlier_mask"], bool).reshape(-1)
        if inliers.sum() < 4:
            return None, inliers
        rays_a = np.column_stack([xy_a[inliers], np.ones(inliers.sum())]) @ np.linalg.inv(K_a).T
        rays_b = np.column_stack([xy_b[inliers], np.ones(inliers.sum())]) @ np.linalg.inv(K_b).T
        dec = pycolmap.pose_from_homography_matrix(est["H"], np.asarray(K_a, np.float64),
                                                   np.asarray(K_b, np.float64), rays_a, rays_b)
        b_from_a = np.eye(4)
        b_from_a[:3, :] = dec["cam2_from_cam1"].matrix()
        a_from_b = g.invert(b_from_a)
        norm = np.linalg.norm(a_from_b[:3, 3])
        if not np.isfinite(a_from_b).all() or norm < 1e-12:
            return None, inliers
        a_from_b[:3, 3] /= norm
        return a_from_b, inliers

    def track_pair(self, a: int, kp_a: FrameKeypoints, b: int, kp_b: FrameKeypoints, K_a: np.ndarray,
                   K_b: np.ndarray, max_error_px: float = 1.0) -> PairPrediction | None:
        """Frames ``a``, ``b`` matched for the bundle adjustment's tracks only (``SiftOptions.track_window``): the
        essential matrix's pose (``|t| = 1``) and its inlier matches as the evidence (source ``keypoints``,
        ``scale_m`` 0: no metric scale, no plane matches), or ``None`` below ``track_min_inliers`` inliers. Faster
        than :meth:`hypotheses`: no homography, RANSAC from 100 hypotheses up, no pose choice."""
        m = self.match(kp_a, kp_b)
        if len(m) < self.options.track_min_inliers:
            return None
        xy_a, xy_b = kp_a.xy[m[:, 0]], kp_b.xy[m[:, 1]]
        est = self.relative_pose(xy_a, xy_b, K_a, K_b, (kp_a.width, kp_a.height), (kp_b.width, kp_b.height),
                                 max_error_px, seed=a, min_trials=100)
        count = 0 if est is None else int(est.inliers.sum())
        if count < self.options.track_min_inliers:
            return None
        evidence = PoseEvidence(source="keypoints", reason="track matches", num_matches=len(m),
                                inliers_keypoints=count, inliers_network=0, parallax_px=float("nan"), scale_m=0.0,
                                scale_source="none", scale_points=0,
                                inliers=MatchedPixels(xy_a[est.inliers], xy_b[est.inliers]))
        return PairPrediction(a=int(a), b=int(b), cam_a_from_cam_b=est.cam_a_from_cam_b,
                              matches=np.zeros((0, 2), np.int64), match_scores=np.zeros(0), evidence=evidence)

    def hypotheses(self, kp_a: FrameKeypoints, kp_b: FrameKeypoints, K_a: np.ndarray, K_b: np.ndarray,
                   max_error_px: float = 1.0, seed: int = 0) -> TwoViewHypotheses:
        """Match two frames and fit both two-view models on the matches (the input of ``features.verify``)."""
        m = self.match(kp_a, kp_b)
        pix = MatchedPixels(kp_a.xy[m[:, 0]], kp_b.xy[m[:, 1]])
        if len(pix) < 5:
            return TwoViewHypotheses(pix)
        size_a, size_b = (kp_a.width, kp_a.height), (kp_b.width, kp_b.height)
        ess = self.relative_pose(pix.xy_a, pix.xy_b, K_a, K_b, size_a, size_b, max_error_px, seed)
        if ess is None:
            return TwoViewHypotheses(pix)
        hom, hom_inliers = self.homography_pose(pix.xy_a, pix.xy_b, K_a, K_b, max_error_px, seed)
        return TwoViewHypotheses(pix, essential=ess.cam_a_from_cam_b, essential_inliers=ess.inliers,
                                 homography=hom, homography_inliers=hom_inliers)
