"""Shared pieces of the dataset readers: decoding the jsons' mask formats and building seqplanes' sample dicts.

Samples follow docs/architecture.md "Training / dataset samples" exactly (the synthetic datasets' type).
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
from torch.utils.data import Dataset

from seqplanes import geometry
from seqplanes import samples as schema
from seqplanes.datasets import conventions as conv
from seqplanes.errors import InputError

# --------------------------------------------------------------------------------------------------
# Mask formats of the jsons (COCO-style polygons and run-length encodings)
# --------------------------------------------------------------------------------------------------


def rasterize_polygons(polygons, height: int, width: int) -> np.ndarray:
    """Union of COCO-style polygons ``[[x0, y0, x1, y1, ...], ...]`` as an ``[H, W]`` bool mask.

    Vertices are pixel indices (as ``cv2.findContours`` gives them: the boundary pixels themselves), so a
    polygon through the corner pixels of a filled rectangle gives back exactly that rectangle. Like
    pycocotools' ``merge`` of the polygons, inner rings (holes) are filled rather than subtracted.
    """
    canvas = Image.new("1", (int(width), int(height)), 0)
    draw = ImageDraw.Draw(canvas)
    for poly in polygons:
        xy = np.asarray(poly, dtype=np.float64).reshape(-1)
        if xy.size % 2 or xy.size < 2:
            raise ValueError(f"a polygon needs an even number of coordinates, got {xy.size}")
        pts = [(float(x), float(y)) for x, y in xy.reshape(-1, 2)]
        if len(pts) == 1:
            draw.point(pts, fill=1)
        else:
            draw.polygon(pts, fill=1, outline=1)
    return np.asarray(canvas, dtype=bool)


def rle_counts_from_string(counts: str) -> list[int]:
    """Run lengths of a COCO compressed RLE string (5 bits a character, offset 48, runs after the second
    stored as the difference to the run two before)."""
    runs: list[int] = []
    data = counts.encode("ascii") if isinstance(counts, str) else bytes(counts)
    p = 0
    while p < len(data):
        x, k, more = 0, 0, True
        while more:
            if p >= len(data):
                raise ValueError("truncated RLE string")
            c = data[p] - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)  # sign extension of the last 5-bit group
        if len(runs) > 2:
            x += runs[-2]
        runs.append(x)
    return runs


def rle_string_from_counts(runs) -> str:
    """Inverse of :func:`rle_counts_from_string` (used to write data in the COCO format)."""
    out = bytearray()
    runs = [int(r) for r in runs]
    for i, r in enumerate(runs):
        x = r - runs[i - 2] if i > 2 else r
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(c + 48)
    return out.decode("ascii")


def decode_rle(rle: dict) -> np.ndarray:
    """``[H, W]`` bool mask of a COCO RLE ``{"size": [H, W], "counts": str | list}`` (column-major runs,
    starting with a run of zeros)."""
    try:
        height, width = (int(v) for v in rle["size"])
        counts = rle["counts"]
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"an RLE needs 'size' [H, W] and 'counts', got keys {sorted(rle)}") from None
    runs = rle_counts_from_string(counts) if isinstance(counts, (str, bytes)) else [int(c) for c in counts]
    if any(r < 0 for r in runs) or sum(runs) != height * width:
        raise ValueError(f"RLE runs sum to {sum(runs)}, not H * W = {height * width}")
    values = np.zeros(len(runs), dtype=bool)
    values[1::2] = True
    flat = np.repeat(values, runs)
    return flat.reshape(width, height).T.copy()  # runs walk down the columns (Fortran order)


def encode_rle(mask: np.ndarray) -> dict:
    """COCO compressed RLE of an ``[H, W]`` bool mask (inverse of :func:`decode_rle`)."""
    mask = np.asarray(mask, dtype=bool)
    flat = mask.T.reshape(-1).astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        runs = [0] + runs
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": rle_string_from_counts(runs)}


def annotation_mask(segmentation, height: int, width: int) -> np.ndarray:
    """``[H, W]`` bool mask of a json annotation's ``segmentation`` (polygon list or RLE dict)."""
    if isinstance(segmentation, dict):
        mask = decode_rle(segmentation)
        if mask.shape != (height, width):
            raise ValueError(f"RLE of size {mask.shape} in an image of size {(height, width)}")
        return mask
    if isinstance(segmentation, list):
        return rasterize_polygons(segmentation, height, width)
    raise ValueError(f"segmentation must be a polygon list or an RLE dict, got {type(segmentation).__name__}")


