"""A hand-built planar room with exact per-frame planes, for the exporter tests (no model, no fusion needed).

The room is an axis-aligned box (floor, ceiling, 4 walls) in an OpenCV world (y down); cameras walk along x
inside it looking roughly at +z. Per-frame segmentation and planar depth are ray-cast exactly with open3d.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from seqplanes import geometry
from seqplanes.types import FramePlanes, Frames, PairPrediction, PlaneTrack, RunReport, Scene

# box: x in [-2, 2], y in [-1.2, 1.3] (y down: floor at +1.3), z in [-1, 3]
X0, X1, Y0, Y1, Z0, Z1 = -2.0, 2.0, -1.2, 1.3, -1.0, 3.0
# (normal, offset) with n . X = d in the world, and the quad corners
PLANES = [
    ("floor", (0, 1, 0), Y1, [(X0, Y1, Z0), (X1, Y1, Z0), (X1, Y1, Z1), (X0, Y1, Z1)]),
    ("ceiling", (0, -1, 0), -Y0, [(X0, Y0, Z0), (X0, Y0, Z1), (X1, Y0, Z1), (X1, Y0, Z0)]),
    ("back", (0, 0, 1), Z1, [(X0, Y0, Z1), (X0, Y1, Z1), (X1, Y1, Z1), (X1, Y0, Z1)]),
    ("left", (-1, 0, 0), -X0, [(X0, Y0, Z0), (X0, Y1, Z0), (X0, Y1, Z1), (X0, Y0, Z1)]),
    ("right", (1, 0, 0), X1, [(X1, Y0, Z0), (X1, Y0, Z1), (X1, Y1, Z1), (X1, Y1, Z0)]),
    ("front", (0, 0, -1), -Z0, [(X0, Y0, Z0), (X1, Y0, Z0), (X1, Y1, Z0), (X0, Y1, Z0)]),
]
COLORS = np.array([[150, 120, 90], [230, 230, 230], [90, 140, 200], [200, 90, 90], [90, 190, 110], [180, 180, 60]],
                  np.uint8)


def room_poses(n: int) -> np.ndarray:
    """``[n, 4, 4]`` world_from_cam: centres along x, small yaw; camera 0 is not the identity here."""
    poses = []
    for i in range(n):
        yaw = np.radians(-15 + 30 * i / max(n - 1, 1))
        R = geometry.so3_exp(np.array([0.0, yaw, 0.0])) @ geometry.so3_exp(np.array([np.radians(-8), 0.0, 0.0]))
        poses.append(geometry.make_pose(R, [-0.8 + 1.6 * i / max(n - 1, 1), 0.1, 0.2 + 0.1 * i]))
    return np.stack(poses)


def _value_noise(X: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth 3D value noise ``[...]`` in [0, 1] of points ``[..., 3]`` (a lattice of hashed values, trilinear)."""
    P = X / scale
    i0 = np.floor(P).astype(np.int64)
    f = P - i0
    f = f * f * (3 - 2 * f)

    def h(ix, iy, iz):
        v = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
        return ((v * 2654435761) % 4294967296 / 4294967296.0) % 1.0

    out = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (f[..., 0] if dx else 1 - f[..., 0]) * (f[..., 1] if dy else 1 - f[..., 1]) * (
                    f[..., 2] if dz else 1 - f[..., 2])
                out = out + w * h(i0[..., 0] + dx, i0[..., 1] + dy, i0[..., 2] + dz)
    return out


def textured_image(world_from_cam, K, width, height, ids, depth) -> np.ndarray:
    """Colour frame with a view-independent texture (value noise of the world point), enough for SIFT."""
    X = geometry.transform_points(world_from_cam, geometry.depth_to_points(depth, K))
    base = COLORS[np.clip(ids, 0, len(COLORS) - 1)].astype(np.float64)
    tex = 0.5 * _value_noise(X, 0.08, 1) + 0.3 * _value_noise(X, 0.02, 2) + 0.2 * _value_noise(X, 0.3, 3)
    img = base * (0.35 + 1.0 * tex[..., None])
    img[ids < 0] = 0
    return np.clip(img, 0, 255).astype(np.uint8)


