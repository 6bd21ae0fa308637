"""Rigid and similarity transforms, quaternions, planes and planar depth: the geometry every stage shares.

Conventions (the one place they are written down; see also docs/CONVENTIONS.md of the project):

* Camera axes are OpenCV's: x right, y down, z forward (rerun's ``RDF``, COLMAP's too).
* ``a_from_b`` maps points in frame ``b`` into frame ``a``: ``X_a = a_from_b @ X_b``. Names used everywhere:
  ``world_from_cam``, ``cam_from_world``, ``cam_a_from_cam_b``. 4x4 homogeneous matrices, float64 in numpy,
  float32 in torch.
* The world of a reconstruction is camera 0 (``world_from_cam[0] = I``) unless ground truth says otherwise.
  The pair model, given frames ``a`` then ``b``, predicts ``cam_a_from_cam_b``; chaining is
  ``world_from_cam[b] = world_from_cam[a] @ cam_a_from_cam_b``.
* Quaternions are unit Hamilton quaternions stored ``(x, y, z, w)``, scalar last (scipy, pycolmap, rerun).
  A quaternion with ``w < 0`` is negated before it is reported (:func:`canonical_quaternion`).
* Units: metres; radians inside the code, degrees only in reports.
* ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels of the image as given; resizing scales ``K``.
  Pixel centres sit at integer + 0.5: pixel (u, v) looks along ``K^-1 [u + 0.5, v + 0.5, 1]``.
* A plane in some frame is ``n . X = d`` with unit ``n`` and ``d > 0`` (distance from that frame's origin), so
  ``n`` points from the origin towards the plane. The network's parameter is ``p = n / d``; the planar depth of
  pixel (u, v) is ``z = 1 / (p . K^-1 [u + 0.5, v + 0.5, 1])``, valid only where that dot product is > 0.
* Moving a plane: with ``X_a = R X_b + t``, ``n_a = R n_b`` and ``d_a = d_b + n_a . t``.

Functions come in numpy form (float64) and, where the network needs them differentiable, torch form
(suffix ``_torch``). Batched inputs carry leading dimensions ``[..., 4, 4]``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# --------------------------------------------------------------------------------------------------
# SE(3) basics (numpy)
# --------------------------------------------------------------------------------------------------


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 ``[R t; 0 1]`` from a rotation ``[..., 3, 3]`` and translation ``[..., 3]``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def compose(a_from_b: np.ndarray, b_from_c: np.ndarray) -> np.ndarray:
    """``a_from_c = a_from_b @ b_from_c`` (broadcasts over leading dimensions)."""
    return np.asarray(a_from_b, dtype=np.float64) @ np.asarray(b_from_c, dtype=np.float64)


def invert(a_from_b: np.ndarray) -> np.ndarray:
    """``b_from_a`` of a rigid ``a_from_b`` ``[..., 4, 4]``, using the transpose, not a general inverse."""
    T = np.asarray(a_from_b, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(a_from_b: np.ndarray, X_b: np.ndarray) -> np.ndarray:
    """Points ``[..., 3]`` in frame b -> frame a."""
    T = np.asarray(a_from_b, dtype=np.float64)
    return np.asarray(X_b, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def relative_pose(world_from_a: np.ndarray, world_from_b: np.ndarray) -> np.ndarray:
    """``a_from_b = inv(world_from_a) @ world_from_b``."""
    return compose(invert(world_from_a), world_from_b)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians) of rotation matrices ``[..., 3, 3]``; numerically safe near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R, axis1=-2, axis2=-1)
    c = np.clip((tr - 1.0) / 2.0, -1.0, 1.0)
    # atan2 with the skew part keeps precision at small angles where arccos is flat.
    w = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1
    )
    s = np.linalg.norm(w, axis=-1) / 2.0
    return np.arctan2(s, c)


def rotation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Geodesic angle between two rotations, in degrees."""
    return np.degrees(rotation_angle(np.swapaxes(R_pred, -1, -2) @ R_gt))


def translation_angle_error_deg(t_pred: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """Angle (degrees) between two translation directions ``[..., 3]``, scale-free; NaN where either is zero.

    ``atan2(|a x b|, a . b)`` keeps precision near 0 and 180 degrees, where ``arccos`` is flat.
    """
    a = np.asarray(t_pred, dtype=np.float64)
    b = np.asarray(t_gt, dtype=np.float64)
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))
    degenerate = (np.linalg.norm(a, axis=-1) < 1e-12) | (np.linalg.norm(b, axis=-1) < 1e-12)
    return np.where(degenerate, np.nan, angle)


