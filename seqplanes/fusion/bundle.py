"""Keypoint bundle adjustment: every camera pose refined against the keypoint tracks of the whole sequence.

The chained trajectory (``fusion/poses.py``) strings pair poses together, each from its own two views: an error of
one pair's rotation, translation direction or scale is never corrected by its neighbours. Here the inlier matches of
every keypoint-posed pair are joined into tracks across frames (a keypoint of frame ``i`` matched into ``i - 1`` and
``i + 1`` is one 3D point), triangulated with the chained poses, and one robust least squares moves all cameras
(frame 0 fixed: world = camera 0) and points to minimise the reprojection errors, as incremental SfM's global bundle
adjustment does. Metric scale, which keypoints cannot see, stays the network's: each keypoint-posed pair's baseline
``|t|`` (its depth scale, made consistent along the chain by ``fusion/scale.py``) is a loose prior in log scale, so
the trajectory's metres are the geometric mean of the pairs' and its shape is the keypoints'. Pairs whose translation
is the network's (sources ``network`` and ``keypoints-rotation``) enter as relative-pose priors with the network's
uncertainty, so frames that keypoints do not connect stay posed. Afterwards each frame's planes are brought to the
solved points (:func:`frame_depth_scales`): with one scale along the sequence, the network's frame-by-frame depth
errors would otherwise put one wall at several depths.

numpy and scipy.sparse (analytic Jacobians, Levenberg-Marquardt on the reduced camera system, which is sparse for
video: a camera shares points with its neighbours only). Not in the paper.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

from seqplanes import geometry, validate
from seqplanes.fusion.verify import KEYPOINT_TRANSLATION_SOURCES, keypoint_posed, triangulate
from seqplanes.types import FrameSummary, MatchedPixels, PairPrediction, PlaneHits


@dataclass(frozen=True)
class BundleOptions:
    """Keypoint bundle adjustment (:func:`bundle_adjust`)."""

    enabled: bool = True  # on by default (``reconstruct --no-bundle`` turns it off); only with keypoint verification
    sigma_px: float = 1.0  # reprojection residual scale (the verification's Sampson inlier threshold)
    max_error_px: float = 4.0  # observations further than this after the first solve are dropped, then solved again
    min_angle_deg: float = 0.5  # a track's first and last rays must meet under at least this angle to be used
    sigma_log_scale: float = 0.3  # prior on each keypoint-posed pair's baseline |t|, in log scale (the network's)
    sigma_translation_m: float = 0.1  # priors of network translations (sources network, keypoints-rotation)
    sigma_rotation_deg: float = 3.0  # prior of network rotations (source network)
    sigma_keypoint_rotation_deg: float = 0.1  # prior of the rotations of near-pure-rotation pairs (keypoints-rotation)
    rescale_planes: bool = True  # each frame's plane offsets scaled to its solved points (frame_depth_scales)
    min_scale_points: int = 10  # points on a frame's planes needed to rescale them
    min_plane_points: int = 3  # a plane with this many points takes their factor, the others the frame's (0: the
    # frame's for all)
    max_chain_disagreement_deg: float = 5.0  # a keypoint pair this far from the chained trajectory is left out
    max_iterations: int = 30  # Levenberg-Marquardt iterations per solve (two solves: before and after the cut)

    def __post_init__(self):
        validate.flag(self.enabled, "bundle option enabled")
        validate.flag(self.rescale_planes, "bundle option rescale_planes")
        validate.integer(self.min_scale_points, "bundle option min_scale_points", low=1)
        validate.integer(self.min_plane_points, "bundle option min_plane_points", low=0)
        for name in ("sigma_px", "max_error_px", "min_angle_deg", "sigma_log_scale", "sigma_translation_m",
                     "sigma_rotation_deg", "sigma_keypoint_rotation_deg", "max_chain_disagreement_deg"):
            validate.number(getattr(self, name), f"bundle option {name}", low=0, low_open=True)
        validate.integer(self.max_iterations, "bundle option max_iterations", low=1)


@dataclass(frozen=True)
class BundleReport:
    """What :func:`bundle_adjust` did (scene.json ``info.bundle``)."""

    tracks: int  # 3D points solved
    observations: int  # their observations kept after the outlier cut
    dropped_observations: int  # observations cut as outliers (> max_error_px after the first solve)
    multi_view_tracks: int  # points seen in three frames or more (what ties pairs together)
    rms_px_before: float  # reprojection RMS of the kept observations with the chained poses
    rms_px_after: float
    median_px_after: float
    scale_change: float  # mean camera-centre distance from camera 0 after / before
    reason: str = ""  # why nothing was done, when nothing was
    pairs_left_out: int = 0  # keypoint-posed pairs whose rotation disagreed with the chained trajectory
    frames_rescaled: int = 0  # frames whose plane offsets were rescaled to the points (frame_depth_scales)
    frame_scale_quartiles: tuple[float, float, float] = (1.0, 1.0, 1.0)  # of those frames' scale factors


@dataclass(frozen=True)
class KeypointTracks:
    """Keypoint tracks: observation ``o`` is point ``point[o]`` seen in frame ``frame[o]`` at pixel ``xy[o]``."""

    frame: np.ndarray  # [O] int
    point: np.ndarray  # [O] int, 0 .. P-1
    xy: np.ndarray  # [O, 2]
    num_points: int


@dataclass(frozen=True)
class BundleResult:
    """The adjusted trajectory, the solved points and their observations (:func:`bundle_adjust`)."""

    world_from_cam: np.ndarray  # [n, 4, 4], camera 0 unchanged
    points: np.ndarray  # [P, 3] world positions of the tracks
    tracks: KeypointTracks  # their observations kept after the outlier cut
    report: BundleReport


def _components(num_nodes: int, edges: Sequence[tuple[int, int]]) -> np.ndarray:
    """``[num_nodes]`` component label of each node of the undirected graph ``edges``."""
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    graph = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(num_nodes, num_nodes))
    return connected_components(graph, directed=False)[1]


def keypoint_tracks(pairs: Sequence[PairPrediction]) -> KeypointTracks:
    """Join the inlier matches of the keypoint-posed pairs into tracks (connected matched keypoints); a track that
    reaches one frame at two different keypoints is ambiguous and dropped."""
    index: dict[tuple[int, float, float], int] = {}
    edges: list[tuple[int, int]] = []

    def node(frame: int, xy) -> int:
        return index.setdefault((frame, float(xy[0]), float(xy[1])), len(index))

    for p in pairs:
        ev = p.evidence
        if ev is None or ev.source not in KEYPOINT_TRANSLATION_SOURCES or ev.inliers is None:
            continue
        edges += [(node(p.a, xa), node(p.b, xb)) for xa, xb in zip(ev.inliers.xy_a, ev.inliers.xy_b)]
    if not index:
        return KeypointTracks(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), 0)
    roots = _components(len(index), edges)
    frame = np.array([f for f, _, _ in index])
    xy = np.array([(x, y) for _, x, y in index], np.float64)
    # a track must see each frame once and at least two frames
    order = np.lexsort((frame, roots))
    r, f = roots[order], frame[order]
    dup = np.zeros(len(order), bool)
    dup[1:] = (r[1:] == r[:-1]) & (f[1:] == f[:-1])
    bad_roots = set(r[dup].tolist())
    counts = np.bincount(roots, minlength=len(index))
    keep = (counts[roots] >= 2) & ~np.isin(roots, list(bad_roots))
    _, point = np.unique(roots[keep], return_inverse=True)
    return KeypointTracks(frame[keep], point.astype(int), xy[keep], int(point.max() + 1) if keep.any() else 0)


def _project(K: np.ndarray, Xc: np.ndarray) -> np.ndarray:
    z = np.maximum(Xc[:, 2], 1e-6)
    return np.stack([K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2]], axis=1)


def _triangulate_tracks(tracks: KeypointTracks, K: np.ndarray, world_from_cam: np.ndarray,
                        cam_from_world: np.ndarray, min_angle_deg: float):
    """``(X [P, 3] world, ok [P])``: each track triangulated from its first and last frames
    (:func:`~seqplanes.fusion.verify.triangulate`, one call per frame pair); ``ok`` where the rays meet under at
    least ``min_angle_deg`` in front of every camera of the track."""
    P = tracks.num_points
    order = np.lexsort((tracks.frame, tracks.point))
    pts = tracks.point[order]
    starts = np.r_[0, np.flatnonzero(np.diff(pts)) + 1]
    ends = np.r_[starts[1:], len(pts)] - 1
    first, last = np.empty(P, int), np.empty(P, int)
    first[pts[starts]], last[pts[ends]] = order[starts], order[ends]
    fa, fb = tracks.frame[first], tracks.frame[last]
    X = np.full((P, 3), np.nan)
    angle = np.zeros(P)
    for a, b in set(zip(fa.tolist(), fb.tolist())):
        sel = np.flatnonzero((fa == a) & (fb == b))
        m = MatchedPixels(tracks.xy[first[sel]], tracks.xy[last[sel]])
        X_a, angle[sel] = triangulate(m, K, K, geometry.relative_pose(world_from_cam[a], world_from_cam[b]))
        X[sel] = geometry.transform_points(world_from_cam[a], X_a)
    ok = (angle >= min_angle_deg) & np.isfinite(X).all(1)
    Xc = np.einsum("nij,nj->ni", cam_from_world[tracks.frame, :3, :3], np.nan_to_num(X[tracks.point])) \
        + cam_from_world[tracks.frame, :3, 3]
    behind = np.zeros(P, bool)
    np.logical_or.at(behind, tracks.point, Xc[:, 2] <= 1e-3)
    return X, ok & ~behind


@dataclass(frozen=True)
class _Prior:
    """Pair priors: log-scale of |C_b - C_a| (keypoint translations), translation (3; network translations) and
    rotation (3; network rotations and the keypoint rotations of near-pure-rotation pairs, which give no track)."""

    scale: np.ndarray  # [S] log |t| for kind 0
    scale_pairs: np.ndarray  # [S, 2]
    trans: np.ndarray  # [T, 3] t_ab (cam a) of network translations
    trans_pairs: np.ndarray  # [T, 2]
    rot: np.ndarray  # [Q, 3, 3] R_ab of network rotations
    rot_pairs: np.ndarray  # [Q, 2]
    rot_sigma: np.ndarray  # [Q] radians


def _keypoint_components(pairs: Sequence[PairPrediction]) -> np.ndarray:
    """``[n]`` per frame (of the frames ``pairs`` name) a label shared by the frames keypoint-posed pairs join."""
    n = 1 + max((max(p.a, p.b) for p in pairs), default=-1)
    return _components(n, [(p.a, p.b) for p in pairs if keypoint_posed(p)])


def _priors(pairs: Sequence[PairPrediction], options: BundleOptions) -> _Prior:
    """The pair priors. A network-posed pair whose frames keypoint-posed pairs already join is left out: its pose is
    degrees off where the keypoints' are a tenth of one (on TUM every 4th frame, the network's bridges (i, i+2) as
    priors turned the adjusted pairs by 4.7 deg), and chaining takes the same path (``fusion/poses.py``)."""
    component = _keypoint_components(pairs)
    scale, scale_pairs, trans, trans_pairs, rot, rot_pairs, rot_sigma = [], [], [], [], [], [], []
    for p in pairs:
        T = np.asarray(p.cam_a_from_cam_b, np.float64)
        source = p.evidence.source if p.evidence is not None else "network"
        norm = float(np.linalg.norm(T[:3, 3]))
        if source == "network" and component[p.a] == component[p.b]:
            continue
        if source in KEYPOINT_TRANSLATION_SOURCES:
            if norm > 0:
                scale.append(np.log(norm))
                scale_pairs.append((p.a, p.b))
        else:
            trans.append(T[:3, 3])
            trans_pairs.append((p.a, p.b))
            rot.append(T[:3, :3])
            rot_pairs.append((p.a, p.b))
            rot_sigma.append(np.radians(options.sigma_rotation_deg if source == "network"
                                        else options.sigma_keypoint_rotation_deg))
    arr = lambda x, shape: np.array(x, np.float64).reshape(shape)  # noqa: E731
    return _Prior(arr(scale, (-1,)), arr(scale_pairs, (-1, 2)).astype(int),
                  arr(trans, (-1, 3)), arr(trans_pairs, (-1, 2)).astype(int), arr(rot, (-1, 3, 3)),
                  arr(rot_pairs, (-1, 2)).astype(int), arr(rot_sigma, (-1,)))


# the reduced camera system is solved dense up to this many unknowns (6 per camera: 500 cameras, 72 MB), sparse above
_DENSE_UNKNOWNS = 3000


class _Problem:
    """Unknowns: per camera ``i >= 1`` its rotation (cam_from_world ``R_i``, updated as ``exp(w) R_i``) and centre
    ``C_i``; per point its world position. Camera 0 is fixed. Solved by Levenberg-Marquardt on the reduced camera
    system (the points' 3x3 blocks eliminated by the Schur complement, as every bundle adjuster does), the robust
    loss by iteratively reweighted least squares (soft L1 on each observation's reprojection, in units of
    ``sigma_px``; the pair priors are quadratic)."""

    def __init__(self, K, R, C, X, tracks: KeypointTracks, priors: _Prior, options: BundleOptions):
        self.K, self.R, self.C, self.X = K, R.copy(), C.copy(), X.copy()
        self.n, self.P = len(R), len(X)
        self.tracks, self.priors, self.options = tracks, priors, options

    # residuals --------------------------------------------------------------------------------------------------
    def _observed(self, R, C, X) -> tuple[np.ndarray, np.ndarray]:
        """``(Xc [O, 3], r [O, 2])``: each observation's point in its camera and its reprojection residual in units
        of ``sigma_px``."""
        tr = self.tracks
        Xc = np.einsum("nij,nj->ni", R[tr.frame], X[tr.point] - C[tr.frame])
        return Xc, (_project(self.K, Xc) - tr.xy) / self.options.sigma_px

    def reprojection(self, R, C, X) -> np.ndarray:
        """``[O, 2]`` reprojection residuals in units of ``sigma_px``."""
        return self._observed(R, C, X)[1]

    def prior_residuals(self, R, C) -> np.ndarray:
        o, pr = self.options, self.priors
        out = []
        if len(pr.scale):
            a, b = pr.scale_pairs.T
            out.append((np.log(np.maximum(np.linalg.norm(C[b] - C[a], axis=1), 1e-9)) - pr.scale) / o.sigma_log_scale)
        if len(pr.trans):
            a, b = pr.trans_pairs.T
            t = np.einsum("nij,nj->ni", R[a], C[b] - C[a])
            out.append(((t - pr.trans) / o.sigma_translation_m).ravel())
        if len(pr.rot):
            a, b = pr.rot_pairs.T
            E = np.transpose(pr.rot, (0, 2, 1)) @ R[a] @ np.transpose(R[b], (0, 2, 1))
            vee = 0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], 1)
            out.append((vee / pr.rot_sigma[:, None]).ravel())
        return np.concatenate(out) if out else np.zeros(0)

    def cost(self, R, C, X) -> float:
        r = self.reprojection(R, C, X)
        s = (r**2).sum(1)
        return float((2.0 * (np.sqrt(1.0 + s) - 1.0)).sum() + (self.prior_residuals(R, C) ** 2).sum())

    # one Levenberg-Marquardt step -------------------------------------------------------------------------------
    def _prior_jacobian(self) -> sparse.csr_matrix:
        """``[m, 6 (n - 1)]`` (sparse: each row touches two cameras): the priors' derivatives by the camera updates
        (small-angle forms)."""
        o, pr, R, C = self.options, self.priors, self.R, self.C
        rows, cols, vals = [], [], []

        def put(r0, cam, block):  # block [k, h, 6] at rows r0[k] .. r0[k] + h of camera cam[k] (camera 0: none)
            keep = cam >= 1
            k, h = int(keep.sum()), block.shape[1]
            rr = (r0[keep][:, None, None] + np.arange(h)[None, :, None]) * np.ones((1, 1, 6), int)
            cc = (6 * (cam[keep] - 1))[:, None, None] + np.arange(6)[None, None, :] * np.ones((1, h, 1), int)
            rows.append(rr.reshape(k * h * 6))
            cols.append(cc.reshape(k * h * 6))
            vals.append(block[keep].reshape(k * h * 6))

        m = len(pr.scale) + 3 * len(pr.trans) + 3 * len(pr.rot)
        r0 = 0
        if len(pr.scale):
            a, b = pr.scale_pairs.T
            d = C[b] - C[a]
            g = (d / np.maximum((d**2).sum(1), 1e-18)[:, None] / o.sigma_log_scale)[:, None, :]  # [S, 1, 3]
            z = np.zeros_like(g)
            starts = r0 + np.arange(len(a))
            put(starts, b, np.concatenate([z, g], 2))
            put(starts, a, np.concatenate([z, -g], 2))
            r0 += len(a)
        if len(pr.trans):
            a, b = pr.trans_pairs.T
            t = np.einsum("nij,nj->ni", R[a], C[b] - C[a])
            starts = r0 + 3 * np.arange(len(a))
            put(starts, b, np.concatenate([np.zeros((len(a), 3, 3)), R[a]], 2) / o.sigma_translation_m)
            put(starts, a, np.concatenate([-geometry._skew(t), -R[a]], 2) / o.sigma_translation_m)
            r0 += 3 * len(a)
        if len(pr.rot):
            a, b = pr.rot_pairs.T
            Mt = np.transpose(pr.rot, (0, 2, 1))
            E = Mt @ R[a] @ np.transpose(R[b], (0, 2, 1))
            starts = r0 + 3 * np.arange(len(a))
            s = pr.rot_sigma[:, None, None]
            put(starts, a, np.concatenate([Mt, np.zeros((len(a), 3, 3))], 2) / s)
            put(starts, b, np.concatenate([-E, np.zeros((len(a), 3, 3))], 2) / s)
        cat = (lambda x: np.concatenate(x)) if rows else (lambda x: np.zeros(0))  # noqa: E731
        return sparse.coo_matrix((cat(vals), (cat(rows).astype(int), cat(cols).astype(int))),
                                 shape=(m, 6 * (self.n - 1))).tocsr()

    def normal_equations(self):
        """Gauss-Newton blocks at the current state: cameras ``H_cc [6N, 6N]`` (sparse), ``g_c``; points
        ``H_pp [P, 3, 3]``, ``g_p``; per observation ``H_cp [O, 6, 3]`` (zero for camera 0)."""
        tr, K = self.tracks, self.K
        O, N = len(tr.frame), self.n - 1
        R, C = self.R, self.C
        Xc, r = self._observed(R, C, self.X)
        w = 1.0 / np.sqrt(1.0 + (r**2).sum(1))  # soft L1 weights
        z = np.maximum(Xc[:, 2], 1e-6)
        dp = np.zeros((O, 2, 3))
        dp[:, 0, 0] = K[0, 0] / z
        dp[:, 0, 2] = -K[0, 0] * Xc[:, 0] / z**2
        dp[:, 1, 1] = K[1, 1] / z
        dp[:, 1, 2] = -K[1, 1] * Xc[:, 1] / z**2
        dp /= self.options.sigma_px
        Rf = R[tr.frame]
        Jc = np.concatenate([-dp @ geometry._skew(Xc), -dp @ Rf], axis=2)  # [O, 2, 6]: d / d(w, C)
        Jp = dp @ Rf  # [O, 2, 3]
        Jc[tr.frame == 0] = 0.0
        cam = np.maximum(tr.frame - 1, 0)
        wJc = w[:, None, None] * Jc
        Hcc_blocks = np.einsum("oki,okj->oij", wJc, Jc)
        idx = (cam[:, None, None] * 6 + np.arange(6)[None, :, None]) * (6 * N) + cam[:, None, None] * 6 \
            + np.arange(6)[None, None, :]
        rows, cols = np.divmod(idx.ravel(), 6 * N)
        Hcc = sparse.coo_matrix((Hcc_blocks.ravel(), (rows, cols)), shape=(6 * N, 6 * N)).tocsr()
        g_c = np.bincount((cam[:, None] * 6 + np.arange(6)).ravel(), np.einsum("oki,ok->oi", wJc, r).ravel(),
                          minlength=6 * N)
        Hcp = np.einsum("oki,okj->oij", wJc, Jp)
        wJp = w[:, None, None] * Jp
        Hpp = np.zeros((self.P, 3, 3))
        np.add.at(Hpp, tr.point, np.einsum("oki,okj->oij", wJp, Jp))
        g_p = np.zeros((self.P, 3))
        np.add.at(g_p, tr.point, np.einsum("oki,ok->oi", wJp, r))
        base = self.prior_residuals(R, C)
        if len(base):
            Jr = self._prior_jacobian()
            Hcc = Hcc + (Jr.T @ Jr).tocsr()
            g_c += Jr.T @ base
        return Hcc, g_c, Hpp, g_p, Hcp, cam

    def step(self, lam: float, eqs):
        """The damped update ``(dc [N, 6], dX [P, 3])`` of the reduced camera system."""
        Hcc, g_c, Hpp, g_p, Hcp, cam = eqs
        tr, N = self.tracks, self.n - 1
        A = Hcc + sparse.diags(lam * Hcc.diagonal() + 1e-9)
        Hpp_d = Hpp + lam * Hpp * np.eye(3)[None] + 1e-12 * np.eye(3)[None]
        Hpp_inv = np.linalg.inv(Hpp_d)
        Y = Hcp @ Hpp_inv[tr.point]  # [O, 6, 3]
        o1, o2 = _same_point_pairs(tr.point, self.P)
        blocks = Y[o1] @ np.transpose(Hcp[o2], (0, 2, 1))  # [Q, 6, 6]
        idx = (cam[o1][:, None, None] * 6 + np.arange(6)[None, :, None]) * (6 * N) + cam[o2][:, None, None] * 6 \
            + np.arange(6)[None, None, :]
        if 6 * N <= _DENSE_UNKNOWNS:  # a few hundred cameras: dense is faster than a sparse factorisation here
            S = A.toarray() - np.bincount(idx.ravel(), blocks.ravel(), minlength=(6 * N) ** 2).reshape(6 * N, 6 * N)
        else:
            rows, cols = np.divmod(idx.ravel(), 6 * N)
            S = (A - sparse.coo_matrix((blocks.ravel(), (rows, cols)), shape=(6 * N, 6 * N))).tocsc()
        rhs = g_c - np.bincount((cam[:, None] * 6 + np.arange(6)).ravel(),
                                np.einsum("oij,oj->oi", Y, g_p[tr.point]).ravel(), minlength=6 * N)
        dc = -(np.linalg.solve(S, rhs) if isinstance(S, np.ndarray) else np.asarray(spsolve(S, rhs)).reshape(-1))
        if not np.all(np.isfinite(dc)):
            raise np.linalg.LinAlgError("singular reduced camera system")
        back = np.zeros((self.P, 3))
        np.add.at(back, tr.point, np.einsum("oij,oi->oj", Hcp, dc.reshape(N, 6)[cam]))
        dX = -np.einsum("pij,pj->pi", Hpp_inv, g_p + back)
        return dc.reshape(N, 6), dX

    def apply(self, dc, dX):
        R, C = self.R.copy(), self.C.copy()
        R[1:] = geometry.so3_exp(dc[:, :3]) @ R[1:]
        C[1:] = C[1:] + dc[:, 3:]
        return R, C, self.X + dX

    def solve(self, max_iterations: int) -> None:
        """Levenberg-Marquardt until the cost stops falling (relative change < 1e-4) or ``max_iterations``."""
        lam = 1e-3
        cost = self.cost(self.R, self.C, self.X)
        for _ in range(max_iterations):
            eqs = self.normal_equations()
            for _ in range(10):
                try:
                    R, C, X = self.apply(*self.step(lam, eqs))
                    new = self.cost(R, C, X)
                except np.linalg.LinAlgError:
                    new = np.inf
                if new < cost:
                    break
                lam *= 10.0
            else:
                return
            self.R, self.C, self.X = R, C, X
            lam = max(lam / 10.0, 1e-7)
            done = cost - new < 1e-4 * cost
            cost = new
            if done:
                return


def _same_point_pairs(point: np.ndarray, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Every ordered pair ``(o1, o2)`` of observations of one point (``o1 == o2`` included)."""
    order = np.argsort(point, kind="stable")
    counts = np.bincount(point, minlength=num_points)
    start = np.cumsum(counts) - counts
    k = counts[point[order]]
    o1 = np.repeat(order, k)
    offs = np.arange(int(k.sum())) - np.repeat(np.cumsum(k) - k, k)
    o2 = order[np.repeat(start[point[order]], k) + offs]
    return o1, o2


def _agrees_with_chain(pair: PairPrediction, world_from_cam: np.ndarray, max_deg: float) -> bool:
    """Whether a keypoint-posed pair's rotation is within ``max_deg`` of the chained trajectory's between its frames
    (always for the pairs the chain went through, and for the network's). A pair the chain did not take that
    disagrees by more is a wrong essential matrix (a bridge on 18 inliers, 75 deg off, on TUM every 4th frame): its
    matches would join the tracks of right ones and bend every camera they see."""
    if not keypoint_posed(pair):
        return True
    chained = geometry.relative_pose(world_from_cam[pair.a], world_from_cam[pair.b])
    return float(geometry.rotation_error_deg(np.asarray(pair.cam_a_from_cam_b)[:3, :3], chained[:3, :3])) <= max_deg


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r**2))) if len(r) else float("nan")


