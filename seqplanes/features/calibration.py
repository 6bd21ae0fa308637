"""The focal length of frames that carry no intrinsics (no K file, no EXIF), estimated from the frames themselves.

Up to ``CalibrationOptions.max_frames`` frames spread over the sequence are matched with SIFT (``features.sift``);
each pair whose matches a general (non-planar, non-rotational) epipolar geometry explains gives a fundamental matrix
``F``. With square pixels and the principal point at the image centre, ``E(f) = K(f)^T F K(f)`` is an essential
matrix (two equal singular values) only at the true focal length ``f``: a sweep over ``f`` minimises the summed
Mendonca-Cipolla criterion ``(s1 - s2) / (s1 + s2)`` of all pairs (robustly truncated, weighted by inliers), and a
bootstrap over the pairs says how well the frames determine it. COLMAP's incremental mapper with focal refinement
(multi-view bundle adjustment) then polishes the value where it registers most of the frames (docs/architecture.md,
"Intrinsics from the capture", has the measured table).
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seqplanes import validate
from seqplanes.colmap_runtime import import_pycolmap
from seqplanes.colmap_runtime import write_database as colmap_database
from seqplanes.errors import InputError
from seqplanes.features.sift import COLMAP_PEAK_THRESHOLD, FrameKeypoints, SiftMatcher, SiftOptions
from seqplanes.progress import Progress, no_progress
from seqplanes.types import Frames


@dataclass(frozen=True)
class CalibrationOptions:
    """How the focal length is estimated from the frames (defaults measured by ``benchmarks/bench_intrinsics.py``).

    ``max_frames`` frames spread evenly over the sequence are used, each paired with the next ``window`` of them;
    a pair counts when pycolmap classifies its two-view geometry as general (``UNCALIBRATED``: not a plane nor a
    pure rotation) with at least ``min_inliers`` inliers. The estimate is refused with fewer than ``min_pairs``
    such pairs, a minimum at the end of the searched range (``focal_range`` times the longer image side), or a
    bootstrap spread above ``max_spread`` (relative). ``refine`` polishes the sweep's value by COLMAP's mapper
    with focal refinement where it registers at least ``min_registered`` of the frames and stays within
    ``max_refine_change`` of the sweep.
    """

    max_frames: int = 30
    window: int = 3
    min_inliers: int = 30
    min_pairs: int = 3
    focal_range: tuple[float, float] = (0.25, 4.0)  # x the longer side: 127 to 14 deg across it
    max_spread: float = 0.05
    refine: bool = True
    min_registered: float = 0.75
    max_refine_change: float = 0.10
    truncate: float = 0.2  # a pair's criterion counts at most this much (a wrong F does not drag the sum)
    # a pair whose matches one homography explains to more than this share is a plane or a rotation (no focal);
    # above COLMAP's 0.8, as indoor views are often mostly one wall (a synthetic room: 2 general pairs at 0.8, 5 at 0.9)
    max_homography_share: float = 0.9
    seed: int = 0
    # 1024 keypoints: matching is quadratic in them (2048 took 4x as long) and F needs far fewer
    # COLMAP's contrast threshold, with which the focal estimate was measured (bench_intrinsics.py)
    sift: SiftOptions = field(default_factory=lambda: SiftOptions(max_features=1024, num_threads=2,
                                                                  peak_threshold=COLMAP_PEAK_THRESHOLD))

    def __post_init__(self):
        for name in ("max_frames", "window", "min_inliers", "min_pairs"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"calibration option {name} must be a positive integer, got {v!r}")
        if self.max_frames < 3:
            raise InputError(f"calibration option max_frames must be at least 3, got {self.max_frames}")
        lo, hi = self.focal_range
        if not 0 < lo < hi:
            raise InputError(f"calibration option focal_range must be (low, high) with 0 < low < high, got "
                             f"{self.focal_range!r}")
        for name in ("max_spread", "min_registered", "max_refine_change", "truncate", "max_homography_share"):
            validate.number(getattr(self, name), f"calibration option {name}", low=0.0, high=1.0, low_open=True)


@dataclass(frozen=True)
class FocalEstimate:
    """The estimated intrinsics of a sequence and how they were found (``scene.json`` ``info.intrinsics``)."""

    K: np.ndarray  # [3, 3] square pixels, principal point at the image centre
    method: str  # "bundle adjustment" (the mapper's refined focal) or "essential sweep"
    frames: int  # frames matched
    pairs: int  # pairs with a general two-view geometry
    spread: float  # relative bootstrap spread of the sweep over the pairs (0.01 = 1%)
    sweep_focal_px: float  # the sweep's focal length, before the bundle adjustment
    registered: int  # frames the mapper registered (0 when it did not run or failed)
    seconds: float

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    @property
    def source(self) -> str:
        """``Frames.intrinsics_source`` of the estimate: where K came from, in one phrase."""
        return (f"estimated from {self.frames} frames ({self.pairs} pairs, {self.method}, spread "
                f"{100 * self.spread:.1f}%)")

    def as_dict(self) -> dict:
        return {"method": self.method, "frames": self.frames, "pairs": self.pairs,
                "spread_percent": round(100 * self.spread, 3), "sweep_focal_px": self.sweep_focal_px,
                "registered": self.registered, "seconds": round(self.seconds, 3)}


# --------------------------------------------------------------------------------------------------
# the criterion
# --------------------------------------------------------------------------------------------------


def essential_criterion(F: np.ndarray, focals: np.ndarray, cx: float, cy: float) -> np.ndarray:
    """``[m]`` Mendonca-Cipolla criterion ``(s1 - s2) / (s1 + s2)`` of ``E = K^T F K`` for each focal length in
    ``focals [m]`` (square pixels, principal point ``(cx, cy)``): 0 where ``E`` is an essential matrix.

    ``F [3, 3]`` maps pixels of the first image to epipolar lines of the second (``x_b^T F x_a = 0``)."""
    f = np.asarray(focals, dtype=np.float64).reshape(-1)
    K = np.zeros((len(f), 3, 3))
    K[:, 0, 0] = K[:, 1, 1] = f
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = cx, cy, 1.0
    E = np.transpose(K, (0, 2, 1)) @ np.asarray(F, dtype=np.float64) @ K
    s = np.linalg.svd(E, compute_uv=False)
    return (s[:, 0] - s[:, 1]) / np.maximum(s[:, 0] + s[:, 1], 1e-300)


def sweep_focal(fundamentals: Sequence[np.ndarray], weights: Sequence[float], width: int, height: int, *,
                focal_range: tuple[float, float] = (0.25, 4.0), truncate: float = 0.2, samples: int = 800,
                bootstrap: int = 200, seed: int = 0) -> tuple[float, float, bool]:
    """``(focal_px, spread, inside)``: the focal length minimising the weighted, truncated essential criterion
    summed over the pairs' fundamental matrices, its relative bootstrap spread over the pairs (std of log focal),
    and whether the minimum lies inside ``focal_range`` (times the longer side) rather than at an end of it."""
    longer = max(width, height)
    grid = np.exp(np.linspace(math.log(focal_range[0] * longer), math.log(focal_range[1] * longer), samples))
    cost = np.stack([np.minimum(essential_criterion(F, grid, width / 2, height / 2), truncate)
                     for F in fundamentals]) * np.asarray(weights, dtype=np.float64)[:, None]
    best = int(np.argmin(cost.sum(0)))
    inside = 0 < best < samples - 1
    # parabola through the three grid samples around the minimum (the grid is uniform in log focal)
    focal = grid[best]
    if inside:
        c0, c1, c2 = cost[:, best - 1:best + 2].sum(0)
        den = c0 - 2 * c1 + c2
        if den > 0:
            step = math.log(grid[1] / grid[0])
            focal = float(grid[best] * math.exp(step * 0.5 * (c0 - c2) / den))
    rng = np.random.default_rng(seed)
    n = len(fundamentals)
    picks = rng.integers(0, n, size=(bootstrap, n))
    boot = grid[np.argmin(np.stack([cost[p].sum(0) for p in picks]), axis=1)]
    return float(focal), float(np.std(np.log(boot))), bool(inside)


# --------------------------------------------------------------------------------------------------
# pairs and the mapper
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GeneralPair:
    a: int  # indices into the matched frames
    b: int
    geometry: object  # pycolmap.TwoViewGeometry (UNCALIBRATED: F and its inlier matches)
    matches: np.ndarray  # [M, 2] uint32 all descriptor matches


def spread_indices(n: int, k: int) -> list[int]:
    """``min(n, k)`` frame indices spread evenly over ``0 .. n-1``, first and last included."""
    return sorted({int(i) for i in np.linspace(0, n - 1, min(n, k)).round()})


def frame_keypoints(images, indices: Sequence[int], matcher: SiftMatcher,
                    progress: Progress | None = None) -> list[FrameKeypoints]:
    """SIFT keypoints of ``images[i]`` for each ``i`` in ``indices`` (only those frames are decoded)."""
    progress = progress or no_progress
    return [matcher.extract(np.asarray(images[i])) for i in progress(indices, desc="calibration features",
                                                                      total=len(indices))]


def general_pairs(keypoints: Sequence[FrameKeypoints], matcher: SiftMatcher, width: int, height: int,
                   options: CalibrationOptions, progress: Progress) -> list[GeneralPair]:
    """The pairs (each frame with the next ``window``) pycolmap finds a general epipolar geometry for."""
    pycolmap = import_pycolmap()

    prior = 1.2 * max(width, height)  # COLMAP's default prior; only its two-view classification sees it
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=width, height=height,
                             params=[prior, width / 2, height / 2])
    geometry_options = pycolmap.TwoViewGeometryOptions()
    geometry_options.ransac.max_error = 1.0 * max(1.0, max(width, height) / 640)
    geometry_options.ransac.random_seed = options.seed
    geometry_options.min_num_inliers = options.min_inliers
    geometry_options.max_H_inlier_ratio = options.max_homography_share
    general = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    n = len(keypoints)
    candidates = [(a, b) for a in range(n) for b in range(a + 1, min(n, a + 1 + options.window))]
    pairs = []
    for a, b in progress(candidates, desc="calibration pairs", total=len(candidates)):
        m = matcher.match(keypoints[a], keypoints[b])
        if len(m) < options.min_inliers:
            continue
        m = m.astype(np.uint32)
        g = pycolmap.estimate_two_view_geometry(camera, keypoints[a].xy, camera, keypoints[b].xy, m,
                                                geometry_options)
        if g.config == general and len(g.inlier_matches) >= options.min_inliers:
            pairs.append(GeneralPair(a, b, g, m))
    return pairs


def write_database(path: str | Path, keypoints: Sequence[FrameKeypoints], pairs: Sequence[GeneralPair], focal: float,
                   width: int, height: int) -> None:
    """A COLMAP database at ``path``: one ``SIMPLE_PINHOLE`` camera at ``focal`` (no prior: COLMAP may change it),
    one image per keypoint set (named ``000000.png`` ...) and the pairs' matches and two-view geometries."""
    pycolmap = import_pycolmap()

    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=width, height=height, params=[focal, width / 2, height / 2])
    camera.has_prior_focal_length = False
    colmap_database(path, camera, [f"{i:06d}.png" for i in range(len(keypoints))],
                    [np.asarray(kp.xy, np.float32).reshape(-1, 2) for kp in keypoints],
                    [(p.a, p.b, p.matches, p.geometry) for p in pairs])


