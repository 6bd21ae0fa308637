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
from seqplanes.datasets.samples import encode_rle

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


def write_nopesac_room(root: Path, monkeypatch, split: str = "test", scene: str = "scene0707_00",
                       annotated: frozenset = frozenset({1, 3, 4, 5, 6})) -> tuple[View, View]:
    """The box-room pair of :func:`two_views` written in the NOPE-SAC layout (views "0" = frame 20, "1" = frame
    60; the ceiling, plane 2, unannotated; annotations in shuffled order). Returns the two rendered views."""
    BitMasks = fake_detectron2(monkeypatch)
    v0, v1 = two_views()
    ids0, masks0, params0 = view_planes_of(v0, set(annotated), order_seed=3)
    ids1, masks1, params1 = view_planes_of(v1, set(annotated), order_seed=4)
    j0 = write_nopesac_view(root, BitMasks, scene, 20, v0.image, v0.depth, masks0, params0, v0.K)
    j1 = write_nopesac_view(root, BitMasks, scene, 60, v1.image, v1.depth, masks1, params1, v1.K)
    pair = {"0": j0, "1": j1, "rel_pose": nopesac_rel_pose(v0.world_from_cam, v1.world_from_cam),
            "gt_corrs": gt_corrs(ids0, ids1)}
    write_nopesac_json(root, split, [pair])
    return v0, v1


def gt_corrs(ids0: list[int], ids1: list[int]) -> list[list[int]]:
    """NOPE-SAC's gt_corrs: [local index in view "0", local index in view "1"] of equal global ids."""
    return [[i, j] for i, a in enumerate(ids0) for j, b in enumerate(ids1) if a == b]


# --------------------------------------------------------------------------------------------------
# SparsePlanes Matterport3D layout
# --------------------------------------------------------------------------------------------------


def habitat_camera(world_from_cam: np.ndarray) -> dict:
    """The json ``camera`` of a view: Habitat agent pose (OpenGL camera axes), quaternion (w, x, y, z)."""
    R_gl = world_from_cam[:3, :3] @ conv.OPENGL_FROM_OPENCV
    q = conv.quat_wxyz_from_xyzw(g.matrix_to_quat(R_gl))
    return {"position": world_from_cam[:3, 3].tolist(), "rotation": q.tolist()}


def write_mp3d_view(root: Path, house: str, img: str, view: View, annotated: set[int], instance_ids: dict,
                    obs_dir: str = "observations", write_rgb: bool = True,
                    color_in_obs: bool = True) -> tuple[dict, list]:
    """One view's files in the SparsePlanes layout; returns (json entry, world ids in annotation order).

    The semantic map holds house-level instance ids ``instance_ids[world id]`` (0 = non-plane); annotations
    are written in increasing instance id, as ``render_plane.py`` numbers the planes of a view.
    """
    H, W = view.depth.shape
    visible = [int(i) for i in np.unique(view.ids) if int(i) in annotated]
    visible.sort(key=lambda i: instance_ids[i])
    semantic = np.zeros((H, W), np.uint32)
    for i in visible:
        semantic[view.ids == i] = instance_ids[i]
    rgba = np.concatenate([view.image, np.full((H, W, 1), 255, np.uint8)], axis=2)
    if write_rgb:
        (root / "rgb" / house).mkdir(parents=True, exist_ok=True)
        Image.fromarray(rgba, mode="RGBA").save(root / "rgb" / house / f"{img}.png")
    obs = {"depth_sensor": view.depth.astype(np.float32), "semantic_sensor": semantic}
    if color_in_obs:
        obs["color_sensor"] = rgba
    (root / obs_dir / house).mkdir(parents=True, exist_ok=True)
    with open(root / obs_dir / house / f"{img}.pkl", "wb") as f:
        pickle.dump(obs, f)
    anns = []
    for k, i in enumerate(visible):
        m = view.ids == i
        ys, xs = np.nonzero(m)
        anns.append({"id": k, "image_id": f"{house}_{img}", "category_id": 0, "iscrowd": 0, "area": int(m.sum()),
                     "bbox": [int(xs.min()), int(ys.min()), int(np.ptp(xs) + 1), int(np.ptp(ys) + 1)],
                     "bbox_mode": 1, "width": W, "height": H, "segmentation": encode_rle(m),
                     "plane": conv.nd_from_param(view.plane_params(i)).tolist()})
    entry = {"file_name": f"/Pool1/users/jinlinyi/dataset/mp3d_rpnet_v4_sep20/rgb/{house}/{img}.png",
             "image_id": f"{house}_{img}", "height": H, "width": W, "camera": habitat_camera(view.world_from_cam),
             "annotations": anns}
    return entry, visible


