"""Multi-view planes: each frame's network planes are proposals that its neighbouring frames' pixels decide.

For every frame, after the trajectory is solved (chain and bundle adjustment), with the frames read again at a
working resolution (``MultiviewOptions.width``):

1. **Source views**: the nearest frames either side whose baseline is at least ``min_baseline`` of the frame's
   typical plane depth (a few centimetres of baseline at 2 m say little about depth), up to ``max_views``.
2. **Plane parameters** (:func:`refine_plane`): for each plane of the frame with enough textured pixels, patches
   sampled in its segment are scored by ZNCC against the source views through the plane-induced homography
   (:mod:`fusion.photometric`) over hypotheses around the proposal, coarse to fine: a sweep of the offset, then of
   the offset and the normal's tilt together, narrowing each round. The winner replaces the proposal when it
   agrees with the pixels (mean ZNCC ``min_score``) better than the proposal does (by ``min_gain``, 0 by default: a
   glossy or smooth segment scores nearly alike at every depth, and its network plane may be twice too far); a
   segment with too little texture keeps its network / keypoint plane, recorded as such.
3. **Pixels** (:func:`relabel`): every pixel is given to the plane (or to "no plane") whose homography explains it
   best: cost ``1 - ZNCC`` per plane, a constant for "no plane", a penalty for leaving the network's label, the
   costs box-filtered (cost-volume filtering) and the cheapest kept; pixels without texture keep their network
   label. A plane may take pixels only within ``reach`` of its network segment, so the boundaries move to where the
   image says, at the working resolution rather than the network's 128 x 96.

The output is a new :class:`~seqplanes.types.FrameSummary` per frame (same plane indices, so the pairs' plane
matches stay valid) at the working resolution, and a :class:`MultiviewReport`.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from seqplanes import geometry as g
from seqplanes import parallel, validate
from seqplanes.errors import InputError
from seqplanes.fusion.photometric import PatchScorer, View, dense_zncc, plane_homography, texture, warp_points
from seqplanes.fusion.summary import mask_outlines, plane_colors
from seqplanes.progress import no_progress
from seqplanes.types import FrameSummary, PairPrediction


@dataclass(frozen=True)
class MultiviewOptions:
    """Options of :func:`multiview_planes` (``ReconstructOptions.multiview``)."""

    enabled: bool = True
    width: int = 320  # working resolution (pixels across; the height follows the aspect)
    # candidate source frames i +- k, nearest first (12 and 16: a slow pan's nearer frames are under min_baseline)
    offsets: tuple[int, ...] = (1, 2, 3, 4, 6, 8, 12, 16)
    max_views: int = 4  # source views per frame (the best two of them vote per pixel)
    min_views: int = 2  # a frame with fewer keeps its network planes (one view cannot outvote an occlusion)
    min_baseline: float = 0.03  # source baseline / typical plane depth of the frame, at least
    max_baseline: float = 0.15  # ... and at most this (wider baselines change a patch's look beyond its homography)
    # a frame that finds fewer than min_views within max_baseline takes them within this (fast motion: its nearest
    # frames are already 15-20% of the depth away; 0: never), from frames turned by at most wide_max_turn_deg (wide
    # turns leave little overlap: every 10th HoloLens frame turns by 20-70 deg)
    wide_baseline: float = 0.2
    wide_max_turn_deg: float = 20.0
    search_views: int = 2  # of those, the farthest ones score the parameter search (all of them the pixels)
    search_fallback: bool = False  # ... all of them where the farthest miss half the segment's patches (measured: off)
    samples: int = 64  # patch centres scored per plane in the parameter search
    radius: int = 2  # patch of (2 r + 1)^2 samples ...
    step: int = 2  # ... every `step` pixels (a 9 x 9 footprint by default)
    margin: int = 2  # patches keep this many pixels beyond their footprint off the segment's edge (blur, halos)
    # grey-level standard deviation (0-1) below which a patch has no texture (0.02 before session 29: the dark carpet
    # and the smooth walls of the HoloLens frames kept network planes the pixels can judge; docs/architecture.md)
    min_std: float = 0.015
    min_textured: int = 30  # textured pixels a segment needs for its plane to be searched
    min_score: float = 0.35  # mean ZNCC a searched plane must reach to be taken
    # ... and beat the proposal's by more than this (0.03 before session 29: a segment whose scores are nearly flat
    # over depth, glossy cabinets or smooth walls, kept a network plane up to 2x too far; docs/architecture.md)
    min_gain: float = 0.0
    window: int = 7  # ZNCC window of the per-pixel scores
    smooth: int = 9  # box filter of the per-pixel costs
    none_cost: float = 0.6  # per-pixel cost of "no plane" (a plane must reach ZNCC 0.4 to keep a pixel)
    leave_cost: float = 0.2  # per-pixel cost of giving a pixel to another plane than the network's
    reach: float = 0.08  # how far (share of the width) a plane may grow beyond its network segment
    relabel: bool = True  # step 3 (off: the network's segments with the refined planes)
    # a textured plane whose best hypothesis stays below this mean ZNCC loses its pixels (-1: never)
    drop_below: float = 0.2
    merge_deg: float = 4.0  # two planes of one frame closer than this and ...
    merge_offset: float = 0.04  # ... this share of their offset are one plane (the smaller's pixels join the larger)
    # step 4 (off by default): the pairs' plane matches from the pixels instead of the network's (measured worse on
    # the HoloLens frames at stride 2: scene delta1 0.570-0.584 against 0.640 with the network's, docs/architecture.md)
    rematch: bool = False
    match_share: float = 0.3  # share of a plane's pixels that must land on the other frame's plane
    match_deg: float = 10.0  # and their planes agree within this angle ...
    match_offset: float = 0.1  # ... and this share of the offset
    # step 5 (``reconstruct --points``): textured pixels no plane explains become coloured points, by a
    # fronto-parallel sweep of their patches over ``point_depths`` depths across ``point_range`` x the frame's
    # typical plane depth, kept where the best ZNCC reaches ``point_min_zncc`` inside the range
    points: bool = False
    point_step: int = 3  # one candidate pixel per point_step x point_step block of the working resolution
    point_depths: int = 48
    point_range: tuple[float, float] = (0.25, 4.0)
    point_min_zncc: float = 0.7
    point_max_plane_zncc: float = 0.3  # a pixel whose plane scores below this ZNCC there is not explained by it
    point_unique: int = 3  # depth steps either side of the best ...
    point_margin: float = 0.15  # ... beyond which no depth may score within this of it
    point_voxel: float = 0.02  # the points thinned to one per voxel of this size (the trajectory's units)
    # the frame's other planes' normals (more than ``alt_min_deg`` from a plane's own) are hypotheses of its plane
    # too, each with an offset sweep of ``alt_steps`` steps (0: only the plane's own normal; docs/architecture.md)
    alt_steps: int = 7
    alt_min_deg: float = 15.0
    # other normals within this angle of one already taken are one hypothesis (the first in the frame's plane order;
    # 0: every other plane's normal, before session 21): planes of one wall or floor split by the network swept the
    # same candidates; the tilt rounds reach 15.5 deg around the winner (docs/architecture.md, "Speed")
    alt_unique_deg: float = 15.0
    # tilt rounds whose span is below this try the tilts about each axis alone (5 instead of 9; 0: every round a
    # 3 x 3 grid of tilts, the default)
    cross_below_deg: float = 0.0
    alt_margin: float = 0.05  # ... taken when its best offset scores this much above the own normal's best offset
    # ... and then: "max" both refined to the end, the better kept; "margin" the alternative kept only alt_margin
    # above the refined own normal; "greedy" the alternative alone refined (before session 19)
    alt_choice: str = "max"
    # frames processed at once (0: one per CPU core, at most 4); the results do not depend on it
    workers: int = 0
    # ... in forked worker processes (seqplanes/parallel.py: threads share the GIL between numpy calls on arrays of
    # ~40k samples), else in threads of this process
    processes: bool = True

    def __post_init__(self):
        validate.flag(self.enabled, "option multiview.enabled")
        validate.flag(self.relabel, "option multiview.relabel")
        validate.integer(self.width, "option multiview.width", low=32)
        validate.integer(self.margin, "option multiview.margin", low=0)
        validate.integer(self.workers, "option multiview.workers", low=0)
        validate.flag(self.processes, "option multiview.processes")
        for name in ("max_views", "min_views", "search_views", "samples", "radius", "step", "min_textured", "window",
                     "smooth"):
            validate.integer(getattr(self, name), f"option multiview.{name}", low=1)
        validate.flag(self.rematch, "option multiview.rematch")
        validate.integer(self.alt_steps, "option multiview.alt_steps", low=0)
        validate.number(self.alt_min_deg, "option multiview.alt_min_deg", low=0, high=180)
        validate.number(self.alt_unique_deg, "option multiview.alt_unique_deg", low=0, high=90)
        validate.number(self.wide_max_turn_deg, "option multiview.wide_max_turn_deg", low=0, high=180)
        validate.number(self.cross_below_deg, "option multiview.cross_below_deg", low=0)
        validate.number(self.alt_margin, "option multiview.alt_margin", low=0)
        if self.alt_choice not in ("max", "margin", "greedy"):
            raise InputError(f"option multiview.alt_choice must be max, margin or greedy, got {self.alt_choice!r}")
        validate.flag(self.points, "option multiview.points")
        validate.integer(self.point_step, "option multiview.point_step", low=1)
        validate.integer(self.point_depths, "option multiview.point_depths", low=3)
        validate.number(self.point_min_zncc, "option multiview.point_min_zncc", low=-1, high=1)
        lo, hi = (validate.number(v, "option multiview.point_range", low=0, low_open=True) for v in self.point_range)
        if lo >= hi:
            raise InputError(f"option multiview.point_range must be (near, far), near < far, got {self.point_range}")
        for name in ("max_baseline", "wide_baseline", "min_baseline", "min_std", "min_gain", "none_cost", "leave_cost",
                     "reach", "merge_deg", "merge_offset", "match_share", "match_deg", "match_offset"):
            validate.number(getattr(self, name), f"option multiview.{name}", low=0)
        validate.number(self.min_score, "option multiview.min_score", low=-1, high=1)
        validate.number(self.drop_below, "option multiview.drop_below", low=-1, high=1)
        ks = tuple(self.offsets)
        if not ks or any(isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1 for k in ks):
            raise InputError(f"option multiview.offsets must be frame offsets >= 1, got {ks}")
        object.__setattr__(self, "offsets", tuple(int(k) for k in ks))


@dataclass(frozen=True)
class MultiviewReport:
    """What the pixels did (scene.json ``info.multiview``)."""

    frames: int = 0  # frames with at least one source view
    planes: int = 0  # frame planes considered
    refined: int = 0  # planes whose parameters the pixels chose
    kept_texture: int = 0  # kept the proposal: too little texture in the segment
    kept_score: int = 0  # kept the proposal: no hypothesis scored above it and reached min_score
    dropped: int = 0  # textured frame planes the pixels contradict (below ``drop_below``): their pixels freed
    merged: int = 0  # frame planes given to a larger plane of their frame that is the same plane
    rematched_pairs: int = 0  # pairs whose plane matches the pixels re-drew
    points: int = 0  # points of the surfaces no plane explains (MultiviewOptions.points), after thinning
    relabelled: float = 0.0  # share of the working-resolution pixels whose label changed
    to_no_plane: float = 0.0  # share of the pixels moved from a plane to "no plane"
    zncc_before: float = float("nan")  # median over refined planes of the proposal's mean ZNCC
    zncc_after: float = float("nan")  # ... and the chosen plane's
    seconds: float = 0.0
    sources: dict = field(default_factory=dict)  # types.PLANE_SOURCES -> count


@dataclass(frozen=True)
class MultiviewResult:
    """The output of :func:`multiview_planes`."""

    summaries: list  # [n] FrameSummary at the working resolution, same plane indices
    pairs: list  # the pairs, plane matches re-drawn from the pixels where ``rematched``
    rematched: frozenset  # indices into ``pairs`` of the re-drawn ones
    fits: list  # [n] lists of PlaneFit, one per frame plane
    report: MultiviewReport
    points: np.ndarray | None = None  # [N, 3] float32 world points no plane explains (MultiviewOptions.points)
    point_colors: np.ndarray | None = None  # [N, 3] uint8


@dataclass(frozen=True)
class PlaneFit:
    """The outcome of :func:`refine_plane` for one frame plane."""

    normal: np.ndarray  # [3] camera frame
    offset: float
    source: str  # "pixels" or "network"
    reason: str  # refined | texture | score
    before: float  # mean ZNCC of the proposal (nan: not scored)
    after: float  # of the chosen plane


def working_size(width: int, height: int, target: int) -> tuple[int, int]:
    """``(w, h)`` of the working resolution: ``target`` pixels across (never above the input), aspect kept."""
    w = min(int(target), int(width))
    return w, max(1, int(round(height * w / width)))


def to_view(image: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray, size: tuple[int, int]) -> View:
    """The frame's grey image at ``size`` (area-averaged) with its intrinsics scaled to it."""
    from PIL import Image

    H, W = image.shape[:2]
    grey = np.asarray(Image.fromarray(np.asarray(image, dtype=np.uint8)).convert("L").resize(size, Image.BOX),
                      dtype=np.float32) / 255.0
    return View(grey=grey, K=g.scale_intrinsics(K, size[0] / W, size[1] / H), world_from_cam=world_from_cam)


