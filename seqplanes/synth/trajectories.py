"""Camera paths inside a room's free space: smooth `video` paths (adjacent overlap >= 70%) and `sparse` view
sequences whose adjacent overlaps are drawn into [10%, 50%] (mean ~25%), chosen by measured overlap.

Overlap is measured on cheap depth-only renders at a probe resolution (``geometry.pair_overlap``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from seqplanes.geometry import make_pose, pair_overlap, relative_pose, rotation_angle, scale_intrinsics
from seqplanes.synth import options
from seqplanes.synth.render import RoomRenderer
from seqplanes.synth.scenes import Room

MODES = options.MODES


@dataclass(frozen=True)
class TrajectoryTargets:
    """What the paths aim at. Sparse overlaps are drawn from ``lo + (hi - lo) * Beta(a, b)`` and the candidate
    closest to the draw (inside ``[sparse_lo, sparse_hi]`` on the probe render) is taken; the margins to the
    10%/50% targets absorb the difference between probe and full-resolution overlap."""

    video_min_overlap: float = 0.72  # at the probe resolution; adjacent frames then measure >= 70%
    sparse_lo: float = 0.12
    sparse_hi: float = 0.47
    sparse_beta: tuple[float, float] = (1.6, 3.0)  # mean of the draw: 0.12 + 0.35 * 0.348 = 0.24
    max_rotation_deg: float = 58.0  # relative rotation of adjacent sparse views (the target says <= 60)
    height_range: tuple[float, float] = (1.0, 2.0)  # camera height above the floor
    probe_width: int = 96  # depth-only probe renders used to measure overlap
    # share of the start views that look down at a table, desk, counter or shelf top from close by (0.5-1.3 m
    # away, the view of a person at a desk) instead of across the room; 0 keeps every earlier trajectory
    near_views: float = 0.0
    # the slow hand-held pan (mode "pan"): the video path's step (6-20 cm), turn rates (5 deg) and drift of the
    # point of interest scaled by this, about 1 cm and 0.5 deg per frame, as a person filming a room slowly
    pan_pace: float = 0.08

    def __post_init__(self):
        if not 0.0 <= self.near_views <= 1.0:
            raise ValueError(f"near_views must be in [0, 1], got {self.near_views}")
        if not 0.0 < self.pan_pace <= 1.0:
            raise ValueError(f"pan_pace must be in (0, 1], got {self.pan_pace}")


DEFAULT_TARGETS = TrajectoryTargets()


class NoUsableView(RuntimeError):
    """A room where the view search found no camera that meets the targets (rare: a cramped or odd layout)."""



def camera_pose(position: np.ndarray, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """``world_from_cam [4, 4]`` of an OpenCV camera at ``position`` looking along heading ``yaw`` (about world z,
    0 = +x), tilted up by ``pitch`` and rolled by ``roll`` about its optical axis (radians)."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    c, s = math.cos(roll), math.sin(roll)
    x = c * right + s * down
    y = -s * right + c * down
    return make_pose(np.stack([x, y, f], axis=1), position)


def _probe(K: np.ndarray, width: int, height: int, probe_width: int):
    pw = min(probe_width, width)
    ph = max(1, round(height * pw / width))
    return scale_intrinsics(K, pw / width, ph / height), pw, ph


def _view_ok(depth: np.ndarray, gid: np.ndarray, strict: bool = True) -> bool:
    """A usable view: the room is closed (every ray hits), the camera is not staring into a surface close by,
    and at least three surfaces cover 3% of the view each (a bare wall teaches nothing). Video steps use the
    loose form (only not too close), so a smooth walk is never forced to jump."""
    if not np.all(depth > 0):
        return False
    if not strict:
        return float(np.mean(depth < 0.6)) < 0.35
    if float(np.mean(depth < 0.8)) > 0.2 or float(np.median(depth)) < 1.3:
        return False
    return _shows_surfaces(gid)


