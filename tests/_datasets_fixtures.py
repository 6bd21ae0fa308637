"""Test helpers for seqplanes.datasets: an exact box-room renderer and writers of tiny datasets in the authors'
on-disk layouts (NOPE-SAC ScanNetv2, SparsePlanes Matterport3D, PlaneRecTR ScanNetv1), with known answers.

The writers reproduce the files as the authors' scripts write them (keys, paths, conventions: ``n * d`` planes,
Habitat-axis ``rel_pose`` with (w, x, y, z) quaternions, integer pixel centres in ``camera_K``, BGR npz images,
detectron2 ``BitMasks`` pickles); they are independent of the readers except for the convention functions,
which tests/test_datasets_conventions.py checks against the authors' own formulas.
"""

from __future__ import annotations

import json
import pickle
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from seqplanes import geometry as g
from seqplanes.datasets import conventions as conv

# --------------------------------------------------------------------------------------------------
# An exact box room: every ray from inside hits exactly one wall first
# --------------------------------------------------------------------------------------------------

# world planes n . X = d (world origin inside, d > 0); id = index + 1; OpenCV-like world (y down)
ROOM = [
    (np.array([0.0, 1.0, 0.0]), 1.2),  # 1 floor
    (np.array([0.0, -1.0, 0.0]), 1.3),  # 2 ceiling
    (np.array([1.0, 0.0, 0.0]), 2.0),  # 3 right wall
    (np.array([-1.0, 0.0, 0.0]), 2.1),  # 4 left wall
    (np.array([0.0, 0.0, 1.0]), 4.0),  # 5 far wall
    (np.array([0.0, 0.0, -1.0]), 3.0),  # 6 back wall
]
COLOURS = np.array([[0, 0, 0], [200, 60, 40], [40, 200, 60], [60, 40, 200], [220, 220, 40], [40, 220, 220],
                    [220, 40, 220]], np.uint8)


@dataclass
class View:
    image: np.ndarray  # [H, W, 3] uint8 RGB
    depth: np.ndarray  # [H, W] float32 z-depth
    ids: np.ndarray  # [H, W] int world plane id (1-based)
    K: np.ndarray  # ours
    world_from_cam: np.ndarray

    def plane_params(self, plane_id: int) -> np.ndarray:
        """``p = n / d`` of world plane ``plane_id`` in this camera (OpenCV axes)."""
        n, d = ROOM[plane_id - 1]
        n_c, d_c = g.transform_plane(g.invert(self.world_from_cam), n, d)
        return g.plane_to_param(n_c, d_c)


def render_room(world_from_cam: np.ndarray, K: np.ndarray, H: int, W: int) -> View:
    rays = g.pixel_rays(K, H, W).reshape(-1, 3)
    R, c = world_from_cam[:3, :3], world_from_cam[:3, 3]
    dirs = rays @ R.T
    t = np.full((len(rays), len(ROOM)), np.inf)
    for k, (n, d) in enumerate(ROOM):
        nd = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            tk = (d - n @ c) / nd
        t[:, k] = np.where((nd > 1e-12) & (tk > 0), tk, np.inf)
    k = t.argmin(1)
    depth = t[np.arange(len(rays)), k].reshape(H, W)  # rays have z = 1, so t is z-depth
    ids = (k + 1).reshape(H, W)
    return View(COLOURS[ids], depth.astype(np.float32), ids, K.copy(), world_from_cam.copy())


def two_views(H: int = 48, W: int = 64) -> tuple[View, View]:
    """Views "0" and "1" of the room with a real overlap (about 30 degrees of yaw apart)."""
    K = np.array([[50.0, 0.0, W / 2], [0.0, 50.0, H / 2], [0.0, 0.0, 1.0]])
    P0 = g.make_pose(g.so3_exp(np.array([0.05, 0.35, 0.02])), [0.3, 0.1, -0.5])
    P1 = g.make_pose(g.so3_exp(np.array([-0.04, -0.2, 0.03])), [-0.4, 0.0, 0.2])
    return render_room(P0, K, H, W), render_room(P1, K, H, W)


# --------------------------------------------------------------------------------------------------
# detectron2's BitMasks, for writing pickles as NOPE-SAC does
# --------------------------------------------------------------------------------------------------