def trusted_links(pairs: Sequence[PairPrediction], n: int, verified: bool,
                  solved: np.ndarray | None = None) -> np.ndarray:
    """``[n - 1]`` bool: whether the relative pose of frames ``a`` and ``a + 1`` rests on keypoints (a pair posed by
    keypoints, rotation and translation, spans it, or the bundle adjustment solved both frames together: ``solved``,
    ``BundleResult.solved_links``; a slow pan's near-pure rotations get their translations there). Photometric
    evidence through a network-posed link is noise at best (HoloLens every 10th frame, v6: scene delta1 0.23 -> 0.12
    when every link was used). Unverified predictions (``--poses network``, the oracle's) trust every link: their
    poses are all there is."""
    links = np.full(max(n - 1, 0), not verified)
    for p in pairs:
        if p.evidence is not None and p.evidence.source == "keypoints":
            links[min(p.a, p.b):max(p.a, p.b)] = True
    if solved is not None and len(solved) == len(links):
        links |= np.asarray(solved, bool)
    return links


def choose_sources(i: int, world_from_cam: np.ndarray, depth: float, options: MultiviewOptions,
                   trusted: np.ndarray | None = None) -> list[int]:
    """Source frames of frame ``i``: nearest first, alternating sides, baseline within ``[min_baseline,
    max_baseline] * depth``, joined to ``i`` by ``trusted`` links only (default: every link); where fewer than
    ``min_views`` are found so, those within ``wide_baseline * depth`` and turned by at most ``wide_max_turn_deg``
    instead."""
    picked = _sources_within(i, world_from_cam, options.max_baseline * depth, None, options, depth, trusted)
    if len(picked) < options.min_views and options.wide_baseline > options.max_baseline:
        picked = _sources_within(i, world_from_cam, options.wide_baseline * depth, options.wide_max_turn_deg,
                                 options, depth, trusted)
    return picked