def bundle_adjust(world_from_cam: np.ndarray, pairs: Sequence[PairPrediction], K: np.ndarray,
                  options: BundleOptions | None = None) -> BundleResult:
    """The chained poses ``world_from_cam [n, 4, 4]`` refined against the keypoint tracks of ``pairs``
    (module docstring); camera 0 stays where it is. Returns the input unchanged (with ``report.reason``) when the
    keypoints give no track of two frames seen under ``min_angle_deg``."""
    options = options or BundleOptions()
    W = np.asarray(world_from_cam, np.float64)
    K = np.asarray(K, np.float64)
    n = len(W)

    def nothing(why: str) -> BundleResult:
        return BundleResult(W.copy(), np.zeros((0, 3)), KeypointTracks(np.zeros(0, int), np.zeros(0, int),
                                                                       np.zeros((0, 2)), 0),
                            BundleReport(0, 0, 0, 0, float("nan"), float("nan"), float("nan"), 1.0, why))

    if n < 2:
        return nothing("fewer than two frames")
    agreeing = [p for p in pairs if _agrees_with_chain(p, W, options.max_chain_disagreement_deg)]
    left_out = len(pairs) - len(agreeing)
    pairs = agreeing
    tracks = keypoint_tracks(pairs)
    if tracks.num_points == 0:
        return nothing("no keypoint track (no keypoint-posed pair, or only ambiguous tracks)")
    cam_from_world = np.linalg.inv(W)
    X0, ok = _triangulate_tracks(tracks, K, W, cam_from_world, options.min_angle_deg)
    tracks, X0 = _subset(tracks, ok), X0[ok]
    if tracks.num_points == 0:
        return nothing("no keypoint track seen under the minimum angle")
    priors = _priors(pairs, options)
    problem = _Problem(K, cam_from_world[:, :3, :3], W[:, :3, 3], X0, tracks, priors, options)
    O0 = len(tracks.frame)
    before = _rms(problem.reprojection(problem.R, problem.C, problem.X) * options.sigma_px)
    problem.solve(options.max_iterations)
    # cut the outliers (the points keep their solved positions) and solve again
    err = np.linalg.norm(problem.reprojection(problem.R, problem.C, problem.X), axis=1) * options.sigma_px
    keep_obs = err <= options.max_error_px
    kept = KeypointTracks(tracks.frame[keep_obs], tracks.point[keep_obs], tracks.xy[keep_obs], tracks.num_points)
    views = np.bincount(kept.point, minlength=kept.num_points)
    kept = _subset(kept, views >= 2)
    dropped = O0 - len(kept.frame)
    if not kept.num_points:
        return nothing("every observation was an outlier")
    problem = _Problem(K, problem.R, problem.C, problem.X[views >= 2], kept, priors, options)
    problem.solve(options.max_iterations)
    R, C = problem.R, problem.C
    r_px = problem.reprojection(problem.R, problem.C, problem.X).ravel() * options.sigma_px
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = np.transpose(R, (0, 2, 1))
    out[:, :3, 3] = C
    out[0] = W[0]
    spread = lambda M: float(np.mean(np.linalg.norm(M[:, :3, 3] - M[0, :3, 3], axis=1)))  # noqa: E731
    change = spread(out) / spread(W) if spread(W) > 0 else 1.0
    multi = int((np.bincount(kept.point, minlength=kept.num_points) >= 3).sum())
    return BundleResult(out, problem.X, kept, BundleReport(
        tracks=int(kept.num_points), observations=int(len(kept.frame)), dropped_observations=int(dropped),
        multi_view_tracks=multi, rms_px_before=before, rms_px_after=_rms(r_px),
        median_px_after=float(np.median(np.linalg.norm(r_px.reshape(-1, 2), axis=1))) if len(r_px) else float("nan"),
        scale_change=float(change), pairs_left_out=int(left_out)))