def fake_detectron2(monkeypatch):
    """Install a stand-in ``detectron2.structures.masks.BitMasks`` (detectron2's attributes: ``tensor`` bool,
    ``image_size = tensor.shape[1:]``) so ``pickle`` writes exactly the globals NOPE-SAC's files name."""
    mod = types.ModuleType("detectron2.structures.masks")

    class BitMasks:
        def __init__(self, tensor):
            self.tensor = torch.as_tensor(tensor, dtype=torch.bool)
            self.image_size = self.tensor.shape[1:]

    BitMasks.__module__ = "detectron2.structures.masks"
    BitMasks.__qualname__ = "BitMasks"
    mod.BitMasks = BitMasks
    for name in ("detectron2", "detectron2.structures"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    monkeypatch.setitem(sys.modules, "detectron2.structures.masks", mod)
    return BitMasks


def box_polygon(mask: np.ndarray) -> list[list[float]]:
    """cv2.findContours' polygon of a mask that is one filled rectangle: its corner pixels."""
    ys, xs = np.nonzero(mask)
    x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
    if mask.sum() != (x1 - x0 + 1) * (y1 - y0 + 1):
        raise ValueError("box_polygon needs a rectangular mask")
    return [[float(x0), float(y0), float(x0), float(y1), float(x1), float(y1), float(x1), float(y0)]]


# --------------------------------------------------------------------------------------------------
# NOPE-SAC ScanNetv2 layout
# --------------------------------------------------------------------------------------------------


def write_nopesac_view(root: Path, BitMasks, scene: str, frame: int, image: np.ndarray, depth: np.ndarray,
                       masks: np.ndarray, params: np.ndarray, K: np.ndarray, polygons=None,
                       colour_scale: int = 2, frames_dir: bool = False) -> dict:
    """Write one view's files; return its json entry. ``params`` are ours (n/d), written as n*d."""
    H, W = depth.shape
    scans = root / "scans" / scene / ("frames" if frames_dir else "")
    (scans / "color").mkdir(parents=True, exist_ok=True)
    (scans / "depth").mkdir(parents=True, exist_ok=True)
    big = Image.fromarray(image).resize((W * colour_scale, H * colour_scale), Image.NEAREST)
    big.save(scans / "color" / f"{frame}.jpg", quality=98)
    Image.fromarray(np.round(depth * 1000.0).astype(np.uint16)).save(scans / "depth" / f"{frame}.png")
    ann_dir = root / "twoView_Anns" / scene
    ann_dir.mkdir(parents=True, exist_ok=True)
    with open(ann_dir / f"{frame}.pkl", "wb") as f:
        pickle.dump({"plane_masks": BitMasks(torch.from_numpy(masks.astype(np.float32))),
                     "camera_K": conv.integer_centre_intrinsics(K)}, f)
    nd = conv.nd_from_param(params) if len(params) else np.zeros((0, 3))
    anns = []
    for i, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        anns.append({
            "id": i, "image_id": "", "category_id": 0, "area": float(m.sum()),
            "segmentation": polygons[i] if polygons is not None else [[0.0, 0.0, 1.0, 0.0, 1.0, 1.0]],
            "width": W, "height": H, "plane": nd[i].tolist(), "iscrowd": 0,
            "bbox": [float(xs.min()), float(ys.min()), float(np.ptp(xs) + 1), float(np.ptp(ys) + 1)], "bbox_mode": 1,
        })
    return {"image_id": f"{scene}-{frame}", "file_name": f"ScanNet/scans/{scene}/color/{frame}.jpg",
            "height": H, "width": W, "annotations": anns, "gt_plane_num": len(anns)}


def write_nopesac_json(root: Path, split: str, pairs: list[dict]) -> Path:
    path = root / "scannet_json" / f"cached_set_{split}V2.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"categories": [{"id": 0, "name": "plane"}], "data": pairs}))
    return path


def view_planes_of(view: View, annotated: set[int], order_seed: int) -> tuple[list[int], np.ndarray, np.ndarray]:
    """(world ids in json order, masks [P, H, W], params [P, 3]) of the annotated visible planes, shuffled."""
    ids = [int(i) for i in np.unique(view.ids) if int(i) in annotated]
    np.random.default_rng(order_seed).shuffle(ids)
    masks = np.stack([view.ids == i for i in ids])
    params = np.stack([view.plane_params(i) for i in ids])
    return ids, masks, params


def nopesac_rel_pose(world_from_cam0: np.ndarray, world_from_cam1: np.ndarray) -> dict:
    """rel_pose as NOPE-SAC's generate_scannetv2_data_final.py derives it from ScanNet's OpenCV camera-to-world
    poses, re-derived here with scipy (independent of the code under test)."""
    from scipy.spatial.transform import Rotation

    extr0, extr1 = np.linalg.inv(world_from_cam0), np.linalg.inv(world_from_cam1)
    T_rel = extr1 @ np.linalg.inv(extr0)  # poses[1] @ poses_inv[0]
    mA = np.diag([1.0, -1.0, -1.0])
    R_ = mA @ T_rel[:3, :3] @ np.linalg.inv(mA)
    t_ = mA @ T_rel[:3, 3]
    x, y, z, w = Rotation.from_matrix(R_).as_quat()
    q = np.array([w, x, y, z])
    if q[0] < 0:
        q = -q
    return {"position": t_.tolist(), "rotation": q.tolist()}


def gt_corrs(ids0: list[int], ids1: list[int]) -> list[list[int]]:
    """NOPE-SAC's gt_corrs: [local index in view "0", local index in view "1"] of equal global ids."""
    return [[i, j] for i, a in enumerate(ids0) for j, b in enumerate(ids1) if a == b]
