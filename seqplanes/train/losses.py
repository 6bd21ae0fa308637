"""Training losses of PlaneRecTR++: matched per-query plane losses over every decoder layer, and the pose loss.

Weights follow REFERENCE.md "Training"; every function returns named, already weighted terms whose sum is the
total, so a metrics log shows exactly what the optimiser sees.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch
import torch.nn.functional as F

from seqplanes import validate
from seqplanes.geometry import (
    invert_torch,
    planar_depth_from_rays_torch,
    pose_from_rt_torch,
    quat_to_matrix_torch,
    se3_log_torch,
)
from seqplanes.train.matcher import (
    NO_OBJECT,
    FrameTarget,
    HungarianMatcher,
    MatchCosts,
    TargetBatch,
    point_sample,
    prepare_targets,
    uncertain_points,
)

MONO_TERMS = ("cls", "mask_bce", "mask_dice", "param_l1", "param_cos", "depth_planar", "depth_plane")


@dataclass(frozen=True)
class LossConfig:
    """Loss weights and sampling sizes. Defaults are the paper's (REFERENCE.md "Training")."""

    w_class: float = 2.0
    no_object_weight: float = 0.1
    w_bce: float = 5.0
    w_dice: float = 5.0
    w_param_l1: float = 1.0
    w_param_cos: float = 5.0
    w_depth_planar: float = 2.0  # planar depth from p and K vs ground-truth depth inside the mask
    w_depth_plane: float = 2.0  # the plane-level depth head vs ground-truth depth inside the mask
    w_pose_t: float = 5.0
    w_pose_r: float = 15.0
    w_corr: float = 0.0  # auxiliary correspondence loss on C (not in the paper: 0 keeps pose-only supervision)
    mono_weight_in_pairs: float = 0.1  # phase 2 scales the monocular losses by this
    deep_supervision: bool = True  # also supervise every earlier decoder layer (``aux``)
    num_points: int = 12544  # importance-sampled mask points per matched mask (Mask2Former's 112 x 112),
    # capped at the number of cells of the predicted mask (H/4 x W/4)
    oversample: float = 3.0
    importance: float = 0.75
    num_depth_points: int = 1024  # depth pixels sampled inside each plane target's mask
    max_depth: float = 20.0  # planar depth cap (metres) where a predicted plane misses a ray
    match: MatchCosts = field(default_factory=MatchCosts)

    def __post_init__(self):
        flags = {"w_corr": "`w_corr`", "mono_weight_in_pairs": "`mono_weight_in_pairs`"}
        for f in fields(self):
            value = getattr(self, f.name)
            name = flags.get(f.name, f"loss {f.name}")
            if f.name in ("deep_supervision", "match"):
                continue
            if f.name in ("num_points", "num_depth_points"):
                validate.integer(value, name, low=1)
            elif f.name == "importance":
                validate.number(value, name, low=0.0, high=1.0)
            elif f.name in ("oversample", "max_depth"):
                validate.number(value, name, low=0.0, low_open=True)
            else:
                validate.number(value, name, low=0.0)


# --------------------------------------------------------------------------------------------------
# monocular losses of every decoder layer at once
# --------------------------------------------------------------------------------------------------


def stack_layers(layers: list[dict]) -> dict[str, torch.Tensor]:
    """The prediction keys of ``L`` decoder layers stacked into ``[L, B, N, ...]`` tensors (with gradient)."""
    keys = ("logits", "params", "mask_logits", "depth_maps")
    return {k: torch.stack([layer[k] for layer in layers]) for k in keys if k in layers[0]}


def _per_layer_sum(values: torch.Tensor, layer: torch.Tensor, L: int) -> torch.Tensor:
    """``[L]`` sums of per-row ``values [R]`` by their ``layer [R]`` index."""
    return values.new_zeros(L).index_add_(0, layer, values)