def _raycast(world_from_cam, K, width, height):
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    for _, _, _, quad in PLANES:
        V = np.asarray(quad, np.float32)
        rs.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(np.array([[0, 1, 2], [0, 2, 3]], np.uint32)))
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K), o3d.core.Tensor(geometry.invert(world_from_cam)), width, height)
    out = rs.cast_rays(rays)
    ids = out["geometry_ids"].numpy().astype(np.int64)
    ids[ids == o3d.t.geometry.RaycastingScene.INVALID_ID] = -1
    depth = out["t_hit"].numpy().astype(np.float32)
    depth[~np.isfinite(depth)] = 0
    return ids, depth


def room(n_frames: int = 4, width: int = 64, height: int = 48, world_is_cam0: bool = True, textured: bool = False):
    """``(scene, frames)``: an exact reconstruction of the room and matching in-memory frames with GT poses."""
    K = geometry.intrinsics_from_fov(70.0, width, height)
    gt = room_poses(n_frames)
    # the reconstruction's world is camera 0 (docs/conventions.md); the GT keeps its own world
    world_from_cam = np.einsum("ij,njk->nik", geometry.invert(gt[0]), gt) if world_is_cam0 else gt
    to_world = geometry.invert(gt[0]) if world_is_cam0 else np.eye(4)

    frame_planes, images, seen = [], [], []
    for i in range(n_frames):
        ids, depth = _raycast(gt[i], K, width, height)
        visible = [g for g in range(len(PLANES)) if (ids == g).sum() >= 4]
        seg = np.full((height, width), -1, np.int32)
        normals, offsets = [], []
        cam_from_gt_world = geometry.invert(gt[i])
        for k, g in enumerate(visible):
            seg[ids == g] = k
            n_c, d_c = geometry.transform_plane(cam_from_gt_world, np.array(PLANES[g][1], float), PLANES[g][2])
            normals.append(n_c)
            offsets.append(d_c)
        depth[seg < 0] = 0
        frame_planes.append(FramePlanes(
            segmentation=seg, normals=np.array(normals).reshape(-1, 3), offsets=np.array(offsets),
            scores=np.ones(len(visible)), depth=depth, K=K, query_index=np.arange(len(visible))))
        if textured:
            img = textured_image(gt[i], K, width, height, ids, depth)
        else:
            img = np.zeros((height, width, 3), np.uint8)
            for k, g in enumerate(visible):
                img[seg == k] = COLORS[g]
            # a little pattern so images are not flat
            img = np.clip(img.astype(int) + ((np.indices((height, width)).sum(0) % 7) * 3)[..., None], 0, 255)
        images.append(img.astype(np.uint8))
        seen.append(visible)

    tracks = []
    for g, (_, n, d, quad) in enumerate(PLANES):
        obs = tuple((i, seen[i].index(g)) for i in range(n_frames) if g in seen[i])
        if not obs:
            continue
        n_w, d_w = geometry.transform_plane(to_world, np.array(n, float), d)
        V = geometry.transform_points(to_world, np.asarray(quad, float))
        tracks.append(PlaneTrack(
            track_id=len(tracks), normal=n_w, offset=float(d_w), observations=obs, vertices=V,
            faces=np.array([[0, 1, 2], [0, 2, 3]]), color=COLORS[g], area_m2=float(
                np.linalg.norm(np.cross(V[1] - V[0], V[3] - V[0]))),
            vertex_colors=np.tile(COLORS[g], (4, 1)) if g % 2 else None))
    track_of = {(i, k): t.track_id for t in tracks for i, k in t.observations}
    pairs = []
    for a in range(n_frames - 1):
        b = a + 1
        matches = [(k, kb) for k in range(len(seen[a])) for kb in range(len(seen[b]))
                   if track_of.get((a, k)) is not None and track_of.get((a, k)) == track_of.get((b, kb))]
        pairs.append(PairPrediction(a=a, b=b, cam_a_from_cam_b=geometry.relative_pose(gt[a], gt[b]),
                                    matches=np.array(matches, np.int64).reshape(-1, 2),
                                    match_scores=np.linspace(0.9, 0.5, len(matches))))
    names = tuple(f"{i:06d}.png" for i in range(n_frames))
    scene = Scene(K=K, width=width, height=height, names=names, world_from_cam=world_from_cam, pairs=tuple(pairs),
                  tracks=tuple(tracks), frame_planes=tuple(frame_planes), gt_world_from_cam=gt,
                  timings={"encoding": 0.5, "pairing": 0.25, "fusion": 0.125},
                  report=RunReport(predictor_class="hand-built"))
    frames = Frames(images=images, names=names, K=K, width=width, height=height, gt_world_from_cam=gt)
    return scene, frames


