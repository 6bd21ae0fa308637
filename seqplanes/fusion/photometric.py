"""Photometric agreement of a plane between views: the plane-induced homography, patch ZNCC, and the two ways
:mod:`fusion.multiview` scores planes with them.

A plane ``n . X = d`` of the reference camera (``p = n / d``) maps a reference pixel ``x`` to the source pixel
``H x`` with ``H = K_src (R + t p^T) K_ref^-1`` for ``src_from_ref = [R | t]`` (docs/conventions.md). Each score
compares a reference patch with the source pixels the homography sends it to (every patch sample warped, so a
slanted plane's patch deforms as it does in the image), by zero-mean normalised cross-correlation (ZNCC, in
[-1, 1], invariant to gain and offset: exposure changes between frames do not matter).

* :func:`sparse_scores` scores many candidate planes at once on a few hundred sampled patches of one segment (the
  parameter search of a plane);
* :func:`dense_zncc` scores one plane at every pixel of the image (box-filtered moments; the re-segmentation).

Across several source views a pixel keeps the mean of its best two ZNCCs (:func:`best_two_mean`): a view where the
pixel is occluded or out of the image does not vote it down.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import ndimage

INVALID = np.nan  # ZNCC where a patch leaves the source image or has no texture


@dataclass(frozen=True)
class View:
    """One grey image at the working resolution and its pose: what the scores read of a frame."""

    grey: np.ndarray  # [h, w] float32 in [0, 1]
    K: np.ndarray  # [3, 3] intrinsics at this resolution
    world_from_cam: np.ndarray  # [4, 4]

    @cached_property
    def bilinear(self) -> Bilinear:
        """The grey image's sampler (made once per view)."""
        return Bilinear(self.grey)


