"""Which frames of a video to reconstruct: a frame is kept once the view has moved enough since the last kept one
(the median displacement of corners tracked from it), unless it is blurred or repeats the frame before it.

Pure numpy/scipy on small grey images (``io.video`` decodes them); measures and thresholds: docs/architecture.md,
"Frames of a video".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from seqplanes.errors import InputError

# what a decision says about a frame (counted in the run report)
KEPT, MOVING, DUPLICATE, BLURRED, SKIPPED = "kept", "moving", "duplicate", "blurred", "skipped"


@dataclass(frozen=True)
class KeyframeOptions:
    """How frames are chosen from a video. ``stride`` (every S-th decoded frame) or ``fps`` (at most F frames per
    second of the timestamps) replace the content rule; ``max_frames`` stops after N kept frames in every mode.

    The content rule: keep a frame when the median displacement of the corners tracked from the last kept frame
    reaches ``min_motion`` of the image diagonal, or fewer than ``min_tracks`` of those corners are still tracked;
    a frame due but blurred (sharpness below ``blur_ratio`` of the median of the ``blur_window`` frames before it)
    waits for a sharp one until the displacement reaches ``max_motion``; a frame whose mean absolute difference from
    the previous one is below ``duplicate_level`` grey levels is dropped. Where the last kept frame has too few
    corners to track (a texture-less view), a frame is kept every ``textureless_gap_s`` seconds."""

    min_motion: float = 0.08
    max_motion: float = 0.12
    min_tracks: float = 0.5
    blur_ratio: float = 0.6
    blur_window: int = 15
    duplicate_level: float = 0.5
    textureless_gap_s: float = 0.5
    track_size: int = 192  # long side of the tracking image (pixels)
    sharp_size: int = 640  # long side of the image the sharpness is measured on
    stride: int | None = None
    fps: float | None = None
    max_frames: int | None = None

    def __post_init__(self):
        for name in ("stride", "max_frames"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise InputError(f"`{name}` must be a positive integer, got {v!r}")
        if self.fps is not None and not (isinstance(self.fps, int | float) and not isinstance(self.fps, bool)
                                         and math.isfinite(self.fps) and self.fps > 0):
            raise InputError(f"`fps` must be a positive number of frames per second, got {self.fps!r}")
        if self.stride is not None and self.fps is not None:
            raise InputError("give either `stride` or `fps`, not both")
        if not 0 < self.min_motion <= self.max_motion:
            raise ValueError(f"KeyframeOptions: need 0 < min_motion <= max_motion, got {self.min_motion}, "
                             f"{self.max_motion}")
        if not (0 <= self.min_tracks <= 1 and 0 <= self.blur_ratio <= 1 and self.blur_window >= 1
                and self.duplicate_level >= 0 and self.textureless_gap_s > 0 and self.track_size >= 32
                and self.sharp_size >= 32):
            raise ValueError(f"KeyframeOptions out of range: {self}")

    @property
    def rule(self) -> str:
        """``content``, ``stride`` or ``fps``: what chooses the frames."""
        return "stride" if self.stride is not None else "fps" if self.fps is not None else "content"

    @property
    def needs_images(self) -> bool:
        """Whether :meth:`KeyframeSelector.decide` looks at the pixels (the content rule) or only at indices and
        timestamps (``stride``, ``fps``)."""
        return self.rule == "content"


# --------------------------------------------------------------------------------------------------
# measures on grey images (float32, 0-255)
# --------------------------------------------------------------------------------------------------


def sharpness(gray: np.ndarray) -> float:
    """Variance of the 4-neighbour Laplacian of ``gray [H, W]`` (interior pixels): falls as blur removes detail."""
    g = np.asarray(gray, np.float32)
    lap = g[1:-1, :-2] + g[1:-1, 2:] + g[:-2, 1:-1] + g[2:, 1:-1] - 4.0 * g[1:-1, 1:-1]
    return float(lap.var())


def mean_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two grey images of one size (grey levels)."""
    return float(np.mean(np.abs(np.asarray(a, np.float32) - np.asarray(b, np.float32))))


def _pyramid(gray: np.ndarray, levels: int) -> list[np.ndarray]:
    out = [np.asarray(gray, np.float32)]
    for _ in range(levels - 1):
        g = out[-1]
        h, w = g.shape[0] // 2 * 2, g.shape[1] // 2 * 2
        out.append(g[:h, :w].reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3)))
    return out