def write_mp3d_json(root: Path, split: str, pairs: list[dict]) -> Path:
    path = root / "mp3d_planercnn_json" / f"cached_set_{split}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"info": "test", "categories": [{"id": 0, "name": "plane"}], "data": pairs}))
    return path


def sparseplanes_rel_pose(cam0: dict, cam1: dict) -> dict:
    """SparsePlanes' rel_pose from the two json cameras: A's (view "0") pose in B's (view "1") frame."""
    from scipy.spatial.transform import Rotation

    def mat(cam):
        w, x, y, z = cam["rotation"]
        return g.make_pose(Rotation.from_quat([x, y, z, w]).as_matrix(), cam["position"])

    T = np.linalg.inv(mat(cam1)) @ mat(cam0)
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return {"position": T[:3, 3].tolist(), "rotation": [w, x, y, z]}


# --------------------------------------------------------------------------------------------------
# PlaneRecTR ScanNetv1 layout
# --------------------------------------------------------------------------------------------------

SCANNETV1_K640 = [[517.97, 0.0, 320.0], [0.0, 517.97, 240.0], [0.0, 0.0, 1.0]]


def planerectr_depth(params: np.ndarray, seg: np.ndarray, raw: np.ndarray) -> np.ndarray:
    """PlaneRecTR's plane2depth: rays at ``K640^-1 [x / w * 640, y / h * 480, 1]``, sensor depth off planes."""
    H, W = seg.shape
    x, y = np.meshgrid(np.arange(W) / W * 640.0, np.arange(H) / H * 480.0)
    rays = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(np.array(SCANNETV1_K640)).T
    depth = raw.astype(np.float64).copy()
    for k, p in enumerate(params):
        m = seg == k
        depth[m] = 1.0 / (rays[m] @ p)
    return depth


def write_scannetv1(root: Path, split: str, views: list[View], annotated: set[int]) -> Path:
    """npz files and the json index as generate_scannetv1_plane_dataset.py writes them (BGR images, n/d planes
    in OpenCV axes, planar depth from their formula, 20 = non-plane)."""
    (root / split).mkdir(parents=True, exist_ok=True)
    anns = []
    for i, view in enumerate(views):
        ids = [int(k) for k in np.unique(view.ids) if int(k) in annotated]
        ids.sort(key=lambda k: -int((view.ids == k).sum()))
        seg = np.full(view.ids.shape, 20, np.uint8)
        for k, wid in enumerate(ids):
            seg[view.ids == wid] = k
        params = np.array([view.plane_params(w) for w in ids]).reshape(-1, 3)
        raw = view.depth.copy()
        raw[::7, ::5] = 0.0  # sensor holes
        depth = planerectr_depth(params, seg, raw)[None].astype(np.float32)
        np.savez(root / split / f"{i}_d2.npz", image=view.image[..., ::-1].copy(), plane=params.astype(np.float32),
                 depth=depth, raw_depth=raw, segmentation=seg, num_planes=np.array([len(ids)]))
        anns.append({"image_id": f"scene0000_00_frame-{i:06d}", "image_format": "CV2_BGR",
                     "width": view.depth.shape[1], "height": view.depth.shape[0],
                     "npz_file_name": f"/home/jingjia/data/planerecon/scannetv1_plane/{split}/{i}_d2.npz",
                     "segments_info": [{"id": k, "bbox": [0, 0, 1, 1], "bbox_mode": 1, "iscrowd": 0,
                                        "area": int((seg == k).sum())} for k in range(len(ids))]})
    path = root / f"scannetv1_plane_len{len(views)}_{split}.json"
    path.write_text(json.dumps({"info": {"description": "test"}, "camera": SCANNETV1_K640,
                                "categories": [{"id": 1, "name": "plane"}], "annotations": anns}))
    return path
