"""Runs a Predictor (and optionally the COLMAP two-view peer) over evaluation pairs, or over single frames, and
accumulates the metrics of ``eval.metrics`` into the JSON summary ``seqplanes evaluate`` writes and prints.

Pairs come from the synthetic pair dataset (a held-out seed), from sequence folders on disk (``pairs.json`` or
adjacent frames) or from a public two-view split; frame ``2 i`` / ``2 i + 1`` are the two views of pair ``i`` as far
as the predictor is concerned. Single frames (ScanNetv1, PlaneRecTR's single-view protocol) are frame ``i``; both
paths share :class:`FrameMetrics`, the per-frame part (segmentation, recall curves, plane parameter errors).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqplanes import geometry as g
from seqplanes.errors import InputError
from seqplanes.eval import metrics as em
from seqplanes.features.sift import SiftMatcher
from seqplanes.features.verify import POSE_SOURCES, FrameFeatures, VerifyOptions, verify_pair
from seqplanes.io.sequence_folder import SequenceFolder
from seqplanes.progress import Progress, no_progress
from seqplanes.types import FramePlanes, PairPrediction

# --------------------------------------------------------------------------------------------------
# Evaluation pairs
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalPair:
    """Two views with their ground truth, as the benchmark consumes them (numpy, float64 geometry)."""

    name: str
    image_a: np.ndarray  # [H, W, 3] uint8
    image_b: np.ndarray
    K_a: np.ndarray  # [3, 3]
    K_b: np.ndarray
    gt_a: em.FrameGT
    gt_b: em.FrameGT
    cam_a_from_cam_b: np.ndarray  # [4, 4] ground truth
    corr: np.ndarray  # [C, 2] corresponding GT plane indices (m_a, m_b)
    overlap: float = float("nan")


def _to_numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def frame_gt_from_sample(frame: dict) -> tuple[em.FrameGT, np.ndarray, np.ndarray, np.ndarray]:
    """``(FrameGT, image [H, W, 3] uint8, K, instance_to_plane [M_inst])`` from a dataset frame sample.

    Only ``labels == 1`` instances are planes; ``instance_to_plane`` maps instance indices to GT plane indices
    (-1 for the non-plane instance), so the sample's ``corr`` can be re-indexed.
    """
    image = _to_numpy(frame["image"]).astype(np.float32)
    if image.ndim != 3 or image.shape[0] != 3:
        raise ValueError(f"frame image must be [3, H, W], got {image.shape}")
    image = np.clip(np.rint(image.transpose(1, 2, 0) * 255.0), 0, 255).astype(np.uint8)
    H, W = image.shape[:2]
    masks = _to_numpy(frame["masks"]).astype(bool)
    labels = _to_numpy(frame["labels"]).astype(np.int64)
    params = _to_numpy(frame["params"]).astype(np.float64)
    if masks.shape[1:] != (H, W) or len(labels) != len(masks) or params.shape != (len(masks), 3):
        raise ValueError(f"frame masks {masks.shape}, labels {labels.shape}, params {params.shape} do not fit {H}x{W}")
    is_plane = labels == 1
    instance_to_plane = np.full(len(labels), -1, dtype=np.int64)
    instance_to_plane[is_plane] = np.arange(int(is_plane.sum()))
    seg = np.full((H, W), -1, dtype=np.int64)
    for inst in np.flatnonzero(is_plane):
        seg[masks[inst]] = instance_to_plane[inst]
    normals, offsets = g.param_to_plane(params[is_plane])
    K = _to_numpy(frame["K"]).astype(np.float64)
    depth = _to_numpy(frame["depth"]).astype(np.float64)
    return em.FrameGT(seg, normals.reshape(-1, 3), offsets.reshape(-1), depth, K), image, K, instance_to_plane


def pair_from_sample(sample: dict, name: str) -> EvalPair:
    """An :class:`EvalPair` from a pair sample of the dataset (docs/architecture.md)."""
    gt_a, img_a, K_a, map_a = frame_gt_from_sample(sample["a"])
    gt_b, img_b, K_b, map_b = frame_gt_from_sample(sample["b"])
    corr = _to_numpy(sample["corr"]).astype(np.int64).reshape(-1, 2)
    corr = np.stack([map_a[corr[:, 0]], map_b[corr[:, 1]]], 1) if len(corr) else corr
    corr = corr[(corr >= 0).all(1)]  # correspondences of planes only
    overlap = float(_to_numpy(sample.get("overlap", float("nan"))))
    T = _to_numpy(sample["cam_a_from_cam_b"]).astype(np.float64)
    return EvalPair(name, img_a, img_b, K_a, K_b, gt_a, gt_b, T, corr, overlap)


class PublicPairs(Sequence):
    """The first ``max_pairs`` (default all) pair samples of a public two-view split (``dataset``, from
    ``datasets.build_dataset``) as :class:`EvalPair`, at their own resolution, converted on access; ``dataset_name``
    (``scannetv2``, ``mp3d``) picks the split's evaluation defaults (``eval.options.theta_for``)."""

    def __init__(self, dataset, dataset_name: str, max_pairs: int | None = None):
        if max_pairs is not None and max_pairs <= 0:
            raise InputError(f"`num_pairs` must be positive, got {max_pairs}")
        self.dataset, self.dataset_name = dataset, dataset_name
        self._n = len(dataset) if max_pairs is None else min(len(dataset), int(max_pairs))

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> EvalPair:
        if not 0 <= i < self._n:
            raise IndexError(i)
        return pair_from_sample(self.dataset[i], self.dataset.pair_id(i))


