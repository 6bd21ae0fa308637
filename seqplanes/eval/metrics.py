"""The paper's evaluation metrics as pure numpy functions: relative pose, 3D plane AP, correspondence, segmentation,
depth / normal recall and best-match plane errors. No model, no I/O; ``eval.benchmark`` feeds them.

Protocol choices (one reading of the released SparsePlanes / NOPE-SAC / PlaneRecTR evaluation code):

* Pose: translation error ``|t_pred - t_gt|`` (m), rotation error = geodesic angle (deg); shares use ``<=``.
  A failed estimate (a classical peer that returns nothing) has error ``inf``: it misses every threshold, and the
  median / mean are taken with failures counted as 180 degrees (the worst possible rotation).
* 3D plane AP: per pair, the predicted planes of both views are merged in view a's frame (view b's planes moved by
  the predicted ``cam_a_from_cam_b``); a matched pair becomes one plane with the principal direction of its two
  normals, the mean of its two offsets and the larger of its two scores. Ground truth is merged the same way with
  the true pose and the true correspondences. The mask IoU of a merged entry to a ground-truth entry is the mean of
  the per-view IoUs over the views where both have a member (0 if none): single vs single in the same view is that
  view's IoU, a merged pair vs a single plane is the IoU in the single plane's view, merged vs merged is the average
  of both views. Normal errors are sign-agnostic (``arccos |n_p . n_g|``), offset errors ``|d_p - d_g|``.
  Within a pair detections are walked by decreasing score; each goes to the ground-truth entry of highest IoU among
  those meeting all active conditions (VOC's rule with the conditions folded in), a second detection of an entry is
  a false positive. Detections of the whole test set are then ranked by score and the VOC all-point AP (precision
  envelope integrated over recall) is reported in percent.
* Correspondence: a predicted match is correct when each side's best-IoU ground-truth plane has IoU >= 0.5 and those
  two ground-truth planes correspond; precision, recall and TP count over the whole set.
* Segmentation: VI (bits), RI and SC inside the ground-truth planar region, averaged over frames; SC is the
  symmetric covering PlaneRecTR reports (mean of GT-by-prediction and prediction-by-GT covering).
* Recall curves: a ground-truth plane is matched by the predicted plane with IoU > 0.5 (at most one exists, both
  segmentations being partitions); depth error = mean |z_pred - z_gt| over their intersection, normal error = angle
  between the normals. Per-pixel recall = recalled intersection pixels / GT planar pixels, averaged over frames;
  per-plane recall = recalled planes / GT planes over the whole set. Thresholds use ``<=``.
* Plane parameter errors: Hungarian matching on the L1 distance of ``p = n / d``, then the mean normal angle (deg)
  and mean offset error (mm) of the matched planes per frame, averaged over frames.
* Depth agreement (scene depth and single-view planar depth against sensor depth, not from the papers): on the
  ground-truth pixels with depth > 0, coverage = share with a predicted depth (> 0); delta1 = share whose
  prediction is within a factor 1.25 (``max(z / z_gt, z_gt / z) < 1.25``, the depth-estimation convention) with
  uncovered pixels counted as failures; ``delta1_covered`` the same share among covered pixels only; AbsRel =
  mean ``|z - z_gt| / z_gt`` over covered pixels. Over several views each figure is the mean of the per-view
  figures (views where it is undefined left out), so every view counts alike whatever its valid area.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from seqplanes import geometry as g
from seqplanes.types import FramePlanes

TRANSLATION_THRESHOLDS_M = (1.0, 0.5, 0.2)
ROTATION_THRESHOLDS_DEG = (30.0, 15.0, 10.0)
FAILED_ROTATION_DEG = 180.0
# (JSON key, offset threshold beta in m, normal threshold alpha in degrees), as the paper's AP table
AP_SETTINGS = (("1m_30deg", 1.0, 30.0), ("0.5m_15deg", 0.5, 15.0), ("0.2m_5deg", 0.2, 5.0))
AP_COLUMNS = ("all", "no_offset", "no_normal")
MASK_IOU_THRESHOLD = 0.5
DEPTH_DELTA1_RATIO = 1.25
DEPTH_RECALL_THRESHOLDS_M = tuple(round(0.05 * i, 2) for i in range(1, 13))  # 0.05 .. 0.60
NORMAL_RECALL_THRESHOLDS_DEG = tuple(2.5 * i for i in range(1, 13))  # 2.5 .. 30


# --------------------------------------------------------------------------------------------------
# Ground truth of one frame
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameGT:
    """Ground-truth planes of one frame, in its camera frame, at the evaluation resolution."""

    segmentation: np.ndarray  # [H, W] int: GT plane index m per pixel, -1 = not a plane
    normals: np.ndarray  # [M, 3] unit normals (n . X = d, d > 0)
    offsets: np.ndarray  # [M] distances d > 0
    depth: np.ndarray  # [H, W] z-depth in metres, 0 = invalid
    K: np.ndarray  # [3, 3]

    def __post_init__(self):
        M = len(self.offsets)
        if self.normals.shape != (M, 3):
            raise ValueError(f"FrameGT normals must be [M, 3] with M = {M}, got {self.normals.shape}")
        if self.segmentation.shape != self.depth.shape:
            raise ValueError(f"FrameGT segmentation {self.segmentation.shape} and depth {self.depth.shape} differ")
        if self.segmentation.max(initial=-1) >= M:
            raise ValueError(f"FrameGT segmentation holds index {self.segmentation.max()} but only {M} planes")

    @property
    def num_planes(self) -> int:
        return int(len(self.offsets))

    @property
    def params(self) -> np.ndarray:
        """``p = n / d`` ``[M, 3]``."""
        return g.plane_to_param(self.normals, self.offsets)


def planar_depth_map(segmentation: np.ndarray, params: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Per-pixel planar depth ``[H, W]`` of the plane each pixel is labelled with (``p = n / d`` ``[P, 3]``);
    0 off planes and where the ray misses its plane."""
    seg = np.asarray(segmentation)
    H, W = seg.shape
    depth = np.zeros((H, W))
    on = seg >= 0
    if on.any():
        rays = g.pixel_rays(K, H, W)[on]
        dots = np.einsum("mc,mc->m", rays, np.asarray(params, np.float64).reshape(-1, 3)[seg[on]])
        depth[on] = np.where(dots > 1e-12, 1.0 / np.maximum(dots, 1e-12), 0.0)
    return depth


