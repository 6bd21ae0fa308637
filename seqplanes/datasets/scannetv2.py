"""ScanNetv2 two-view planes in the NOPE-SAC layout as seqplanes pair samples (torch ``Dataset``).

Layout (NOPE-SAC README; every convention conversion is in ``conventions.py``)::

    ROOT/scannet_json/cached_set_{train,test}V2.json   pairs: "0", "1", "rel_pose", "gt_corrs"
    ROOT/twoView_Anns/<scene>/<frame>.pkl               {"plane_masks": BitMasks [P, 480, 640], "camera_K"}
    ROOT/scans/<scene>/color/<frame>.jpg                ScanNet colour (1296 x 968, resized to 640 x 480)
    ROOT/scans/<scene>/depth/<frame>.png                ScanNet depth, uint16 millimetres, 640 x 480

(``scans/<scene>/frames/color`` as PlaneRecTR++ lays it out is found too.) Pair sample ``a`` is the json's
view ``"1"`` (the papers' reference frame), ``b`` its view ``"0"``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from PIL import Image

from seqplanes.datasets import conventions as conv
from seqplanes.datasets import safe_pickle
from seqplanes.datasets.samples import (
    TwoViewJsonDataset,
    annotation_mask,
    resize_image,
    view_planes,
)
from seqplanes.errors import InputError

SPLITS = ("train", "test")
_SCENE = re.compile(r"scene\d{4}_\d{2}")


class ScanNetV2Pairs(TwoViewJsonDataset):
    """ScanNetv2 two-view split of NOPE-SAC (``split`` = ``"train"`` or ``"test"``).

    Args:
        root: the dataset folder (see the module docstring).
        size: ``(w, h)`` of the samples; default the annotations' 640 x 480.
        max_planes / min_area: instance selection of the frame samples (architecture.md).
        mask_source: ``"pickle"`` (default) takes the exact masks of ``twoView_Anns``; ``"polygons"``
            rasterises the json's polygons (what the COCO-based AP evaluation of NOPE-SAC compares against; a
            plane's inner holes are filled there).
    """

    def __init__(self, root: str | os.PathLike, split: str = "train", *, size: tuple[int, int] | None = None,
                 max_planes: int = 30, min_area: int = 1, mask_source: str = "pickle"):
        if split not in SPLITS:
            raise InputError(f"ScanNetv2 split {split!r} is not one of {SPLITS}")
        if mask_source not in ("pickle", "polygons"):
            raise InputError(f"mask_source {mask_source!r} is not 'pickle' or 'polygons'")
        self.mask_source = mask_source
        super().__init__(root, split, f"cached_set_{split}V2.json", "scannet_json", size=size,
                         max_planes=max_planes, min_area=min_area)

    # -- files ---------------------------------------------------------------------------------------

    def _scene_and_frame(self, view: dict) -> tuple[str, str]:
        image_id = str(view.get("image_id", ""))
        if "-" in image_id:
            scene, frame = image_id.rsplit("-", 1)
            return scene, frame
        match = _SCENE.search(str(view.get("file_name", "")))
        if not match:
            raise InputError(f"{self.json_path}: cannot tell the scene of view {view.get('file_name')!r}")
        return match.group(), Path(view["file_name"]).stem

    def _color_path(self, scene: str, frame: str, view: dict) -> Path:
        name = Path(str(view.get("file_name", f"{frame}.jpg"))).name
        scans = self.root / "scans" / scene
        for path in (scans / "color" / name, scans / "frames" / "color" / name):
            if path.is_file():
                return path
        raise InputError(
            f"colour image {self.root / 'scans' / scene / 'color' / name} is missing; extract the ScanNet scans "
            "(color/ and depth/ of each scene) under ROOT/scans as docs/datasets.md describes"
        )

    def _read_view(self, view: dict) -> dict:
        scene, frame = self._scene_and_frame(view)
        W, H = int(view.get("width", 640)), int(view.get("height", 480))
        color = self._color_path(scene, frame, view)
        image = np.asarray(Image.open(color).convert("RGB"))
        image = resize_image(image, (W, H))  # their cv2.resize of the 1296 x 968 colour to the depth size
        depth_path = color.parent.parent / "depth" / f"{Path(color).stem}.png"
        try:
            depth = conv.metres_from_millimetres(np.asarray(Image.open(depth_path)))
        except FileNotFoundError:
            raise InputError(f"depth image {depth_path} is missing; extract the ScanNet depth PNGs") from None
        if depth.shape != (H, W):
            depth = np.asarray(Image.fromarray(depth).resize((W, H), Image.NEAREST))
        ann = safe_pickle.load(self.root / "twoView_Anns" / scene / f"{frame}.pkl")
        if not isinstance(ann, dict) or "camera_K" not in ann:
            raise InputError(f"{self.root / 'twoView_Anns' / scene / frame}.pkl holds no camera_K")
        K = conv.intrinsics_from_integer_centres(np.asarray(ann["camera_K"], dtype=np.float64))
        params, valid = view_planes(view, f"{self.json_path} view {view.get('image_id')}")
        P = len(params)
        if self.mask_source == "pickle":
            pm = ann.get("plane_masks")
            masks = pm.numpy() if isinstance(pm, safe_pickle.MaskStack) else np.asarray(pm, dtype=bool)
            if masks.ndim != 3 or masks.shape[0] != P:
                raise InputError(
                    f"twoView_Anns/{scene}/{frame}.pkl has masks of shape {masks.shape} but the json {P} planes; "
                    "the annotation files do not belong together (use mask_source='polygons' or re-download)"
                )
            if masks.shape[1:] != (H, W):
                masks = np.stack([np.asarray(Image.fromarray(m).resize((W, H), Image.NEAREST)) for m in masks])
        else:
            masks = np.stack([annotation_mask(a["segmentation"], H, W) for a in view["annotations"]]) if P else \
                np.zeros((0, H, W), dtype=bool)
        return {"image": image, "K": K, "depth": depth, "masks": masks.astype(bool), "params": params, "valid": valid}
