"""The oracle: the Predictor protocol answered from a synthetic sequence's ground truth, for tests and benchmarks.

Exact planes, poses and id matches, with optional seeded pose noise, plane noise and wrong matches (the scoring of
plane tracks against ground-truth plane ids is ``eval/tracks.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from seqplanes import geometry
from seqplanes.errors import InputError
from seqplanes.io.frames import read_frames
from seqplanes.io.sequence_folder import PLANES_JSON, read_planes_json
from seqplanes.types import FramePlanes, Frames, PairPrediction


def _ground_truth_of(frames: Frames):
    """``(plane_ids, planes, world_from_cam, K)`` of frames read from a synthetic sequence folder."""
    root = Path(frames.root or ".")
    if frames.gt_plane_ids is None or frames.gt_world_from_cam is None or not (root / PLANES_JSON).is_file():
        raise InputError(
            f"{frames.root} lacks ground truth for the oracle (planes/*.png, planes.json and world_from_cam in "
            "cameras.json); generate a sequence with `seqplanes synth`"
        )
    return frames.gt_plane_ids, read_planes_json(root), frames.gt_world_from_cam, frames.K


class OraclePredictor:
    """Predictor from ground truth (docs/architecture.md, "Predictors").

    ``encode`` turns frame ``i``'s plane-id map into :class:`FramePlanes` (plane ``k`` = the ``k``-th id by
    decreasing area; normals / offsets of planes.json moved into the camera with ``world_from_cam``; score 1;
    planar depth from the plane parameters). ``pair`` returns the exact ``cam_a_from_cam_b`` and the matches of
    planes sharing a global id.

    Args:
        plane_ids: a sequence folder (``planes/``, ``planes.json``, poses in ``cameras.json``; then the next
            three come from it), or ``[n]`` of ``[H, W]`` uint16 id maps (0 = no plane), indexable lazily.
        planes: ``{id: (normal [3], offset)}`` in world coordinates (``normal . X = offset``).
        world_from_cam: ``[n, 4, 4]`` ground-truth poses.
        K: ``[3, 3]`` intrinsics of the id maps.
        pose_noise_m, pose_noise_deg: per-axis standard deviation of a random right-multiplied SE(3)
            perturbation of every pair pose (translation metres, rotation degrees).
        plane_noise_deg, plane_noise_m: per-frame noise of the camera-frame normals (random rotation, per-axis
            sigma) and offsets.
        wrong_match_fraction: each match's ``k_b`` is replaced by another plane of frame ``b`` with this
            probability; match scores then become uniform in [0.5, 1] (all of them, so they carry no hint).
        min_area: planes with fewer pixels in a frame are not reported in it.
        seed: every random draw depends on ``(seed, frame)`` or ``(seed, a, b)`` only, so results do not
            depend on call order.
    """

    def __init__(
        self, plane_ids: Sequence[np.ndarray] | str | Path, planes: dict | None = None,
        world_from_cam: np.ndarray | None = None, K: np.ndarray | None = None, *,
        pose_noise_m: float = 0.0, pose_noise_deg: float = 0.0, plane_noise_deg: float = 0.0,
        plane_noise_m: float = 0.0, wrong_match_fraction: float = 0.0, min_area: int = 1, seed: int = 0,
    ):
        if isinstance(plane_ids, str | Path):  # OraclePredictor(sequence_dir)
            plane_ids, planes, world_from_cam, K = _ground_truth_of(read_frames(plane_ids))
        if planes is None or world_from_cam is None or K is None:
            raise ValueError("OraclePredictor needs a sequence folder or all of plane_ids, planes, world_from_cam, K")
        self.plane_id_maps = plane_ids
        self.world_from_cam = np.asarray(world_from_cam, dtype=np.float64)
        if self.world_from_cam.ndim != 3 or self.world_from_cam.shape[1:] != (4, 4):
            raise ValueError(f"world_from_cam must be [n, 4, 4], got {self.world_from_cam.shape}")
        if len(plane_ids) != len(self.world_from_cam):
            raise ValueError(f"{len(plane_ids)} plane-id maps but {len(self.world_from_cam)} poses")
        self.K = np.asarray(K, dtype=np.float64)
        max_id = max([int(i) for i in planes] + [0])
        self._normals = np.zeros((max_id + 1, 3))
        self._offsets = np.zeros(max_id + 1)
        for pid, (normal, offset) in planes.items():
            self._normals[int(pid)] = normal
            self._offsets[int(pid)] = offset
        self._known = np.zeros(max_id + 1, dtype=bool)
        self._known[[int(i) for i in planes]] = True
        for name, v in (("pose_noise_m", pose_noise_m), ("pose_noise_deg", pose_noise_deg),
                        ("plane_noise_deg", plane_noise_deg), ("plane_noise_m", plane_noise_m)):
            if v < 0:
                raise ValueError(f"{name} must be >= 0, got {v}")
        if not 0.0 <= wrong_match_fraction <= 1.0:
            raise ValueError(f"wrong_match_fraction must be in [0, 1], got {wrong_match_fraction}")
        self.pose_noise_m = float(pose_noise_m)
        self.pose_noise_rad = float(np.radians(pose_noise_deg))
        self.plane_noise_rad = float(np.radians(plane_noise_deg))
        self.plane_noise_m = float(plane_noise_m)
        self.wrong_match_fraction = float(wrong_match_fraction)
        self.min_area = int(min_area)
        self.seed = int(seed)

    @classmethod
    def from_frames(cls, frames: Frames, **kwargs) -> OraclePredictor:
        """An oracle for :class:`Frames` read by ``io.frames.read_frames`` from a synthetic sequence folder
        (its stride / max-frames selection kept); raises ``InputError`` when the ground truth is missing."""
        return cls(*_ground_truth_of(frames), **kwargs)

    # ---------------------------------------------------------------------------------------------

    def frame_plane_ids(self, index: int) -> np.ndarray:
        """Global ids ``[P]`` of frame ``index``'s planes, in plane-index order (largest first)."""
        ids_map = np.asarray(self.plane_id_maps[index])
        ids, counts = np.unique(ids_map[ids_map > 0], return_counts=True)
        keep = counts >= self.min_area
        ids, counts = ids[keep], counts[keep]
        if len(ids) and (ids.max() >= len(self._known) or not self._known[ids].all()):
            raise InputError(f"frame {index}'s plane-id map holds ids missing from planes.json")
        return ids[np.lexsort((ids, -counts))].astype(np.int64)

    def encode(self, index: int, image: np.ndarray, K: np.ndarray) -> tuple[FramePlanes, object]:
        ids_map = np.asarray(self.plane_id_maps[index])
        H, W = ids_map.shape
        ids = self.frame_plane_ids(index)
        P = len(ids)
        lut = np.full(max(int(ids_map.max()) + 1, 1), -1, dtype=np.int32)
        lut[ids] = np.arange(P, dtype=np.int32)
        seg = lut[ids_map]
        normals, offsets = geometry.transform_plane(
            geometry.invert(self.world_from_cam[index]), self._normals[ids], self._offsets[ids]
        )
        if (self.plane_noise_rad > 0 or self.plane_noise_m > 0) and P:
            rng = np.random.default_rng([self.seed, 1, index])
            R = geometry.so3_exp(rng.normal(0.0, self.plane_noise_rad, (P, 3)))
            normals = np.einsum("pij,pj->pi", R, normals)
            offsets = np.maximum(offsets + rng.normal(0.0, self.plane_noise_m, P), 1e-3)
        params = geometry.plane_to_param(normals, offsets)
        rays = geometry.pixel_rays(self.K, H, W)
        depth = np.zeros((H, W), dtype=np.float32)
        on = seg >= 0
        dots = np.einsum("mc,mc->m", rays[on], params[seg[on]])
        depth[on] = np.where(dots > 1e-12, 1.0 / np.maximum(dots, 1e-12), 0.0)
        planes = FramePlanes(
            segmentation=seg, normals=normals, offsets=offsets, scores=np.ones(P), depth=depth, K=self.K.copy(),
            query_index=np.arange(P),
        )
        return planes, (index, ids)

    def pair(self, a: int, enc_a: object, b: int, enc_b: object, planes_a: FramePlanes,
             planes_b: FramePlanes) -> PairPrediction:
        (ia, ids_a), (ib, ids_b) = enc_a, enc_b
        if (ia, ib) != (a, b):
            raise ValueError(f"pair ({a}, {b}) was given the encodings of frames ({ia}, {ib})")
        T = geometry.relative_pose(self.world_from_cam[a], self.world_from_cam[b])
        rng = np.random.default_rng([self.seed, 2, a, b])
        if self.pose_noise_m > 0 or self.pose_noise_rad > 0:
            xi = np.concatenate([rng.normal(0, self.pose_noise_m, 3), rng.normal(0, self.pose_noise_rad, 3)])
            T = T @ geometry.se3_exp(xi)
        common, ka, kb = np.intersect1d(ids_a, ids_b, return_indices=True)
        matches = np.stack([ka, kb], 1).astype(np.int64).reshape(-1, 2)
        scores = np.ones(len(matches))
        if self.wrong_match_fraction > 0 and len(matches):
            scores = rng.uniform(0.5, 1.0, len(matches))
            wrong = rng.random(len(matches)) < self.wrong_match_fraction
            if len(ids_b) > 1:
                for m in np.flatnonzero(wrong):
                    others = np.delete(np.arange(len(ids_b)), matches[m, 1])
                    matches[m, 1] = rng.choice(others)
        return PairPrediction(a=a, b=b, cam_a_from_cam_b=T, matches=matches, match_scores=scores)