@dataclass(frozen=True)
class EvalFrame:
    """One view with its ground truth, for the single-view protocol (numpy, float64 geometry)."""

    name: str
    image: np.ndarray  # [H, W, 3] uint8
    K: np.ndarray  # [3, 3]
    gt: em.FrameGT


def frame_from_sample(frame: dict, name: str) -> EvalFrame:
    """An :class:`EvalFrame` from a frame sample of a dataset (docs/architecture.md)."""
    gt, image, K, _ = frame_gt_from_sample(frame)
    return EvalFrame(name, image, K, gt)


class DatasetFrames(Sequence):
    """The first ``max_frames`` (default all) frame samples of ``dataset`` as :class:`EvalFrame`, converted on access;
    named by ``dataset.frame_id(i)`` where the reader has it (e.g. ``datasets.scannetv1.ScanNetV1Frames``)."""

    def __init__(self, dataset, max_frames: int | None = None):
        if max_frames is not None and max_frames <= 0:
            raise InputError(f"`DatasetFrames.max_frames` must be positive, got {max_frames}")
        self.dataset = dataset
        self._n = len(dataset) if max_frames is None else min(len(dataset), int(max_frames))
        if self._n == 0:
            raise InputError("the split holds no frames")

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> EvalFrame:
        if not 0 <= i < self._n:
            raise IndexError(i)
        name = self.dataset.frame_id(i) if hasattr(self.dataset, "frame_id") else f"frame-{i:05d}"
        return frame_from_sample(self.dataset[i], name)


class SynthPairs(Sequence):
    """Held-out synthetic pairs ``0 .. n-1`` of ``SynthPairDataset`` at ``seed``, converted on access."""

    def __init__(self, seed: int, num_pairs: int, size: tuple[int, int], mode: str = "sparse", **dataset_options):
        from seqplanes.synth.dataset import SynthPairDataset

        if num_pairs <= 0:
            raise InputError(f"`num_pairs` must be positive, got {num_pairs}")
        if seed < 0:
            raise InputError(f"the seed of the synthetic split (`SynthPairs.seed`) must be >= 0, got {seed}")
        self.seed, self.mode, self.size = int(seed), mode, tuple(size)
        self.dataset = SynthPairDataset(seed=seed, length=num_pairs, size=size, mode=mode, **dataset_options)
        self._n = int(num_pairs)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> EvalPair:
        if not 0 <= i < self._n:
            raise IndexError(i)
        return pair_from_sample(self.dataset[i], f"synth-{self.seed}-{i:05d}")


# --- sequence folders ------------------------------------------------------------------------------


def _check_sequence_gt(folder: SequenceFolder) -> None:
    """``InputError`` unless a sequence folder has the ground truth evaluation needs."""
    present = {"planes.json": folder.has_planes_json, "planes": folder.has_plane_ids, "depth": folder.has_depth,
               "world_from_cam of every frame in cameras.json": folder.has_all_poses}
    missing = [what for what, there in present.items() if not there]
    if missing:
        raise InputError(
            f"{folder.root} lacks the ground truth evaluation needs ({', '.join(missing)}); generate it with "
            "`seqplanes synth`"
        )