def resample_planes(planes: FramePlanes, K: np.ndarray, height: int, width: int) -> FramePlanes:
    """``planes`` at another resolution: nearest-neighbour labels (pixel centres), planar depth recomputed from the
    plane parameters with ``K`` of the new resolution. Returned unchanged when the size already matches."""
    if planes.segmentation.shape == (height, width):
        return planes
    seg = g.nearest_resize(planes.segmentation, width, height).astype(np.int32)
    return FramePlanes(
        segmentation=seg,
        normals=planes.normals,
        offsets=planes.offsets,
        scores=planes.scores,
        depth=planar_depth_map(seg, planes.params, K).astype(np.float32),
        K=np.asarray(K, np.float64).copy(),
        query_index=planes.query_index,
    )


# --------------------------------------------------------------------------------------------------
# Relative pose
# --------------------------------------------------------------------------------------------------


def relative_pose_errors(pred_a_from_b: np.ndarray, gt_a_from_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (deg) errors ``[n]`` of relative poses ``[n, 4, 4]``."""
    pred = np.asarray(pred_a_from_b, dtype=np.float64)
    gt = np.asarray(gt_a_from_b, dtype=np.float64)
    if pred.shape != gt.shape or pred.shape[-2:] != (4, 4):
        raise ValueError(f"relative_pose_errors needs two [n, 4, 4] arrays, got {pred.shape} and {gt.shape}")
    t_err = np.linalg.norm(pred[..., :3, 3] - gt[..., :3, 3], axis=-1)
    r_err = g.rotation_error_deg(pred[..., :3, :3], gt[..., :3, :3])
    return np.atleast_1d(t_err), np.atleast_1d(r_err)


def _error_summary(errors: np.ndarray, thresholds, unit: str, fill: float | None) -> dict:
    e = np.asarray(errors, dtype=np.float64).ravel()
    if e.size == 0:
        raise ValueError("error statistics need at least one error")
    failed = ~np.isfinite(e)
    if failed.any() and fill is None:
        raise ValueError(f"{int(failed.sum())} errors are not finite and no failure value is defined for {unit}")
    # failures miss every threshold; in the median / mean they count as the worst value
    filled = np.where(failed, fill if fill is not None else 0.0, e)
    out = {f"median_{unit}": float(np.median(filled)), f"mean_{unit}": float(np.mean(filled))}
    for t in thresholds:
        out[f"le_{t:g}{unit}"] = float(np.mean(np.where(failed, False, e <= t)))
    return out


def translation_stats(errors_m: np.ndarray) -> dict:
    """``{"median_m", "mean_m", "le_1m", "le_0.5m", "le_0.2m"}`` of translation errors (shares in [0, 1])."""
    return _error_summary(errors_m, TRANSLATION_THRESHOLDS_M, "m", None)


def rotation_stats(errors_deg: np.ndarray) -> dict:
    """``{"median_deg", "mean_deg", "le_30deg", "le_15deg", "le_10deg"}`` of rotation errors.

    ``inf`` / ``nan`` entries are failures: they miss every threshold and count as 180 degrees in the median and mean.
    """
    return _error_summary(errors_deg, ROTATION_THRESHOLDS_DEG, "deg", FAILED_ROTATION_DEG)


# --------------------------------------------------------------------------------------------------
# Masks: contingency tables and IoU
# --------------------------------------------------------------------------------------------------


def contingency_table(pred_seg: np.ndarray, num_pred: int, gt_seg: np.ndarray, num_gt: int) -> np.ndarray:
    """Pixel counts ``[P + 1, M + 1]`` of (predicted label, GT label); row / column 0 is label -1 (no plane)."""
    pred_seg = np.asarray(pred_seg)
    gt_seg = np.asarray(gt_seg)
    if pred_seg.shape != gt_seg.shape:
        raise ValueError(f"predicted segmentation {pred_seg.shape} and GT segmentation {gt_seg.shape} differ in shape")
    p = pred_seg.ravel().astype(np.int64) + 1
    q = gt_seg.ravel().astype(np.int64) + 1
    if p.size and (p.min() < 0 or p.max() > num_pred or q.min() < 0 or q.max() > num_gt):
        raise ValueError(f"segmentation labels outside -1..{num_pred - 1} (pred) or -1..{num_gt - 1} (GT)")
    return np.bincount(p * (num_gt + 1) + q, minlength=(num_pred + 1) * (num_gt + 1)).reshape(num_pred + 1, num_gt + 1)


def iou_from_contingency(table: np.ndarray) -> np.ndarray:
    """Mask IoU ``[P, M]`` of every predicted plane with every GT plane from a contingency table."""
    inter = table[1:, 1:].astype(np.float64)
    area_pred = table[1:, :].sum(1).astype(np.float64)
    area_gt = table[:, 1:].sum(0).astype(np.float64)
    union = area_pred[:, None] + area_gt[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def mask_iou(pred_seg: np.ndarray, num_pred: int, gt_seg: np.ndarray, num_gt: int) -> np.ndarray:
    """IoU ``[P, M]`` between the planes of two label maps ``[H, W]`` (-1 = no plane)."""
    return iou_from_contingency(contingency_table(pred_seg, num_pred, gt_seg, num_gt))


# --------------------------------------------------------------------------------------------------
# Segmentation: VI, RI, SC inside the GT planar region
# --------------------------------------------------------------------------------------------------


def segmentation_scores(pred_seg: np.ndarray, gt_seg: np.ndarray) -> tuple[float, float, float] | None:
    """(VI in bits, RI, SC) of one frame inside the GT planar region; ``None`` if the frame has no GT plane pixel.

    Labels are any integers with -1 = no plane; inside the region, predicted non-plane pixels form one segment.
    """
    pred_seg = np.asarray(pred_seg)
    gt_seg = np.asarray(gt_seg)
    if pred_seg.shape != gt_seg.shape:
        raise ValueError(f"predicted segmentation {pred_seg.shape} and GT segmentation {gt_seg.shape} differ in shape")
    region = gt_seg >= 0
    if not region.any():
        return None
    # relabel to 0..U-1 on the region; every row and column of the table is then non-empty
    _, p = np.unique(pred_seg[region], return_inverse=True)
    _, q = np.unique(gt_seg[region], return_inverse=True)
    nq = int(q.max()) + 1
    table = np.bincount(p * nq + q, minlength=(int(p.max()) + 1) * nq).reshape(-1, nq).astype(np.float64)
    N = table.sum()
    a = table.sum(1)  # predicted segment sizes
    b = table.sum(0)  # GT segment sizes
    # Rand index: share of pixel pairs on which the two partitions agree
    pairs = N * (N - 1) / 2.0
    disagree = (np.square(a).sum() + np.square(b).sum()) / 2.0 - np.square(table).sum()
    ri = 1.0 - disagree / pairs if pairs > 0 else 1.0
    # variation of information H(P) + H(G) - 2 I(P; G), base 2
    joint = table / N
    pa, pb = a / N, b / N
    h_a = -np.sum(pa * np.log2(pa))
    h_b = -np.sum(pb * np.log2(pb))
    nz = joint > 0
    mi = np.sum(joint[nz] * np.log2(joint[nz] / np.outer(pa, pb)[nz]))
    vi = max(float(h_a + h_b - 2.0 * mi), 0.0)
    # symmetric segmentation covering
    iou = table / (a[:, None] + b[None, :] - table)
    sc = 0.5 * ((iou.max(0) * b).sum() + (iou.max(1) * a).sum()) / N
    return vi, float(ri), float(sc)


# --------------------------------------------------------------------------------------------------
# Single-view plane recall (depth and normal) and best-match parameter errors
# --------------------------------------------------------------------------------------------------


@dataclass
class RecallCounts:
    """Recall accumulators over frames; per-pixel recall is averaged per frame, per-plane recall pooled."""

    depth_thresholds: np.ndarray
    normal_thresholds: np.ndarray
    pixel_depth_sum: np.ndarray  # [T] sum over frames of the per-frame per-pixel recall
    pixel_normal_sum: np.ndarray
    plane_depth_hits: np.ndarray  # [T] recalled GT planes
    plane_normal_hits: np.ndarray
    num_frames: int = 0
    num_gt_planes: int = 0

    @classmethod
    def empty(cls, depth_thresholds=DEPTH_RECALL_THRESHOLDS_M, normal_thresholds=NORMAL_RECALL_THRESHOLDS_DEG):
        dt = np.asarray(depth_thresholds, dtype=np.float64)
        nt = np.asarray(normal_thresholds, dtype=np.float64)
        return cls(dt, nt, np.zeros(len(dt)), np.zeros(len(nt)), np.zeros(len(dt)), np.zeros(len(nt)))

    def add_frame(self, pred: FramePlanes, gt: FrameGT) -> None:
        """Accumulate one frame (prediction at the GT resolution); frames without GT planes are skipped."""
        if pred.segmentation.shape != gt.segmentation.shape:
            raise ValueError(f"prediction {pred.segmentation.shape} and GT {gt.segmentation.shape} differ in shape")
        M = gt.num_planes
        gt_pixels = int((gt.segmentation >= 0).sum())
        if M == 0 or gt_pixels == 0:
            return
        table = contingency_table(pred.segmentation, pred.num_planes, gt.segmentation, M)
        iou = iou_from_contingency(table)  # [P, M]
        inter = table[1:, 1:]
        depth_err = np.full(M, np.inf)
        normal_err = np.full(M, np.inf)
        pix = np.zeros(M)
        if pred.num_planes:
            best = iou.argmax(0)
            matched = iou[best, np.arange(M)] > MASK_IOU_THRESHOLD
            diff = np.abs(np.asarray(pred.depth, np.float64) - np.asarray(gt.depth, np.float64))
            for m in np.flatnonzero(matched):
                k = best[m]
                both = (pred.segmentation == k) & (gt.segmentation == m)
                depth_err[m] = diff[both].mean()
                cos = np.clip(np.dot(pred.normals[k], gt.normals[m]), -1.0, 1.0)
                normal_err[m] = np.degrees(np.arccos(cos))
                pix[m] = inter[k, m]
        d_hit = depth_err[None, :] <= self.depth_thresholds[:, None]  # [T, M]
        n_hit = normal_err[None, :] <= self.normal_thresholds[:, None]
        self.pixel_depth_sum += (d_hit * pix).sum(1) / gt_pixels
        self.pixel_normal_sum += (n_hit * pix).sum(1) / gt_pixels
        self.plane_depth_hits += d_hit.sum(1)
        self.plane_normal_hits += n_hit.sum(1)
        self.num_frames += 1
        self.num_gt_planes += M

    def curves(self) -> dict:
        """Recall curves as fractions: thresholds and per-pixel / per-plane depth and normal recall."""
        f = max(self.num_frames, 1)
        m = max(self.num_gt_planes, 1)
        return {
            "depth_thresholds_m": self.depth_thresholds.tolist(),
            "per_pixel_depth": (self.pixel_depth_sum / f).tolist(),
            "per_plane_depth": (self.plane_depth_hits / m).tolist(),
            "normal_thresholds_deg": self.normal_thresholds.tolist(),
            "per_pixel_normal": (self.pixel_normal_sum / f).tolist(),
            "per_plane_normal": (self.plane_normal_hits / m).tolist(),
        }


def best_match_plane_errors(pred_params: np.ndarray, gt_params: np.ndarray) -> tuple[float, float] | None:
    """Mean normal error (deg) and offset error (mm) of planes ``p = n / d`` after Hungarian matching on L1 cost.

    ``pred_params [P, 3]``, ``gt_params [M, 3]``; ``None`` when either side is empty.
    """
    pred = np.asarray(pred_params, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_params, dtype=np.float64).reshape(-1, 3)
    if len(pred) == 0 or len(gt) == 0:
        return None
    cost = np.abs(pred[:, None, :] - gt[None, :, :]).sum(-1)
    rows, cols = linear_sum_assignment(cost)
    n_p, d_p = g.param_to_plane(pred[rows])
    n_g, d_g = g.param_to_plane(gt[cols])
    ang = np.degrees(np.arccos(np.clip((n_p * n_g).sum(-1), -1.0, 1.0)))
    return float(ang.mean()), float(np.abs(d_p - d_g).mean() * 1000.0)


# --------------------------------------------------------------------------------------------------
# Two-view merging and 3D plane AP
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MergedPlanes:
    """Planes of a pair merged in view a's frame; ``members[q] = (k_a, k_b)`` with -1 where a view has none."""

    normals: np.ndarray  # [Q, 3]
    offsets: np.ndarray  # [Q]
    scores: np.ndarray  # [Q]
    members: np.ndarray  # [Q, 2] int


def merge_two_views(
    normals_a: np.ndarray,
    offsets_a: np.ndarray,
    normals_b: np.ndarray,
    offsets_b: np.ndarray,
    cam_a_from_cam_b: np.ndarray,
    matches: np.ndarray,
    scores_a: np.ndarray | None = None,
    scores_b: np.ndarray | None = None,
) -> MergedPlanes:
    """Merge the planes of views a and b in view a's frame (unmatched planes of a, of b, then the matched pairs).

    A match ``(k_a, k_b)`` becomes one plane: the principal direction of the two normals (sign of their sum), the
    mean offset, and the larger score. Scores default to 1.
    """
    n_a = np.asarray(normals_a, np.float64).reshape(-1, 3)
    n_b = np.asarray(normals_b, np.float64).reshape(-1, 3)
    d_a = np.asarray(offsets_a, np.float64).reshape(-1)
    d_b = np.asarray(offsets_b, np.float64).reshape(-1)
    s_a = np.ones(len(d_a)) if scores_a is None else np.asarray(scores_a, np.float64).reshape(-1)
    s_b = np.ones(len(d_b)) if scores_b is None else np.asarray(scores_b, np.float64).reshape(-1)
    matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    if len(n_a) != len(d_a) or len(n_b) != len(d_b) or len(s_a) != len(d_a) or len(s_b) != len(d_b):
        raise ValueError(
            f"merge_two_views: view a has {n_a.shape} normals, {d_a.shape} offsets, {s_a.shape} scores; "
            f"view b has {n_b.shape}, {d_b.shape}, {s_b.shape}"
        )
    if len(matches) and (matches[:, 0].max() >= len(d_a) or matches[:, 1].max() >= len(d_b) or matches.min() < 0):
        raise ValueError(f"matches index planes outside view a ({len(d_a)}) or view b ({len(d_b)})")
    if len(np.unique(matches[:, 0])) != len(matches) or len(np.unique(matches[:, 1])) != len(matches):
        raise ValueError("matches must be one-to-one (a plane appears in at most one match)")
    n_b_in_a, d_b_in_a = g.transform_plane(cam_a_from_cam_b, n_b, d_b)
    free_a = np.setdiff1d(np.arange(len(d_a)), matches[:, 0])
    free_b = np.setdiff1d(np.arange(len(d_b)), matches[:, 1])
    normals = [n_a[free_a], n_b_in_a[free_b]]
    offsets = [d_a[free_a], d_b_in_a[free_b]]
    scores = [s_a[free_a], s_b[free_b]]
    members = [np.stack([free_a, -np.ones_like(free_a)], 1), np.stack([-np.ones_like(free_b), free_b], 1)]
    if len(matches):
        pair_n = np.stack([n_a[matches[:, 0]], n_b_in_a[matches[:, 1]]], 1)  # [C, 2, 3]
        scatter = np.einsum("cki,ckj->cij", pair_n, pair_n)
        _, vecs = np.linalg.eigh(scatter)
        avg = vecs[..., -1]  # eigenvector of the largest eigenvalue
        sign = np.where(np.einsum("ci,cki->c", avg, pair_n) < 0, -1.0, 1.0)
        normals.append(avg * sign[:, None])
        offsets.append(0.5 * (d_a[matches[:, 0]] + d_b_in_a[matches[:, 1]]))
        scores.append(np.maximum(s_a[matches[:, 0]], s_b[matches[:, 1]]))
        members.append(matches)
    return MergedPlanes(
        np.concatenate(normals).reshape(-1, 3),
        np.concatenate(offsets),
        np.concatenate(scores),
        np.concatenate(members).reshape(-1, 2).astype(np.int64),
    )


def merged_mask_iou(pred: MergedPlanes, gt: MergedPlanes, iou_a: np.ndarray, iou_b: np.ndarray) -> np.ndarray:
    """IoU ``[Q_pred, Q_gt]`` of merged entries: mean per-view IoU over views where both have a member, else 0.

    ``iou_a [P_a, M_a]`` and ``iou_b [P_b, M_b]`` are the per-view IoUs of predicted with GT planes.
    """
    total = np.zeros((len(pred.offsets), len(gt.offsets)))
    count = np.zeros_like(total)
    for view, iou in ((0, iou_a), (1, iou_b)):
        kp = pred.members[:, view]
        kg = gt.members[:, view]
        if iou.size == 0:  # no predicted or no GT plane in this view: no entry can overlap there
            continue
        both = (kp[:, None] >= 0) & (kg[None, :] >= 0)
        vals = iou[np.clip(kp, 0, None)[:, None], np.clip(kg, 0, None)[None, :]]
        total += np.where(both, vals, 0.0)
        count += both
    return np.divide(total, count, out=np.zeros_like(total), where=count > 0)


@dataclass(frozen=True)
class PairDetections:
    """Per-pair AP input: the scores of the merged predictions and, per (setting, column), their TP flags."""

    scores: np.ndarray  # [Q]
    tp: dict  # (setting key, column) -> [Q] bool, in the order of ``scores``
    num_gt: int


def ap_detections(pred: MergedPlanes, gt: MergedPlanes, iou: np.ndarray) -> PairDetections:
    """Label each merged prediction TP / FP for every AP setting and column (see the module docstring)."""
    Q, G = len(pred.offsets), len(gt.offsets)
    if iou.shape != (Q, G):
        raise ValueError(f"merged IoU must be [{Q}, {G}], got {iou.shape}")
    cos = np.abs(pred.normals @ gt.normals.T) if Q and G else np.zeros((Q, G))
    normal_err = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    offset_err = np.abs(pred.offsets[:, None] - gt.offsets[None, :])
    order = np.argsort(-pred.scores, kind="stable")
    tp = {}
    for key, beta, alpha in AP_SETTINGS:
        for col in AP_COLUMNS:
            ok = iou >= MASK_IOU_THRESHOLD
            if col != "no_normal":
                ok &= normal_err <= alpha
            if col != "no_offset":
                ok &= offset_err <= beta
            flags = np.zeros(Q, dtype=bool)
            taken = np.zeros(G, dtype=bool)
            for q in order:
                if not ok[q].any():
                    continue
                m = int(np.argmax(np.where(ok[q], iou[q], -1.0)))
                if not taken[m]:
                    taken[m] = True
                    flags[q] = True
            tp[(key, col)] = flags
    return PairDetections(pred.scores.copy(), tp, G)


def voc_average_precision(scores: np.ndarray, is_tp: np.ndarray, num_gt: int) -> float:
    """VOC all-point AP in percent of detections ``scores [D]``, ``is_tp [D]`` ranked over the whole set.

    Precision is made monotone from the right and integrated over every recall step; 0 when ``num_gt`` is 0.
    """
    scores = np.asarray(scores, dtype=np.float64).ravel()
    is_tp = np.asarray(is_tp, dtype=bool).ravel()
    if scores.shape != is_tp.shape:
        raise ValueError(f"scores {scores.shape} and TP flags {is_tp.shape} differ in shape")
    if num_gt <= 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    tp = np.cumsum(is_tp[order])
    fp = np.cumsum(~is_tp[order])
    rec = np.concatenate([[0.0], tp / num_gt, [1.0]])
    prec = np.concatenate([[0.0], tp / np.maximum(tp + fp, 1), [0.0]])
    prec = np.maximum.accumulate(prec[::-1])[::-1]
    step = np.flatnonzero(rec[1:] != rec[:-1]) + 1
    return float(100.0 * np.sum((rec[step] - rec[step - 1]) * prec[step]))


def plane_ap(detections: list[PairDetections]) -> dict:
    """``{setting: {column: AP percent}}`` over all pairs (ranking over the whole test set)."""
    num_gt = sum(d.num_gt for d in detections)
    scores = np.concatenate([d.scores for d in detections]) if detections else np.zeros(0)
    out = {}
    for key, _, _ in AP_SETTINGS:
        out[key] = {}
        for col in AP_COLUMNS:
            flags = np.concatenate([d.tp[(key, col)] for d in detections]) if detections else np.zeros(0, bool)
            out[key][col] = voc_average_precision(scores, flags, num_gt)
    return out


# --------------------------------------------------------------------------------------------------
# Plane correspondence
# --------------------------------------------------------------------------------------------------


def correspondence_counts(
    matches: np.ndarray, iou_a: np.ndarray, iou_b: np.ndarray, gt_corr: np.ndarray
) -> tuple[int, int, int]:
    """(correct, predicted, ground-truth) match counts of one pair.

    ``matches [C, 2]`` predicted (k_a, k_b); ``iou_a [P_a, M_a]``, ``iou_b [P_b, M_b]``; ``gt_corr [C_gt, 2]``
    corresponding GT plane indices (m_a, m_b).
    """
    matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    gt_corr = np.asarray(gt_corr, dtype=np.int64).reshape(-1, 2)
    gt_set = {(int(a), int(b)) for a, b in gt_corr}
    correct = 0
    if len(matches) and iou_a.shape[1] and iou_b.shape[1]:
        best_a, best_b = iou_a.argmax(1), iou_b.argmax(1)
        for ka, kb in matches:
            ma, mb = int(best_a[ka]), int(best_b[kb])
            if iou_a[ka, ma] >= MASK_IOU_THRESHOLD and iou_b[kb, mb] >= MASK_IOU_THRESHOLD and (ma, mb) in gt_set:
                correct += 1
    return correct, len(matches), len(gt_set)


def correspondence_scores(correct: int, predicted: int, ground_truth: int) -> dict:
    """``{"precision", "recall", "f_score", "tp"}`` from counts summed over the set (0 where undefined)."""
    p = correct / predicted if predicted else 0.0
    r = correct / ground_truth if ground_truth else 0.0
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return {"precision": float(p), "recall": float(r), "f_score": float(f), "tp": int(correct)}


# --------------------------------------------------------------------------------------------------
# Depth agreement (scene depth, single-view planar depth against sensor depth)
# --------------------------------------------------------------------------------------------------


def _ratio(num: int | float, den: int) -> float | None:
    return float(num) / den if den else None


@dataclass(frozen=True)
class DepthScores:
    """Agreement of a predicted depth map with ground truth on one view, kept as counts (module docstring)."""

    valid: int  # ground-truth pixels with depth > 0
    covered: int  # of those, pixels with a predicted depth > 0
    within: int  # of the covered ones, pixels within a factor DEPTH_DELTA1_RATIO of the ground truth
    abs_rel_sum: float  # sum of |z - z_gt| / z_gt over the covered pixels

    @property
    def coverage(self) -> float | None:
        return _ratio(self.covered, self.valid)

    @property
    def delta1(self) -> float | None:
        """Share of valid pixels within 1.25 of the ground truth, uncovered pixels failing."""
        return _ratio(self.within, self.valid)

    @property
    def delta1_covered(self) -> float | None:
        """Share of covered pixels within 1.25 of the ground truth."""
        return _ratio(self.within, self.covered)

    @property
    def abs_rel(self) -> float | None:
        return _ratio(self.abs_rel_sum, self.covered)

    def as_dict(self) -> dict:
        return {"coverage": self.coverage, "delta1": self.delta1, "delta1_covered": self.delta1_covered,
                "abs_rel": self.abs_rel, "valid_px": self.valid, "covered_px": self.covered}


def _depth_pair(pred_depth: np.ndarray, gt_depth: np.ndarray, who: str):
    """``(pred, gt, valid, covered)``: the two ``[H, W]`` maps as float64 and the masks of valid ground truth and
    of the valid pixels a prediction covers."""
    pred = np.asarray(pred_depth, dtype=np.float64)
    gt = np.asarray(gt_depth, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 2:
        raise ValueError(f"{who} needs two [H, W] maps of one size, got {pred.shape} and {gt.shape}")
    valid = np.isfinite(gt) & (gt > 0)
    return pred, gt, valid, valid & np.isfinite(pred) & (pred > 0)


def depth_scores(pred_depth: np.ndarray, gt_depth: np.ndarray, ratio: float = DEPTH_DELTA1_RATIO) -> DepthScores:
    """:class:`DepthScores` of ``pred_depth [H, W]`` against ``gt_depth [H, W]`` (z-depth, same units, 0 = none)."""
    pred, gt, valid, covered = _depth_pair(pred_depth, gt_depth, "depth_scores")
    z, z_gt = pred[covered], gt[covered]
    within = np.maximum(z / z_gt, z_gt / z) < ratio
    return DepthScores(valid=int(valid.sum()), covered=int(covered.sum()), within=int(within.sum()),
                       abs_rel_sum=float((np.abs(z - z_gt) / z_gt).sum()))


@dataclass(frozen=True)
class DepthSummary:
    """Means over views of the per-view :class:`DepthScores` figures (``None`` where no view defines one)."""

    views: int
    coverage: float | None
    delta1: float | None
    delta1_covered: float | None
    abs_rel: float | None

    def as_dict(self) -> dict:
        return {"views": self.views, "coverage": self.coverage, "delta1": self.delta1,
                "delta1_covered": self.delta1_covered, "abs_rel": self.abs_rel}


@dataclass(frozen=True)
class DepthScale:
    """A view's predicted depth against ground truth up to one factor, on the covered pixels: how much of the
    disagreement is the scale of the view and how much its shape."""

    ratio: float  # median of z_gt / z: the factor that best aligns the prediction (> 1: predicted too near)
    gt_median_m: float  # median ground-truth depth of the covered pixels
    pred_median_m: float  # median predicted depth of the same pixels
    within_scaled: int  # covered pixels within DEPTH_DELTA1_RATIO of the ground truth once scaled by ``ratio``
    covered: int

    @property
    def delta1_scaled(self) -> float:
        return self.within_scaled / self.covered

    def as_dict(self) -> dict:
        return {"scale_ratio": self.ratio, "gt_median_m": self.gt_median_m, "pred_median_m": self.pred_median_m,
                "delta1_scaled": self.delta1_scaled}


def depth_scale(pred_depth: np.ndarray, gt_depth: np.ndarray, ratio: float = DEPTH_DELTA1_RATIO) -> DepthScale | None:
    """:class:`DepthScale` of ``pred_depth`` against ``gt_depth`` (as :func:`depth_scores`); ``None`` when the
    prediction covers no valid pixel."""
    pred, gt, _, covered = _depth_pair(pred_depth, gt_depth, "depth_scale")
    if not covered.any():
        return None
    z, z_gt = pred[covered], gt[covered]
    s = float(np.median(z_gt / z))
    within = np.maximum(s * z / z_gt, z_gt / (s * z)) < ratio
    return DepthScale(ratio=s, gt_median_m=float(np.median(z_gt)), pred_median_m=float(np.median(z)),
                      within_scaled=int(within.sum()), covered=int(covered.sum()))


@dataclass(frozen=True)
class ScaleSummary:
    """:class:`DepthScale` over views: the spread of the per-view factor, delta1 once each view is scaled (mean over
    views), and ``depth_slope``, the least-squares slope of log predicted against log true median depth across
    views (1: the prediction follows how far each view looks; 0: one depth whatever the view; ``None`` with fewer
    than 3 views or no spread in the true depth)."""

    views: int
    ratio_median: float | None
    ratio_p25: float | None
    ratio_p75: float | None
    delta1_scaled: float | None
    depth_slope: float | None

    def as_dict(self) -> dict:
        return asdict(self)


def summarize_scale(scales) -> ScaleSummary:
    """:class:`ScaleSummary` of per-view :class:`DepthScale` values (``None`` entries are views without a covered
    pixel and are left out)."""
    s = [x for x in scales if x is not None]
    if not s:
        return ScaleSummary(0, None, None, None, None, None)
    r = np.array([x.ratio for x in s])
    gt, pred = np.log([x.gt_median_m for x in s]), np.log([x.pred_median_m for x in s])
    slope = None
    if len(s) >= 3 and np.ptp(gt) > 1e-6:
        slope = float(np.polyfit(gt, pred, 1)[0])
    return ScaleSummary(views=len(s), ratio_median=float(np.median(r)), ratio_p25=float(np.percentile(r, 25)),
                        ratio_p75=float(np.percentile(r, 75)),
                        delta1_scaled=float(np.mean([x.delta1_scaled for x in s])), depth_slope=slope)


def summarize_depth(scores) -> DepthSummary:
    """:class:`DepthSummary` of a sequence of :class:`DepthScores` (one per view)."""
    scores = list(scores)

    def mean(key: str) -> float | None:
        values = [v for v in (getattr(s, key) for s in scores) if v is not None]
        return float(np.mean(values)) if values else None

    return DepthSummary(views=len(scores), coverage=mean("coverage"), delta1=mean("delta1"),
                        delta1_covered=mean("delta1_covered"), abs_rel=mean("abs_rel"))
