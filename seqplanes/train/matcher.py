"""Per-frame Hungarian matching of plane queries to ground-truth instances, with the paper's matching cost.

Masks are compared on sampled points (Mask2Former-style) and depths on pixels sampled inside each target
mask, so memory stays bounded at any image size; the point-sampling helpers here are shared with the losses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from seqplanes.geometry import pixel_rays_at_torch, planar_depth_from_rays_torch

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
) -> torch.Tensor:
    """Mask2Former's importance sampling: points ``[M, P, 2]`` in ``[0, 1]`` for mask logits ``[M, h, w]``.

    ``importance * P`` points are the most uncertain (|logit| smallest) of ``oversample * P`` uniform candidates,
    the rest uniform; the choice carries no gradient.
    """
    M = logits.shape[0]
    n_cand = max(int(num_points * oversample), 1)
    n_imp = int(importance * num_points)
    cand = torch.rand(M, n_cand, 2, generator=generator).to(logits.device)  # CPU draws: see prepare_targets
    with torch.no_grad():
        unc = -point_sample(logits[:, None].detach(), cand)[:, 0].abs()  # [M, n_cand]
    top = unc.topk(n_imp, dim=1).indices
    picked = torch.gather(cand, 1, top[..., None].expand(-1, -1, 2))
    rand = torch.rand(M, num_points - n_imp, 2, generator=generator).to(logits.device)
    return torch.cat([picked, rand], 1)


# --------------------------------------------------------------------------------------------------
# targets prepared once per batch (shared by every decoder layer's matching and losses)
# --------------------------------------------------------------------------------------------------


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


def pred_depth_at_targets(params: torch.Tensor, target: FrameTarget, max_depth: float) -> torch.Tensor:
    """Planar depth ``[N, M, P]`` of predicted planes ``params [N, 3]`` at each target's sampled depth pixels.

    Depth is ``1 / max(p . ray, 1 / max_depth)``: capped at ``max_depth`` metres where a plane misses the ray.
    """
    M, P = target.depth_u.shape
    z = planar_depth_from_rays_torch(params[None], target.depth_rays.reshape(1, M * P, 3), 1.0 / max_depth)[0]
    return z.reshape(-1, M, P)


# --------------------------------------------------------------------------------------------------
# cost and matching
# --------------------------------------------------------------------------------------------------


def _bce_cost(pred_logits: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
    """Mean point BCE ``[N, M]`` between logits ``[N, P]`` and soft targets ``[M, P]``."""
    P = pred_logits.shape[1]
    pos = F.binary_cross_entropy_with_logits(pred_logits, torch.ones_like(pred_logits), reduction="none")
    neg = F.binary_cross_entropy_with_logits(pred_logits, torch.zeros_like(pred_logits), reduction="none")
    return (pos @ tgt.T + neg @ (1.0 - tgt).T) / P


def _dice_cost(pred_logits: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
    """Dice cost ``[N, M]``: ``1 - (2 |x t| + 1) / (|x| + |t| + 1)`` with ``x = sigmoid(logits)``."""
    x = pred_logits.sigmoid()
    num = 2.0 * x @ tgt.T
    den = x.sum(-1)[:, None] + tgt.sum(-1)[None, :]
    return 1.0 - (num + 1.0) / (den + 1.0)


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


def cost_terms(
    logits: torch.Tensor, params: torch.Tensor, mask_logits: torch.Tensor, target: FrameTarget,
    costs: MatchCosts, generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """Unweighted cost matrices ``[N, M]`` of one frame: ``class``, ``param``, ``depth``, ``bce``, ``dice``.

    ``param`` and ``depth`` are zero in the columns of non-plane targets (they have no plane parameters).

    Args:
        logits: ``[N, 3]`` class logits; params: ``[N, 3]`` predicted ``p``; mask_logits: ``[N, h, w]``.
    """
    N = logits.shape[0]
    M = target.num_targets
    prob = logits.softmax(-1)
    cls = -prob[:, target.labels]
    h, w = mask_logits.shape[-2:]
    pts = lattice_points(h, w, costs.num_points, mask_logits.device, generator)[None]
    pred_pts = point_sample(mask_logits[None], pts)[0]  # [N, P]
    tgt_pts = point_sample(target.masks[None], pts)[0]  # [M, P]
    plane = target.is_plane.to(params.dtype)
    param = torch.cdist(params, target.params, p=1) * plane[None]
    if target.depth_u.shape[1] and M:
        z = pred_depth_at_targets(params, target, costs.max_depth)  # [N, M, P]
        depth = (z - target.depth_gt[None]).abs().mean(-1) * target.depth_ok.to(z.dtype)[None]
    else:
        depth = torch.zeros(N, M, dtype=params.dtype, device=params.device)
    return {
        "class": cls, "param": param, "depth": depth, "bce": _bce_cost(pred_pts, tgt_pts),
        "dice": _dice_cost(pred_pts, tgt_pts),
    }


class HungarianMatcher:
    """Optimal one-to-one assignment of ``N`` queries to ``M <= N`` targets per frame (scipy's Hungarian)."""

    def __init__(self, costs: MatchCosts | None = None):
        self.costs = costs or MatchCosts()

    def cost_matrix(self, logits, params, mask_logits, target: FrameTarget, generator=None) -> torch.Tensor:
        """Weighted cost ``[N, M]`` of one frame (see :func:`cost_terms`)."""
        c = self.costs
        t = cost_terms(logits, params, mask_logits, target, c, generator)
        return (
            c.w_class * t["class"] + c.w_param * t["param"] + c.w_depth * t["depth"]
            + c.w_bce * t["bce"] + c.w_dice * t["dice"]
        )

    @torch.no_grad()
    def __call__(
        self, pred: dict, frames: list[FrameTarget], generator: torch.Generator | None = None
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per frame, ``(query_index [m], target_index [m])`` int64 with ``m = min(N, M)``, sorted by query.

        Args:
            pred: ``logits [B, N, 3]``, ``params [B, N, 3]``, ``mask_logits [B, N, h, w]`` (one decoder layer).
            frames: B prepared targets.
        """
        logits, params, masks = pred["logits"], pred["params"], pred["mask_logits"]
        B = logits.shape[0]
        if len(frames) != B or params.shape[:2] != logits.shape[:2] or masks.shape[:2] != logits.shape[:2]:
            raise ValueError(
                f"matcher: logits {tuple(logits.shape)}, params {tuple(params.shape)}, mask_logits "
                f"{tuple(masks.shape)} and {len(frames)} targets do not agree on [B, N]"
            )
        out = []
        for b in range(B):
            M = frames[b].num_targets
            if M == 0:
                empty = torch.zeros(0, dtype=torch.long)
                out.append((empty, empty))
                continue
            C = self.cost_matrix(logits[b].float(), params[b].float(), masks[b].float(), frames[b], generator)
            C = C.cpu().double().numpy()
            # a non-finite cost (diverged prediction) must not crash the solver; it just never wins
            C = np.nan_to_num(C, nan=1e6, posinf=1e6, neginf=-1e6)
            rows, cols = linear_sum_assignment(C)
            out.append((torch.as_tensor(rows, dtype=torch.long), torch.as_tensor(cols, dtype=torch.long)))
        return out