class FolderPairs(Sequence):
    """Pairs of sequence folders (``DIR`` itself or its sub-folders, FORMATS.md, with synthetic ground truth):
    the pairs of ``pairs.json``, else adjacent frames; read by ``synth.dataset.SequenceFolderDataset`` (same
    target rules as training: planes of >= ``min_area`` pixels, largest ``max_planes``), resized to ``size``."""

    def __init__(self, root: str | Path, size: tuple[int, int] | None = None, max_pairs: int | None = None,
                 **dataset_options):
        from seqplanes.synth.dataset import SequenceFolderDataset

        root = Path(root)
        if not root.exists():
            raise InputError(f"`data` {root} does not exist")
        try:
            self.dataset = SequenceFolderDataset(root, pairs=True, size=size, **dataset_options)
        except FileNotFoundError:
            raise InputError(
                f"{root} is neither a sequence folder (cameras.json, rgb/, planes/, depth/, planes.json) nor a folder "
                "of them; make one with `seqplanes synth -o DIR ...`"
            ) from None
        for folder in self.dataset.folders:
            _check_sequence_gt(folder)
        self._n = len(self.dataset) if max_pairs is None else min(len(self.dataset), int(max_pairs))
        if self._n == 0:
            raise InputError(f"{root} holds no frame pairs (sequences need at least 2 frames)")

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> EvalPair:
        if not 0 <= i < self._n:
            raise IndexError(i)
        s, a, b, _ = self.dataset.items[i]
        return pair_from_sample(self.dataset[i], f"{self.dataset.sequences[s].name}:{a}-{b}")


# --------------------------------------------------------------------------------------------------
# Accumulating the metrics
# --------------------------------------------------------------------------------------------------


def _rounded(v: float | None, digits: int) -> float | None:
    return None if v is None else round(float(v), digits)


class FrameMetrics:
    """The single-view metrics over frames: VI / RI / SC inside the GT planar region, the depth / normal recall
    curves and the Hungarian-matched plane parameter errors (the per-frame part pair and frame evaluation share)."""

    def __init__(self):
        self.seg: list[tuple[float, float, float]] = []
        self.recall = em.RecallCounts.empty()
        self.param_err: list[tuple[float, float]] = []

    def add(self, planes: FramePlanes, gt: em.FrameGT) -> dict:
        """Score one frame (``planes`` at the GT resolution); its ``vi`` / ``ri`` / ``sc`` and
        ``normal_error_deg`` / ``offset_error_mm``, ``None`` where undefined (no GT or no predicted plane)."""
        s = em.segmentation_scores(planes.segmentation, gt.segmentation)
        if s is not None:
            self.seg.append(s)
        self.recall.add_frame(planes, gt)
        e = em.best_match_plane_errors(planes.params, gt.params)
        if e is not None:
            self.param_err.append(e)
        vi, ri, sc = (None, None, None) if s is None else s
        n_err, d_err = (None, None) if e is None else e
        return {"vi": vi, "ri": ri, "sc": sc, "normal_error_deg": n_err, "offset_error_mm": d_err}

    def summary(self) -> dict:
        """The ``segmentation``, ``recall`` and ``plane_params`` blocks of the evaluation JSON (frame means; ``None``
        with nothing to average over)."""
        seg = np.array(self.seg).reshape(-1, 3)
        par = np.array(self.param_err).reshape(-1, 2)
        return {
            "segmentation": {
                "vi": float(seg[:, 0].mean()) if len(seg) else None,
                "ri": float(seg[:, 1].mean()) if len(seg) else None,
                "sc": float(seg[:, 2].mean()) if len(seg) else None,
                "frames": int(len(seg)),
            },
            "recall": self.recall.curves(),
            "plane_params": {
                "normal_error_deg": float(par[:, 0].mean()) if len(par) else None,
                "offset_error_mm": float(par[:, 1].mean()) if len(par) else None,
                "frames": int(len(par)),
            },
        }


