"""The per-layer, per-frame matcher and monocular losses as they were before batching (commit f888a0e), kept
only as the reference that tests/test_train_equal_losses.py compares the batched implementation against.

Unchanged helpers (target preparation, point sampling) come from the package; everything that was rewritten is
copied here verbatim, loops and all.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from seqplanes.geometry import planar_depth_from_rays_torch
from seqplanes.train.losses import (
    MONO_TERMS,
    LossConfig,
    correspondence_loss,
    pose_from_prediction,
    pose_loss_terms,
    prepare_targets,
)
from seqplanes.train.matcher import NO_OBJECT, FrameTarget, MatchCosts, lattice_points, point_sample, uncertain_points


def _bce_cost(pred_logits, tgt):
    P = pred_logits.shape[1]
    pos = F.binary_cross_entropy_with_logits(pred_logits, torch.ones_like(pred_logits), reduction="none")
    neg = F.binary_cross_entropy_with_logits(pred_logits, torch.zeros_like(pred_logits), reduction="none")
    return (pos @ tgt.T + neg @ (1.0 - tgt).T) / P


def _dice_cost(pred_logits, tgt):
    x = pred_logits.sigmoid()
    num = 2.0 * x @ tgt.T
    den = x.sum(-1)[:, None] + tgt.sum(-1)[None, :]
    return 1.0 - (num + 1.0) / (den + 1.0)


def pred_depth_at_targets(params, target: FrameTarget, max_depth: float):
    M, P = target.depth_u.shape
    z = planar_depth_from_rays_torch(params[None], target.depth_rays.reshape(1, M * P, 3), 1.0 / max_depth)[0]
    return z.reshape(-1, M, P)


def cost_terms(logits, params, mask_logits, target: FrameTarget, costs: MatchCosts, generator=None):
    N = logits.shape[0]
    M = target.num_targets
    prob = logits.softmax(-1)
    cls = -prob[:, target.labels]
    h, w = mask_logits.shape[-2:]
    pts = lattice_points(h, w, costs.num_points, mask_logits.device, generator)[None]
    pred_pts = point_sample(mask_logits[None], pts)[0]
    tgt_pts = point_sample(target.masks[None], pts)[0]
    plane = target.is_plane.to(params.dtype)
    param = torch.cdist(params, target.params, p=1) * plane[None]
    if target.depth_u.shape[1] and M:
        z = pred_depth_at_targets(params, target, costs.max_depth)
        depth = (z - target.depth_gt[None]).abs().mean(-1) * target.depth_ok.to(z.dtype)[None]
    else:
        depth = torch.zeros(N, M, dtype=params.dtype, device=params.device)
    return {"class": cls, "param": param, "depth": depth, "bce": _bce_cost(pred_pts, tgt_pts),
            "dice": _dice_cost(pred_pts, tgt_pts)}


@torch.no_grad()
def match(pred: dict, frames: list[FrameTarget], costs: MatchCosts, generator=None):
    logits, params, masks = pred["logits"], pred["params"], pred["mask_logits"]
    out = []
    for b in range(logits.shape[0]):
        if frames[b].num_targets == 0:
            empty = torch.zeros(0, dtype=torch.long)
            out.append((empty, empty))
            continue
        t = cost_terms(logits[b].float(), params[b].float(), masks[b].float(), frames[b], costs, generator)
        C = (costs.w_class * t["class"] + costs.w_param * t["param"] + costs.w_depth * t["depth"]
             + costs.w_bce * t["bce"] + costs.w_dice * t["dice"])
        C = np.nan_to_num(C.cpu().double().numpy(), nan=1e6, posinf=1e6, neginf=-1e6)
        rows, cols = linear_sum_assignment(C)
        out.append((torch.as_tensor(rows, dtype=torch.long), torch.as_tensor(cols, dtype=torch.long)))
    return out


def layer_losses(pred, frames, indices, config: LossConfig, generator=None):
    logits, params = pred["logits"], pred["params"]
    mask_logits, depth_maps = pred["mask_logits"], pred["depth_maps"]
    B, N, _ = logits.shape
    dev = logits.device
    zero = logits.sum() * 0.0
    tgt_cls = torch.full((B, N), NO_OBJECT, dtype=torch.long, device=dev)
    for b, (q, k) in enumerate(indices):
        tgt_cls[b, q.to(dev)] = frames[b].labels[k.to(frames[b].labels.device)].to(dev)
    weight = torch.ones(3, dtype=logits.dtype, device=dev)
    weight[NO_OBJECT] = config.no_object_weight
    cls = F.cross_entropy(logits.reshape(B * N, 3).float(), tgt_cls.reshape(-1), weight=weight.float())
    bq = [(b, q, k) for b, (q, k) in enumerate(indices) if len(q)]
    num_masks = max(sum(len(q) for _, q, _ in bq), 1)
    if not bq:
        terms = dict.fromkeys(MONO_TERMS, zero)
        terms["cls"] = config.w_class * cls
        return terms
    src = torch.cat([mask_logits[b, q] for b, q, _ in bq])
    tgt = torch.cat([frames[b].masks[k] for b, _, k in bq])
    num_points = min(config.num_points, src.shape[-2] * src.shape[-1])
    pts = uncertain_points(src, num_points, config.oversample, config.importance, generator)
    src_pts = point_sample(src[:, None].float(), pts)[:, 0]
    with torch.no_grad():
        tgt_pts = point_sample(tgt[:, None].to(src_pts.dtype), pts)[:, 0]
    bce = F.binary_cross_entropy_with_logits(src_pts, tgt_pts, reduction="none").mean(1).sum() / num_masks
    x = src_pts.sigmoid()
    dice = (1.0 - (2.0 * (x * tgt_pts).sum(1) + 1.0) / (x.sum(1) + tgt_pts.sum(1) + 1.0)).sum() / num_masks
    l1 = cos = d_planar = d_plane = zero
    n_planes = 0
    for b, q, k in bq:
        f = frames[b]
        plane = f.is_plane[k]
        if not bool(plane.any()):
            continue
        qp, kp = q[plane], k[plane]
        n_planes += len(kp)
        p_pred, p_gt = params[b, qp].float(), f.params[kp]
        l1 = l1 + (p_pred - p_gt).abs().sum()
        cos = cos + (1.0 - F.cosine_similarity(p_pred, p_gt, dim=-1, eps=1e-8)).sum()
        ok = f.depth_ok[kp]
        if bool(ok.any()):
            qd, kd = qp[ok], kp[ok]
            u, v, gt = f.depth_u[kd], f.depth_v[kd], f.depth_gt[kd]
            z = planar_depth_from_rays_torch(params[b, qd].float()[:, None], f.depth_rays[kd], 1.0 / config.max_depth)
            z = z[:, 0]
            d_planar = d_planar + (z - gt).abs().mean(1).sum()
            H, W = f.masks.shape[-2:]
            coords = torch.stack([(u.float() + 0.5) / W, (v.float() + 0.5) / H], -1)
            dm = point_sample(depth_maps[b, qd][:, None].float(), coords)[:, 0]
            d_plane = d_plane + (dm - gt).abs().mean(1).sum()
    n_planes = max(n_planes, 1)
    return {
        "cls": config.w_class * cls, "mask_bce": config.w_bce * bce, "mask_dice": config.w_dice * dice,
        "param_l1": config.w_param_l1 * l1 / n_planes, "param_cos": config.w_param_cos * cos / n_planes,
        "depth_planar": config.w_depth_planar * d_planar / n_planes,
        "depth_plane": config.w_depth_plane * d_plane / n_planes,
    }


def frame_losses(enc, frames, config: LossConfig, generator=None):
    layers = [enc] + (list(enc.get("aux", [])) if config.deep_supervision else [])
    total, final_indices = {}, None
    for i, layer in enumerate(layers):
        indices = match(layer, frames, config.match, generator)
        if i == 0:
            final_indices = indices
        for name, v in layer_losses(layer, frames, indices, config, generator).items():
            total[name] = total[name] + v if name in total else v
    return total, final_indices


def pair_losses(outputs, batch, config: LossConfig, generator=None):
    """The old ``Criterion.pairs``; also returns the final-layer matches of both views."""
    c = config
    fa = prepare_targets(batch["a"]["targets"], batch["a"]["depth"], batch["a"]["K"], c.num_depth_points, generator)
    ta, ia = frame_losses(outputs["a"], fa, c, generator)
    fb = prepare_targets(batch["b"]["targets"], batch["b"]["depth"], batch["b"]["K"], c.num_depth_points, generator)
    tb, ib = frame_losses(outputs["b"], fb, c, generator)
    terms = {k: c.mono_weight_in_pairs * 0.5 * (ta[k] + tb[k]) for k in ta}
    pair = outputs["pair"]
    t_err, r_err = pose_loss_terms(pose_from_prediction(pair["translation"], pair["quaternion"]),
                                   batch["cam_a_from_cam_b"])
    terms["pose_t"] = c.w_pose_t * t_err
    terms["pose_r"] = c.w_pose_r * r_err
    if c.w_corr > 0:
        terms["corr"] = c.w_corr * correspondence_loss(pair["corr"], ia, ib, batch["corr"])
    terms["total"] = sum(terms.values())
    return terms, ia, ib