# --------------------------------------------------------------------------------------------------
# Resizing
# --------------------------------------------------------------------------------------------------


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``[H, W, 3]`` uint8 -> ``[h, w, 3]`` (bilinear) with ``size = (w, h)``."""
    if image.shape[1::-1] == tuple(size):
        return image
    return np.asarray(Image.fromarray(image).resize(tuple(size), Image.BILINEAR))


def resize_nearest(array: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``[H, W]`` (or ``[N, H, W]``) bool / float32 / int map -> ``(w, h)`` by nearest neighbour."""
    if array.shape[-1:-3:-1] == tuple(size):
        return array
    if array.ndim == 3:
        return np.stack([resize_nearest(a, size) for a in array]) if len(array) else np.zeros(
            (0, size[1], size[0]), dtype=array.dtype
        )
    dtype = array.dtype
    src = array.astype(np.uint8) if dtype == np.bool_ else array.astype(np.float32)
    out = np.asarray(Image.fromarray(src).resize(tuple(size), Image.NEAREST))
    return out.astype(dtype)


# --------------------------------------------------------------------------------------------------
# Samples
# --------------------------------------------------------------------------------------------------


def plane_ids_from_corr(num_a: int, num_b: int, corr) -> tuple[np.ndarray, np.ndarray]:
    """Global plane ids (1-based) for two views from their correspondences ``[C, 2]`` (plane in a, plane in
    b): a's planes get ``1 .. num_a``, each corresponding plane of b its partner's id, the rest new ids."""
    ids_a = np.arange(1, num_a + 1, dtype=np.int64)
    ids_b = np.zeros(num_b, dtype=np.int64)
    corr = np.asarray(corr, dtype=np.int64).reshape(-1, 2)
    for i, j in corr:
        if not (0 <= i < num_a and 0 <= j < num_b):
            raise ValueError(f"correspondence ({i}, {j}) is outside {num_a} x {num_b} planes")
        if ids_b[j] and ids_b[j] != ids_a[i]:
            raise ValueError(f"plane {j} of view b corresponds to two planes of view a")
        ids_b[j] = ids_a[i]
    free = ids_b == 0
    ids_b[free] = num_a + 1 + np.arange(int(free.sum()))
    return ids_a, ids_b