class Accumulator:
    """Collects per-pair results; :meth:`summary` turns them into the JSON layout of ``seqplanes evaluate``."""

    def __init__(self, with_colmap: bool = False):
        self.with_colmap = with_colmap
        self.t_err: list[float] = []
        self.r_err: list[float] = []
        self.detections: list[em.PairDetections] = []
        self.corr = np.zeros(3, dtype=np.int64)  # correct, predicted, ground truth
        self.frames = FrameMetrics()  # both views of every pair
        self.colmap_r_err: list[float] = []
        self.colmap_t_dir_err: list[float] = []
        self.per_pair: list[dict] = []
        self.predictor_seconds = 0.0
        self.colmap_seconds = 0.0

    def add(self, pair: EvalPair, planes_a: FramePlanes, planes_b: FramePlanes, pred: PairPrediction,
            colmap=None) -> dict:
        """Score one pair (``planes_*`` at the GT resolution, ``colmap`` a ``features.two_view.TwoViewPose`` or
        None)."""
        t_err, r_err = em.relative_pose_errors(pred.cam_a_from_cam_b[None], pair.cam_a_from_cam_b[None])
        self.t_err.append(float(t_err[0]))
        self.r_err.append(float(r_err[0]))
        gt_a, gt_b = pair.gt_a, pair.gt_b
        iou_a = em.mask_iou(planes_a.segmentation, planes_a.num_planes, gt_a.segmentation, gt_a.num_planes)
        iou_b = em.mask_iou(planes_b.segmentation, planes_b.num_planes, gt_b.segmentation, gt_b.num_planes)
        counts = em.correspondence_counts(pred.matches, iou_a, iou_b, pair.corr)
        self.corr += np.array(counts)
        pm = em.merge_two_views(planes_a.normals, planes_a.offsets, planes_b.normals, planes_b.offsets,
                                pred.cam_a_from_cam_b, pred.matches, planes_a.scores, planes_b.scores)
        gm = em.merge_two_views(gt_a.normals, gt_a.offsets, gt_b.normals, gt_b.offsets, pair.cam_a_from_cam_b,
                                pair.corr)
        self.detections.append(em.ap_detections(pm, gm, em.merged_mask_iou(pm, gm, iou_a, iou_b)))
        self.frames.add(planes_a, gt_a)
        self.frames.add(planes_b, gt_b)
        record = {
            "name": pair.name, "overlap": None if np.isnan(pair.overlap) else round(pair.overlap, 4),
            "t_err_m": round(float(t_err[0]), 5), "r_err_deg": round(float(r_err[0]), 4),
            "matches": counts[1], "correct_matches": counts[0], "gt_matches": counts[2],
        }
        if pred.evidence is not None:
            record |= {"pose_source": pred.evidence.source, "keypoint_inliers": pred.evidence.inliers_keypoints,
                       "network_inliers": pred.evidence.inliers_network}
        if self.with_colmap:
            if colmap is not None and colmap.success:
                gt_T = pair.cam_a_from_cam_b
                re = float(g.rotation_error_deg(colmap.cam_a_from_cam_b[:3, :3], gt_T[:3, :3]))
                td = float(g.translation_angle_error_deg(colmap.cam_a_from_cam_b[:3, 3], gt_T[:3, 3]))
            else:
                re, td = float("inf"), float("inf")
            self.colmap_r_err.append(re)
            self.colmap_t_dir_err.append(td)
            record["colmap_r_err_deg"] = round(re, 4) if np.isfinite(re) else None
            record["colmap_inliers"] = 0 if colmap is None else int(colmap.num_inliers)
        self.per_pair.append(record)
        return record

    def summary(self, config: dict | None = None, per_pair: bool = True) -> dict:
        """The evaluation JSON: shares and recalls as fractions in [0, 1], AP in percent (the paper's units);
        metrics with nothing to average over (e.g. no GT plane in any frame) are ``None``, never NaN."""
        n = len(self.t_err)
        if n == 0:
            raise ValueError("no pairs were evaluated")
        out = {
            "pairs": n,
            "pose": {
                "translation": em.translation_stats(np.array(self.t_err)),
                "rotation": em.rotation_stats(np.array(self.r_err)),
            },
            "ap": em.plane_ap(self.detections),
            "correspondence": {
                **em.correspondence_scores(*(int(v) for v in self.corr)),
                "predicted": int(self.corr[1]), "ground_truth": int(self.corr[2]),
            },
            **self.frames.summary(),
            "colmap": None,
            "timing": {"predictor_s_per_pair": self.predictor_seconds / n},
        }
        sources = [r["pose_source"] for r in self.per_pair if "pose_source" in r]
        if sources:
            out["pose_sources"] = {s: sources.count(s) for s in POSE_SOURCES}
        if self.with_colmap:
            r = np.array(self.colmap_r_err)
            failures = int((~np.isfinite(r)).sum())
            td = np.array(self.colmap_t_dir_err)
            out["colmap"] = {
                "rotation": em.rotation_stats(r),
                "failures": failures,
                "failure_rate": failures / n,
                "translation_direction_median_deg": float(np.median(np.where(np.isfinite(td), td, 180.0))),
                "note": "failed pairs count as 180 deg in median/mean and miss every threshold",
            }
            out["timing"]["colmap_s_per_pair"] = self.colmap_seconds / n
        if config is not None:
            out["config"] = config
        if per_pair:
            out["per_pair"] = self.per_pair
        return out


