"""The ground truth of evaluation pairs and frames as a ``Predictor``: it checks the benchmark (every metric must come
out perfect) and is ``evaluate --oracle``'s predictor.

It answers from what ``eval/benchmark.py`` reads (``EvalPair``: two views' ``FrameGT``, their relative pose and
plane correspondences; ``EvalFrame``), where ``predictors/oracle.py`` answers from a sequence folder's plane-id maps
and world planes (one id per plane across the sequence, optional noise): the two read different ground truths.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from seqplanes.eval import metrics as em
from seqplanes.eval.benchmark import EvalFrame, EvalPair
from seqplanes.types import FramePlanes, PairPrediction


def planes_from_gt(gt: em.FrameGT) -> FramePlanes:
    """The ground truth of a frame as ``FramePlanes`` (score 1, planar depth from the plane parameters)."""
    H, W = gt.segmentation.shape
    return FramePlanes(
        segmentation=gt.segmentation.astype(np.int32),
        normals=gt.normals.copy(),
        offsets=gt.offsets.copy(),
        scores=np.ones(gt.num_planes),
        depth=em.planar_depth_map(gt.segmentation, gt.params, gt.K).astype(np.float32),
        K=gt.K.copy(),
        query_index=np.arange(gt.num_planes),
    )


class GroundTruthPredictor:
    """``Predictor`` answering from the ground truth: exact planes, and for pairs the true pose and the true
    correspondences. Built on ``pairs``, frame ``2 i`` / ``2 i + 1`` is view a / b of pair ``i``; built on
    ``frames`` (single-view evaluation), frame ``i`` is ``frames[i]`` and there is no pair head. Keeps the last
    item it loaded."""

    def __init__(self, pairs: Sequence[EvalPair] | None = None, *, frames: Sequence[EvalFrame] | None = None):
        if (pairs is None) == (frames is None):
            raise ValueError("GroundTruthPredictor needs either pairs or frames")
        self.items = pairs if pairs is not None else frames
        self.views_per_item = 2 if pairs is not None else 1
        self._cached: tuple[int, EvalPair | EvalFrame] | None = None

    def _item(self, i: int) -> EvalPair | EvalFrame:
        if self._cached is None or self._cached[0] != i:
            self._cached = (i, self.items[i])
        return self._cached[1]

    def encode(self, index: int, image: np.ndarray, K: np.ndarray) -> tuple[FramePlanes, object]:
        item = self._item(index // self.views_per_item)
        if self.views_per_item == 1:
            return planes_from_gt(item.gt), index
        return planes_from_gt(item.gt_a if index % 2 == 0 else item.gt_b), index

    def pair(self, a: int, enc_a: object, b: int, enc_b: object, planes_a: FramePlanes,
             planes_b: FramePlanes) -> PairPrediction:
        if self.views_per_item != 2:
            raise ValueError("GroundTruthPredictor built on single frames has no pairs")
        if (a // 2, a % 2, b) != (b // 2, 0, a + 1):
            raise ValueError(f"GroundTruthPredictor pairs frames 2i and 2i+1, got ({a}, {b})")
        p = self._item(a // 2)
        return PairPrediction(a, b, p.cam_a_from_cam_b.copy(), p.corr.copy(), np.ones(len(p.corr)))