def mapper_focal(keypoints: Sequence[FrameKeypoints], pairs: Sequence[GeneralPair], focal: float, width: int,
                 height: int, seed: int = 0) -> tuple[float | None, int]:
    """``(focal_px or None, registered frames)`` of COLMAP's incremental mapper started at ``focal`` with focal
    refinement on, over the pairs' verified matches (a temporary database; no image is read)."""
    pycolmap = import_pycolmap()

    with tempfile.TemporaryDirectory(prefix="seqplanes-calib-") as tmp:
        db_path = Path(tmp) / "database.db"
        write_database(db_path, keypoints, pairs, focal, width, height)
        o = pycolmap.IncrementalPipelineOptions()
        o.ba_refine_focal_length = True
        o.ba_refine_principal_point = False
        o.ba_refine_extra_params = False
        # video baselines are short and small frames have few keypoints: COLMAP's defaults (16 deg, 100 and 30
        # inliers) suit photo collections and left most HoloLens frames unregistered (bench_intrinsics.py)
        o.mapper.init_min_tri_angle = 4.0
        o.mapper.init_min_num_inliers = 30
        o.mapper.abs_pose_min_num_inliers = 15
        o.min_num_matches = 15
        o.min_model_size = 3
        o.num_threads = 2
        o.random_seed = seed
        (Path(tmp) / "images").mkdir()
        (Path(tmp) / "sparse").mkdir()
        pycolmap.set_random_seed(seed)
        models = pycolmap.incremental_mapping(str(db_path), str(Path(tmp) / "images"), str(Path(tmp) / "sparse"),
                                              options=o)
    if not models:
        return None, 0
    best = max(models.values(), key=lambda r: r.num_reg_images())
    cam = next(iter(best.cameras.values()))
    return float(cam.params[0]), int(best.num_reg_images())