def stacked_layer_losses(
    pred: dict,
    targets: TargetBatch,
    indices: list[list[tuple[torch.Tensor, torch.Tensor]]],
    config: LossConfig,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """Weighted monocular terms (keys :data:`MONO_TERMS`) summed over ``L`` stacked decoder layers.

    Each layer's terms are normalised as on their own (per-layer number of matched masks and planes) and then
    summed, as in Mask2Former's deep supervision; random mask points are drawn layer after layer.

    Args:
        pred: ``logits [L, B, N, 3]``, ``params [L, B, N, 3]``, ``mask_logits [L, B, N, h, w]``,
            ``depth_maps [L, B, N, h', w']`` (:func:`stack_layers`).
        targets: the B frames' prepared targets.
        indices: ``[L][B]`` matches ``(query_index, target_index)`` from ``HungarianMatcher.match_layers``.
    """
    logits, params = pred["logits"], pred["params"]
    mask_logits, depth_maps = pred["mask_logits"], pred["depth_maps"]
    L, B, N, _ = logits.shape
    if len(indices) != L or any(len(row) != B for row in indices) or targets.num_frames != B:
        raise ValueError(f"losses: {L} layers x {B} frames of predictions, {targets.num_frames} targets and "
                         f"indices for {[len(r) for r in indices]} frames per layer")
    zero = logits.sum() * 0.0  # keeps the graph connected when a batch has no targets
    rows = _matched_rows(indices, targets, logits.device)
    cls = _class_loss(logits, rows, targets, config)
    if not rows.count:
        terms = dict.fromkeys(MONO_TERMS, zero)
        terms["cls"] = config.w_class * cls
        return terms
    if rows.count % L:
        raise ValueError("losses: every layer must match the same number of queries")
    bce, dice = _mask_losses(mask_logits, rows, targets, config, generator, L)
    l1, cos, d_planar, d_plane = _plane_losses(params, depth_maps, rows, targets, config, L, zero)
    return {
        "cls": config.w_class * cls,
        "mask_bce": config.w_bce * bce,
        "mask_dice": config.w_dice * dice,
        "param_l1": config.w_param_l1 * l1,
        "param_cos": config.w_param_cos * cos,
        "depth_planar": config.w_depth_planar * d_planar,
        "depth_plane": config.w_depth_plane * d_plane,
    }


@dataclass(frozen=True)
class _MatchedRows:
    """The matched (query, target) rows of all layers and frames, layer-major, then frame, then query (the order of
    the per-layer code, so random draws line up): each row's ``layer``, ``frame``, ``query`` and ``target`` (an index
    into the batch's concatenated targets), ``[R]`` long tensors on the predictions' device."""

    layer: torch.Tensor
    frame: torch.Tensor
    query: torch.Tensor
    target: torch.Tensor

    @property
    def count(self) -> int:
        return len(self.layer)


def _matched_rows(indices: list[list[tuple[torch.Tensor, torch.Tensor]]], targets: TargetBatch,
                  dev: torch.device) -> _MatchedRows:
    lidx, bidx, qidx, gidx = [], [], [], []
    for layer, row in enumerate(indices):
        for b, (q, k) in enumerate(row):
            if len(q):
                lidx.append(torch.full((len(q),), layer, dtype=torch.long))
                bidx.append(torch.full((len(q),), b, dtype=torch.long))
                qidx.append(q.long().cpu())
                gidx.append(k.long().cpu() + int(targets.offsets[b]))
    if not lidx:
        empty = torch.zeros(0, dtype=torch.long, device=dev)
        return _MatchedRows(empty, empty, empty, empty)
    return _MatchedRows(*(torch.cat(v).to(dev) for v in (lidx, bidx, qidx, gidx)))


def _class_loss(logits: torch.Tensor, rows: _MatchedRows, targets: TargetBatch, config: LossConfig) -> torch.Tensor:
    """Matched queries take their target's label, all others no-object; a weighted mean per layer, summed."""
    L, B, N, _ = logits.shape
    dev = logits.device
    tgt_cls = torch.full((L, B, N), NO_OBJECT, dtype=torch.long, device=dev)
    if rows.count:
        tgt_cls[rows.layer, rows.frame, rows.query] = targets.labels_cat[rows.target].to(dev)
    weight = torch.ones(3, dtype=torch.float32, device=dev)
    weight[NO_OBJECT] = config.no_object_weight
    nll = F.cross_entropy(logits.reshape(L * B * N, 3).float(), tgt_cls.reshape(-1), weight=weight,
                          reduction="none").view(L, B * N)
    return (nll.sum(1) / weight[tgt_cls.view(L, B * N)].sum(1)).sum()


def _mask_losses(mask_logits: torch.Tensor, rows: _MatchedRows, targets: TargetBatch, config: LossConfig,
                 generator: torch.Generator | None, L: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(bce, dice)`` on importance-sampled points of the matched predictions, the ground truth sampled at the same
    points, normalised by the number of matched masks per layer."""
    lidx, gidx = rows.layer, rows.target
    num_masks = max(rows.count // L, 1)
    src = mask_logits[lidx, rows.frame, rows.query]  # [R, h, w]
    # no more points than the prediction has cells: at low training resolutions more would only cost time
    num_points = min(config.num_points, src.shape[-2] * src.shape[-1])
    pts = uncertain_points(src, num_points, config.oversample, config.importance, generator, groups=L)
    src_pts = point_sample(src[:, None].float(), pts)[:, 0]
    with torch.no_grad():
        # ground truth in one grid_sample: row r reads its target's map at slot (target, layer), which is unique
        # (a target is matched at most once per layer); empty slots sample outside the image
        G, P = targets.masks_cat.shape[0], pts.shape[1]
        slot = gidx * L + lidx
        grid = pts.new_full((G * L, P, 2), -1.0)
        grid[slot] = pts
        tgt_pts = point_sample(targets.masks_cat[:, None].to(src_pts.dtype), grid.view(G, L * P, 2))
        tgt_pts = tgt_pts.view(G * L, P)[slot]
    bce = F.binary_cross_entropy_with_logits(src_pts, tgt_pts, reduction="none").mean(1).sum() / num_masks
    x = src_pts.sigmoid()
    dice = (1.0 - (2.0 * (x * tgt_pts).sum(1) + 1.0) / (x.sum(1) + tgt_pts.sum(1) + 1.0)).sum() / num_masks
    return bce, dice


def _plane_losses(params: torch.Tensor, depth_maps: torch.Tensor, rows: _MatchedRows, targets: TargetBatch,
                  config: LossConfig, L: int, zero: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``(param_l1, param_cos, depth_planar, depth_plane)`` on plane targets only, each layer normalised by its own
    number of planes (``zero`` for a batch without planes or without depth)."""
    l1 = cos = d_planar = d_plane = zero
    plane = targets.plane_cat[rows.target]
    if not bool(plane.any()):
        return l1, cos, d_planar, d_plane
    lp, bp, qp, gp = rows.layer[plane], rows.frame[plane], rows.query[plane], rows.target[plane]
    n_planes = torch.bincount(lp, minlength=L).clamp_min(1).to(torch.float32)
    p_pred, p_gt = params[lp, bp, qp].float(), targets.params_cat[gp]
    l1 = (_per_layer_sum((p_pred - p_gt).abs().sum(1), lp, L) / n_planes).sum()
    cos = (_per_layer_sum(1.0 - F.cosine_similarity(p_pred, p_gt, dim=-1, eps=1e-8), lp, L) / n_planes).sum()
    ok = targets.depth_ok_cat[gp]
    if bool(ok.any()):
        ld, gd = lp[ok], gp[ok]
        u, v, gt = targets.depth_u_cat[gd], targets.depth_v_cat[gd], targets.depth_gt_cat[gd]  # [m, P]
        # each matched query against its own target's pixels: a batch of m single-plane frames
        z = planar_depth_from_rays_torch(p_pred[ok][:, None], targets.depth_rays_cat[gd], 1.0 / config.max_depth)
        d_planar = (_per_layer_sum((z[:, 0] - gt).abs().mean(1), ld, L) / n_planes).sum()
        H, W = targets.masks_cat.shape[-2:]
        coords = torch.stack([(u.float() + 0.5) / W, (v.float() + 0.5) / H], -1)  # [m, P, 2]
        dm = point_sample(depth_maps[ld, bp[ok], qp[ok]][:, None].float(), coords)[:, 0]  # [m, P]
        d_plane = (_per_layer_sum((dm - gt).abs().mean(1), ld, L) / n_planes).sum()
    return l1, cos, d_planar, d_plane


def layer_losses(
    pred: dict,
    frames: list[FrameTarget],
    indices: list[tuple[torch.Tensor, torch.Tensor]],
    config: LossConfig,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """Weighted monocular terms of one decoder layer (``logits [B, N, 3]`` ...; :func:`stacked_layer_losses`)."""
    return stacked_layer_losses(stack_layers([pred]), TargetBatch.of(frames), [indices], config, generator)


def frame_losses(
    enc: dict,
    frames: list[FrameTarget],
    config: LossConfig,
    matcher: HungarianMatcher | None = None,
    generator: torch.Generator | None = None,
) -> tuple[dict[str, torch.Tensor], list[tuple[torch.Tensor, torch.Tensor]]]:
    """Monocular terms summed over the final layer and (with deep supervision) every ``aux`` layer.

    Each layer is matched on its own, as in Mask2Former (all layers' cost matrices in one batched pass).
    Returns the weighted terms and the final layer's matches.
    """
    matcher = matcher or HungarianMatcher(config.match)
    layers = [enc] + (list(enc.get("aux", [])) if config.deep_supervision else [])
    stacked = stack_layers(layers)
    targets = TargetBatch.of(frames)
    indices = matcher.match_layers(stacked, targets, generator)
    return stacked_layer_losses(stacked, targets, indices, config, generator), indices[0]


# --------------------------------------------------------------------------------------------------
# pair losses
# --------------------------------------------------------------------------------------------------


def pose_from_prediction(translation: torch.Tensor, quaternion: torch.Tensor) -> torch.Tensor:
    """``cam_a_from_cam_b [B, 4, 4]`` from ``translation [B, 3]`` and ``quaternion [B, 4]`` (xyzw), differentiably."""
    return pose_from_rt_torch(quat_to_matrix_torch(quaternion), translation)


def pose_loss_terms(pred_a_from_b: torch.Tensor, gt_a_from_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unweighted ``(|G_t|, |G_r|)`` batch means of ``G = log(inv(T_pred) T_gt)`` (translation, rotation parts).

    ``|.|`` is the Euclidean norm; its gradient is 0 (not NaN) at the ground truth, and ``se3_log_torch`` keeps
    it finite at 180-degree errors.
    """
    if pred_a_from_b.shape[-2:] != (4, 4) or pred_a_from_b.shape != gt_a_from_b.shape:
        raise ValueError(
            f"pose loss needs two [B, 4, 4] poses, got {tuple(pred_a_from_b.shape)} and {tuple(gt_a_from_b.shape)}"
        )
    G = se3_log_torch(invert_torch(pred_a_from_b) @ gt_a_from_b.to(pred_a_from_b.dtype))
    return torch.linalg.vector_norm(G[..., :3], dim=-1).mean(), torch.linalg.vector_norm(G[..., 3:], dim=-1).mean()


def correspondence_loss(
    corr: torch.Tensor,
    indices_a: list[tuple[torch.Tensor, torch.Tensor]],
    indices_b: list[tuple[torch.Tensor, torch.Tensor]],
    gt_corr: list[torch.Tensor],
    eps: float = 1e-6,
) -> torch.Tensor:
    """Mean ``-log C[q_a, q_b]`` over ground-truth plane correspondences, mapped to queries by the matchings.

    Args:
        corr: ``[B, N, N]`` dual-softmax matrix (rows: queries of a).
        indices_a / indices_b: final-layer matches ``(query, target)`` of each frame.
        gt_corr: B tensors ``[C, 2]`` of (target index in a, target index in b).
    """
    terms = []
    for b, pairs in enumerate(gt_corr):
        if len(pairs) == 0:
            continue
        qa_of = {int(k): int(q) for q, k in zip(*indices_a[b])}
        qb_of = {int(k): int(q) for q, k in zip(*indices_b[b])}
        sel = [(qa_of[int(i)], qb_of[int(j)]) for i, j in pairs.tolist() if int(i) in qa_of and int(j) in qb_of]
        if sel:
            qa, qb = torch.tensor(sel, dtype=torch.long, device=corr.device).T
            terms.append(-torch.log(corr[b, qa, qb].float() + eps))
    if not terms:
        return corr.sum() * 0.0
    return torch.cat(terms).mean()


# --------------------------------------------------------------------------------------------------
# the criterion the training loop calls
# --------------------------------------------------------------------------------------------------


class Criterion:
    """Losses of a monocular batch (:meth:`frames`) or a pair batch (:meth:`pairs`).

    Both return a dict of weighted terms plus ``total`` (their sum), a scalar tensor with gradient.
    """

    def __init__(self, config: LossConfig | None = None):
        self.config = config or LossConfig()
        self.matcher = HungarianMatcher(self.config.match)

    def _targets(self, batch: dict, generator) -> list[FrameTarget]:
        return prepare_targets(
            batch["targets"], batch["depth"], batch["K"], self.config.num_depth_points, generator
        )

    def frames(self, outputs: dict, batch: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """``outputs = network(images, K)`` (key ``a``), ``batch = collate_frames(...)``."""
        terms, _ = frame_losses(outputs["a"], self._targets(batch, generator), self.config, self.matcher, generator)
        terms["total"] = sum(terms.values())
        return terms

    def pairs(self, outputs: dict, batch: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """``outputs = network(images_a, K_a, images_b, K_b)``, ``batch = collate_pairs(...)``.

        Monocular terms are the mean over views a and b times ``mono_weight_in_pairs``; then the pose terms
        (and the correspondence term when ``w_corr > 0``).
        """
        c = self.config
        ta, ia = frame_losses(outputs["a"], self._targets(batch["a"], generator), c, self.matcher, generator)
        tb, ib = frame_losses(outputs["b"], self._targets(batch["b"], generator), c, self.matcher, generator)
        terms = {k: c.mono_weight_in_pairs * 0.5 * (ta[k] + tb[k]) for k in ta}
        pair = outputs["pair"]
        pred = pose_from_prediction(pair["translation"], pair["quaternion"])
        t_err, r_err = pose_loss_terms(pred, batch["cam_a_from_cam_b"])
        terms["pose_t"] = c.w_pose_t * t_err
        terms["pose_r"] = c.w_pose_r * r_err
        if c.w_corr > 0:
            terms["corr"] = c.w_corr * correspondence_loss(pair["corr"], ia, ib, batch["corr"])
        terms["total"] = sum(terms.values())
        return terms