def _shows_surfaces(gid: np.ndarray, count: int = 3, share: float = 0.03) -> bool:
    """At least ``count`` surfaces cover ``share`` of the view each."""
    return int(np.count_nonzero(np.bincount(gid.ravel()) >= share * gid.size)) >= count


def _near_view_ok(depth: np.ndarray, gid: np.ndarray) -> bool:
    """A usable close-up: the room is closed, the nearest surface is not at the lens, and at least three surfaces
    cover 3% of the view each (a top alone, filling the frame, teaches nothing)."""
    if not np.all(depth > 0) or float(np.median(depth)) < 0.5 or float(np.mean(depth < 0.35)) > 0.05:
        return False
    return _shows_surfaces(gid)


def support_tops(room: Room, min_area_m2: float = 0.06, z_range: tuple[float, float] = (0.3, 1.6)):
    """The upward-facing planar faces a person looks down at (table, desk, counter, shelf and cabinet tops):
    ``[(vertices [V, 3], triangles [T, 3])]`` of plane surfaces with a vertical normal, ``z_range`` above the
    floor and at least ``min_area_m2``."""
    tops = []
    for s in room.surfaces:
        if not s.is_plane or s.kind in ("floor", "ceiling") or s.normal[2] < 0.97:
            continue
        if not z_range[0] <= s.offset / s.normal[2] <= z_range[1]:
            continue
        a, b, c = (s.vertices[s.triangles[:, k]] for k in range(3))
        if 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()) >= min_area_m2:
            tops.append((s.vertices, s.triangles))
    return tops


def _near_state(room: Room, rng: np.random.Generator, targets: TrajectoryTargets, tops, tries: int = 8):
    """A camera 0.5-1.3 m (horizontally) from a random point of a random top, 0.35-0.9 m above it (inside
    ``targets.height_range``), looking at it; ``None`` when no free position turns up."""
    for _ in range(tries):
        verts, tris = tops[int(rng.integers(len(tops)))]
        w = rng.dirichlet(np.ones(3))
        X = w @ verts[tris[int(rng.integers(len(tris)))]]
        ang = rng.uniform(-np.pi, np.pi, 16)
        r = rng.uniform(0.5, 1.3, 16)
        z = np.clip(X[2] + rng.uniform(0.35, 0.9, 16), *targets.height_range)
        P = np.c_[X[0] - r * np.cos(ang), X[1] - r * np.sin(ang), z]
        free = np.flatnonzero(room.free(P))
        if free.size:
            k = free[0]
            pitch = float(np.clip(math.atan2(X[2] - z[k], r[k]) + rng.normal(0, 0.08), -1.0, 0.1))
            roll = float(np.clip(rng.normal(0, 0.04), -0.12, 0.12))
            return P[k], float(ang[k]) + rng.normal(0, 0.15), pitch, roll
    return None


def _random_state(room: Room, rng: np.random.Generator, targets: TrajectoryTargets, tries: int = 16):
    lo, hi = room.floor_polygon.min(axis=0), room.floor_polygon.max(axis=0)
    for _ in range(tries):
        # a batch of candidate positions at once (free-space tests are vectorised); the first free one wins
        P = np.c_[rng.uniform(lo, hi, (128, 2)), rng.uniform(*targets.height_range, 128)]
        free = np.flatnonzero(room.free(P))
        if free.size:
            p = P[free[0]]
            # look roughly across the room (towards a random point inside), then tilt and roll a little
            q = rng.uniform(lo, hi)
            yaw = math.atan2(q[1] - p[1], q[0] - p[0]) + rng.normal(0, 0.6)
            pitch = float(np.clip(rng.normal(-0.2, 0.15), -0.7, 0.25))
            roll = float(np.clip(rng.normal(0, 0.04), -0.12, 0.12))
            return p, yaw, pitch, roll
    raise NoUsableView(f"room {room.seed}: no free camera position found")


