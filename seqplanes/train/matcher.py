"""Per-frame Hungarian matching of plane queries to ground-truth instances, with the paper's matching cost.

Masks are compared on sampled points (Mask2Former-style) and depths on pixels sampled inside each target
mask, so memory stays bounded at any image size; the point-sampling helpers here are shared with the losses.
The cost matrices of every decoder layer and frame of a batch are computed in one pass over padded targets
(:class:`TargetBatch`); only the assignment itself runs per (layer, frame), in scipy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from seqplanes.geometry import pixel_rays_at_torch

PLANE, NON_PLANE, NO_OBJECT = 1, 0, 2

# --------------------------------------------------------------------------------------------------
# point sampling
# --------------------------------------------------------------------------------------------------


def point_sample(maps: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Bilinear values ``[B, C, P]`` of ``maps [B, C, h, w]`` at ``coords [B, P, 2]`` (x, y) in ``[0, 1]``.

    ``(0, 0)`` is the image's top-left corner and ``(1, 1)`` its bottom-right one, whatever the map's resolution
    (``align_corners=False``), so a stride-4 map and a full-resolution mask sample the same image location.
    """
    grid = coords[:, None] * 2.0 - 1.0  # [B, 1, P, 2]
    return F.grid_sample(maps, grid, mode="bilinear", align_corners=False)[:, :, 0]