def plane_homography(K_ref: np.ndarray, K_src: np.ndarray, src_from_ref: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` homographies (reference pixel -> source pixel) of the planes ``p = n / d`` ``[..., 3]``."""
    R, t = src_from_ref[:3, :3], src_from_ref[:3, 3]
    p = np.asarray(p, dtype=np.float64)
    M = R + t[:, None] * p[..., None, :]  # R + t p^T
    return K_src @ M @ np.linalg.inv(K_ref)


def warp_points(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``[..., N, 2]`` source pixels of reference pixels ``xy [N, 2]`` under ``H [..., 3, 3]`` (nan behind)."""
    H = np.asarray(H, dtype=np.float32)[..., None, :, :]  # [..., 1, 3, 3] against [N]
    x, y = (np.asarray(xy[:, c], dtype=np.float32) for c in (0, 1))
    row = lambda r: H[..., r, 0] * x + H[..., r, 1] * y + H[..., r, 2]  # noqa: E731
    w = row(2)
    w = np.where(w > 1e-6, w, np.nan)
    return np.stack([row(0) / w, row(1) / w], -1)


class Bilinear:
    """Bilinear samples of one image at pixel positions (pixel centres at +0.5; nan outside the centres' hull).

    The image is kept padded by one nan pixel on each side, once per image: a position is clamped into the pad and
    every sample that touches it is nan, so no per-sample inside test is needed (the same values as a test would
    give: a sample is valid where ``0 <= x - 0.5 < w - 1`` and ``0 <= y - 0.5 < h - 1``).
    """

    def __init__(self, image: np.ndarray):
        h, w = image.shape
        padded = np.full((h + 2, w + 2), np.nan, dtype=np.float32)
        padded[1:-1, 1:-1] = image
        flat = padded.reshape(-1)
        self.stride = w + 2
        # per cell (index of its top-left corner): the top-left corner, the float32 difference to its right-hand
        # neighbour, the bottom-left corner and its difference, packed as one 16-byte item: a sample reads them with
        # one gather and interpolates in float64 exactly as ``a + (b - a) fx`` does
        right = np.full_like(flat, np.nan)
        right[:-1] = flat[1:] - flat[:-1]
        below = np.full((len(flat), 2), np.nan, np.float32)
        below[:-self.stride] = np.stack([flat[self.stride:], right[self.stride:]], -1)
        self.cells = np.ascontiguousarray(np.column_stack([flat, right, below])).view("V16").reshape(-1)
        self.limit = (np.float32(w - 0.5), np.float32(h - 0.5))

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Float64 samples at ``(x, y)`` (arrays of one shape, float32 or float64; nan positions give nan)."""
        half = np.float32(0.5)
        x, y = x - half, y - half  # the pixel grid's coordinates
        # each position's cell, clamped to the pad's (fmax maps nan there too)
        x0 = np.floor(np.fmin(np.fmax(x, np.float32(-1)), self.limit[0])).astype(np.int32)
        y0 = np.floor(np.fmin(np.fmax(y, np.float32(-1)), self.limit[1])).astype(np.int32)
        fx = x.astype(np.float64)  # in float64, as the scores were measured
        fx -= x0
        fy = y.astype(np.float64)
        fy -= y0
        i = y0 * self.stride
        i += x0
        i += self.stride + 1
        # in place, in one dtype: the same values as top + (bottom - top) fy, several times faster
        corners = np.take(self.cells, i).view(np.float32).reshape(*i.shape, 4)
        top = corners[..., 1].astype(np.float64)
        top *= fx
        top += corners[..., 0]
        out = corners[..., 3].astype(np.float64)
        out *= fx
        out += corners[..., 2]
        out -= top
        out *= fy
        out += top
        return out


def sample(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at pixel positions ``xy [..., 2]`` (pixel centres at +0.5; nan outside)."""
    xy = np.asarray(xy)
    with np.errstate(invalid="ignore"):
        return Bilinear(image)(xy[..., 0], xy[..., 1])


def patch_offsets(radius: int, step: int) -> np.ndarray:
    """``[(2r + 1)^2, 2]`` offsets of a square patch sampled every ``step`` pixels."""
    r = np.arange(-radius, radius + 1) * step
    return np.stack(np.meshgrid(r, r), -1).reshape(-1, 2).astype(np.float64)


def zncc(a: np.ndarray, b: np.ndarray, min_std: float) -> np.ndarray:
    """ZNCC over the last axis of ``a`` and ``b`` (nan where a sample is missing or either side is flat)."""
    am = a - a.mean(-1, keepdims=True)
    bm = b - b.mean(-1, keepdims=True)
    sa = np.sqrt((am * am).mean(-1))
    sb = np.sqrt((bm * bm).mean(-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (am * bm).mean(-1) / (sa * sb)
    return np.where((sa > min_std) & (sb > min_std * 0.5), np.clip(out, -1.0, 1.0), np.nan)


def best_two_mean(scores: np.ndarray) -> np.ndarray:
    """Mean of the best two of ``scores [V, ...]`` over the views axis, nan-aware (one valid view: that one)."""
    s = np.where(np.isnan(scores), -np.inf, scores)
    if len(s) == 1:
        out = s[0]
    else:
        # the best two in either order (their mean does not depend on it): a partition, not a sort
        two = s if len(s) == 2 else -np.partition(-s, 1, axis=0)[:2]
        first, second = np.maximum(two[0], two[1]), np.minimum(two[0], two[1])
        out = np.where(np.isinf(second), first, (first + second) / 2)
    return np.where(np.isinf(out), np.nan, out)


class PatchScorer:
    """Scores candidate planes on fixed reference patches: ``scorer(p [C, 3]) -> [C, M]`` best-two ZNCC.

    What does not depend on the plane is computed once: the reference patches (centred and normalised) and, per
    source view, ``A = K_src R K_ref^-1`` and ``b = K_src t`` applied to the patch pixels, since the homography of
    ``p`` is ``A + b (K_ref^-T p)^T``: a candidate costs one dot product per pixel before the sampling.
    """

    def __init__(self, ref: View, sources: Sequence[View], centres: np.ndarray, *, radius: int, step: int,
                 min_std: float):
        offsets = patch_offsets(radius, step)
        xy = (centres[:, None, :] + offsets[None]).reshape(-1, 2)
        self.shape = (len(centres), len(offsets))
        self.xy1 = np.concatenate([xy, np.ones((len(xy), 1))], 1)  # [N, 3]
        with np.errstate(invalid="ignore"):
            patches = ref.bilinear(xy[:, 0], xy[:, 1]).reshape(self.shape)  # the view's padded image, made once
        centred = patches - patches.mean(-1, keepdims=True)
        std = np.sqrt((centred * centred).mean(-1))
        self.ref = (centred / np.maximum(std, 1e-9)[:, None]).astype(np.float32)
        self.ref_ok = std > min_std
        self.min_std = min_std
        self.Kinv_T = np.linalg.inv(ref.K).T
        self.sources = []
        for src in sources:
            src_from_ref = np.linalg.inv(src.world_from_cam) @ ref.world_from_cam
            A = src.K @ src_from_ref[:3, :3] @ np.linalg.inv(ref.K)
            self.sources.append((src.bilinear, (self.xy1 @ A.T).astype(np.float32),
                                 (src.K @ src_from_ref[:3, 3]).astype(np.float32)))

    def __call__(self, candidates: np.ndarray) -> np.ndarray:
        q = np.asarray(candidates, dtype=np.float64).reshape(-1, 3) @ self.Kinv_T.T  # K_ref^-T p
        s = (self.xy1 @ q.T).T.astype(np.float32)  # [C, N]
        per_view = []
        for bilinear, Ax, b in self.sources:
            w = Ax[None, :, 2] + b[2] * s
            w = np.where(w > 1e-6, w, np.nan)
            with np.errstate(invalid="ignore"):
                warped = bilinear((Ax[None, :, 0] + b[0] * s) / w, (Ax[None, :, 1] + b[1] * s) / w)
            per_view.append(self._zncc(warped.reshape(len(q), *self.shape)))
        return best_two_mean(np.stack(per_view))

    def _zncc(self, warped: np.ndarray) -> np.ndarray:
        centred = warped - warped.mean(-1, keepdims=True)
        std = np.sqrt((centred * centred).mean(-1))
        with np.errstate(invalid="ignore", divide="ignore"):
            out = (centred * self.ref[None]).mean(-1) / std
        ok = self.ref_ok[None] & (std > self.min_std * 0.5)
        return np.where(ok, np.clip(out, -1.0, 1.0), np.nan)


def sparse_scores(ref: View, sources: Sequence[View], centres: np.ndarray, candidates: np.ndarray, *,
                  radius: int, step: int, min_std: float) -> np.ndarray:
    """``[C, M]`` best-two ZNCC of candidate planes ``p [C, 3]`` (reference camera) at patch centres ``[M, 2]``."""
    return PatchScorer(ref, sources, centres, radius=radius, step=step, min_std=min_std)(candidates)


def _box(x: np.ndarray, size: int) -> np.ndarray:
    return ndimage.uniform_filter(x, size=size, mode="nearest")


def window_moments(a: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """``(mean, variance)`` of ``a`` in box windows of ``size`` pixels (what :func:`box_moments` needs of its first
    image: computed once when one image is compared with several)."""
    m = _box(a, size)
    return m, _box(a * a, size) - m * m


def box_moments(a: np.ndarray, b: np.ndarray, size: int,
                a_moments: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Windowed ZNCC of two images (box windows of ``size`` pixels; nan where ``b`` is missing or flat);
    ``a_moments``: :func:`window_moments` of ``a``, when already made."""
    valid = np.isfinite(b)
    b0 = np.where(valid, b, 0.0)
    cover = _box(valid.astype(np.float32), size)
    ma, va = a_moments if a_moments is not None else window_moments(a, size)
    mb = _box(b0, size)
    vb = _box(b0 * b0, size) - mb * mb
    cov = _box(a * b0, size) - ma * mb
    with np.errstate(invalid="ignore", divide="ignore"):
        out = cov / np.sqrt(np.maximum(va, 1e-12) * np.maximum(vb, 1e-12))
    return np.where((cover > 0.999) & (vb > 1e-6), np.clip(out, -1.0, 1.0), np.nan)


def dense_zncc(ref: View, sources: Sequence[View], p: np.ndarray, *, window: int,
               box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """``[h, w]`` best-two ZNCC of one plane ``p [3]`` at every reference pixel of ``box = (u0, v0, u1, v1)``
    (default: the whole image; nan outside it and where there is no evidence)."""
    h, w = ref.grey.shape
    u0, v0, u1, v1 = box if box is not None else (0, 0, w, h)
    u, v = np.meshgrid(np.arange(u0, u1) + 0.5, np.arange(v0, v1) + 0.5)
    xy = np.stack([u.ravel(), v.ravel()], -1)
    crop = ref.grey[v0:v1, u0:u1]
    moments = window_moments(crop, window)  # the reference's, shared by every source view
    per_view = []
    for src in sources:
        src_from_ref = np.linalg.inv(src.world_from_cam) @ ref.world_from_cam
        H = plane_homography(ref.K, src.K, src_from_ref, p)
        q = warp_points(H, xy)
        with np.errstate(invalid="ignore"):
            warped = src.bilinear(q[:, 0], q[:, 1]).reshape(crop.shape).astype(np.float32)
        per_view.append(box_moments(crop, warped, window, moments))
    out = np.full((h, w), np.nan, dtype=np.float32)
    out[v0:v1, u0:u1] = best_two_mean(np.stack(per_view))
    return out


def texture(grey: np.ndarray, window: int) -> np.ndarray:
    """``[h, w]`` standard deviation of ``grey`` in box windows (where ZNCC can say anything)."""
    return np.sqrt(np.maximum(window_moments(grey, window)[1], 0.0))