def frame_sample(
    image: np.ndarray,
    K: np.ndarray,
    depth: np.ndarray,
    plane_masks: np.ndarray,
    plane_params: np.ndarray,
    plane_ids: np.ndarray,
    world_from_cam: np.ndarray,
    *,
    max_planes: int,
    min_area: int,
    size: tuple[int, int] | None = None,
    valid: np.ndarray | None = None,
) -> dict:
    """One frame sample (architecture.md), built by the shared sample code (``seqplanes.samples``).

    Args:
        image: ``[H, W, 3]`` uint8 RGB. K: ``[3, 3]`` ours. depth: ``[H, W]`` metres, 0 = invalid.
        plane_masks: ``[P, H, W]`` bool. plane_params: ``[P, 3]`` ``p = n / d``. plane_ids: ``[P]`` distinct
            global ids >= 1. world_from_cam: ``[4, 4]``. size: ``(w, h)`` to resize to (``K`` scaled), or None.
        valid: ``[P]`` bool, or None for all; an invalid plane (undefined parameters) is never an instance,
            and its pixels are not non-plane either.

    The masks are painted into a plane-id map (where masks overlap, the later plane wins) and handed to
    ``seqplanes.samples.frame_sample``: planes of at least ``min_area`` pixels, largest first, at most
    ``max_planes``, then one non-plane instance over the valid-depth pixels of no plane.
    """
    H, W = image.shape[:2]
    P = len(plane_params)
    if image.shape != (H, W, 3) or image.dtype != np.uint8:
        raise ValueError(f"image must be [H, W, 3] uint8, got {image.shape} {image.dtype}")
    if plane_masks.shape != (P, H, W) or depth.shape != (H, W) or np.shape(plane_ids) != (P,):
        raise ValueError(
            f"masks {plane_masks.shape}, depth {depth.shape}, ids {np.shape(plane_ids)} do not fit "
            f"{P} planes of an image {H}x{W}"
        )
    plane_ids = np.asarray(plane_ids, dtype=np.int64)
    if P and (plane_ids.min() < 1 or len(np.unique(plane_ids)) != P):
        raise ValueError(f"plane ids must be distinct and >= 1, got {plane_ids.tolist()}")
    K = np.asarray(K, dtype=np.float64)
    if size is not None and tuple(size) != (W, H):
        w, h = (int(v) for v in size)
        image = resize_image(image, (w, h))
        depth = resize_nearest(depth.astype(np.float32), (w, h))
        plane_masks = resize_nearest(plane_masks.astype(bool), (w, h))
        K = geometry.scale_intrinsics(K, w / W, h / H)
        H, W = h, w
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    ok = np.ones(P, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    # invalid planes get ids above every real one and no parameters: in no instance, and not non-plane
    paint = np.where(ok, plane_ids, plane_ids.max(initial=0) + 1 + np.arange(P))
    id_map = np.zeros((H, W), dtype=np.int64)
    for k in range(P):
        id_map[plane_masks[k]] = paint[k]
    params = {int(plane_ids[k]): np.asarray(plane_params[k], dtype=np.float64) for k in range(P) if ok[k]}
    return schema.frame_sample(image, K, depth, id_map, np.asarray(world_from_cam, dtype=np.float64),
                                      params, int(max_planes), max(int(min_area), 1))


# --------------------------------------------------------------------------------------------------
# Two-view jsons (NOPE-SAC and SparsePlanes share the format)
# --------------------------------------------------------------------------------------------------


def find_json(root: Path, name: str, subdir: str) -> Path:
    """``root/subdir/name`` or ``root/name``; ``InputError`` naming both when neither exists."""
    for path in (root / subdir / name, root / name):
        if path.is_file():
            return path
    raise InputError(
        f"found neither {root / subdir / name} nor {root / name}; point `root` at the dataset folder laid out "
        "as docs/datasets.md describes"
    )


def load_pairs_json(path: Path) -> list[dict]:
    """The ``data`` list of a two-view json (NOPE-SAC / SparsePlanes), checked for the keys we use."""
    try:
        with open(path) as f:
            summary = json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"{path} is not valid JSON ({e}); re-download it") from None
    data = summary.get("data") if isinstance(summary, dict) else None
    if not isinstance(data, list):
        raise InputError(f"{path} has no 'data' list of pairs; is it a cached_set_*.json of the two-view split?")
    for i, pair in enumerate(data[:1]):
        missing = {"0", "1", "rel_pose", "gt_corrs"} - set(pair)
        if missing:
            raise InputError(f"{path}: pair {i} lacks {sorted(missing)}; is it a cached_set_*.json?")
    return data


def view_planes(view: dict, source: str) -> tuple[np.ndarray, np.ndarray]:
    """``(params [P, 3] n/d, valid [P] bool)`` of a json view's annotations (``n * d`` on disk); a zero plane
    (through the camera) is marked invalid rather than failing the whole pair."""
    anns = view.get("annotations", [])
    nd = np.array([a["plane"] for a in anns], dtype=np.float64).reshape(-1, 3)
    valid = np.isfinite(nd).all(1) & ((nd * nd).sum(1) > 1e-12)
    params = np.zeros_like(nd)
    if valid.any():
        params[valid] = conv.param_from_nd(nd[valid])
    if not valid.all():
        warnings.warn(f"{source}: {int((~valid).sum())} plane(s) with a zero n*d vector are ignored", stacklevel=3)
    return params, valid


def build_pair(va: dict, vb: dict, corr: np.ndarray, cam_a_from_cam_b: np.ndarray, *, size, max_planes: int,
               min_area: int) -> dict:
    """A pair sample from two decoded views (``image``, ``K``, ``depth``, ``masks``, ``params``, ``valid``),
    the correspondences ``[C, 2]`` (plane in a, plane in b) and ``cam_a_from_cam_b``; world = camera a.

    Correspondences become shared global plane ids, so ``corr`` of the sample follows from them exactly as in
    the synthetic datasets; ``overlap`` is ``geometry.pair_overlap`` of the two depth maps (view a's ``K``).
    """
    ids_a, ids_b = plane_ids_from_corr(len(va["params"]), len(vb["params"]), corr)
    kw = {"max_planes": max_planes, "min_area": min_area, "size": size}
    fa = frame_sample(va["image"], va["K"], va["depth"], va["masks"], va["params"], ids_a, np.eye(4),
                      valid=va.get("valid"), **kw)
    fb = frame_sample(vb["image"], vb["K"], vb["depth"], vb["masks"], vb["params"], ids_b, cam_a_from_cam_b,
                      valid=vb.get("valid"), **kw)
    T = np.asarray(cam_a_from_cam_b, dtype=np.float64)
    depth_b = fb["depth"].numpy()
    if depth_b.shape != fa["depth"].shape:
        raise ValueError(f"the two views differ in size: {tuple(fa['depth'].shape)} and {depth_b.shape}")
    overlap = geometry.pair_overlap(fa["depth"].numpy(), depth_b, fa["K"].double().numpy(), T)
    return schema.pair_sample(fa, fb, overlap, T)