def lattice_points(h: int, w: int, num_points: int, device, generator: torch.Generator | None = None):
    """Centres ``[P, 2]`` (x, y in ``[0, 1]``) of ``min(num_points, h*w)`` distinct cells of an ``h x w`` grid.

    All cells (in order) when the grid has no more than ``num_points`` cells, a uniform sample otherwise: the
    matching cost is then the exact native-resolution cost whenever that is affordable.
    """
    n = h * w
    if num_points >= n:
        idx = torch.arange(n, device=device)
    else:
        idx = torch.randperm(n, generator=generator, device="cpu")[:num_points].to(device)
    y = (idx // w).float().add_(0.5).div_(h)
    x = (idx % w).float().add_(0.5).div_(w)
    return torch.stack([x, y], -1)


def uncertain_points(
    logits: torch.Tensor,
    num_points: int,
    oversample: float = 3.0,
    importance: float = 0.75,
    generator: torch.Generator | None = None,
    groups: int = 1,
) -> torch.Tensor:
    """Mask2Former's importance sampling: points ``[M, P, 2]`` in ``[0, 1]`` for mask logits ``[M, h, w]``.

    ``importance * P`` points are the most uncertain (|logit| smallest) of ``oversample * P`` uniform candidates,
    the rest uniform; the choice carries no gradient. With ``groups = G`` the ``M`` rows are ``G`` equal groups
    (decoder layers) whose draws are made group after group, exactly as ``G`` separate calls would make them.
    """
    M = logits.shape[0]
    if groups < 1 or M % groups:
        raise ValueError(f"uncertain_points: {M} masks do not split into {groups} equal groups")
    m = M // groups
    n_cand = max(int(num_points * oversample), 1)
    n_imp = int(importance * num_points)
    cand = torch.empty(M, n_cand, 2)
    rand = torch.empty(M, num_points - n_imp, 2)
    for g in range(groups):  # CPU draws (see prepare_targets), in place: torch.rand's stream without the copies
        cand[g * m:(g + 1) * m].uniform_(generator=generator)
        rand[g * m:(g + 1) * m].uniform_(generator=generator)
    cand, rand = cand.to(logits.device), rand.to(logits.device)
    with torch.no_grad():
        unc = -point_sample(logits[:, None].detach(), cand)[:, 0].abs()  # [M, n_cand]
    top = unc.topk(n_imp, dim=1, sorted=False).indices  # the set is what counts (losses average over points)
    picked = torch.gather(cand, 1, top[..., None].expand(-1, -1, 2))
    return torch.cat([picked, rand], 1)


@dataclass
class FrameTarget:
    """Ground truth of one frame, with depth pixels sampled inside each target mask.

    ``depth_u / depth_v`` are column / row pixel indices ``[M, P]`` inside target ``k``'s mask where the
    ground-truth depth is valid, ``depth_rays`` their rays; ``depth_ok [M]`` says a plane target has such pixels
    (non-plane targets never do).
    """

    masks: torch.Tensor  # [M, H, W] float32 in {0, 1}
    labels: torch.Tensor  # [M] int64: 1 plane, 0 non-plane
    params: torch.Tensor  # [M, 3] p = n / d (zeros for non-plane)
    K: torch.Tensor  # [3, 3] intrinsics of the image tensor
    depth_u: torch.Tensor  # [M, P] int64 columns
    depth_v: torch.Tensor  # [M, P] int64 rows
    depth_gt: torch.Tensor  # [M, P] metres
    depth_ok: torch.Tensor  # [M] bool
    depth_rays: torch.Tensor  # [M, P, 3] rays (z = 1) of the depth pixels

    @property
    def num_targets(self) -> int:
        return int(self.labels.shape[0])

    @property
    def is_plane(self) -> torch.Tensor:
        return self.labels == PLANE


def prepare_targets(
    targets: list[dict],
    depth: torch.Tensor,
    K: torch.Tensor,
    num_depth_points: int = 1024,
    generator: torch.Generator | None = None,
) -> list[FrameTarget]:
    """Per-frame :class:`FrameTarget` from ``collate_frames`` output.

    Args:
        targets: B dicts with ``masks [M, H, W]`` bool, ``labels [M]``, ``params [M, 3]``.
        depth: ``[B, H, W]`` ground-truth z-depth (0 = invalid).
        K: ``[B, 3, 3]`` intrinsics of the image tensors.
        num_depth_points: pixels sampled (with replacement) inside each plane target's mask.
    """
    if depth.ndim != 3 or K.shape != (depth.shape[0], 3, 3) or len(targets) != depth.shape[0]:
        raise ValueError(
            f"prepare_targets needs B targets, depth [B, H, W] and K [B, 3, 3]; got {len(targets)} targets, "
            f"depth {tuple(depth.shape)}, K {tuple(K.shape)}"
        )
    H, W = depth.shape[-2:]
    out = []
    for b, t in enumerate(targets):
        masks = t["masks"]
        if masks.ndim != 3 or masks.shape[-2:] != (H, W):
            raise ValueError(f"target {b}: masks must be [M, {H}, {W}], got {tuple(masks.shape)}")
        M = masks.shape[0]
        labels = t["labels"].long()
        valid = masks.reshape(M, H * W) & (depth[b].reshape(1, -1) > 0) & (labels[:, None] == PLANE)
        ok = valid.any(1)
        P = num_depth_points
        if M and P:
            # multinomial needs a non-zero row: targets without valid pixels get a dummy row, masked by ok
            # random draws happen on the CPU with a CPU generator, so runs are reproducible on any device
            weights = valid.float().cpu()
            weights[~ok.cpu(), 0] = 1.0
            flat = torch.multinomial(weights, P, replacement=True, generator=generator).to(depth.device)  # [M, P]
        else:
            flat = torch.zeros(M, P, dtype=torch.long, device=depth.device)
        u, v = flat % W, flat // W
        gt = depth[b].reshape(-1)[flat]
        rays = pixel_rays_at_torch(K[b][None], u.reshape(1, -1), v.reshape(1, -1)).reshape(M, P, 3)
        out.append(
            FrameTarget(
                masks=masks.float(), labels=labels, params=t["params"].float(), K=K[b],
                depth_u=u, depth_v=v, depth_gt=gt, depth_ok=ok, depth_rays=rays,
            )
        )
    return out


# --------------------------------------------------------------------------------------------------
# a batch of prepared targets, padded to the largest frame (shared by every decoder layer's costs and losses)
# --------------------------------------------------------------------------------------------------


@dataclass
class TargetBatch:
    """The targets of B frames side by side: padded ``[B, M_max, ...]`` for the cost matrices, concatenated
    ``[sum M, ...]`` (frame ``b``'s target ``k`` at row ``offsets[b] + k``) for the matched losses."""

    frames: list[FrameTarget]
    counts: list[int]  # M of each frame
    offsets: torch.Tensor  # [B] int64 row of each frame's first target in the concatenated tensors
    valid: torch.Tensor  # [B, M_max] bool: a real target (not padding)
    labels: torch.Tensor  # [B, M_max] int64 (padding: 0)
    params: torch.Tensor  # [B, M_max, 3]
    plane: torch.Tensor  # [B, M_max] bool: a real plane target
    depth_ok: torch.Tensor  # [B, M_max] bool
    depth_gt: torch.Tensor  # [B, M_max, P]
    depth_rays: torch.Tensor  # [B, M_max, P, 3]
    masks_cat: torch.Tensor  # [sum M, H, W] float32
    labels_cat: torch.Tensor  # [sum M]
    params_cat: torch.Tensor  # [sum M, 3]
    plane_cat: torch.Tensor  # [sum M] bool
    depth_ok_cat: torch.Tensor  # [sum M] bool
    depth_u_cat: torch.Tensor  # [sum M, P] int64
    depth_v_cat: torch.Tensor  # [sum M, P] int64
    depth_gt_cat: torch.Tensor  # [sum M, P]
    depth_rays_cat: torch.Tensor  # [sum M, P, 3]

    @classmethod
    def of(cls, frames: list[FrameTarget]) -> TargetBatch:
        if not frames:
            raise ValueError("TargetBatch needs at least one frame")
        counts = [f.num_targets for f in frames]
        B, Mx = len(frames), max(max(counts), 1)
        f0 = frames[0]
        dev, P = f0.labels.device, f0.depth_u.shape[1]
        H, W = f0.masks.shape[-2:]

        def pad(get, shape, dtype):
            out = torch.zeros((B, Mx, *shape), dtype=dtype, device=dev)
            for b, f in enumerate(frames):
                out[b, :counts[b]] = get(f)
            return out

        valid = pad(lambda f: torch.ones(f.num_targets, dtype=torch.bool), (), torch.bool)
        cat = lambda get: torch.cat([get(f) for f in frames])  # noqa: E731
        return cls(
            frames=list(frames), counts=counts,
            offsets=torch.tensor([0, *counts[:-1]], dtype=torch.long).cumsum(0).to(dev),
            valid=valid, labels=pad(lambda f: f.labels, (), torch.long),
            params=pad(lambda f: f.params, (3,), torch.float32), plane=pad(lambda f: f.is_plane, (), torch.bool),
            depth_ok=pad(lambda f: f.depth_ok, (), torch.bool), depth_gt=pad(lambda f: f.depth_gt, (P,), torch.float32),
            depth_rays=pad(lambda f: f.depth_rays, (P, 3), torch.float32),
            masks_cat=cat(lambda f: f.masks.reshape(-1, H, W)), labels_cat=cat(lambda f: f.labels),
            params_cat=cat(lambda f: f.params.reshape(-1, 3)), plane_cat=cat(lambda f: f.is_plane),
            depth_ok_cat=cat(lambda f: f.depth_ok), depth_u_cat=cat(lambda f: f.depth_u.reshape(-1, P)),
            depth_v_cat=cat(lambda f: f.depth_v.reshape(-1, P)), depth_gt_cat=cat(lambda f: f.depth_gt.reshape(-1, P)),
            depth_rays_cat=cat(lambda f: f.depth_rays.reshape(-1, P, 3)),
        )

    @property
    def num_frames(self) -> int:
        return len(self.counts)


# --------------------------------------------------------------------------------------------------
# cost and matching
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MatchCosts:
    """Weights of the matching cost (REFERENCE.md "Training": 2, 1, 2, 5, 5)."""

    w_class: float = 2.0
    w_param: float = 1.0
    w_depth: float = 2.0
    w_bce: float = 5.0
    w_dice: float = 5.0
    num_points: int = 12544  # mask points per frame for the cost (Mask2Former's 112 x 112)
    max_depth: float = 20.0  # planar depth cap (metres) where a predicted plane misses a ray
    # depth pixels per target in the cost: the first ones of the target's sampled pixels (i.i.d. draws, so a
    # prefix is a uniform sample); None = all of them (LossConfig.num_depth_points, 1024). 128 costs an eighth
    # and, on the shipped cpu weights (16 training pairs, 7 layers), keeps 99.2% of the matched pairs of the
    # 1024-pixel cost (95.5% of the per-frame assignments identical): near-ties are what it changes
    depth_points: int | None = 128


def _check_stacked(pred: dict, tb: TargetBatch) -> tuple[int, int, int]:
    logits, params, masks = pred["logits"], pred["params"], pred["mask_logits"]
    if (logits.ndim != 4 or logits.shape[1] != tb.num_frames or params.shape[:3] != logits.shape[:3]
            or masks.shape[:3] != logits.shape[:3]):
        raise ValueError(
            f"matcher: logits {tuple(logits.shape)}, params {tuple(params.shape)}, mask_logits "
            f"{tuple(masks.shape)} and {tb.num_frames} targets do not agree on [L, B, N]"
        )
    return logits.shape[:3]


def batched_cost_terms(pred: dict, tb: TargetBatch, costs: MatchCosts,
                       generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Unweighted cost matrices ``[L, B, N, M_max]`` of every layer and frame: ``class``, ``param``, ``depth``,
    ``bce``, ``dice`` (columns ``>= M`` of a frame are padding; ``param`` and ``depth`` are zero in the columns
    of non-plane targets).

    Args:
        pred: decoder layers stacked: ``logits [L, B, N, 3]``, ``params [L, B, N, 3]``, ``mask_logits [L, B, N, h, w]``.
    """
    L, B, N = _check_stacked(pred, tb)
    logits, params, mask_logits = pred["logits"].float(), pred["params"].float(), pred["mask_logits"].float()
    Mx = tb.valid.shape[1]
    h, w = mask_logits.shape[-2:]
    prob = logits.softmax(-1)
    cls = -torch.gather(prob, 3, tb.labels[None, :, None, :].expand(L, B, N, Mx))
    # masks: one lattice per frame, shared by the frame's layers (all cells, in order, at training sizes)
    pts = torch.stack([lattice_points(h, w, costs.num_points, mask_logits.device, generator) for _ in range(B)])
    pred_pts = point_sample(mask_logits.permute(1, 0, 2, 3, 4).reshape(B, L * N, h, w), pts)  # [B, L*N, P]
    tgt_pts = torch.stack([
        F.pad(point_sample(f.masks[None], pts[b:b + 1])[0], (0, 0, 0, Mx - f.num_targets)) if f.num_targets
        else pts.new_zeros(Mx, pts.shape[1]) for b, f in enumerate(tb.frames)
    ])  # [B, M_max, P]
    P = pred_pts.shape[-1]
    pos = F.binary_cross_entropy_with_logits(pred_pts, torch.ones_like(pred_pts), reduction="none")
    neg = pos + pred_pts  # BCE(x, 0) = BCE(x, 1) + x
    tgt_t = tgt_pts.transpose(1, 2)
    bce = (pos @ tgt_t + neg @ (1.0 - tgt_t)) / P
    x = pred_pts.sigmoid()
    dice = 1.0 - (2.0 * x @ tgt_t + 1.0) / (x.sum(-1)[..., None] + tgt_pts.sum(-1)[:, None, :] + 1.0)
    # plane parameters and planar depth at the targets' sampled pixels: plane targets only
    pq = params.permute(1, 0, 2, 3).reshape(B, L * N, 3)
    plane = tb.plane.to(params.dtype)[:, None, :]
    param = torch.cdist(pq, tb.params, p=1) * plane
    Pd = tb.depth_rays.shape[2] if costs.depth_points is None else min(costs.depth_points, tb.depth_rays.shape[2])
    if Pd:
        rays = tb.depth_rays[:, :, :Pd].reshape(B, Mx * Pd, 3)
        z = 1.0 / (pq @ rays.transpose(1, 2)).clamp_min(1.0 / costs.max_depth)  # [B, L*N, M_max*Pd]
        err = (z.view(B, L * N, Mx, Pd) - tb.depth_gt[:, None, :, :Pd]).abs_().mean(-1)
        depth = err * tb.depth_ok.to(err.dtype)[:, None, :]
    else:
        depth = torch.zeros_like(param)

    def per_layer(t):  # [B, L*N, M_max] -> [L, B, N, M_max]
        return t.view(B, L, N, Mx).permute(1, 0, 2, 3)

    return {"class": cls, "param": per_layer(param), "depth": per_layer(depth), "bce": per_layer(bce),
            "dice": per_layer(dice)}


def cost_terms(
    logits: torch.Tensor, params: torch.Tensor, mask_logits: torch.Tensor, target: FrameTarget,
    costs: MatchCosts, generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """Unweighted cost matrices ``[N, M]`` of one frame (:func:`batched_cost_terms` of one layer and frame).

    Args:
        logits: ``[N, 3]`` class logits; params: ``[N, 3]`` predicted ``p``; mask_logits: ``[N, h, w]``.
    """
    pred = {"logits": logits[None, None], "params": params[None, None], "mask_logits": mask_logits[None, None]}
    M = target.num_targets
    return {k: v[0, 0, :, :M] for k, v in batched_cost_terms(pred, TargetBatch.of([target]), costs, generator).items()}


class HungarianMatcher:
    """Optimal one-to-one assignment of ``N`` queries to ``M <= N`` targets per frame (scipy's Hungarian)."""

    def __init__(self, costs: MatchCosts | None = None):
        self.costs = costs or MatchCosts()

    def weighted(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        c = self.costs
        return (c.w_class * terms["class"] + c.w_param * terms["param"] + c.w_depth * terms["depth"]
                + c.w_bce * terms["bce"] + c.w_dice * terms["dice"])

    def cost_matrix(self, logits, params, mask_logits, target: FrameTarget, generator=None) -> torch.Tensor:
        """Weighted cost ``[N, M]`` of one frame (see :func:`cost_terms`)."""
        return self.weighted(cost_terms(logits, params, mask_logits, target, self.costs, generator))

    @torch.no_grad()
    def match_layers(self, pred: dict, targets: TargetBatch,
                     generator: torch.Generator | None = None) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
        """``[L][B]`` matches ``(query_index [m], target_index [m])`` int64, ``m = min(N, M)``, sorted by query.

        Args:
            pred: decoder layers stacked (see :func:`batched_cost_terms`).
        """
        L, B, N = _check_stacked(pred, targets)
        C = self.weighted(batched_cost_terms(pred, targets, self.costs, generator))
        # a non-finite cost (diverged prediction) must not crash the solver; it just never wins
        C = np.nan_to_num(C.cpu().double().numpy(), nan=1e6, posinf=1e6, neginf=-1e6)
        out = []
        for layer in range(L):
            row = []
            for b, M in enumerate(targets.counts):
                if M == 0:
                    empty = torch.zeros(0, dtype=torch.long)
                    row.append((empty, empty))
                    continue
                rows, cols = linear_sum_assignment(C[layer, b, :, :M])
                row.append((torch.as_tensor(rows, dtype=torch.long), torch.as_tensor(cols, dtype=torch.long)))
            out.append(row)
        return out

    def __call__(
        self, pred: dict, frames: list[FrameTarget], generator: torch.Generator | None = None
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per frame, ``(query_index [m], target_index [m])`` int64 with ``m = min(N, M)``, sorted by query.

        Args:
            pred: ``logits [B, N, 3]``, ``params [B, N, 3]``, ``mask_logits [B, N, h, w]`` (one decoder layer).
            frames: B prepared targets.
        """
        logits, params, masks = pred["logits"], pred["params"], pred["mask_logits"]
        B_N = logits.shape[:2]
        if len(frames) != logits.shape[0] or params.shape[:2] != B_N or masks.shape[:2] != B_N:
            raise ValueError(
                f"matcher: logits {tuple(logits.shape)}, params {tuple(params.shape)}, mask_logits "
                f"{tuple(masks.shape)} and {len(frames)} targets do not agree on [B, N]"
            )
        stacked = {"logits": logits[None], "params": params[None], "mask_logits": masks[None]}
        return self.match_layers(stacked, TargetBatch.of(frames), generator)[0]