def random_view(room: Room, renderer: RoomRenderer, K: np.ndarray, width: int, height: int,
                rng: np.random.Generator, targets: TrajectoryTargets = DEFAULT_TARGETS, tries: int = 200,
                candidates: int = 6):
    """A random usable ``(world_from_cam, (position, yaw, pitch, roll))`` in free space: the best of
    ``candidates`` usable views, scored by how many surfaces they show and how deep they look into the room; with
    probability ``targets.near_views`` a close-up of a support top instead (``_near_view``), when the room has one."""
    Kp, pw, ph = _probe(K, width, height, targets.probe_width)
    if targets.near_views > 0 and rng.random() < targets.near_views:  # no draw at 0: earlier paths unchanged
        near = _near_view(room, renderer, Kp, pw, ph, rng, targets, tries // 2, candidates)
        if near is not None:
            return near
    best = _best_view(renderer, Kp, pw, ph, lambda: _random_state(room, rng, targets), _view_ok,
                      lambda depth, surfaces: surfaces + 2.0 * min(float(np.median(depth)), 3.0), tries, candidates)
    if best is None:
        raise NoUsableView(f"room {room.seed}: no usable view found")
    return best


def _best_view(renderer: RoomRenderer, Kp: np.ndarray, pw: int, ph: int, propose, usable, score, tries: int,
               candidates: int):
    """The search behind ``random_view``: ``propose()`` camera states (``None``: none this try) until
    ``candidates`` pass ``usable(depth, gid)`` on the probe render or ``tries`` run out; the one with the highest
    ``score(depth, surfaces)`` (surfaces: those covering 1% of the view) as ``(world_from_cam, state)``, or
    ``None``."""
    best = None
    found = 0
    for _ in range(tries):
        st = propose()
        if st is None:
            continue
        T = camera_pose(*st)
        depth, gid = renderer.probe(T, Kp, pw, ph)
        if not usable(depth, gid):
            continue
        value = score(depth, int(np.count_nonzero(np.bincount(gid.ravel()) >= 0.01 * gid.size)))
        if best is None or value > best[0]:
            best = (value, T, st)
        found += 1
        if found >= candidates:
            break
    return None if best is None else (best[1], best[2])


def _near_view(room: Room, renderer: RoomRenderer, Kp: np.ndarray, pw: int, ph: int, rng: np.random.Generator,
               targets: TrajectoryTargets, tries: int, candidates: int):
    """``random_view``'s close-up form (``_near_state``, ``_near_view_ok``): the usable candidate showing the most
    surfaces, or ``None`` (no top in the room, or none seen well) so that the caller looks across the room."""
    tops = support_tops(room)
    if not tops:
        return None
    return _best_view(renderer, Kp, pw, ph, lambda: _near_state(room, rng, targets, tops), _near_view_ok,
                      lambda depth, surfaces: surfaces, tries, candidates)


def _angle_diff(a: float, b: float) -> float:
    return (a - b + math.pi) % (2 * math.pi) - math.pi


def video_trajectory(room: Room, renderer: RoomRenderer, K: np.ndarray, width: int, height: int, n_frames: int,
                     rng: np.random.Generator, targets: TrajectoryTargets = DEFAULT_TARGETS,
                     pace: float = 1.0) -> np.ndarray:
    """A smooth hand-held scan ``[n, 4, 4]`` (world_from_cam): the camera walks with momentum through free space
    while looking at a slowly drifting point of interest inside the room (as a person scanning a room does);
    heading and tilt turn at bounded rates, and the step shrinks until the adjacent probe overlap is at least
    ``targets.video_min_overlap``. ``pace`` scales the step, the turn rates and the drift of the point of interest
    (``targets.pan_pace`` for a slow pan; 1 draws exactly the paths it always drew)."""
    Kp, pw, ph = _probe(K, width, height, targets.probe_width)
    T, (p, yaw, pitch, roll) = random_view(room, renderer, K, width, height, rng, targets)
    poses = [T]
    depth_prev = renderer.probe(T, Kp, pw, ph)[0]
    fwd = T[:3, 2]
    poly = room.floor_polygon
    centre = np.array([*poly.mean(axis=0), 1.0])
    look = p + fwd * min(2.5, float(np.median(depth_prev)) * 0.7)  # the point of interest
    move_dir = yaw + rng.choice([-1, 1]) * rng.uniform(0.5, 2.0)  # walk across the view, not into it
    speed = rng.uniform(0.06, 0.2) * pace
    max_turn = 0.09 * pace  # rad per frame
    while len(poses) < n_frames:
        accepted = False
        scale = 1.0
        for attempt in range(40):
            if attempt and attempt % 8 == 0:  # blocked: turn the walk around
                move_dir += rng.uniform(0.5 * math.pi, 1.5 * math.pi)
            md = move_dir + rng.normal(0, 0.2)
            step = speed * scale
            p2 = p + np.array([math.cos(md) * step, math.sin(md) * step, rng.normal(0, 0.005)])
            p2[2] = np.clip(p2[2], *targets.height_range)
            # the point of interest drifts, pulled gently towards the middle of the room
            look2 = look + rng.normal(0, 0.06, 3) * scale * pace + 0.03 * pace * (centre - look)
            to = look2 - p2
            want_yaw = math.atan2(to[1], to[0])
            want_pitch = float(np.clip(math.atan2(to[2], float(np.linalg.norm(to[:2]))), -0.6, 0.2))
            y2 = yaw + float(np.clip(_angle_diff(want_yaw, yaw), -max_turn, max_turn)) * scale
            pi2 = pitch + float(np.clip(want_pitch - pitch, -0.04 * pace, 0.04 * pace)) * scale
            r2 = float(np.clip(0.9 * roll + rng.normal(0, 0.005), -0.12, 0.12))
            if not room.free(p2[None])[0]:
                scale = max(scale * 0.7, 0.2)
                continue
            T2 = camera_pose(p2, y2, pi2, r2)
            d2 = renderer.probe(T2, Kp, pw, ph)
            if not _view_ok(*d2, strict=False):
                move_dir += rng.uniform(0.5, 1.5) * rng.choice([-1, 1])  # walk away from what blocks the view
                look = 0.5 * (look + centre)
                scale = max(scale * 0.7, 0.2)
                continue
            if pair_overlap(depth_prev, d2[0], Kp, relative_pose(poses[-1], T2)) < targets.video_min_overlap:
                scale *= 0.6
                continue
            p, yaw, pitch, roll, move_dir, look = p2, y2, pi2, r2, md, look2
            poses.append(T2)
            depth_prev = d2[0]
            accepted = True
            break
        if not accepted:  # cornered: turn on the spot a little (still smooth, overlap checked)
            for _ in range(20):
                y2 = yaw + rng.uniform(-0.08, 0.08) * pace
                T2 = camera_pose(p, y2, pitch, roll)
                d2 = renderer.probe(T2, Kp, pw, ph)
                ov = pair_overlap(depth_prev, d2[0], Kp, relative_pose(poses[-1], T2))
                if _view_ok(*d2, strict=False) and ov >= targets.video_min_overlap:
                    yaw = y2
                    poses.append(T2)
                    depth_prev = d2[0]
                    break
            else:
                poses.append(poses[-1].copy())  # hold still rather than jump (overlap 100%)
    return np.stack(poses)


def sparse_trajectory(room: Room, renderer: RoomRenderer, K: np.ndarray, width: int, height: int, n_frames: int,
                      rng: np.random.Generator, targets: TrajectoryTargets = DEFAULT_TARGETS) -> np.ndarray:
    """Widely spaced views ``[n, 4, 4]``: each next view is chosen among random candidates (moves up to ~2 m,
    turns up to ``max_rotation_deg``) as the one whose probe overlap with the previous view is closest to a
    target drawn from ``targets.sparse_beta`` inside ``[sparse_lo, sparse_hi]``."""
    Kp, pw, ph = _probe(K, width, height, targets.probe_width)
    T, st = random_view(room, renderer, K, width, height, rng, targets)
    poses = [T]
    states = [st]
    depth_prev = renderer.probe(T, Kp, pw, ph)[0]
    a, b = targets.sparse_beta
    max_rot = math.radians(targets.max_rotation_deg)
    lo, hi = room.floor_polygon.min(axis=0), room.floor_polygon.max(axis=0)
    while len(poses) < n_frames:
        goal = targets.sparse_lo + (targets.sparse_hi - targets.sparse_lo) * rng.beta(a, b)
        p, yaw, pitch, roll = states[-1]
        best = None
        for rnd in range(12):
            for _ in range(8):
                kind = rng.random()
                if kind < 0.4:  # walk somewhere nearby and look about
                    step = rng.uniform(0.2, 2.0)
                    ang = rng.uniform(-math.pi, math.pi)
                    p2 = p + np.array([math.cos(ang) * step, math.sin(ang) * step, 0.0])
                    y2 = yaw + rng.uniform(-1, 1) * max_rot * 0.9
                elif kind < 0.7:  # turn, with a small step
                    step = rng.uniform(0.0, 0.6)
                    ang = rng.uniform(-math.pi, math.pi)
                    p2 = p + np.array([math.cos(ang) * step, math.sin(ang) * step, 0.0])
                    y2 = yaw + rng.choice([-1, 1]) * rng.uniform(0.3, 0.95) * max_rot
                else:  # a fresh spot of the room that looks back at what the previous view saw
                    p2 = np.array([*rng.uniform(lo, hi), 0.0])
                    target = p + np.array([math.cos(yaw), math.sin(yaw), 0.0]) * rng.uniform(1.0, 3.0)
                    y2 = math.atan2(target[1] - p2[1], target[0] - p2[0]) + rng.normal(0, 0.3)
                p2[2] = rng.uniform(*targets.height_range)
                pi2 = float(np.clip(rng.normal(-0.2, 0.15), -0.7, 0.25))
                r2 = float(np.clip(rng.normal(0, 0.04), -0.12, 0.12))
                if not room.free(p2[None])[0]:
                    continue
                T2 = camera_pose(p2, y2, pi2, r2)
                rel = relative_pose(poses[-1], T2)
                if float(rotation_angle(rel[:3, :3])) > max_rot:
                    continue
                d2 = renderer.probe(T2, Kp, pw, ph)
                if not _view_ok(*d2):
                    continue
                ov = pair_overlap(depth_prev, d2[0], Kp, rel)
                if not targets.sparse_lo <= ov <= targets.sparse_hi:
                    continue
                err = abs(ov - goal)
                if best is None or err < best[0]:
                    best = (err, T2, (p2, y2, pi2, r2), d2[0])
            if best is not None and (best[0] < 0.03 or rnd >= 3):
                break
        if best is None:  # very cramped spot: restart from a fresh random view (rare); keeps the band exact
            if len(poses) == 1:
                T, st = random_view(room, renderer, K, width, height, rng, targets)
                poses, states, depth_prev = [T], [st], renderer.probe(T, Kp, pw, ph)[0]
                continue
            poses.pop()
            states.pop()
            depth_prev = renderer.probe(poses[-1], Kp, pw, ph)[0]
            continue
        _, T2, st2, d2 = best
        poses.append(T2)
        states.append(st2)
        depth_prev = d2
    return np.stack(poses)


def make_trajectory(mode: options.Mode, room: Room, renderer: RoomRenderer, K: np.ndarray, width: int, height: int,
                    n_frames: int, rng: np.random.Generator,
                    targets: TrajectoryTargets = DEFAULT_TARGETS) -> np.ndarray:
    """``video_trajectory`` (``pan``: at ``targets.pan_pace``) or ``sparse_trajectory`` by ``mode``."""
    if mode == "video":
        return video_trajectory(room, renderer, K, width, height, n_frames, rng, targets)
    if mode == "pan":
        return video_trajectory(room, renderer, K, width, height, n_frames, rng, targets, pace=targets.pan_pace)
    if mode == "sparse":
        return sparse_trajectory(room, renderer, K, width, height, n_frames, rng, targets)
    raise ValueError(f"trajectory mode must be one of {MODES}, got {mode!r}")