def _sources_within(i: int, world_from_cam: np.ndarray, farthest: float, max_turn_deg: float | None,
                    options: MultiviewOptions, depth: float, trusted: np.ndarray | None) -> list[int]:
    n = len(world_from_cam)
    centre = world_from_cam[i, :3, 3]
    picked: list[int] = []
    for k in options.offsets:
        for j in (i - k, i + k):
            if 0 <= j < n and len(picked) < options.max_views and (
                    trusted is None or trusted[min(i, j):max(i, j)].all()):
                if options.min_baseline * depth <= np.linalg.norm(world_from_cam[j, :3, 3] - centre) <= farthest and (
                        max_turn_deg is None or g.rotation_error_deg(world_from_cam[i, :3, :3],
                                                                     world_from_cam[j, :3, :3]) <= max_turn_deg):
                    picked.append(j)
    return picked


def _tilted(normal: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``normal`` turned by angles ``a`` and ``b`` (radians) about two axes perpendicular to it: ``[C, 3]``."""
    e1 = np.cross(normal, [0.0, 0.0, 1.0] if abs(normal[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    n = normal[None] + np.tan(a)[:, None] * e1[None] + np.tan(b)[:, None] * e2[None]
    return n / np.linalg.norm(n, axis=1, keepdims=True)


# coarse to fine, each round one batch of candidates around the best so far: (log-offset half span, offset steps,
# tilt half span in degrees, tilt steps); the last rounds step 0.5% and 0.5 deg. (Three rounds and a Nelder-Mead
# refinement instead of the last two: HoloLens stride 10, 86 against 87 planes refined, median ZNCC 0.569 against
# 0.566, 12.9 s against 19.0 s: its evaluations cannot be batched.)
_ROUNDS = ((0.7, 15, 0.0, 1), (0.15, 3, 10.0, 3), (0.05, 3, 4.0, 3), (0.015, 3, 1.5, 3), (0.005, 3, 0.5, 3))


def _grid(normal, offset, span_s, steps_s, span_deg, steps_t, cross: bool = False):
    s = np.linspace(-span_s, span_s, steps_s) if steps_s > 1 else np.zeros(1)
    t = np.radians(np.linspace(-span_deg, span_deg, steps_t)) if steps_t > 1 else np.zeros(1)
    if cross and steps_t > 1:  # the tilts along each axis alone: 2 (steps - 1) + 1 instead of steps^2
        tilts = np.unique(np.concatenate([np.stack([t, np.zeros_like(t)], 1), np.stack([np.zeros_like(t), t], 1)]),
                          axis=0)
        S = np.repeat(s, len(tilts))
        A, B = np.tile(tilts[:, 0], len(s)), np.tile(tilts[:, 1], len(s))
    else:
        S, A, B = (x.ravel() for x in np.meshgrid(s, t, t, indexing="ij"))
    normals = _tilted(normal, A, B)
    offsets = offset * np.exp(S)
    return normals, offsets


def _mean_scores(scores: np.ndarray) -> np.ndarray:
    """Mean ZNCC of each candidate over the patches; a candidate that loses half its patches scores -1."""
    valid = np.isfinite(scores)
    count = valid.sum(1)
    mean = np.where(valid, scores, 0.0).sum(1) / np.maximum(count, 1)
    return np.where(count >= 0.5 * scores.shape[1], mean, -1.0)


def _descend(score, start: tuple, rounds, cross_below_deg: float = 0.0) -> tuple:
    """``(normal, offset, score)`` after the coarse-to-fine ``rounds`` from ``start``, each round's grid around the
    best so far (a round whose tilt span is below ``cross_below_deg``: the tilts about each axis alone)."""
    best_n, best_d, best = start
    for span_s, steps_s, span_deg, steps_t in rounds:
        N, D = _grid(best_n, best_d, span_s, steps_s, span_deg, steps_t, cross=span_deg < cross_below_deg)
        s = score(N, D)
        k = int(np.argmax(s))
        if s[k] > best:
            best_n, best_d, best = N[k], float(D[k]), float(s[k])
    return best_n, best_d, best


def refine_plane(ref: View, sources: Sequence[View], centres: np.ndarray, normal: np.ndarray, offset: float,
                 options: MultiviewOptions, alternatives: np.ndarray | None = None) -> PlaneFit:
    """Choose and refine one plane (``n . X = offset``, reference camera) by its patches ``centres [M, 2]``.

    ``sources`` are ordered nearest first; the last ``search_views`` (the widest baselines) score the search. Where
    they lose half of the patches even for the proposal (the segment lies beyond their image: a fast move, a turn),
    all the sources score it instead (``search_fallback``)."""
    normal = np.asarray(normal, dtype=np.float64)
    if len(centres) < options.min_textured:
        return PlaneFit(normal, float(offset), "network", "texture", float("nan"), float("nan"))

    def scorer_of(views):
        scorer = PatchScorer(ref, views, centres, radius=options.radius, step=options.step, min_std=options.min_std)
        return lambda N, D: _mean_scores(scorer(N / D[:, None]))

    score = scorer_of(sources[-options.search_views:])
    before = float(score(normal[None], np.array([offset]))[0])
    if before == -1.0 and options.search_fallback and len(sources) > options.search_views:
        score = scorer_of(sources)  # the farthest views miss most of the segment: the nearer ones see it
        before = float(score(normal[None], np.array([offset]))[0])
    start = _descend(score, (normal, float(offset), before), _ROUNDS[:1])
    best_n, best_d, best = _descend(score, start, _ROUNDS[1:], options.cross_below_deg)
    if alternatives is not None and len(alternatives) and options.alt_steps > 0:
        alt = _alternative(score, ref, centres, normal, offset, alternatives, options, start)
        if alt is not start:  # an alternative normal won the offset sweep: refined as the own normal was
            alt = _descend(score, alt, _ROUNDS, options.cross_below_deg)
            if options.alt_choice == "greedy" or alt[2] > best + (options.alt_margin if options.alt_choice == "margin"
                                                                   else 0.0):
                best_n, best_d, best = alt
    if best >= options.min_score and best > before and best >= before + options.min_gain:
        return PlaneFit(best_n, best_d, "pixels", "refined", before, best)
    return PlaneFit(normal, float(offset), "network", "score", before, best)


def _alternative(score, ref: View, centres: np.ndarray, normal: np.ndarray, offset: float, alternatives: np.ndarray,
                 options: MultiviewOptions, best: tuple) -> tuple:
    """The search's state after the offset sweep, ``best = (normal, offset, score)``, or an alternative normal's
    best offset where it scores more than ``alt_margin`` above it. Each alternative's offsets are swept around the
    depth the proposal has at the centres' mean ray."""
    ray = np.append((centres.mean(0) - ref.K[:2, 2]) / np.diag(ref.K)[:2], 1.0)
    z = offset / max(float(normal @ ray), 1e-6)
    alt = [(n, float(n @ ray) * z) for n in alternatives if float(n @ ray) > 0.05]
    if not alt:
        return best
    S = np.linspace(-_ROUNDS[0][0], _ROUNDS[0][0], options.alt_steps)
    N = np.concatenate([np.repeat(n[None], len(S), 0) for n, _ in alt])
    D = np.concatenate([d * np.exp(S) for _, d in alt])
    s = score(N, D)
    k = int(np.argmax(s))
    return (N[k], float(D[k]), float(s[k])) if s[k] > best[2] + options.alt_margin else best


def distinct_normals(normals: Sequence[np.ndarray], within_deg: float) -> list[np.ndarray]:
    """``normals`` in order, each left out where it lies within ``within_deg`` of one kept before it (0: all)."""
    if within_deg <= 0:
        return list(normals)
    cos = np.cos(np.radians(within_deg))
    kept: list[np.ndarray] = []
    for n in normals:
        if all(float(n @ m) < cos for m in kept):
            kept.append(n)
    return kept


def _patch_centres(labels: np.ndarray, k: int, textured: np.ndarray, count: int, margin: int) -> np.ndarray:
    """Up to ``count`` textured pixel centres of plane ``k`` (evenly spread, deterministic), ``[M, 2]``."""
    mask = _shrink(labels == k, margin) & textured
    v, u = np.nonzero(mask)
    if len(v) > count:
        pick = np.linspace(0, len(v) - 1, count).round().astype(np.int64)
        v, u = v[pick], u[pick]
    return np.stack([u + 0.5, v + 0.5], -1).astype(np.float64)


def _bounds(mask: np.ndarray, margin: int) -> tuple[int, int, int, int]:
    """``(u0, v0, u1, v1)`` of the mask's bounding box grown by ``margin`` pixels, clipped to the image."""
    h, w = mask.shape
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if len(rows) == 0:
        return 0, 0, 1, 1
    return (max(cols[0] - margin, 0), max(rows[0] - margin, 0), min(cols[-1] + 1 + margin, w),
            min(rows[-1] + 1 + margin, h))


def _in_box(morphology, mask: np.ndarray, margin: int, steps: int) -> np.ndarray:
    """``morphology(mask, iterations=steps)`` made inside the mask's bounding box grown by ``margin`` (the rest of
    the image stays False): the same pixels, a fraction of the work for a small segment."""
    u0, v0, u1, v1 = _bounds(mask, margin)
    out = np.zeros_like(mask)
    out[v0:v1, u0:u1] = morphology(mask[v0:v1, u0:u1], iterations=steps)
    return out


def _grow(mask: np.ndarray, steps: int) -> np.ndarray:
    """``ndimage.binary_dilation(mask, iterations=steps)`` (nothing beyond ``steps`` of the box can be reached)."""
    return _in_box(ndimage.binary_dilation, mask, steps, steps)


def _shrink(mask: np.ndarray, steps: int) -> np.ndarray:
    """``ndimage.binary_erosion(mask, iterations=steps)`` (the image's border erodes; a pixel of margin keeps the
    box's own border False, as the image around it is)."""
    return _in_box(ndimage.binary_erosion, mask, 1, steps)


def relabel(ref: View, sources: Sequence[View], labels: np.ndarray, normals: np.ndarray, offsets: np.ndarray,
            textured: np.ndarray, options: MultiviewOptions) -> tuple[np.ndarray, np.ndarray]:
    """``([h, w]`` new plane label per pixel (-1: no plane) by the filtered per-pixel photometric costs, ``[h, w]``
    the ZNCC of each pixel's chosen plane (nan: no plane or no evidence))."""
    h, w = labels.shape
    P = len(offsets)
    present = [k for k in range(P) if np.any(labels == k)]
    if not present:
        return labels, np.full((h, w), np.nan, np.float32)
    reach = max(1, int(round(options.reach * w)))
    rays = g.pixel_rays(ref.K, h, w)
    cost = np.empty((len(present) + 1, h, w), dtype=np.float32)
    zs = np.full((len(present) + 1, h, w), np.nan, dtype=np.float32)
    for c, k in enumerate(present):
        region = _grow(labels == k, reach) & (rays @ normals[k] > 0.05)
        u0, v0, u1, v1 = box = _bounds(region, options.window + options.smooth)
        z = zs[c] = dense_zncc(ref, sources, normals[k] / offsets[k], window=options.window, box=box)
        # the costs inside the box alone: the filtered cost of a region pixel reaches smooth / 2 pixels, well inside
        inside = (slice(v0, v1), slice(u0, u1))
        zc = z[inside]
        data = np.where(np.isfinite(zc), 1.0 - zc, options.none_cost)
        data = np.where(textured[inside], data, 0.5)  # no texture: the pixels say nothing, the label prior decides
        data = data + options.leave_cost * (labels[inside] != k)
        cost[c] = np.inf
        cost[c][inside] = np.where(region[inside], ndimage.uniform_filter(data.astype(np.float32), options.smooth),
                                   np.inf)
    none = np.where(textured, options.none_cost, 0.5) + options.leave_cost * (labels >= 0)
    cost[-1] = ndimage.uniform_filter(none.astype(np.float32), options.smooth)
    choice = np.argmin(cost, axis=0)
    lookup = np.array([*present, -1], dtype=np.int64)
    return lookup[choice], np.take_along_axis(zs, choice[None], 0)[0]


def merge_duplicates(labels: np.ndarray, normals: np.ndarray, offsets: np.ndarray, max_deg: float,
                     max_share: float) -> tuple[np.ndarray, int]:
    """Give the pixels of a frame plane to a larger one of the same frame that is the same plane (``max_deg``,
    ``max_share`` of the offset): ``(labels, merged count)``. The emptied plane keeps its index."""
    areas = np.bincount(labels[labels >= 0].ravel(), minlength=len(offsets))[:len(offsets)]
    order = [int(k) for k in np.argsort(-areas, kind="stable") if areas[k] > 0]
    cos = np.cos(np.radians(max_deg))
    target = {k: k for k in order}
    for pos, k in enumerate(order):
        for big in order[:pos]:
            if target[big] == big and normals[k] @ normals[big] >= cos and abs(offsets[k] - offsets[big]) <= (
                    max_share * offsets[big]):
                target[k] = big
                break
    lookup = np.arange(-1, len(offsets))
    for k, t in target.items():
        lookup[k + 1] = t
    return lookup[labels + 1], sum(k != t for k, t in target.items())


@dataclass(frozen=True)
class FramePixels:
    """What the plane matching keeps of a processed frame: its labels and planes at the working resolution."""

    labels: np.ndarray  # [h, w] int
    normals: np.ndarray  # [P, 3] camera frame
    offsets: np.ndarray  # [P]
    K: np.ndarray  # [3, 3] working-resolution intrinsics
    world_from_cam: np.ndarray  # [4, 4]


def match_planes(a: FramePixels, b: FramePixels, options: MultiviewOptions, step: int = 2
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Plane matches ``([M, 2] (k_a, k_b), [M] scores)`` of two frames from their pixels: each pixel of frame b's
    plane goes to frame a through that plane's homography; a pair of planes matches when at least ``match_share``
    of the pixels land on it (the score), both planes agree in the world (``match_deg``, ``match_offset``), and
    each is the other's best."""
    h, w = b.labels.shape
    v, u = np.mgrid[0:h:step, 0:w:step]
    kb = b.labels[v, u].ravel()
    keep = kb >= 0
    xy = np.stack([u.ravel() + 0.5, v.ravel() + 0.5], -1)[keep]
    kb = kb[keep]
    Pa, Pb = len(a.offsets), len(b.offsets)
    if len(kb) == 0 or Pa == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    a_from_b = np.linalg.inv(a.world_from_cam) @ b.world_from_cam
    counts = np.zeros((Pb, Pa))
    totals = np.bincount(kb, minlength=Pb).astype(np.float64)
    for k in np.unique(kb):
        sel = kb == k
        Hm = plane_homography(b.K, a.K, a_from_b, b.normals[k] / b.offsets[k])
        q = warp_points(Hm, xy[sel])
        inside = np.isfinite(q).all(1) & (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < w) & (q[:, 1] < h)
        ka = a.labels[q[inside, 1].astype(np.int64), q[inside, 0].astype(np.int64)]
        counts[k] = np.bincount(ka[ka >= 0], minlength=Pa)[:Pa]
    share = counts / np.maximum(totals[:, None], 1)
    n_b_in_a, d_b_in_a = g.transform_plane(a_from_b, b.normals, b.offsets)
    agree = (n_b_in_a @ a.normals.T >= np.cos(np.radians(options.match_deg))) & (
        np.abs(d_b_in_a[:, None] - a.offsets[None]) <= options.match_offset * a.offsets[None])
    score = np.where(agree & (share >= options.match_share), share, 0.0)  # [Pb, Pa]
    kb_idx, ka_idx = np.nonzero((score > 0) & (score == score.max(1, keepdims=True))
                                & (score == score.max(0, keepdims=True)))
    return np.stack([ka_idx, kb_idx], 1).astype(np.int64), score[kb_idx, ka_idx]


def unexplained_points(ref: View, sources: Sequence[View], labels: np.ndarray, confidence: np.ndarray,
                       textured: np.ndarray, depth: float, options: MultiviewOptions) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points ``[N, 3]`` of the textured pixels no plane explains (without a plane, or their plane's
    ZNCC below ``point_max_plane_zncc``), and their pixels ``[N, 2]`` (working resolution), from a fronto-parallel
    sweep of their patches (``MultiviewOptions.points``)."""
    h, w = labels.shape
    margin = options.radius * options.step
    v, u = np.mgrid[margin:h - margin:options.point_step, margin:w - margin:options.point_step]
    explained = (labels[v, u] >= 0) & (np.nan_to_num(confidence[v, u], nan=1.0) >= options.point_max_plane_zncc)
    pick = ~explained & textured[v, u]
    xy = np.stack([u[pick] + 0.5, v[pick] + 0.5], -1).astype(np.float64)
    if not len(xy) or not sources:
        return np.zeros((0, 3)), np.zeros((0, 2))
    z = depth * np.geomspace(*options.point_range, options.point_depths)
    candidates = np.stack([np.zeros_like(z), np.zeros_like(z), 1.0 / z], 1)  # the planes Z = z
    scores = PatchScorer(ref, sources, xy, radius=options.radius, step=options.step, min_std=options.min_std)(
        candidates)  # [Z, M]
    filled = np.where(np.isfinite(scores), scores, -2.0)
    best = np.argmax(filled, axis=0)
    value = filled[best, np.arange(len(xy))]
    # unique: every depth more than `point_unique` steps from the best scores `point_margin` less (no repeated
    # texture or aperture along the epipolar line that another depth explains as well)
    far = np.abs(np.arange(len(z))[:, None] - best[None]) > options.point_unique
    rival = np.where(far, filled, -2.0).max(0)
    keep = (value >= options.point_min_zncc) & (best > 0) & (best < len(z) - 1) & (
        rival <= value - options.point_margin)
    rays = g.rays_through(ref.K, xy[keep])
    return rays / rays[:, 2:3] * z[best[keep], None], xy[keep]


def _colors_at(image: np.ndarray, xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``[N, 3]`` uint8 colours of the frame as given at working-resolution pixel positions ``xy``."""
    H, W = image.shape[:2]
    u = np.clip((xy[:, 0] * W / size[0]).astype(np.int64), 0, W - 1)
    v = np.clip((xy[:, 1] * H / size[1]).astype(np.int64), 0, H - 1)
    return np.asarray(image)[v, u, :3].astype(np.uint8)


def thin_points(points: Sequence[np.ndarray], colors: Sequence[np.ndarray], voxel: float
                ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """All frames' points, one per ``voxel`` (the first in frame order); ``(None, None)`` without any."""
    if not points:
        return None, None
    X, C = np.concatenate(points), np.concatenate(colors)
    _, first = np.unique(np.floor(X / voxel).astype(np.int64), axis=0, return_index=True)
    first = np.sort(first)
    return X[first], C[first]


def encode_confidence(zncc: np.ndarray) -> np.ndarray:
    """``FrameSummary.confidence`` of a per-pixel ZNCC map: half resolution, uint8 (0: none, 1..255: -1..1)."""
    z = np.asarray(zncc, dtype=np.float32)[::2, ::2]
    return np.where(np.isfinite(z), 1 + np.round((np.clip(z, -1, 1) + 1) * 127), 0).astype(np.uint8)


def _new_summary(old: FrameSummary, labels: np.ndarray, image: np.ndarray, K: np.ndarray, normals, offsets,
                 simplify_px: float, min_area_px: float) -> FrameSummary:
    P = old.num_planes
    h, w = labels.shape
    areas = np.bincount(labels[labels >= 0].ravel(), minlength=P)[:P].astype(np.int64)
    old_areas = old.areas if old.areas is not None else np.maximum(old.weights, 1.0)
    density = (w * h) / float(old.width * old.height)  # working pixels per summary pixel
    score = np.where(old_areas > 0, old.weights / np.maximum(old_areas, 1), 0.0)
    return FrameSummary(
        K=K, width=int(w), height=int(h), normals=np.asarray(normals, dtype=np.float64),
        offsets=np.asarray(offsets, dtype=np.float64), weights=areas / density * score,
        outlines=mask_outlines(labels, P, simplify_px, min_area_px), colors=plane_colors(image, labels, P),
        areas=np.round(areas / density).astype(np.int64),
    )


class _Views:
    """Frames as working-resolution :class:`View` s, read on demand and forgotten once behind the window."""

    def __init__(self, image_of: Callable[[int], np.ndarray], K, world_from_cam, size, keep: int):
        self.image_of, self.K, self.world_from_cam, self.size, self.keep = image_of, K, world_from_cam, size, keep
        self.cache: dict[int, tuple[np.ndarray, View]] = {}

    def __call__(self, i: int) -> tuple[np.ndarray, View]:
        if i not in self.cache:
            image = np.asarray(self.image_of(i))
            self.cache[i] = (image, to_view(image, self.K, self.world_from_cam[i], self.size))
        return self.cache[i]

    def forget_before(self, i: int) -> None:
        for j in [j for j in self.cache if j < i - self.keep]:
            del self.cache[j]


def _typical_depth(summary: FrameSummary) -> float:
    """Area-weighted median distance of the frame's planes (the scale of the baseline test)."""
    if summary.num_planes == 0:
        return 1.0
    order = np.argsort(summary.offsets)
    cum = np.cumsum(np.maximum(summary.weights[order], 1e-9))
    return float(max(summary.offsets[order][np.searchsorted(cum, cum[-1] / 2)], 1e-3))


@dataclass
class _Tally:
    """Running counts of :func:`multiview_planes` (the :class:`MultiviewReport`)."""

    frames: int = 0
    planes: int = 0
    refined: int = 0
    texture: int = 0
    score: int = 0
    merged: int = 0
    dropped: int = 0
    rematched: int = 0
    points: int = 0
    changed: int = 0
    to_none: int = 0
    pixels: int = 0
    before: list = field(default_factory=list)
    after: list = field(default_factory=list)

    def add(self, other: _Tally) -> None:
        """Count ``other`` (one frame's tally) in as well."""
        for f in dataclasses.fields(self):
            mine = getattr(self, f.name)
            if isinstance(mine, list):
                mine.extend(getattr(other, f.name))
            else:
                setattr(self, f.name, mine + getattr(other, f.name))

    def add_fit(self, fit: PlaneFit) -> None:
        self.planes += 1
        if fit.source == "pixels":
            self.refined += 1
            self.before.append(fit.before)
            self.after.append(fit.after)
        elif fit.reason == "texture":
            self.texture += 1
        else:
            self.score += 1

    def report(self, seconds: float) -> MultiviewReport:
        median = lambda x: float(np.median(x)) if x else float("nan")  # noqa: E731
        return MultiviewReport(
            frames=self.frames, planes=self.planes, refined=self.refined, kept_texture=self.texture,
            kept_score=self.score, dropped=self.dropped, merged=self.merged, points=self.points,
            rematched_pairs=self.rematched,
            relabelled=self.changed / max(self.pixels, 1), to_no_plane=self.to_none / max(self.pixels, 1),
            zncc_before=median(self.before), zncc_after=median(self.after), seconds=seconds,
            sources={"pixels": self.refined, "network": self.planes - self.refined})


_NO_POINTS = (np.zeros((0, 3)), np.zeros((0, 2)))


def _frame(summary: FrameSummary, ref: View, sources: Sequence[View], size, options: MultiviewOptions,
           tally: _Tally) -> tuple:
    """One frame's planes and labels decided by its source views: ``(labels, normals, offsets, fits,
    confidence, (points, pixels))``."""
    labels = summary.rasterize(size)
    normals, offsets = summary.normals.copy(), summary.offsets.copy()
    if len(sources) < options.min_views:
        fits = [PlaneFit(normals[k], float(offsets[k]), "network", "no views", float("nan"), float("nan"))
                for k in range(summary.num_planes)]
        return labels, normals, offsets, fits, np.full(labels.shape, np.nan, np.float32), _NO_POINTS
    tally.frames += 1
    textured = texture(ref.grey, options.window) > options.min_std
    fits = []
    for k in range(summary.num_planes):
        centres = _patch_centres(labels, k, textured, options.samples, options.radius * options.step + options.margin)
        others = distinct_normals([summary.normals[j] for j in range(summary.num_planes) if j != k and float(
            summary.normals[j] @ summary.normals[k]) < np.cos(np.radians(options.alt_min_deg))],
            options.alt_unique_deg)
        fit = refine_plane(ref, sources, centres, normals[k], offsets[k], options,
                           np.array(others).reshape(-1, 3))
        fits.append(fit)
        tally.add_fit(fit)
        normals[k], offsets[k] = fit.normal, fit.offset
        if fit.reason == "score" and fit.after < options.drop_below:  # the pixels contradict it: no plane there
            labels = np.where(labels == k, -1, labels)
            tally.dropped += 1
    if options.relabel:
        new, confidence = relabel(ref, sources, labels, normals, offsets, textured, options)
    else:
        new, confidence = labels, np.full(labels.shape, np.nan, np.float32)
    new, merged = merge_duplicates(new, normals, offsets, options.merge_deg, options.merge_offset)
    tally.merged += merged
    tally.changed += int(np.count_nonzero(new != labels))
    tally.to_none += int(np.count_nonzero((new < 0) & (labels >= 0)))
    points = unexplained_points(ref, sources, new, confidence, textured, _typical_depth(summary), options) if (
        options.points) else _NO_POINTS
    return new, normals, offsets, fits, confidence, points


@dataclass(frozen=True)
class _Decided:
    """One frame as :func:`_decide_frame` leaves it."""

    summary: FrameSummary  # at the working resolution, with ``refined``, ``plane_zncc`` and ``confidence``
    labels: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    K: np.ndarray
    fits: list
    scored: bool  # the frame had source views
    points: np.ndarray  # [N, 3] camera-frame points no plane explains
    point_colors: np.ndarray  # [N, 3] uint8
    tally: _Tally


def _decide_frame(summary: FrameSummary, image: np.ndarray, ref: View, sources: Sequence[View], size,
                  options: MultiviewOptions, simplify_px: float, min_area_px: float) -> _Decided:
    """Everything of one frame that depends only on it and its source views (runs in a worker process or thread; the
    simplification and minimum area in pixels of the summary)."""
    tally = _Tally()
    labels, normals, offsets, frame_fits, confidence, (X, xy) = _frame(summary, ref, sources, size, options, tally)
    tally.pixels += labels.size
    scale = size[0] / summary.width
    new = _new_summary(summary, labels, image, ref.K, normals, offsets, simplify_px * scale, min_area_px * scale ** 2)
    new = dataclasses.replace(new, refined=np.array([f.source == "pixels" for f in frame_fits], bool),
                              plane_zncc=np.array([f.after for f in frame_fits], np.float64),
                              confidence=encode_confidence(confidence))
    return _Decided(summary=new, labels=labels, normals=normals, offsets=offsets, K=ref.K, fits=frame_fits,
                    scored=bool(sources), points=X, point_colors=_colors_at(image, xy, size), tally=tally)


def multiview_planes(summaries: Sequence[FrameSummary], world_from_cam: np.ndarray,
                     image_of: Callable[[int], np.ndarray], K: np.ndarray, width: int, height: int,
                     options: MultiviewOptions, *, pairs: Sequence[PairPrediction] = (), verified: bool = False,
                     simplify_px: float = 1.0, min_area_px: float = 4.0, progress=None,
                     trusted: np.ndarray | None = None) -> MultiviewResult:
    """Refine every frame's planes and segments by multi-view photometric agreement (module docstring), and
    (``rematch``) match the planes of every pair in ``pairs`` by their pixels.

    Args:
        summaries: ``[n]`` frame summaries (camera-frame planes in the trajectory's units, outlines).
        world_from_cam: ``[n, 4, 4]`` solved poses (the same units as the offsets).
        image_of: ``image_of(i) -> [H, W, 3] uint8`` frame ``i`` as given (read again; a window is cached).
        K, width, height: intrinsics and size of the frames as given.
        pairs: the pairs of the sequence: a source view is used only through links their keypoints posed
            (:func:`trusted_links`; all when not ``verified``), and with ``rematch`` their plane matches are re-drawn.
        verified: the pairs were verified by keypoints (``SequencePredictions.verified``).
        trusted: ``[n - 1]`` the links source views may be reached through (default: :func:`trusted_links` of
            ``pairs``).
    """
    start = time.perf_counter()
    progress = progress or no_progress
    n = len(summaries)
    size = working_size(width, height, options.width)
    keep = max([*options.offsets, *(p.b - p.a for p in pairs)])
    workers = options.workers or min(parallel.cpu_cores(), 4)
    views = _Views(image_of, np.asarray(K, dtype=np.float64), world_from_cam, size, keep=keep)
    by_b: dict[int, list[int]] = {}
    for idx, p in enumerate(pairs):
        by_b.setdefault(max(p.a, p.b), []).append(idx)
    new_pairs = list(pairs)
    trusted = trusted_links(pairs, n, verified) if trusted is None else np.asarray(trusted, bool)
    rematched: set[int] = set()
    pixels: dict[int, FramePixels] = {}
    out, fits, tally = [], [], _Tally()
    points: list[np.ndarray] = []
    colors: list[np.ndarray] = []

    def submit(pool, i: int):
        # the frames are read here, in order, on the calling thread (a video's decoder is not thread-safe)
        image, ref = views(i)
        sources = [views(j)[1] for j in choose_sources(i, world_from_cam, _typical_depth(summaries[i]), options,
                                                       trusted)]
        views.forget_before(i)
        return pool.submit(_decide_frame, summaries[i], image, ref, sources, size, options, simplify_px,
                           min_area_px)

    with parallel.executor(workers, options.processes and workers > 1) as pool:
        pending: deque = deque()
        ahead = iter(range(n))
        for i in progress(range(n), desc="multi-view planes", total=n):
            while len(pending) < workers + 1 and (j := next(ahead, None)) is not None:
                pending.append((j, submit(pool, j)))
            _, job = pending.popleft()  # frame i: the jobs are queued in order
            frame = job.result()
            tally.add(frame.tally)
            if len(frame.points):
                points.append(g.transform_points(world_from_cam[i], frame.points).astype(np.float32))
                colors.append(frame.point_colors)
            if frame.scored:
                pixels[i] = FramePixels(frame.labels, frame.normals, frame.offsets, frame.K, world_from_cam[i])
            for idx in by_b.get(i, []) if options.rematch else []:
                p = pairs[idx]
                if p.a in pixels and p.b in pixels:
                    m, sc = match_planes(pixels[p.a], pixels[p.b], options)
                    new_pairs[idx] = dataclasses.replace(p, matches=m, match_scores=sc, match_voted=None)
                    rematched.add(idx)
            for k in [k for k in pixels if k < i - keep]:
                del pixels[k]
            out.append(frame.summary)
            fits.append(frame.fits)
    tally.rematched = len(rematched)
    X, C = thin_points(points, colors, options.point_voxel)
    tally.points = 0 if X is None else len(X)
    return MultiviewResult(summaries=out, pairs=new_pairs, rematched=frozenset(rematched), fits=fits,
                           report=tally.report(time.perf_counter() - start), points=X, point_colors=C)


def track_sources(tracks: Sequence, summaries: Sequence[FrameSummary]) -> list:
    """``PlaneTrack`` s with their ``source`` and ``zncc`` from their observations' multi-view evidence."""
    out = []
    for t in tracks:
        scores = [float(summaries[f].plane_zncc[k]) for f, k in t.observations
                  if summaries[f].refined is not None and summaries[f].refined[k]]
        out.append(dataclasses.replace(t, source="pixels" if scores else "network",
                                       zncc=float(np.mean(scores)) if scores else None))
    return out
