"""ScanNetv1 single-view planes as converted by PlaneRecTR, as seqplanes frame samples (torch ``Dataset``).

Layout (PlaneRecTR ``tools/generate_scannetv1_plane_dataset.py``; conversions in ``conventions.py``)::

    ROOT/scannetv1_plane_len<N>_{train,val}.json   "camera" (640 x 480 K), "annotations": [{"image_id",
                                                   "image_format", "width", "height", "npz_file_name",
                                                   "segments_info"}]
    ROOT/{train,val}/<i>_d2.npz                    image [H, W, 3] (BGR), plane [P, 3] (n/d, OpenCV axes),
                                                   depth [1, H, W] (planar depth in planes, sensor depth
                                                   elsewhere), raw_depth [H, W], segmentation [H, W]
                                                   (0 .. P-1 planes, 20 = non-plane), num_planes [1]

``"test"`` is accepted for ``"val"`` (the papers' ScanNetv1 test set is this 760-image split). The npz files
are read with ``allow_pickle=False``: they hold plain arrays only.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from seqplanes.datasets import conventions as conv
from seqplanes.datasets.samples import frame_sample
from seqplanes.errors import InputError

SPLITS = ("train", "val", "test")
DEPTH_KEYS = ("depth", "raw_depth")


class ScanNetV1Frames(Dataset):
    """ScanNetv1 single-view planes (``split`` = ``"train"`` or ``"val"``; ``"test"`` = ``"val"``).

    Args:
        root: the folder holding the json index and the ``train/`` / ``val/`` npz folders.
        size: ``(w, h)`` of the samples; default the npz size (256 x 192).
        max_planes / min_area: instance selection of the frame samples (architecture.md).
        depth_key: ``"depth"`` (default; PlaneRecTR's ground-truth planar depth, sensor depth off the planes)
            or ``"raw_depth"`` (the sensor depth).
    """

    def __init__(self, root: str | os.PathLike, split: str = "train", *, size: tuple[int, int] | None = None,
                 max_planes: int = 20, min_area: int = 1, depth_key: str = "depth"):
        if split not in SPLITS:
            raise InputError(f"ScanNetv1 split {split!r} is not one of {SPLITS}")
        if depth_key not in DEPTH_KEYS:
            raise InputError(f"depth_key {depth_key!r} is not one of {DEPTH_KEYS}")
        self.root = Path(root)
        self.split = "val" if split == "test" else split
        self.size = size
        self.max_planes = int(max_planes)
        self.min_area = int(min_area)
        self.depth_key = depth_key
        found = sorted(self.root.glob(f"scannetv1_plane_len*_{self.split}.json"))
        if not found:
            raise InputError(
                f"no {self.root}/scannetv1_plane_len<N>_{self.split}.json; point `root` at the folder PlaneRecTR's "
                "generate_scannetv1_plane_dataset.py wrote (docs/datasets.md)"
            )
        self.json_path = found[-1]
        try:
            index = json.loads(self.json_path.read_text())
            self.annotations = list(index["annotations"])
            self.K640 = np.asarray(index["camera"], dtype=np.float64).reshape(3, 3)
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise InputError(f"{self.json_path} is not a ScanNetv1 plane index ({e}); re-generate it") from None

    def __len__(self) -> int:
        return len(self.annotations)

    def frame_id(self, index: int) -> str:
        return str(self.annotations[index].get("image_id", index))

    def _npz_path(self, ann: dict) -> Path:
        name = Path(str(ann["npz_file_name"])).name  # written with the converter's absolute output path
        path = self.root / self.split / name
        if not path.is_file():
            raise InputError(f"{path} is missing; the {self.split}/ folder must sit beside {self.json_path.name}")
        return path

    def __getitem__(self, index: int) -> dict:
        ann = self.annotations[index]
        path = self._npz_path(ann)
        with np.load(path, allow_pickle=False) as data:
            try:
                image = np.asarray(data["image"], dtype=np.uint8)
                planes = np.asarray(data["plane"], dtype=np.float64).reshape(-1, 3)
                seg = np.asarray(data["segmentation"]).astype(np.int64)
                depth = np.asarray(data[self.depth_key], dtype=np.float32)
            except KeyError as e:
                raise InputError(f"{path} lacks {e}; it is not a PlaneRecTR ScanNetv1 *_d2.npz") from None
        H, W = image.shape[:2]
        depth = depth.reshape(H, W)
        seg = seg.reshape(H, W)
        if str(ann.get("image_format", "CV2_BGR")).upper().endswith("BGR"):
            image = conv.rgb_from_bgr(image)
        P = len(planes)
        # labels >= P (20 = non-plane, 21 = their crop padding) are not planes
        masks = seg[None] == np.arange(P)[:, None, None]
        valid = np.isfinite(planes).all(1) & (np.linalg.norm(planes, axis=1) > 1e-9)
        K = conv.scannetv1_intrinsics(self.K640, W, H)
        return frame_sample(image, K, depth, masks, np.where(valid[:, None], planes, 0.0), np.arange(1, P + 1),
                            np.eye(4), max_planes=self.max_planes, min_area=self.min_area, size=self.size,
                            valid=valid)
