"""Matterport3D two-view planes in the SparsePlanes layout as seqplanes pair samples (torch ``Dataset``).

Layout (SparsePlanes docs/data.md; every convention conversion is in ``conventions.py``)::

    ROOT/mp3d_planercnn_json/cached_set_{train,val,test}.json   pairs: "0", "1", "rel_pose", "gt_corrs"
    ROOT/rgb/<house>/<id>.png                                    Habitat colour, RGBA, 640 x 480
    ROOT/observations/<house>/<id>.pkl                           Habitat observations: color_sensor,
                                                                 depth_sensor (metres), semantic_sensor
                                                                 (plane instance id, 0 = non-plane)

(``obversions/``, as NOPE-SAC's README spells it, is found too.) Pair sample ``a`` is the json's view ``"1"``
(the papers' reference frame), ``b`` its view ``"0"``. Intrinsics are the renders' fixed ``MP3D_K``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image

from seqplanes import geometry
from seqplanes.datasets import conventions as conv
from seqplanes.datasets import safe_pickle
from seqplanes.datasets.samples import TwoViewJsonDataset, annotation_mask, view_planes
from seqplanes.errors import InputError

SPLITS = ("train", "val", "test")
MASK_SOURCES = ("auto", "semantic", "annotations")


def semantic_masks(semantic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plane masks ``[P, H, W]`` and their ids ``[P]`` from a Habitat plane-id map (0 = non-plane), in
    increasing id order: the order SparsePlanes wrote the annotations in (``render_plane.py`` numbers the
    planes of a view by sorted instance id), which PlaneRecTR++'s reader relies on too."""
    ids = np.unique(semantic)
    ids = ids[ids != 0]
    return semantic[None] == ids[:, None, None], ids


class MP3DPairs(TwoViewJsonDataset):
    """Matterport3D two-view split of SparsePlanes (``split`` = ``"train"``, ``"val"`` or ``"test"``).

    Args:
        root: the dataset folder (see the module docstring).
        size: ``(w, h)`` of the samples; default 640 x 480.
        max_planes / min_area: instance selection of the frame samples (architecture.md).
        mask_source: ``"semantic"`` takes the plane masks from the observation's ``semantic_sensor`` (the
            k-th smallest non-zero id is annotation k, as PlaneRecTR++ reads them); ``"annotations"`` decodes
            the json's segmentations (polygons or RLE); ``"auto"`` (default) uses the semantic map when its
            plane count equals the annotation count and the json's segmentations otherwise.
    """

    def __init__(self, root: str | os.PathLike, split: str = "train", *, size: tuple[int, int] | None = None,
                 max_planes: int = 30, min_area: int = 1, mask_source: str = "auto"):
        if split not in SPLITS:
            raise InputError(f"Matterport3D split {split!r} is not one of {SPLITS}")
        if mask_source not in MASK_SOURCES:
            raise InputError(f"mask_source {mask_source!r} is not one of {MASK_SOURCES}")
        self.mask_source = mask_source
        super().__init__(root, split, f"cached_set_{split}.json", "mp3d_planercnn_json", size=size,
                         max_planes=max_planes, min_area=min_area)
        obs = [self.root / name for name in ("observations", "obversions")]
        self.observations_dir = next((p for p in obs if p.is_dir()), obs[0])

    def _house_and_id(self, view: dict) -> tuple[str, str]:
        parts = Path(str(view.get("file_name", ""))).parts
        if len(parts) >= 2:
            return parts[-2], Path(parts[-1]).stem
        house, _, img = str(view.get("image_id", "")).partition("_")
        if not img:
            raise InputError(f"{self.json_path}: cannot tell the house of view {view.get('image_id')!r}")
        return house, img

    def _read_view(self, view: dict) -> dict:
        house, img = self._house_and_id(view)
        obs_path = self.observations_dir / house / f"{img}.pkl"
        obs = safe_pickle.load(obs_path)
        if not isinstance(obs, dict) or "depth_sensor" not in obs:
            raise InputError(f"{obs_path} is not a Habitat observation dict with a depth_sensor")
        rgb_path = self.root / "rgb" / house / f"{img}.png"
        if rgb_path.is_file():
            image = np.asarray(Image.open(rgb_path).convert("RGB"))
        elif "color_sensor" in obs:  # the same render, kept in the observation
            image = np.ascontiguousarray(np.asarray(obs["color_sensor"])[..., :3]).astype(np.uint8)
        else:
            raise InputError(f"{rgb_path} is missing and {obs_path} holds no color_sensor; extract rgb.zip")
        H, W = image.shape[:2]
        depth = np.asarray(obs["depth_sensor"], dtype=np.float32).reshape(H, W)
        K = geometry.scale_intrinsics(conv.MP3D_K, W / conv.MP3D_SIZE[0], H / conv.MP3D_SIZE[1])
        params, valid = view_planes(view, f"{self.json_path} view {view.get('image_id')}")
        masks = None
        if self.mask_source in ("auto", "semantic"):
            if "semantic_sensor" not in obs:
                raise InputError(f"{obs_path} holds no semantic_sensor; use mask_source='annotations'")
            sem, _ = semantic_masks(np.asarray(obs["semantic_sensor"]).reshape(H, W))
            if len(sem) == len(params):
                masks = sem
            elif self.mask_source == "semantic":
                raise InputError(
                    f"{obs_path} has {len(sem)} plane ids but the json {len(params)} planes; "
                    "use mask_source='annotations' (or 'auto')"
                )
        if masks is None:
            anns = view.get("annotations", [])
            masks = np.stack([annotation_mask(a["segmentation"], H, W) for a in anns]) if anns else \
                np.zeros((0, H, W), dtype=bool)
        return {"image": image, "K": K, "depth": depth, "masks": masks, "params": params, "valid": valid}