def pose_errors(pred_a_from_b: np.ndarray, gt_a_from_b: np.ndarray) -> tuple[float, float]:
    """(translation error in metres, rotation error in degrees) of a relative pose, as the paper reports."""
    pred = np.asarray(pred_a_from_b)
    gt = np.asarray(gt_a_from_b)
    t_err = float(np.linalg.norm(pred[:3, 3] - gt[:3, 3]))
    r_err = float(rotation_error_deg(pred[:3, :3], gt[:3, :3]))
    return t_err, r_err


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation (SVD projection, det +1) to a 3x3 matrix."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


# --------------------------------------------------------------------------------------------------
# Quaternions (x, y, z, w)
# --------------------------------------------------------------------------------------------------


def canonical_quaternion(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[..., 4]`` (xyzw) normalised and negated where ``w < 0``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` from quaternions ``[..., 4]`` (xyzw, normalised here)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Canonical quaternion (xyzw, ``w >= 0``) of rotation matrices ``[..., 3, 3]`` (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, M in enumerate(flat):
        tr = M[0, 0] + M[1, 1] + M[2, 2]
        diag = np.array([M[0, 0], M[1, 1], M[2, 2], tr])
        k = int(np.argmax(diag))
        if k == 3:
            s = 2.0 * math.sqrt(max(1.0 + tr, 1e-300))
            q = [(M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s, s / 4]
        elif k == 0:
            s = 2.0 * math.sqrt(max(1.0 + M[0, 0] - M[1, 1] - M[2, 2], 1e-300))
            q = [s / 4, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s, (M[2, 1] - M[1, 2]) / s]
        elif k == 1:
            s = 2.0 * math.sqrt(max(1.0 + M[1, 1] - M[0, 0] - M[2, 2], 1e-300))
            q = [(M[0, 1] + M[1, 0]) / s, s / 4, (M[1, 2] + M[2, 1]) / s, (M[0, 2] - M[2, 0]) / s]
        else:
            s = 2.0 * math.sqrt(max(1.0 + M[2, 2] - M[0, 0] - M[1, 1], 1e-300))
            q = [(M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, s / 4, (M[1, 0] - M[0, 1]) / s]
        out[i] = q
    return canonical_quaternion(out).reshape(R.shape[:-2] + (4,))


def quat_to_matrix_torch(q: torch.Tensor) -> torch.Tensor:
    """Differentiable rotation matrices ``[..., 3, 3]`` from (not necessarily unit) quaternions ``[..., 4]`` xyzw."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat_torch(R: torch.Tensor) -> torch.Tensor:
    """Canonical quaternions ``[..., 4]`` (xyzw, w >= 0) of rotations ``[..., 3, 3]`` (not for backprop)."""
    q = matrix_to_quat(R.detach().cpu().double().numpy())
    return torch.as_tensor(q, dtype=R.dtype, device=R.device)


# --------------------------------------------------------------------------------------------------
# SE(3) log / exp: tangent vector [..., 6] = (rho (translation part), omega (rotation part))
# --------------------------------------------------------------------------------------------------


def _skew(w: np.ndarray) -> np.ndarray:
    z = np.zeros(w.shape[:-1])
    return np.stack(
        [z, -w[..., 2], w[..., 1], w[..., 2], z, -w[..., 0], -w[..., 1], w[..., 0], z], axis=-1
    ).reshape(w.shape[:-1] + (3, 3))


def so3_exp(omega: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation matrices from axis-angle vectors ``[..., 3]``."""
    omega = np.asarray(omega, dtype=np.float64)
    th = np.linalg.norm(omega, axis=-1)[..., None, None]
    W = _skew(omega)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    A = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    B = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + A * W + B * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors ``[..., 3]`` of rotations ``[..., 3, 3]``; exact near 0 and stable near pi."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 3))
    for i, M in enumerate(flat):
        th = float(rotation_angle(M))
        w = np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
        if th < 1e-8:
            out[i] = w / 2.0
        elif th < math.pi - 1e-4:
            out[i] = w * th / (2.0 * math.sin(th))
        else:
            # Near pi the skew part vanishes: the symmetric part is c I + (1 - c) a a^T; take the axis from it.
            c = math.cos(th)
            S = ((M + M.T) / 2.0 - c * np.eye(3)) / (1.0 - c)
            k = int(np.argmax(np.diag(S)))
            a = S[:, k] / math.sqrt(max(S[k, k], 1e-300))
            if np.dot(a, w) < 0:
                a = -a
            out[i] = a * th
    return out.reshape(R.shape[:-2] + (3,))


def _left_jacobian(omega: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(omega, axis=-1)[..., None, None]
    W = _skew(omega)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    B = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    C = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ths - np.sin(ths)) / ths**3)
    return np.eye(3) + B * W + C * (W @ W)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """4x4 poses from tangent vectors ``[..., 6]`` = (rho, omega)."""
    xi = np.asarray(xi, dtype=np.float64)
    rho, omega = xi[..., :3], xi[..., 3:]
    R = so3_exp(omega)
    t = np.einsum("...ij,...j->...i", _left_jacobian(omega), rho)
    return make_pose(R, t)


def se3_log(T: np.ndarray) -> np.ndarray:
    """Tangent vectors ``[..., 6]`` = (rho, omega) of 4x4 poses; ``se3_exp(se3_log(T)) == T``."""
    T = np.asarray(T, dtype=np.float64)
    omega = so3_log(T[..., :3, :3])
    J = _left_jacobian(omega)
    rho = np.linalg.solve(J, T[..., :3, 3][..., None])[..., 0]
    return np.concatenate([rho, omega], axis=-1)


# torch versions (differentiable; used by the pose loss) ------------------------------------------


def _skew_torch(w: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(w[..., 0])
    return torch.stack(
        [z, -w[..., 2], w[..., 1], w[..., 2], z, -w[..., 0], -w[..., 1], w[..., 0], z], dim=-1
    ).reshape(w.shape[:-1] + (3, 3))


def so3_exp_torch(omega: torch.Tensor) -> torch.Tensor:
    """Differentiable Rodrigues ``[..., 3] -> [..., 3, 3]`` (Taylor series near 0)."""
    th2 = (omega * omega).sum(-1)[..., None, None]
    small = th2 < 1e-8
    th2s = torch.where(small, torch.ones_like(th2), th2)
    th = th2s.sqrt()
    A = torch.where(small, 1.0 - th2 / 6.0, torch.sin(th) / th)
    B = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(th)) / th2s)
    W = _skew_torch(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye + A * W + B * (W @ W)


def so3_log_torch(R: torch.Tensor) -> torch.Tensor:
    """Differentiable axis-angle ``[..., 3]`` of rotations ``[..., 3, 3]``.

    The gradient is finite everywhere: the angle comes from ``atan2(|w|, c)`` (no ``arccos`` at +-1), the
    small-angle branch uses the series ``w / 2``, and near pi the axis comes from the symmetric part.
    """
    w = torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], dim=-1
    )
    c = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]) - 1.0) / 2.0
    s2 = (w * w).sum(-1) / 4.0
    s = torch.sqrt(s2.clamp_min(1e-24))
    th = torch.atan2(s, c)
    small = s2 < 1e-12
    # generic: w * th / (2 sin th) with sin th = s
    factor = torch.where(small, torch.full_like(th, 0.5), th / (2.0 * s.clamp_min(1e-12)))
    generic = w * factor[..., None]
    # near pi the skew part vanishes: (R + R^T)/2 = c I + (1 - c) a a^T gives the axis up to sign,
    # taken from the column with the largest diagonal entry; the sign follows the (tiny) skew part.
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    aat = ((R + R.transpose(-1, -2)) / 2.0 - c[..., None, None] * eye) / (1.0 - c).clamp_min(1e-6)[..., None, None]
    diag = torch.diagonal(aat, dim1=-2, dim2=-1)
    k = torch.argmax(diag, dim=-1, keepdim=True)
    col = torch.gather(aat, -1, k[..., None].expand(R.shape[:-2] + (3, 1)))[..., 0]
    a = col / torch.gather(diag, -1, k).clamp_min(1e-12).sqrt()
    a = torch.where((a * w).sum(-1, keepdim=True) < 0, -a, a)
    near_pi = (c < -0.99) & (s < 1e-3)
    return torch.where(near_pi[..., None], a * th[..., None], generic)


def _left_jacobian_inv_torch(omega: torch.Tensor) -> torch.Tensor:
    th2 = (omega * omega).sum(-1)[..., None, None]
    small = th2 < 1e-6
    th2s = torch.where(small, torch.ones_like(th2), th2)
    th = th2s.sqrt()
    half = th / 2.0
    # J^-1 = I - W/2 + (1/th^2)(1 - (th/2) cot(th/2)) W^2
    D = torch.where(small, 1.0 / 12.0 + th2 / 720.0, (1.0 - half * torch.cos(half) / torch.sin(half)) / th2s)
    W = _skew_torch(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye - 0.5 * W + D * (W @ W)


def se3_log_torch(T: torch.Tensor) -> torch.Tensor:
    """Differentiable tangent vectors ``[..., 6]`` = (rho, omega) of poses ``[..., 4, 4]``."""
    omega = so3_log_torch(T[..., :3, :3])
    rho = (_left_jacobian_inv_torch(omega) @ T[..., :3, 3:4])[..., 0]
    return torch.cat([rho, omega], dim=-1)


def se3_exp_torch(xi: torch.Tensor) -> torch.Tensor:
    """Poses ``[..., 4, 4]`` from tangent vectors ``[..., 6]`` = (rho, omega)."""
    rho, omega = xi[..., :3], xi[..., 3:]
    R = so3_exp_torch(omega)
    th2 = (omega * omega).sum(-1)[..., None, None]
    small = th2 < 1e-6
    th2s = torch.where(small, torch.ones_like(th2), th2)
    th = th2s.sqrt()
    B = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(th)) / th2s)
    C = torch.where(small, 1.0 / 6.0 - th2 / 120.0, (th - torch.sin(th)) / (th2s * th))
    W = _skew_torch(omega)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    t = ((eye + B * W + C * (W @ W)) @ rho[..., None])[..., 0]
    return pose_from_rt_torch(R, t)


def pose_from_rt_torch(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``[..., 4, 4]`` from ``R [..., 3, 3]`` and ``t [..., 3]`` (differentiable)."""
    bottom = torch.zeros(R.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([torch.cat([R, t[..., None]], dim=-1), bottom], dim=-2)


def invert_torch(T: torch.Tensor) -> torch.Tensor:
    """Rigid inverse of ``[..., 4, 4]`` (differentiable)."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    return pose_from_rt_torch(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


# --------------------------------------------------------------------------------------------------
# Planes
# --------------------------------------------------------------------------------------------------


def transform_plane(a_from_b: np.ndarray, normal_b: np.ndarray, offset_b: np.ndarray):
    """Planes ``n_b . X = d_b`` (``[..., 3]``, ``[...]``) in frame b -> ``(n_a, d_a)`` in frame a.

    ``n_a = R n_b``, ``d_a = d_b + n_a . t``. If ``d_a`` comes out negative (frame a's origin lies on the
    other side), both are negated so ``d_a >= 0`` holds as the convention requires.
    """
    n_a, d_a = transform_plane_oriented(a_from_b, normal_b, offset_b)
    sign = np.where(d_a < 0, -1.0, 1.0)
    return n_a * sign[..., None], d_a * sign


def transform_plane_oriented(a_from_b: np.ndarray, normal_b: np.ndarray, offset_b: np.ndarray):
    """:func:`transform_plane` without the sign flip: ``n_a = R n_b``, ``d_a = d_b + n_a . t`` (``d_a`` may be < 0).

    For frames that are not the observing camera (a reconstruction's world), where keeping the normal's
    orientation (away from the camera that saw the plane) matters more than a positive offset. Poses
    ``[..., 4, 4]`` broadcast against planes ``[..., 3]``.
    """
    T = np.asarray(a_from_b, dtype=np.float64)
    # einsum with ellipses broadcasts one pose over many planes, or one pose per plane ([..., 4, 4])
    n_a = np.einsum("...ij,...j->...i", T[..., :3, :3], np.asarray(normal_b, dtype=np.float64))
    return n_a, np.asarray(offset_b, dtype=np.float64) + np.einsum("...i,...i->...", n_a, T[..., :3, 3])


def plane_to_param(normal: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """``p = n / d`` ``[..., 3]`` (offset must be > 0)."""
    offset = np.asarray(offset, dtype=np.float64)
    return np.asarray(normal, dtype=np.float64) / offset[..., None]


def param_to_plane(p: np.ndarray):
    """``(n, d)`` from ``p = n / d``: ``d = 1 / |p|``, ``n = p d``."""
    p = np.asarray(p, dtype=np.float64)
    norm = np.linalg.norm(p, axis=-1)
    d = 1.0 / np.maximum(norm, 1e-12)
    return p * d[..., None], d


def pixel_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """``K^-1 [u + 0.5, v + 0.5, 1]`` for every pixel, ``[H, W, 3]`` (z = 1)."""
    K = np.asarray(K, dtype=np.float64)
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    uu, vv = np.meshgrid(u, v)
    pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    return pix @ np.linalg.inv(K).T


def rays_through(K: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``K^-1 [x, y, 1]`` ``[M, 3]`` (z = 1) of pixel positions ``xy [M, 2]`` as given (no centre offset added)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([xy, np.ones(len(xy))]) @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T


def plane_depth_along_rays(rays: np.ndarray, normal: np.ndarray, offset) -> np.ndarray:
    """``[M]`` depth (camera z) where rays ``[M, 3]`` (z = 1) meet camera-frame planes ``n . X = offset`` (one plane,
    or one per ray: ``normal [M, 3]``, ``offset [M]``); inf where a ray does not meet its plane in front."""
    denom = np.einsum("mj,mj->m", rays, np.broadcast_to(np.asarray(normal, np.float64), rays.shape))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.asarray(offset, np.float64) / denom
    return np.where((denom > 1e-9) & (z > 0), z, np.inf)


def planar_depth(p: np.ndarray, K: np.ndarray, height: int, width: int) -> np.ndarray:
    """Planar depth ``[..., H, W]`` of planes ``p = n/d`` ``[..., 3]``; 0 where the ray misses (dot <= 0)."""
    rays = pixel_rays(K, height, width)
    dots = np.einsum("hwc,...c->...hw", rays, np.asarray(p, dtype=np.float64))
    with np.errstate(divide="ignore"):
        return np.where(dots > 1e-12, 1.0 / np.where(dots > 1e-12, dots, 1.0), 0.0)


def pixel_rays_torch(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Rays ``[B, H, W, 3]`` for intrinsics ``K [B, 3, 3]`` (pixel centres at +0.5)."""
    dev, dt = K.device, K.dtype
    v, u = torch.meshgrid(
        torch.arange(height, device=dev, dtype=dt) + 0.5, torch.arange(width, device=dev, dtype=dt) + 0.5,
        indexing="ij",
    )
    pix = torch.stack([u, v, torch.ones_like(u)], -1)  # [H, W, 3]
    Kinv = torch.linalg.inv(K)  # [B, 3, 3]
    return torch.einsum("bij,hwj->bhwi", Kinv, pix)


def planar_depth_torch(p: torch.Tensor, K: torch.Tensor, height: int, width: int, eps: float = 1e-4):
    """Differentiable planar depth ``[B, N, H, W]`` from ``p [B, N, 3]`` and ``K [B, 3, 3]``.

    Where ``p . ray <= eps`` the depth is undefined; it is returned as ``1 / eps`` clipped by the caller.
    """
    rays = pixel_rays_torch(K, height, width)  # [B, H, W, 3]
    dots = torch.einsum("bnc,bhwc->bnhw", p, rays)
    return 1.0 / dots.clamp_min(eps)


def pixel_rays_at_torch(K: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rays ``[B, P, 3]`` (z = 1) of pixels with column / row indices ``u, v [B, P]`` (centre offset +0.5 added)."""
    Kinv = torch.linalg.inv(K)  # [B, 3, 3]
    x = u.to(K.dtype) + 0.5
    y = v.to(K.dtype) + 0.5
    return Kinv[:, None, :, 0] * x[..., None] + Kinv[:, None, :, 1] * y[..., None] + Kinv[:, None, :, 2]


def planar_depth_from_rays_torch(p: torch.Tensor, rays: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """Differentiable planar depth ``[B, N, P]`` of planes ``p [B, N, 3]`` along rays ``[B, P, 3]`` (z = 1).

    ``1 / max(p . ray, eps)``: the same clamp as :func:`planar_depth_torch`.
    """
    dots = (p[:, :, None, :] * rays[:, None, :, :]).sum(-1)
    return 1.0 / dots.clamp_min(eps)


def planar_depth_at_pixels_torch(p: torch.Tensor, K: torch.Tensor, u: torch.Tensor, v: torch.Tensor, eps: float = 1e-4):
    """Differentiable planar depth ``[B, N, P]`` of planes ``p [B, N, 3]`` at pixels ``(u [B, P], v [B, P])``.

    ``u`` (column) and ``v`` (row) are pixel indices, so this equals ``planar_depth_torch(p, K, H, W)[b, n, v, u]``
    at a bounded cost.
    """
    return planar_depth_from_rays_torch(p, pixel_rays_at_torch(K, u, v), eps)


def depth_to_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points ``[H, W, 3]`` from a z-depth map ``[H, W]``."""
    return pixel_rays(K, depth.shape[0], depth.shape[1]) * np.asarray(depth, dtype=np.float64)[..., None]


def project_points(K: np.ndarray, X_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates ``[..., 2]`` (pixel centre of (u, v) at u + 0.5) and depth z ``[...]``."""
    X = np.asarray(X_cam, dtype=np.float64)
    z = X[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (X @ np.asarray(K, dtype=np.float64).T)[..., :2] / z[..., None]
    return uv, z


def nearest_resize(arr: np.ndarray, width: int, height: int) -> np.ndarray:
    """``arr [H, W, ...]`` at ``width x height``, nearest neighbour at pixel centres: output pixel (u, v) takes the
    source pixel holding the point ``((u + 0.5) W / width, (v + 0.5) H / height)``, so labels and depths stay
    exact values of the source (no mixing across edges or with invalid zeros) and ``scale_intrinsics`` holds."""
    arr = np.asarray(arr)
    H, W = arr.shape[:2]
    rows = np.minimum(((np.arange(height) + 0.5) * H / height).astype(np.int64), H - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * W / width).astype(np.int64), W - 1)
    return arr[rows][:, cols]


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """``K`` of an image resized by (sx, sy) (new size / old size), pixel-centre convention kept."""
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0] *= sx
    K2[0, 2] *= sx
    K2[1, 1] *= sy
    K2[1, 2] *= sy
    return K2


def intrinsics_from_fov(fov_x_deg: float, width: int, height: int) -> np.ndarray:
    """Square-pixel ``K`` with horizontal field of view ``fov_x_deg`` and the principal point at the centre."""
    f = (width / 2.0) / math.tan(math.radians(fov_x_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------------
# Similarity alignment
# --------------------------------------------------------------------------------------------------


def umeyama_sim3(src: np.ndarray, dst: np.ndarray, with_scale: bool = True):
    """Least-squares ``(s, R, t)`` with ``dst ~ s R src + t`` for point sets ``[M, 3]`` (Umeyama 1991).

    Raises ``ValueError`` for fewer than 3 points or degenerate (collinear) input when the rotation is
    undetermined.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama_sim3 needs two [M, 3] arrays of equal shape, got {src.shape} and {dst.shape}")
    if src.shape[0] < 3:
        raise ValueError(f"umeyama_sim3 needs at least 3 points, got {src.shape[0]}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / src.shape[0]
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var_s = (xs**2).sum() / src.shape[0]
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def kabsch_rotation(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Rotation ``R`` minimising ``sum_i w_i |dst_i - R src_i|^2`` for direction sets ``[M, 3]`` (no centring).

    Used for unit normals, where translation does not enter. ``R`` is only unique when the directions span
    at least two dimensions; the caller checks that.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"kabsch_rotation needs two [M, 3] arrays of equal shape, got {src.shape} and {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(src),):
        raise ValueError(f"kabsch_rotation weights must be [{len(src)}], got {w.shape}")
    U, _, Vt = np.linalg.svd((dst * w[:, None]).T @ src)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def apply_sim3_to_poses(s: float, R: np.ndarray, t: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """Poses ``[n, 4, 4]`` moved by a similarity: centres ``s R c + t``, rotations ``R R_i`` (stay rigid)."""
    P = np.asarray(world_from_cam, dtype=np.float64)
    out = P.copy()
    out[..., :3, :3] = R @ P[..., :3, :3]
    out[..., :3, 3] = s * P[..., :3, 3] @ R.T + t
    return out


def align_sim3_poses(src_world_from_cam: np.ndarray, dst_world_from_cam: np.ndarray, min_spread: float = 0.05):
    """Similarity ``(s, R, t)`` taking trajectory ``src`` ``[n, 4, 4]`` onto ``dst`` (``dst ~ s R src + t``).

    Umeyama on the camera centres when they span a plane; when they are nearly collinear (second singular value
    of the centred centres below ``min_spread`` times the first) or n < 3, the roll about the line is left free
    by the centres, so the rotation is the chordal mean of ``R_dst_i R_src_i^T`` and ``s, t`` follow by least
    squares on the centres. Apply it with :func:`apply_sim3_to_poses`.
    """
    src = np.asarray(src_world_from_cam, dtype=np.float64)
    dst = np.asarray(dst_world_from_cam, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 3 or src.shape[1:] != (4, 4) or len(src) == 0:
        raise ValueError(f"align_sim3_poses needs two [n, 4, 4] arrays of equal shape, got {src.shape}, {dst.shape}")
    c_src, c_dst = src[:, :3, 3], dst[:, :3, 3]
    sv = np.linalg.svd(c_src - c_src.mean(0), compute_uv=False)
    if len(src) >= 3 and sv[0] > 1e-12 and sv[1] >= min_spread * sv[0]:
        return umeyama_sim3(c_src, c_dst)
    R = orthonormalize(np.einsum("nij,nkj->ik", dst[:, :3, :3], src[:, :3, :3]))
    e0 = (c_src - c_src.mean(0)) @ R.T
    g0 = c_dst - c_dst.mean(0)
    denom = float((e0**2).sum())
    s = float((e0 * g0).sum() / denom) if denom > 1e-18 else 1.0
    return s, R, c_dst.mean(0) - s * R @ c_src.mean(0)


def align_sim3_views(src_world_from_cam: np.ndarray, dst_world_from_cam: np.ndarray, depth: float):
    """Similarity ``(s, R, t)`` taking trajectory ``src`` ``[n, 4, 4]`` onto ``dst`` by the centres and the
    orientations together: ``s`` is the ratio of the centres' RMS spreads (1 when ``src`` does not move) and ``R``
    minimises ``sum_i |c_dst_i - (s R c_src_i + t)|^2 + depth^2 / 2 |R_dst_i - R R_src_i|_F^2`` (one SVD), so a camera
    turned by a small angle ``a`` costs as much as a centre ``depth * a`` away: what either error does to a point
    ``depth`` in front of the camera. ``t`` matches the centroids.

    Unlike Umeyama on the centres (:func:`align_sim3_poses`) the rotation stays determined when the centres are
    nearly collinear (the orientations fix the roll about their line), and unlike :func:`align_sim3_orientations`
    the centres still steer it when they span the room. The scale is the spreads' ratio rather than the least-
    squares one, which shrinks a trajectory whose shape is wrong (a bent path for a straight one) and the scene
    with it.
    """
    src = np.asarray(src_world_from_cam, dtype=np.float64)
    dst = np.asarray(dst_world_from_cam, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 3 or src.shape[1:] != (4, 4) or len(src) == 0:
        raise ValueError(f"align_sim3_views needs two [n, 4, 4] arrays of equal shape, got {src.shape}, {dst.shape}")
    if not np.isfinite(depth) or depth < 0:
        raise ValueError(f"align_sim3_views needs a depth >= 0, got {depth}")
    spread = centre_spread(src)
    s = centre_spread(dst) / spread if spread > 1e-12 else 1.0
    e = src[:, :3, 3] - src[:, :3, 3].mean(0)
    g = dst[:, :3, 3] - dst[:, :3, 3].mean(0)
    M = s * g.T @ e + 0.5 * depth**2 * np.einsum("nij,nkj->ik", dst[:, :3, :3], src[:, :3, :3])
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt
    return float(s), R, dst[:, :3, 3].mean(0) - s * R @ src[:, :3, 3].mean(0)


def centre_spread(world_from_cam: np.ndarray) -> float:
    """RMS distance of the camera centres of ``world_from_cam [n, 4, 4]`` from their mean."""
    c = np.asarray(world_from_cam, dtype=np.float64)[:, :3, 3]
    return float(np.sqrt(((c - c.mean(0)) ** 2).sum(1).mean()))


def align_sim3_orientations(src_world_from_cam: np.ndarray, dst_world_from_cam: np.ndarray,
                            with_scale: bool = True):
    """Similarity ``(s, R, t)`` taking trajectory ``src`` ``[n, 4, 4]`` onto ``dst`` by the camera orientations:
    ``R`` the chordal mean of ``R_dst_i R_src_i^T``, ``s`` the ratio of the centres' RMS spreads
    (:func:`centre_spread`; 1 without ``with_scale`` or when ``src`` does not move), ``t`` matching the centroids.

    Unlike :func:`align_sim3_poses` (Umeyama on the centres), the rotation does not depend on the translations, so
    a trajectory with good rotations and poor translation directions still looks where the reference looks."""
    src = np.asarray(src_world_from_cam, dtype=np.float64)
    dst = np.asarray(dst_world_from_cam, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 3 or src.shape[1:] != (4, 4) or len(src) == 0:
        raise ValueError(f"align_sim3_orientations needs two [n, 4, 4] arrays of equal shape, got {src.shape}, "
                         f"{dst.shape}")
    R = orthonormalize(np.einsum("nij,nkj->ik", dst[:, :3, :3], src[:, :3, :3]))
    spread = centre_spread(src)
    s = centre_spread(dst) / spread if with_scale and spread > 1e-12 else 1.0
    return float(s), R, dst[:, :3, 3].mean(0) - s * R @ src[:, :3, 3].mean(0)


def frustum_corners(K: np.ndarray, width: int, height: int, depth: float) -> np.ndarray:
    """Camera-frame (OpenCV) points ``[4, 3]`` at z = ``depth`` on the rays through the image's outer corners.

    Order: top-left, top-right, bottom-right, bottom-left (pixel edges 0 and W, 0 and H, not pixel centres).
    """
    uv = np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])
    pix = np.concatenate([uv, np.ones((4, 1))], axis=1)
    return (pix @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T) * float(depth)


# --------------------------------------------------------------------------------------------------
# View overlap from depth maps
# --------------------------------------------------------------------------------------------------


def covisible_fraction(depth_src: np.ndarray, depth_dst: np.ndarray, K: np.ndarray, dst_from_src: np.ndarray,
                       tol: float = 0.05) -> float:
    """Share of the valid pixels of ``depth_src [H, W]`` whose 3D point projects inside ``depth_dst [H', W']``
    (same ``K``) and agrees with the depth seen there (nearest pixel) within ``tol`` metres."""
    depth_src = np.asarray(depth_src)
    depth_dst = np.asarray(depth_dst)
    if depth_src.ndim != 2 or depth_dst.ndim != 2:
        raise ValueError(f"depth maps must be [H, W], got {depth_src.shape} and {depth_dst.shape}")
    valid = depth_src > 0
    n_valid = int(valid.sum())
    if n_valid == 0:
        return 0.0
    H0, W0 = depth_src.shape
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(dst_from_src, dtype=np.float64)
    # K (R z K^-1 pix + t) = z (A pix) + K t with A = K R K^-1: separable in pixel rows and columns, so the
    # whole map is a few broadcasts instead of [N, 3] matrix products
    A = K @ T[:3, :3] @ np.linalg.inv(K)
    c = K @ T[:3, 3]
    u = np.arange(W0, dtype=np.float64) + 0.5
    v = np.arange(H0, dtype=np.float64) + 0.5
    z = np.where(valid, depth_src, 0.0).astype(np.float64)
    x, y, w = ((A[i, 0] * u[None, :] + A[i, 1] * v[:, None] + A[i, 2]) * z + c[i] for i in range(3))
    H, W = depth_dst.shape
    ok = valid & (w > 1e-6)
    with np.errstate(divide="ignore", invalid="ignore"):
        pu = np.where(ok, x / w, -1.0)
        pv = np.where(ok, y / w, -1.0)
    ok &= (pu >= 0) & (pu < W) & (pv >= 0) & (pv < H)
    seen = depth_dst[pv[ok].astype(np.int64), pu[ok].astype(np.int64)]
    hit = (seen > 0) & (np.abs(seen - w[ok]) < tol)
    return float(np.count_nonzero(hit)) / n_valid


def pair_overlap(depth_a: np.ndarray, depth_b: np.ndarray, K: np.ndarray, a_from_b: np.ndarray,
                 tol: float = 0.05) -> float:
    """Overlap of two views: the mean over both directions of :func:`covisible_fraction` (5 cm depth test)."""
    a_from_b = np.asarray(a_from_b, dtype=np.float64)
    return 0.5 * (covisible_fraction(depth_a, depth_b, K, invert(a_from_b), tol)
                  + covisible_fraction(depth_b, depth_a, K, a_from_b, tol))
