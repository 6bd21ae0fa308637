"""The training-sample schema: frame and pair samples (dicts of tensors, docs/architecture.md "Training / dataset
samples") built from arrays, and their collate functions; shared by the synthetic datasets and the public ones.
"""

from __future__ import annotations

import numpy as np
import torch


def default_min_area(width: int, height: int, fraction: float = 0.01) -> int:
    """The default minimum plane area: ``fraction`` (1%) of the image, in pixels."""
    return max(1, int(round(fraction * width * height)))


def frame_sample(image: np.ndarray, K: np.ndarray, depth: np.ndarray, plane_ids: np.ndarray,
                 world_from_cam: np.ndarray, plane_params: dict[int, np.ndarray], max_planes: int,
                 min_area: int | None = None) -> dict:
    """One frame sample (dict of tensors, architecture.md) from arrays.

    ``image [H, W, 3]`` uint8, ``depth [H, W]`` metres (0 = invalid), ``plane_ids [H, W]`` global ids (0 =
    non-plane), ``plane_params``: global id -> ``p = n / d`` ``[3]`` in this camera's frame. Planes of at least
    ``min_area`` pixels (default 1% of the image) are kept, largest first (ties: smaller id first), at most
    ``max_planes``; then one non-plane instance covering the valid non-plane pixels, if there are any. Pixels
    of planes that were dropped belong to no instance.
    """
    H, W = plane_ids.shape
    if image.shape != (H, W, 3) or depth.shape != (H, W):
        raise ValueError(f"image {image.shape}, depth {depth.shape} and plane_ids {plane_ids.shape} disagree")
    if min_area is None:
        min_area = default_min_area(W, H)
    ids = plane_ids.astype(np.int64)
    counts = np.bincount(ids.ravel())
    cand = np.flatnonzero(counts >= min_area)
    cand = cand[(cand > 0) & np.isin(cand, np.fromiter(plane_params.keys(), np.int64, len(plane_params)))]
    order = np.lexsort((cand, -counts[cand]))
    keep = cand[order][:max_planes]
    masks = [ids == k for k in keep]
    labels = [1] * len(keep)
    params = [np.asarray(plane_params[int(k)], np.float64) for k in keep]
    gids = [int(k) for k in keep]
    nonplane = (ids == 0) & (depth > 0)
    if nonplane.any():
        masks.append(nonplane)
        labels.append(0)
        params.append(np.zeros(3))
        gids.append(0)
    M = len(masks)
    return {
        "image": torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().div_(255.0),
        "K": torch.as_tensor(np.asarray(K), dtype=torch.float32),
        "depth": torch.as_tensor(np.asarray(depth), dtype=torch.float32),
        "masks": torch.from_numpy(np.stack(masks)) if M else torch.zeros((0, H, W), dtype=torch.bool),
        "labels": torch.tensor(labels, dtype=torch.int64),
        "params": torch.as_tensor(np.stack(params) if M else np.zeros((0, 3)), dtype=torch.float32),
        "plane_ids": torch.tensor(gids, dtype=torch.int64),
        "world_from_cam": torch.as_tensor(np.asarray(world_from_cam), dtype=torch.float32),
    }


def pair_sample(a: dict, b: dict, overlap: float, cam_a_from_cam_b: np.ndarray | None = None) -> dict:
    """A pair sample from two frame samples: relative pose (from the float64 poses when given, else from the
    samples' float32 poses) and instance correspondences ``[C, 2]`` by global plane id."""
    if cam_a_from_cam_b is None:
        rel = torch.linalg.inv(a["world_from_cam"].double()) @ b["world_from_cam"].double()
    else:
        rel = torch.as_tensor(np.asarray(cam_a_from_cam_b, np.float64))
    ia = {int(g): k for k, g in enumerate(a["plane_ids"].tolist()) if g > 0}
    corr = [(ia[int(g)], k) for k, g in enumerate(b["plane_ids"].tolist()) if g > 0 and int(g) in ia]
    corr.sort()
    return {"a": a, "b": b, "cam_a_from_cam_b": rel.float(),
            "corr": torch.tensor(corr, dtype=torch.int64).reshape(-1, 2), "overlap": float(overlap)}


def collate_frames(frames: list[dict]) -> dict:
    """Stack ``image [B, 3, H, W]``, ``K [B, 3, 3]``, ``depth [B, H, W]``, ``world_from_cam [B, 4, 4]``; keep
    ``targets``: a list of per-frame dicts with ``masks``, ``labels``, ``params``, ``plane_ids``."""
    if not frames:
        raise ValueError("collate_frames needs at least one frame")
    shapes = {tuple(f["image"].shape) for f in frames}
    if len(shapes) != 1:
        raise ValueError(f"collate_frames needs frames of one size, got image shapes {sorted(shapes)}")
    out = {k: torch.stack([f[k] for f in frames]) for k in ("image", "K", "depth", "world_from_cam")}
    out["targets"] = [{k: f[k] for k in ("masks", "labels", "params", "plane_ids")} for f in frames]
    return out


def collate_pairs(pairs: list[dict]) -> dict:
    """``{"a": collate_frames(...), "b": collate_frames(...), "cam_a_from_cam_b": [B, 4, 4], "corr": [[C, 2]],
    "overlap": [B]}``."""
    if not pairs:
        raise ValueError("collate_pairs needs at least one pair")
    return {"a": collate_frames([p["a"] for p in pairs]), "b": collate_frames([p["b"] for p in pairs]),
            "cam_a_from_cam_b": torch.stack([p["cam_a_from_cam_b"] for p in pairs]),
            "corr": [p["corr"] for p in pairs],
            "overlap": torch.tensor([p["overlap"] for p in pairs], dtype=torch.float32)}