def corners(gray: np.ndarray, *, cell: int = 12, max_points: int = 100, min_strength: float = 20.0) -> np.ndarray:
    """``[P, 2]`` (x, y) positions of the strongest corner of each ``cell x cell`` block of ``gray`` (Shi-Tomasi:
    the smaller eigenvalue of the structure tensor, Gaussian window sigma 1.5), those at least ``min_strength``
    (grey levels squared per pixel) and a tenth of the strongest, at most ``max_points``, away from the border."""
    g = np.asarray(gray, np.float32)
    gy, gx = np.gradient(g)
    sxx, syy, sxy = (ndimage.gaussian_filter(a, 1.5) for a in (gx * gx, gy * gy, gx * gy))
    tr, det = sxx + syy, sxx * syy - sxy * sxy
    lam = tr / 2 - np.sqrt(np.maximum(tr * tr / 4 - det, 0))
    border = 6
    lam[:border], lam[-border:], lam[:, :border], lam[:, -border:] = 0, 0, 0, 0
    h, w = lam.shape
    ch, cw = h // cell, w // cell
    if ch == 0 or cw == 0:
        return np.zeros((0, 2))
    blocks = lam[:ch * cell, :cw * cell].reshape(ch, cell, cw, cell).transpose(0, 2, 1, 3).reshape(ch, cw, -1)
    best = blocks.argmax(-1)
    strength = np.take_along_axis(blocks, best[..., None], -1)[..., 0]
    ys = np.arange(ch)[:, None] * cell + best // cell
    xs = np.arange(cw)[None, :] * cell + best % cell
    keep = (strength >= min_strength) & (strength >= 0.1 * strength.max())
    order = np.argsort(-strength[keep])[:max_points]
    return np.column_stack([xs[keep][order], ys[keep][order]]).astype(np.float64)


