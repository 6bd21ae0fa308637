"""The classical two-view peer of the pair evaluation (like the paper's SuperGlue row): SIFT, matching and the
essential matrix by LO-RANSAC on one pair of images, with COLMAP's own SIFT defaults (``features/sift.py`` runs it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seqplanes.colmap_runtime import pinhole_camera
from seqplanes.features.sift import COLMAP_PEAK_THRESHOLD, SiftMatcher, SiftOptions

# --------------------------------------------------------------------------------------------------
# Two-view relative pose (the classical peer of the pair model, like the paper's SuperGlue row)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TwoViewPose:
    """Result of the classical two-view estimate for frames a then b.

    ``cam_a_from_cam_b`` has a unit-norm translation: a calibrated two-view geometry fixes its direction only.
    """

    success: bool
    cam_a_from_cam_b: np.ndarray | None  # [4, 4] or None on failure
    num_keypoints: tuple[int, int]
    num_matches: int
    num_inliers: int
    reason: str = ""  # why it failed; empty on success


class TwoViewEstimator:
    """SIFT (CPU) + brute-force matching (ratio test, cross check) + calibrated relative pose by LO-RANSAC.

    The pose comes from COLMAP's essential-matrix LO-RANSAC on the matched keypoints with the known ``K`` (five-point
    minimal solver, cheirality check), the protocol of the paper's SuperGlue row. COLMAP's full two-view geometry
    (``estimate_calibrated_two_view_geometry``) is not used: at indoor baselines it often prefers the homography
    and its decomposition was 100x less accurate on a rendered test pair (2.9 vs 0.03 degrees).
    A pair fails when there are fewer than ``min_inliers`` keypoints, matches or inliers. RANSAC is seeded, so a run
    is repeatable. The peer keeps COLMAP's own SIFT defaults (first octave -1, full resolution, its contrast
    threshold); the pipeline's verification uses :class:`seqplanes.features.sift.SiftMatcher` with its own defaults.
    """

    def __init__(
        self, max_features: int = 4096, num_threads: int = 1, min_inliers: int = 15, max_error_px: float = 1.0,
        seed: int = 0,
    ):
        if max_features <= 0 or num_threads <= 0 or min_inliers <= 0 or max_error_px <= 0:
            raise ValueError(
                f"max_features ({max_features}), num_threads ({num_threads}), min_inliers ({min_inliers}) and "
                f"max_error_px ({max_error_px}) must be positive"
            )
        self._sift = SiftMatcher(SiftOptions(max_features=max_features, first_octave=-1, retry_first_octave=None,
                                             max_image_size=100_000, peak_threshold=COLMAP_PEAK_THRESHOLD,
                                             num_threads=num_threads))
        self._max_error_px, self._seed = max_error_px, seed
        self._min_inliers = min_inliers

    def estimate(self, image_a: np.ndarray, image_b: np.ndarray, K_a: np.ndarray, K_b: np.ndarray) -> TwoViewPose:
        """Relative pose of ``image_b`` in ``image_a``'s camera (``[H, W, 3]`` uint8 images, their ``K``)."""
        pinhole_camera(K_a, image_a.shape[1], image_a.shape[0])  # checks K (shape, no skew) before the work
        pinhole_camera(K_b, image_b.shape[1], image_b.shape[0])
        kp_a, kp_b = self._sift.extract(image_a), self._sift.extract(image_b)
        counts = (len(kp_a), len(kp_b))
        if min(counts) < self._min_inliers:
            return TwoViewPose(False, None, counts, 0, 0, f"too few SIFT keypoints {counts}")
        matches = self._sift.match(kp_a, kp_b)
        if len(matches) < self._min_inliers:
            return TwoViewPose(False, None, counts, len(matches), 0, f"only {len(matches)} matches")
        est = self._sift.relative_pose(kp_a.xy[matches[:, 0]], kp_b.xy[matches[:, 1]], K_a, K_b,
                                       (kp_a.width, kp_a.height), (kp_b.width, kp_b.height), self._max_error_px,
                                       self._seed)
        inliers = 0 if est is None else int(est.inliers.sum())
        if est is None or inliers < self._min_inliers:
            return TwoViewPose(False, None, counts, len(matches), inliers, f"no relative pose ({inliers} inliers)")
        return TwoViewPose(True, est.cam_a_from_cam_b, counts, len(matches), inliers)


def two_view_pose(image_a: np.ndarray, image_b: np.ndarray, K_a: np.ndarray, K_b: np.ndarray, **options) -> TwoViewPose:
    """One-off :meth:`TwoViewEstimator.estimate` (builds the estimator each call; reuse one for many pairs)."""
    return TwoViewEstimator(**options).estimate(image_a, image_b, K_a, K_b)