def write_sequence(folder: Path, frames: Frames, with_poses: bool = True) -> Path:
    """Write ``frames`` as a sequence folder (rgb/ + cameras.json, docs/formats.md)."""
    from PIL import Image

    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    entries = []
    for i, name in enumerate(frames.names):
        Image.fromarray(frames.images[i]).save(folder / "rgb" / name)
        e = {"name": name}
        if with_poses and frames.gt_world_from_cam is not None:
            e["world_from_cam"] = frames.gt_world_from_cam[i].tolist()
        entries.append(e)
    (folder / "cameras.json").write_text(json.dumps(
        {"width": frames.width, "height": frames.height, "K": frames.K.tolist(), "frames": entries}))
    return folder


def assert_same_pairs(a: Scene, b: Scene) -> None:
    """The pairs of two scenes are the same: frames, poses, plane matches, their scores and votes."""
    assert len(a.pairs) == len(b.pairs)
    for p, q in zip(a.pairs, b.pairs):
        assert (p.a, p.b) == (q.a, q.b)
        np.testing.assert_array_equal(p.cam_a_from_cam_b, q.cam_a_from_cam_b)
        np.testing.assert_array_equal(p.matches, q.matches)
        np.testing.assert_array_equal(p.match_scores, q.match_scores)
        assert (p.match_voted is None) == (q.match_voted is None)
        if p.match_voted is not None:
            np.testing.assert_array_equal(p.match_voted, q.match_voted)


# EXIF tags of the focal length and orientation, for writing test images (io.frames reads them)
EXIF_TAGS = {"ORIENTATION": 0x0112, "FOCAL_LENGTH": 0x920A, "FOCAL_35MM": 0xA405, "PLANE_X": 0xA20E,
             "PLANE_Y": 0xA20F, "PLANE_UNIT": 0xA210, "PIXEL_X": 0xA002, "PIXEL_Y": 0xA003}


def exif_bytes(orientation: int = 1, **tags) -> bytes:
    """EXIF for ``Image.save(..., exif=)``: the orientation in IFD0, ``tags`` (``EXIF_TAGS`` names) in the Exif IFD."""
    from PIL import Image

    ex = Image.Exif()
    ex[EXIF_TAGS["ORIENTATION"]] = orientation
    ifd = ex.get_ifd(0x8769)
    for name, value in tags.items():
        ifd[EXIF_TAGS[name]] = value
    return ex.tobytes()


def pixel_blocks(size, seed=0) -> np.ndarray:
    """``[h, w, 3]`` uint8 random colour blocks of 8 x 8 pixels (what JPEG and HEIC keep nearly exactly)."""
    w, h = size
    cells = np.random.default_rng(seed).integers(0, 255, (h // 8, w // 8, 3))
    return np.kron(cells, np.ones((8, 8, 1))).astype(np.uint8)


def exif_jpeg(path: Path, size=(64, 48), seed=0, orientation: int = 1, **tags) -> np.ndarray:
    """Write a JPEG of :func:`pixel_blocks` with :func:`exif_bytes`; returns its pixels as stored."""
    from PIL import Image

    pixels = pixel_blocks(size, seed)
    Image.fromarray(pixels).save(path, exif=exif_bytes(orientation, **tags), quality=95)
    return pixels