class _Windows:
    """Bilinear samples of one grey image in ``(2 radius + 1)^2`` windows around points (integer offsets from a
    sub-pixel centre), gathered as one ``(2 radius + 2)^2`` patch per point; the image is padded by its edge so a
    window may reach past the border."""

    def __init__(self, image: np.ndarray, radius: int):
        self.radius, self.pad = radius, radius + 2
        self.image = np.pad(np.asarray(image, np.float32), self.pad, mode="edge")
        n = 2 * radius + 2
        self.rows = np.arange(n)[None, :, None] * self.image.shape[1]
        self.cols = np.arange(n)[None, None, :]

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``[P, (2 radius + 1)^2]`` samples around the centres ``x, y [P]``."""
        h, w = self.image.shape
        n = 2 * self.radius + 2
        xs = np.clip(x - self.radius + self.pad, 0, w - n - 1e-3)
        ys = np.clip(y - self.radius + self.pad, 0, h - n - 1e-3)
        x0, y0 = np.floor(xs).astype(np.int64), np.floor(ys).astype(np.int64)
        fx = (xs - x0).astype(np.float32)[:, None, None]
        fy = (ys - y0).astype(np.float32)[:, None, None]
        patch = self.image.ravel()[(y0 * w + x0)[:, None, None] + self.rows + self.cols]
        top = patch[:, :-1, :-1] * (1 - fx) + patch[:, :-1, 1:] * fx
        bottom = patch[:, 1:, :-1] * (1 - fx) + patch[:, 1:, 1:] * fx
        return (top * (1 - fy) + bottom * fy).reshape(len(x), -1)


def global_shift(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(dx, dy)``: the translation that best maps grey image ``a`` onto ``b`` (phase correlation, whole pixels),
    the starting guess of :func:`track_points` for motions larger than its pyramid follows."""
    h, w = a.shape
    win = np.outer(np.hanning(h), np.hanning(w))
    fa = np.fft.rfft2((a - a.mean()) * win)
    fb = np.fft.rfft2((b - b.mean()) * win)
    cross = fb * np.conj(fa)
    corr = np.fft.irfft2(cross / np.maximum(np.abs(cross), 1e-9), s=a.shape)
    dy, dx = np.unravel_index(int(np.argmax(corr)), corr.shape)
    return np.array([dx - w if dx > w // 2 else dx, dy - h if dy > h // 2 else dy], np.float64)


def track_points(prev: np.ndarray, curr: np.ndarray, points: np.ndarray, *, radius: int = 4, levels: int = 3,
                 iterations: int = 6, min_zncc: float = 0.8, guess: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal Lucas-Kanade: where the ``[P, 2]`` (x, y) ``points`` of grey image ``prev`` are in ``curr``.
    Returns ``(positions [P, 2], ok [P] bool)``; a point is lost when it leaves the image, its window is
    untextured, or its window after tracking correlates with the one it came from below ``min_zncc`` (zero-mean
    normalised cross-correlation: 0.8 kept 97.5% of the HoloLens corners that track back to within a pixel).
    Follows up to about ``2 ** levels * radius`` pixels of motion around ``guess`` (``(dx, dy)``, default none)."""
    P = len(points)
    if P == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    pyr_a, pyr_b = _pyramid(prev, levels), _pyramid(curr, levels)
    d = np.zeros((P, 2)) + (0.0 if guess is None else np.asarray(guess, np.float64).reshape(1, 2))
    ok = np.ones(P, bool)
    for level in range(levels - 1, -1, -1):
        a, b = pyr_a[level], pyr_b[level]
        scale = 2.0 ** level
        px, py = points[:, 0] / scale, points[:, 1] / scale
        gy, gx = np.gradient(a)
        template = _Windows(a, radius)(px, py)
        ix, iy = _Windows(gx, radius)(px, py), _Windows(gy, radius)(px, py)
        gxx, gyy, gxy = (ix * ix).sum(1), (iy * iy).sum(1), (ix * iy).sum(1)
        det = gxx * gyy - gxy * gxy
        flat = det <= 1e-6 * np.maximum(gxx + gyy, 1e-12) ** 2
        det = np.where(flat, 1.0, det)
        ok &= ~flat
        windows_b = _Windows(b, radius)
        for _ in range(iterations):
            e = windows_b(px + d[:, 0] / scale, py + d[:, 1] / scale) - template
            bx, by = (e * ix).sum(1), (e * iy).sum(1)
            step = np.column_stack([gyy * bx - gxy * by, gxx * by - gxy * bx]) / det[:, None]
            d -= step * scale
            if np.abs(step).max(initial=0) < 0.01:
                break
    h, w = prev.shape
    new = points + d
    # a window that no longer looks like itself (zero-mean normalised cross-correlation): occluded or drifted
    ta = _Windows(pyr_a[0], radius)(points[:, 0], points[:, 1])
    tb = _Windows(pyr_b[0], radius)(new[:, 0], new[:, 1])
    ta, tb = ta - ta.mean(1, keepdims=True), tb - tb.mean(1, keepdims=True)
    zncc = (ta * tb).sum(1) / np.sqrt((ta * ta).sum(1) * (tb * tb).sum(1) + 1e-9)
    inside = (new[:, 0] >= 0) & (new[:, 0] <= w - 1) & (new[:, 1] >= 0) & (new[:, 1] <= h - 1)
    ok &= inside & np.isfinite(new).all(1) & (zncc >= min_zncc)
    return new, ok


class MotionTracker:
    """How far the view has moved since a reference frame: corners found on the reference are tracked frame to
    frame (:func:`track_points`); :attr:`motion` is the median displacement of those still tracked, over the image
    diagonal, and :attr:`tracked` the share still tracked. ``None`` / 0 when the reference had too few corners."""

    MIN_CORNERS = 10

    def __init__(self, gray: np.ndarray):
        self.reset(gray)

    def reset(self, gray: np.ndarray) -> None:
        self.prev = np.asarray(gray, np.float32)
        self.start = corners(self.prev)
        self.points = self.start.copy()
        self.alive = np.ones(len(self.start), bool)
        self.diagonal = math.hypot(*self.prev.shape)

    @property
    def textured(self) -> bool:
        return len(self.start) >= self.MIN_CORNERS

    def update(self, gray: np.ndarray) -> None:
        gray = np.asarray(gray, np.float32)
        if self.alive.any():
            idx = np.flatnonzero(self.alive)
            new, ok = track_points(self.prev, gray, self.points[idx], guess=global_shift(self.prev, gray))
            self.points[idx] = new
            self.alive[idx] = ok
        self.prev = gray

    @property
    def tracked(self) -> float:
        return float(self.alive.mean()) if len(self.alive) else 0.0

    @property
    def motion(self) -> float | None:
        if not self.textured or not self.alive.any():
            return None
        shift = np.linalg.norm(self.points[self.alive] - self.start[self.alive], axis=1)
        return float(np.median(shift) / self.diagonal)


# --------------------------------------------------------------------------------------------------
# the selector
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Decision:
    keep: bool
    reason: str  # KEPT, MOVING (not moved enough yet), DUPLICATE, BLURRED, SKIPPED (stride / fps)
    motion: float | None = None  # displacement since the last kept frame over the diagonal (content rule)


class KeyframeSelector:
    """Decides frame by frame, in decoding order, which frames to keep (:class:`KeyframeOptions`). Keeps only the
    tracking state and the last ``blur_window`` sharpness values, so a long video streams in constant memory.

    ``decide(index, time_s, track_gray, sharp_gray)``: the grey images (long side ``track_size`` and
    ``sharp_size``) are needed by the content rule only (``options.needs_images``)."""

    def __init__(self, options: KeyframeOptions | None = None):
        self.options = options or KeyframeOptions()
        self.kept = 0
        self.counts: dict[str, int] = {}
        self._tracker: MotionTracker | None = None
        self._last_gray: np.ndarray | None = None
        self._sharpness: list[float] = []
        self._last_kept_time = -math.inf
        self._first_time: float | None = None
        self._last_slot = -1

    @property
    def done(self) -> bool:
        """``max_frames`` frames kept: nothing more will be."""
        return self.options.max_frames is not None and self.kept >= self.options.max_frames

    def decide(self, index: int, time_s: float, track_gray: np.ndarray | None = None,
               sharp_gray: np.ndarray | None = None) -> Decision:
        o = self.options
        if self.done:
            decision = Decision(False, SKIPPED)
        elif o.rule == "stride":
            decision = Decision(index % o.stride == 0, KEPT if index % o.stride == 0 else SKIPPED)
        elif o.rule == "fps":
            if self._first_time is None:
                self._first_time = time_s
            slot = math.floor((time_s - self._first_time) * o.fps + 1e-6)
            decision = Decision(slot > self._last_slot, KEPT if slot > self._last_slot else SKIPPED)
            if decision.keep:
                self._last_slot = slot
        else:
            if track_gray is None or sharp_gray is None:
                raise ValueError("KeyframeSelector: the content rule needs the grey images")
            decision = self._by_content(time_s, np.asarray(track_gray, np.float32), sharp_gray)
        self.counts[decision.reason] = self.counts.get(decision.reason, 0) + 1
        self.kept += decision.keep
        return decision

    def _by_content(self, time_s: float, gray: np.ndarray, sharp_gray: np.ndarray) -> Decision:
        o = self.options
        if self._last_gray is not None and mean_difference(gray, self._last_gray) < o.duplicate_level:
            return Decision(False, DUPLICATE)
        self._last_gray = gray
        s = sharpness(sharp_gray)
        window = self._sharpness[-o.blur_window:]
        blurred = len(window) >= 3 and s < o.blur_ratio * float(np.median(window))
        self._sharpness = window + [s]
        if self._tracker is None:
            return self._keep(time_s, gray, None)
        self._tracker.update(gray)
        motion = self._tracker.motion
        if self._tracker.textured:
            due = (motion is not None and motion >= o.min_motion) or self._tracker.tracked < o.min_tracks
            urgent = motion is None or motion >= o.max_motion or self._tracker.tracked < o.min_tracks / 2
        else:
            due = urgent = time_s - self._last_kept_time >= o.textureless_gap_s
        if not due:
            return Decision(False, MOVING, motion)
        if blurred and not urgent:
            return Decision(False, BLURRED, motion)
        return self._keep(time_s, gray, motion)

    def _keep(self, time_s: float, gray: np.ndarray, motion: float | None) -> Decision:
        if self._tracker is None:
            self._tracker = MotionTracker(gray)
        else:
            self._tracker.reset(gray)
        self._last_kept_time = time_s
        return Decision(True, KEPT, motion)