def _subset(tracks: KeypointTracks, keep_points: np.ndarray) -> KeypointTracks:
    """The tracks of the points where ``keep_points [P]`` is set, renumbered."""
    keep_points = np.asarray(keep_points, bool)
    new_index = np.cumsum(keep_points) - 1
    obs = keep_points[tracks.point]
    return KeypointTracks(tracks.frame[obs], new_index[tracks.point[obs]], tracks.xy[obs], int(keep_points.sum()))


def frame_depth_scales(result: BundleResult, hits: Mapping[tuple[int, int], PlaneHits],
                       summaries: Sequence[FrameSummary], K: np.ndarray, min_points: int = 10,
                       min_plane_points: int = 0) -> list[np.ndarray]:
    """Per frame ``[P_i]`` factors for its plane offsets: the median ratio of the solved points' depth to the depth
    of the frame plane (the network's) that each point's keypoint falls in, over the frame's points (1 where fewer
    than ``min_points`` lie on its planes); with ``min_plane_points`` > 0, a plane with that many points of its own
    takes their median instead.

    The network's depth errs frame by frame by a factor (the single-view figure of the HoloLens frames: per-view
    factors 1.0-1.3 between the quartiles), which the per-pair metric scale absorbed where poses were chained pair by
    pair; once the bundle adjustment gives the sequence one scale, each frame's planes must be brought to it, or the
    same wall seen from two frames lands at two depths."""
    scales = [np.ones(s.num_planes) for s in summaries]
    tr = result.tracks
    if not len(tr.frame):
        return scales
    plane_of: dict[tuple[int, float, float], int] = {}
    for h in hits.values():
        for frame, xy, k in ((h.a, h.matches.xy_a, h.k_a), (h.b, h.matches.xy_b, h.k_b)):
            for (x, y), kk in zip(xy.tolist(), np.asarray(k).tolist()):
                if kk >= 0:
                    plane_of[(frame, x, y)] = kk
    k = np.array([plane_of.get((f, x, y), -1) for f, (x, y) in zip(tr.frame.tolist(), tr.xy.tolist())], int)
    on = k >= 0
    if not on.any():
        return scales
    f, k, xy = tr.frame[on], k[on], tr.xy[on]
    cam_from_world = np.linalg.inv(result.world_from_cam)
    X = result.points[tr.point[on]]
    z_point = np.einsum("nj,nj->n", cam_from_world[f, 2, :3], X) + cam_from_world[f, 2, 3]
    rays = geometry.rays_through(np.asarray(K, np.float64), xy)  # z = 1
    normals = np.array([summaries[i].normals[j] for i, j in zip(f.tolist(), k.tolist())])
    offsets = np.array([summaries[i].offsets[j] for i, j in zip(f.tolist(), k.tolist())])
    z_plane = geometry.plane_depth_along_rays(rays, normals, offsets)
    ok = np.isfinite(z_plane) & (z_point > 0)
    ratio = z_point / z_plane
    for i in np.unique(f[ok]):
        sel = ok & (f == i)
        if sel.sum() >= min_points:
            scales[i][:] = float(np.median(ratio[sel]))
        if min_plane_points > 0:
            for j in np.unique(k[sel]):
                own = sel & (k == j)
                if own.sum() >= min_plane_points:
                    scales[i][j] = float(np.median(ratio[own]))
    return scales


def rescale_offsets(summaries: Sequence[FrameSummary], scales: Sequence[np.ndarray]) -> list[FrameSummary]:
    """The summaries with frame ``i``'s plane offsets times ``scales[i]`` (normals and outlines unchanged)."""
    return [s if np.all(scales[i] == 1.0) else replace(s, offsets=np.asarray(s.offsets, np.float64) * scales[i])
            for i, s in enumerate(summaries)]


def with_trajectory_poses(pairs: Sequence[PairPrediction], world_from_cam: np.ndarray) -> list[PairPrediction]:
    """The pairs with the keypoint-verified ones posed as the adjusted trajectory places their frames (what a later
    stage that takes pair poses as priors, the plane adjustment, must start from: the pairs' own poses would pull
    the cameras back to the chain); the network's pairs unchanged."""
    W = np.asarray(world_from_cam, np.float64)
    return [replace(p, cam_a_from_cam_b=geometry.relative_pose(W[p.a], W[p.b])) if keypoint_posed(p) else p
            for p in pairs]