# --------------------------------------------------------------------------------------------------
# the estimate
# --------------------------------------------------------------------------------------------------


def _no_estimate(why: str) -> InputError:
    return InputError(f"cannot estimate the focal length from the frames: {why}; give the field of view "
                      "(`fov_deg`, about 65 for a phone's main camera held landscape, 50 portrait) or a K file "
                      "(`intrinsics`)")


def estimate_intrinsics(images, width: int, height: int, options: CalibrationOptions | None = None,
                        progress: Progress | None = None) -> FocalEstimate:
    """Square-pixel ``K`` with the principal point at the centre and the focal length estimated from ``images``
    (a sequence of ``[H, W, 3]`` uint8 frames of one camera, e.g. ``Frames.images``; only the frames used are
    decoded). Raises ``InputError`` asking for the field of view when the frames do not determine it: fewer than
    3 frames, too few pairs with a general two-view geometry (no texture, a pure rotation, a single plane, no
    overlap), or an estimate the bootstrap finds uncertain."""
    pycolmap = import_pycolmap()

    options = options or CalibrationOptions()
    progress = progress or no_progress
    t0 = time.perf_counter()
    n = len(images)
    if n < 3:
        raise _no_estimate(f"{n} frame{'s' * (n != 1)}, at least 3 are needed")
    chosen = spread_indices(n, options.max_frames)
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2  # COLMAP's INFO lines are not for users
    try:
        matcher = SiftMatcher(options.sift)
        keypoints = frame_keypoints(images, chosen, matcher, progress)
        pairs = general_pairs(keypoints, matcher, width, height, options, progress)
        if len(pairs) < options.min_pairs:
            raise _no_estimate(f"{len(pairs)} of the pairs among {len(chosen)} frames show a general two-view "
                               f"geometry, at least {options.min_pairs} are needed (too little texture or overlap, "
                               "a pure rotation or a single plane)")
        focal, spread, inside = sweep_focal([p.geometry.F for p in pairs],
                                            [len(p.geometry.inlier_matches) for p in pairs], width, height,
                                            focal_range=options.focal_range, truncate=options.truncate,
                                            seed=options.seed)
        if not inside:
            raise _no_estimate(f"the best focal length lies at the end of the range searched ({focal:.0f} px)")
        if spread > options.max_spread:
            raise _no_estimate(f"the {len(pairs)} pairs disagree (bootstrap spread {100 * spread:.1f}%, more than "
                               f"{100 * options.max_spread:.0f}%)")
        method, final, registered = "essential sweep", focal, 0
        if options.refine:
            refined, registered = mapper_focal(keypoints, pairs, focal, width, height, options.seed)
            if (refined is not None and registered >= max(3, options.min_registered * len(chosen))
                    and abs(math.log(refined / focal)) <= options.max_refine_change):
                method, final = "bundle adjustment", refined
    finally:
        pycolmap.logging.minloglevel = level
    K = np.array([[final, 0.0, width / 2], [0.0, final, height / 2], [0.0, 0.0, 1.0]])
    return FocalEstimate(K=K, method=method, frames=len(chosen), pairs=len(pairs), spread=spread,
                         sweep_focal_px=float(focal), registered=registered, seconds=time.perf_counter() - t0)


def with_intrinsics(frames: Frames, options: CalibrationOptions | None = None,
                    progress: Progress | None = None) -> tuple[Frames, FocalEstimate | None]:
    """``frames`` with ``K`` estimated (:func:`estimate_intrinsics`) when they carry none (``frames.K is None``,
    as ``io.frames.read_frames(..., intrinsics_required=False)`` leaves them), and the estimate; frames that have
    a ``K`` come back unchanged with ``None``."""
    if frames.K is not None:
        return frames, None
    estimate = estimate_intrinsics(frames.images, frames.width, frames.height, options, progress)
    validate.intrinsics_for_image(estimate.K, frames.width, frames.height, "the estimated intrinsics")
    return dataclasses.replace(frames, K=estimate.K, intrinsics_source=estimate.source), estimate