def pair_corr_and_pose(pair: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(corr [C, 2] as (plane in a, plane in b), cam_a_from_cam_b)`` of a json pair (a = view "1")."""
    # gt_corrs rows are (plane in view "0", plane in view "1"): swap into (plane in a, plane in b)
    corr = np.asarray(pair["gt_corrs"], dtype=np.int64).reshape(-1, 2)[:, ::-1]
    return corr, conv.cam_a_from_cam_b_from_rel_pose(pair["rel_pose"])


class TwoViewJsonDataset(Dataset):
    """Base of the readers of NOPE-SAC / SparsePlanes two-view jsons: pair samples, or single views of them.

    Subclasses check their own arguments, call ``__init__`` and implement
    ``_read_view(view_json) -> {"image", "K", "depth", "masks", "params", "valid"}``.
    """

    def __init__(self, root: str | os.PathLike, split: str, json_name: str, json_subdir: str, *,
                 size: tuple[int, int] | None, max_planes: int, min_area: int):
        """Loads the pairs of ``root/json_subdir/json_name`` (or ``root/json_name``); ``size`` ``(w, h)`` or None
        (the files' size), ``max_planes`` / ``min_area`` the instance selection of the samples."""
        self.root = Path(root)
        self.split = split
        self.size = size
        self.max_planes = int(max_planes)
        self.min_area = int(min_area)
        self.json_path = find_json(self.root, json_name, json_subdir)
        self.pairs = load_pairs_json(self.json_path)

    def _read_view(self, view: dict) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_id(self, index: int) -> str:
        """``"<image_id of a>__<image_id of b>"`` of pair ``index``."""
        p = self.pairs[index]
        return f"{p[conv.REFERENCE_VIEW]['image_id']}__{p[conv.OTHER_VIEW]['image_id']}"

    def __getitem__(self, index: int) -> dict:
        pair = self.pairs[index]
        va = self._read_view(pair[conv.REFERENCE_VIEW])
        vb = self._read_view(pair[conv.OTHER_VIEW])
        corr, cam_a_from_cam_b = pair_corr_and_pose(pair)
        return build_pair(va, vb, corr, cam_a_from_cam_b, size=self.size, max_planes=self.max_planes,
                          min_area=self.min_area)

    def view_sample(self, index: int, which: str) -> dict:
        """Frame sample of view ``which`` (``"a"`` or ``"b"``) of pair ``index``, reading only that view; plane
        ids and ``world_from_cam`` are those of the pair sample."""
        if which not in ("a", "b"):
            raise ValueError(f"which must be 'a' or 'b', got {which!r}")
        pair = self.pairs[index]
        corr, cam_a_from_cam_b = pair_corr_and_pose(pair)
        n_a = len(pair[conv.REFERENCE_VIEW].get("annotations", []))
        n_b = len(pair[conv.OTHER_VIEW].get("annotations", []))
        ids_a, ids_b = plane_ids_from_corr(n_a, n_b, corr)
        key, ids, pose = ((conv.REFERENCE_VIEW, ids_a, np.eye(4)) if which == "a"
                          else (conv.OTHER_VIEW, ids_b, cam_a_from_cam_b))
        v = self._read_view(pair[key])
        return frame_sample(v["image"], v["K"], v["depth"], v["masks"], v["params"], ids, pose, valid=v["valid"],
                            max_planes=self.max_planes, min_area=self.min_area, size=self.size)


class PairViews(Dataset):
    """The single views of a two-view dataset as frame samples: item ``2 i`` is view a of pair ``i``, item
    ``2 i + 1`` its view b (for monocular training on a two-view split)."""

    def __init__(self, pairs: TwoViewJsonDataset):
        self.pairs = pairs

    def __len__(self) -> int:
        return 2 * len(self.pairs)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(index)
        return self.pairs.view_sample(index // 2, "ab"[index % 2])