def evaluate_pairs(
    predictor,
    pairs: Sequence[EvalPair],
    colmap=None,
    progress: Progress = no_progress,
    verify: VerifyOptions | None = None,
) -> Accumulator:
    """Run ``predictor`` (and the ``colmap`` two-view estimator, if given) over ``pairs``; return the accumulator.

    With ``verify`` (``VerifyOptions(poses="auto" | "keypoints")``) every pair's pose is chosen as the pipeline
    chooses it (:func:`seqplanes.features.verify.verify_pair`); the default scores the network's pose, the paper's
    protocol. Predictions at another resolution than the ground truth are resampled to it (nearest-neighbour labels,
    planar depth recomputed from the plane parameters with the GT ``K``).
    """
    acc = Accumulator(with_colmap=colmap is not None)
    sift = SiftMatcher() if verify is not None and verify.poses != "network" else None
    for i in progress(range(len(pairs)), desc="evaluate", total=len(pairs)):
        pair = pairs[i]
        t0 = time.perf_counter()
        planes_a, enc_a = predictor.encode(2 * i, pair.image_a, pair.K_a)
        planes_b, enc_b = predictor.encode(2 * i + 1, pair.image_b, pair.K_b)
        pred = predictor.pair(2 * i, enc_a, 2 * i + 1, enc_b, planes_a, planes_b)
        if sift is not None:
            size_a = (pair.image_a.shape[1], pair.image_a.shape[0])
            pred = verify_pair(pred, sift, feats_a=FrameFeatures(sift, pair.image_a),
                               feats_b=FrameFeatures(sift, pair.image_b), planes_a=planes_a, K_a=pair.K_a, K_b=pair.K_b,
                               size_a=size_a, options=verify)
        acc.predictor_seconds += time.perf_counter() - t0
        planes_a = em.resample_planes(planes_a, pair.gt_a.K, *pair.gt_a.segmentation.shape)
        planes_b = em.resample_planes(planes_b, pair.gt_b.K, *pair.gt_b.segmentation.shape)
        two_view = None
        if colmap is not None:
            t0 = time.perf_counter()
            two_view = colmap.estimate(pair.image_a, pair.image_b, pair.K_a, pair.K_b)
            acc.colmap_seconds += time.perf_counter() - t0
        acc.add(pair, planes_a, planes_b, pred, two_view)
    return acc


class FrameAccumulator:
    """Collects per-frame results of the single-view protocol (PlaneRecTR on ScanNetv1); :meth:`summary` has the
    pair summary's ``segmentation`` / ``recall`` / ``plane_params`` blocks, ``frames`` instead of ``pairs``, and
    ``pose`` / ``ap`` / ``correspondence`` / ``colmap`` ``None`` (no second view)."""

    def __init__(self):
        self.metrics = FrameMetrics()
        self.per_frame: list[dict] = []
        self.predictor_seconds = 0.0

    def add(self, frame: EvalFrame, planes: FramePlanes) -> dict:
        """Score one frame (``planes`` at the GT resolution)."""
        scores = self.metrics.add(planes, frame.gt)
        record = {"name": frame.name, "planes": planes.num_planes, "gt_planes": frame.gt.num_planes}
        record |= {k: _rounded(v, 4) for k, v in scores.items()}
        self.per_frame.append(record)
        return record

    def summary(self, config: dict | None = None, per_frame: bool = True) -> dict:
        """The single-view evaluation JSON (recalls as fractions in [0, 1], VI in bits, errors in deg / mm)."""
        n = len(self.per_frame)
        if n == 0:
            raise ValueError("no frames were evaluated")
        out = {
            "frames": n, "pose": None, "ap": None, "correspondence": None,
            **self.metrics.summary(),
            "colmap": None,
            "timing": {"predictor_s_per_frame": self.predictor_seconds / n},
        }
        if config is not None:
            out["config"] = config
        if per_frame:
            out["per_frame"] = self.per_frame
        return out


def evaluate_frames(
    predictor,
    frames: Sequence[EvalFrame],
    progress: Progress = no_progress,
) -> FrameAccumulator:
    """Run ``predictor.encode`` over single ``frames`` (frame ``i`` = index ``i``); return the accumulator.

    Predictions at another resolution than the ground truth are resampled to it as in :func:`evaluate_pairs`.
    """
    acc = FrameAccumulator()
    for i in progress(range(len(frames)), desc="evaluate", total=len(frames)):
        frame = frames[i]
        t0 = time.perf_counter()
        planes, _ = predictor.encode(i, frame.image, frame.K)
        acc.predictor_seconds += time.perf_counter() - t0
        acc.add(frame, em.resample_planes(planes, frame.gt.K, *frame.gt.segmentation.shape))
    return acc
