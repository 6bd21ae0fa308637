"""Global adjustment: one sparse least-squares over all camera poses and track planes, removing chaining drift.

Residuals: every observation's plane against its track's world plane moved into that camera (plane-to-plane),
and every pair's relative pose as a soft prior; robust (soft-L1) loss, camera 0 fixed. Not in the paper.

The priors are weighted by where each pose came from (``AdjustOptions.pair_sigmas``): a keypoint-verified rotation
is good to a tenth of a degree and a regressed one to a few degrees, and the network's plane offsets err in
proportion to their distance. With one set of sigmas for every pair the network's planes bent correct keypoint
poses: the scene depth of ``examples/room`` fell from 0.83 to 0.25 (docs/architecture.md, "Global adjustment").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from seqplanes import geometry, validate
from seqplanes.features.verify import KEYPOINT_ROTATION_SOURCES, KEYPOINT_TRANSLATION_SOURCES
from seqplanes.types import PairPrediction


@dataclass(frozen=True)
class AdjustOptions:
    """Global adjustment (:func:`adjust_poses_and_planes`) and its rounds in the pipeline."""

    enabled: bool = False  # off by default (``reconstruct --adjust``)
    sigma_normal: float = 0.02  # about 1.1 degrees
    sigma_offset_m: float = 0.03  # plane offsets: this plus sigma_offset_rel times the offset
    sigma_offset_rel: float = 0.1
    sigma_rel_translation_m: float = 0.1  # the network's relative poses
    sigma_rel_rotation_deg: float = 3.0
    sigma_keypoint_rotation_deg: float = 0.1  # keypoint-verified rotations (sources "keypoints*")
    sigma_keypoint_translation_rel: float = 0.03  # keypoint translations (source "keypoints"): this times |t| ...
    sigma_keypoint_translation_m: float = 0.01  # ... plus this
    max_nfev: int = 50
    rounds: int = 3  # adjust -> re-merge -> re-associate, repeated while re-association joins tracks

    def __post_init__(self):
        validate.flag(self.enabled, "adjust option enabled")
        for name in ("sigma_normal", "sigma_offset_m", "sigma_rel_translation_m", "sigma_rel_rotation_deg",
                     "sigma_keypoint_rotation_deg", "sigma_keypoint_translation_m"):
            validate.number(getattr(self, name), f"adjust option {name}", low=0, low_open=True)
        for name in ("sigma_offset_rel", "sigma_keypoint_translation_rel"):
            validate.number(getattr(self, name), f"adjust option {name}", low=0)
        for name in ("max_nfev", "rounds"):
            validate.integer(getattr(self, name), f"adjust option {name}", low=1)

    def offset_sigmas(self, offsets: np.ndarray) -> np.ndarray:
        """Residual scale ``[O]`` of observed plane offsets ``[O]`` (metres): the network errs more on far planes."""
        return self.sigma_offset_m + self.sigma_offset_rel * np.abs(np.asarray(offsets, np.float64))

    def pair_sigmas(self, pairs: Sequence[PairPrediction]) -> tuple[np.ndarray, np.ndarray]:
        """``(translation [m] in metres, rotation [m] in degrees)``: the prior scales of the pairs' relative poses.

        A keypoint rotation (sources ``keypoints`` and ``keypoints-rotation``) gets ``sigma_keypoint_rotation_deg``,
        a keypoint translation (source ``keypoints``: direction from the essential matrix, metres from the chained
        scale) ``sigma_keypoint_translation_rel * |t| + sigma_keypoint_translation_m``; the network's pose and the
        network translation of a ``keypoints-rotation`` pair keep the ``sigma_rel_*`` of a regressed pose.
        """
        source = [p.evidence.source if p.evidence is not None else "network" for p in pairs]
        rot = np.array([self.sigma_keypoint_rotation_deg if s in KEYPOINT_ROTATION_SOURCES
                        else self.sigma_rel_rotation_deg for s in source], np.float64)
        norm = np.array([np.linalg.norm(np.asarray(p.cam_a_from_cam_b, np.float64)[:3, 3]) for p in pairs])
        trans = np.where(np.array([s in KEYPOINT_TRANSLATION_SOURCES for s in source], bool),
                         self.sigma_keypoint_translation_rel * norm + self.sigma_keypoint_translation_m,
                         self.sigma_rel_translation_m)
        return trans, rot


@dataclass(frozen=True)
class AdjustResult:
    world_from_cam: np.ndarray  # [n, 4, 4], camera 0 unchanged
    normals: np.ndarray  # [T, 3] adjusted world normals of the tracks passed in
    offsets: np.ndarray  # [T]
    cost_before: float  # 0.5 * sum of robust-loss residuals, as scipy reports
    cost_after: float
    nfev: int
    num_residuals: int
    num_params: int


def _tangent_bases(normals: np.ndarray) -> np.ndarray:
    """``[T, 3, 2]`` orthonormal bases of the planes orthogonal to each unit normal (minimal normal update)."""
    helper = np.eye(3)[np.argmin(np.abs(normals), axis=1)]
    e1 = np.cross(normals, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return np.stack([e1, np.cross(normals, e1)], axis=-1)


def adjust_poses_and_planes(
    world_from_cam: np.ndarray,
    *,
    observations: np.ndarray,
    obs_normals: np.ndarray,
    obs_offsets: np.ndarray,
    obs_weights: np.ndarray,
    track_normals: np.ndarray,
    track_offsets: np.ndarray,
    pairs: Sequence[PairPrediction] = (),
    sigma_normal: float = 0.02,
    sigma_offset: float | np.ndarray = 0.03,
    sigma_rel_translation: float | np.ndarray = 0.1,
    sigma_rel_rotation_deg: float | np.ndarray = 3.0,
    max_nfev: int = 50,
) -> AdjustResult:
    """Jointly adjust poses ``[n, 4, 4]`` and world planes ``[T]`` to the per-frame plane observations.

    Args:
        world_from_cam: initial poses (chained); ``world_from_cam[0]`` stays fixed (the gauge).
        observations: ``[O, 2]`` int ``(frame, track)``: the frame of each observation and its track.
        obs_normals, obs_offsets: ``[O, 3]``, ``[O]`` the observed camera-frame planes.
        obs_weights: ``[O]`` relative confidence (scales the plane residuals by ``sqrt(weight)``).
        track_normals, track_offsets: ``[T, 3]``, ``[T]`` initial world planes (e.g. robust merges).
        pairs: relative-pose priors ``cam_a_from_cam_b`` (keep frames without planes constrained).
        sigma_*: residual scales; residuals are divided by them, then a soft-L1 loss with scale 1 applies,
            so a wrong match (many sigmas off) is down-weighted instead of bending the solution.
            ``sigma_offset`` may be one per observation ``[O]``, the two pair sigmas one per pair ``[len(pairs)]``
            (a keypoint-verified pose is worth far more than a regressed one).

    The plane residual of an observation is ``((R_i^T n_t - n_obs) / sigma_normal, (d_t - n_t . t_i - d_obs) /
    sigma_offset)``; poses are updated on the right, ``world_from_cam_i = T_i^0 exp(xi_i)``; a track's normal
    moves in its tangent plane, ``n_t = normalize(n_t^0 + B_t u_t)``.
    """
    P0 = np.asarray(world_from_cam, dtype=np.float64)
    n = len(P0)
    obs = np.asarray(observations, dtype=np.int64).reshape(-1, 2)
    of, ot = obs[:, 0], obs[:, 1]
    N_obs = np.asarray(obs_normals, dtype=np.float64).reshape(-1, 3)
    d_obs = np.asarray(obs_offsets, dtype=np.float64).reshape(-1)
    sw = np.sqrt(np.asarray(obs_weights, dtype=np.float64).reshape(-1))
    N0 = np.asarray(track_normals, dtype=np.float64).reshape(-1, 3)
    D0 = np.asarray(track_offsets, dtype=np.float64).reshape(-1)
    T = len(N0)
    if not (len(N_obs) == len(d_obs) == len(sw) == len(obs)):
        raise ValueError(f"observation arrays disagree: {obs.shape}, {N_obs.shape}, {d_obs.shape}, {sw.shape}")
    if len(obs) and (of.min() < 0 or of.max() >= n or ot.min() < 0 or ot.max() >= T):
        raise ValueError(f"observations name frames outside [0, {n}) or tracks outside [0, {T})")
    B = _tangent_bases(N0) if T else np.zeros((0, 3, 2))
    sig_d = np.broadcast_to(np.asarray(sigma_offset, np.float64), (len(obs),))
    keep = [j for j, p in enumerate(pairs) if 0 <= p.a < n and 0 <= p.b < n]
    sig_t = np.broadcast_to(np.asarray(sigma_rel_translation, np.float64), (len(pairs),))[keep]
    sig_r = np.radians(np.broadcast_to(np.asarray(sigma_rel_rotation_deg, np.float64), (len(pairs),))[keep])
    pairs = [pairs[j] for j in keep]
    pa = np.array([p.a for p in pairs], dtype=np.int64)
    pb = np.array([p.b for p in pairs], dtype=np.int64)
    b_from_a_meas = geometry.invert(np.stack([p.cam_a_from_cam_b for p in pairs])) if pairs else np.zeros((0, 4, 4))

    n_pose = 6 * (n - 1)
    n_par = n_pose + 3 * T

    def unpack(x):
        xi = np.zeros((n, 6))
        xi[1:] = x[:n_pose].reshape(n - 1, 6)
        poses = P0 @ geometry.se3_exp(xi)
        q = x[n_pose:].reshape(T, 3)
        nt = N0 + np.einsum("tij,tj->ti", B, q[:, :2])
        nt /= np.linalg.norm(nt, axis=1, keepdims=True)
        return poses, nt, D0 + q[:, 2]

    def residuals(x):
        poses, nt, dt = unpack(x)
        n_pred, d_pred = geometry.transform_plane_oriented(geometry.invert(poses[of]), nt[ot], dt[ot])
        r_plane = np.concatenate(
            [(n_pred - N_obs) / sigma_normal * sw[:, None], ((d_pred - d_obs) / sig_d * sw)[:, None]], 1
        )
        if not len(pairs):
            return r_plane.ravel()
        # E = (b_from_a measured) @ a_from_b estimated; identity when they agree
        E = b_from_a_meas @ geometry.relative_pose(poses[pa], poses[pb])
        rot = 0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], 1)
        r_pair = np.concatenate([E[:, :3, 3] / sig_t[:, None], rot / sig_r[:, None]], 1)
        return np.concatenate([r_plane.ravel(), r_pair.ravel()])

    # sparsity: a plane residual block sees its frame's pose (not frame 0's) and its track; a pair block both poses
    n_res = 4 * len(obs) + 6 * len(pairs)
    J = lil_matrix((n_res, n_par), dtype=np.int8)
    for o, (f, tr) in enumerate(zip(of, ot)):
        rows = slice(4 * o, 4 * o + 4)
        if f > 0:
            J[rows, 6 * (f - 1): 6 * f] = 1
        J[rows, n_pose + 3 * tr: n_pose + 3 * tr + 3] = 1
    r0 = 4 * len(obs)
    for j, (a, b) in enumerate(zip(pa, pb)):
        rows = slice(r0 + 6 * j, r0 + 6 * j + 6)
        for f in (a, b):
            if f > 0:
                J[rows, 6 * (f - 1): 6 * f] = 1

    x0 = np.zeros(n_par)
    if n_par == 0 or n_res == 0:
        return AdjustResult(P0.copy(), N0.copy(), D0.copy(), 0.0, 0.0, 0, n_res, n_par)
    res0 = residuals(x0)
    cost0 = float(0.5 * np.sum(2.0 * (np.sqrt(1.0 + res0**2) - 1.0)))  # soft_l1's rho, as scipy's cost
    sol = least_squares(
        residuals, x0, jac_sparsity=J.tocsr(), loss="soft_l1", f_scale=1.0, method="trf", tr_solver="lsmr",
        x_scale="jac", max_nfev=max_nfev,
    )
    poses, nt, dt = unpack(sol.x)
    poses[0] = P0[0]
    return AdjustResult(poses, nt, dt, cost0, float(sol.cost), int(sol.nfev), n_res, n_par)
