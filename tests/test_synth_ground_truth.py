"""Ground truth of generated sequences is exact: depths warp between frames, plane pixels lie on their planes,
per-frame planes agree with planes.json, pairs.json agrees with the frames, files follow docs/formats.md; for
procedural rooms and for rooms furnished from the (tiny, test-written) catalogue, whose mesh planes come from
clustering coplanar faces."""

import json

import numpy as np
import pytest
from PIL import Image

from seqplanes.geometry import (
    depth_to_points,
    invert,
    pair_overlap,
    pixel_rays,
    project_points,
    relative_pose,
    transform_plane,
    transform_points,
)
from seqplanes.synth.assets import Catalog
from seqplanes.synth.writer import render_sequence, synth_dataset

SIZE = (160, 120)


@pytest.fixture(scope="module", params=["procedural", "catalogue"])
def seq_dir(request, tmp_path_factory, tiny_catalog):
    root = tmp_path_factory.mktemp("synth") / "out"
    assets = tiny_catalog if request.param == "catalogue" else None
    seq = synth_dataset(root, sequences=1, frames=5, mode="video", size=SIZE, seed=11, style=request.param,
                        assets=assets)[0]
    assert json.loads((seq / "planes.json").read_text())["room"]["style"] == request.param
    return seq


def load(seq):
    cams = json.loads((seq / "cameras.json").read_text())
    K = np.array(cams["K"])
    frames = []
    for f in cams["frames"]:
        depth = np.asarray(Image.open(seq / "depth" / f["name"])).astype(np.float64) / 1000.0
        ids = np.asarray(Image.open(seq / "planes" / f["name"])).astype(np.int64)
        frames.append((np.array(f["world_from_cam"]), depth, ids, f))
    planes = {p["id"]: p for p in json.loads((seq / "planes.json").read_text())["planes"]}
    return cams, K, frames, planes


def test_files_follow_the_format(seq_dir):
    cams, K, frames, planes = load(seq_dir)
    assert (cams["width"], cams["height"]) == SIZE
    assert K[0, 0] == K[1, 1] and K[0, 2] == SIZE[0] / 2 and K[1, 2] == SIZE[1] / 2
    fov = np.degrees(2 * np.arctan(SIZE[0] / 2 / K[0, 0]))
    assert 55 <= fov <= 75
    names = sorted(p.name for p in (seq_dir / "rgb").iterdir())
    assert names == [f["name"] for f in cams["frames"]] == [f"{i:06d}.png" for i in range(5)]
    for name in names:
        rgb = Image.open(seq_dir / "rgb" / name)
        assert rgb.mode == "RGB" and rgb.size == SIZE
        for sub in ("depth", "planes"):
            im = Image.open(seq_dir / sub / name)
            assert im.mode in ("I;16", "I;16B", "I;16L") and im.size == SIZE
    for T, depth, ids, _ in frames:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert 1.0 - 1e-9 <= T[2, 3] <= 2.0 + 1e-9  # camera height above the floor (z = 0)
        assert (depth > 0).all()  # closed rooms: every pixel has depth
        assert set(np.unique(ids)) - {0} <= set(planes)
    for p in planes.values():
        assert abs(np.linalg.norm(p["normal"]) - 1) < 1e-12 and p["kind"]


def _bilinear(img, x, y):
    i, j = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - i, y - j
    return (img[j, i] * (1 - fx) * (1 - fy) + img[j, i + 1] * fx * (1 - fy)
            + img[j + 1, i] * (1 - fx) * fy + img[j + 1, i + 1] * fx * fy)


@pytest.mark.parametrize("a,b", [(0, 1), (1, 3), (0, 4)])
def test_depth_warps_into_the_other_frame(seq_dir, a, b):
    """Back-project frame a's depth (from disk), move it by the poses into b, and compare its z with b's depth
    interpolated there (inverse depth is affine on a plane, so bilinear 1/z is exact up to quantisation)."""
    _, K, frames, _ = load(seq_dir)
    Ta, da, ia, _ = frames[a]
    Tb, db, ib, _ = frames[b]
    H, W = da.shape
    X = depth_to_points(da, K).reshape(-1, 3)
    uv, z = project_points(K, transform_points(relative_pose(Tb, Ta), X))
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5  # continuous pixel-centre coordinates
    inside = (z > 0) & (x >= 0) & (y >= 0) & (x < W - 1) & (y < H - 1)
    idx = np.flatnonzero(inside)
    i, j = np.floor(x[idx]).astype(int), np.floor(y[idx]).astype(int)
    src_id = ia.reshape(-1)[idx]
    same = (src_id > 0) & (ib[j, i] == src_id) & (ib[j, i + 1] == src_id) & (ib[j + 1, i] == src_id) & \
        (ib[j + 1, i + 1] == src_id)
    idx = idx[same]
    z_b = 1.0 / _bilinear(1.0 / db, x[idx], y[idx])
    err = np.abs(z_b - z[idx])
    assert len(idx) > 2000, "too few co-visible pixels to test"
    assert np.median(err) < 1e-3, f"median depth warp error {np.median(err) * 1e3:.3f} mm"
    assert np.percentile(err, 95) < 3e-3


def test_plane_pixels_satisfy_their_plane(seq_dir):
    _, K, frames, planes = load(seq_dir)
    for T, depth, ids, f in frames:
        rays = pixel_rays(K, *depth.shape)
        per_frame = {p["id"]: p for p in f["planes"]}
        mask = ids > 0
        X = rays[mask] * depth[mask, None]
        k = ids[mask]
        n = np.array([per_frame[int(i)]["normal"] for i in k])
        d = np.array([per_frame[int(i)]["offset"] for i in k])
        res = np.abs((n * X).sum(1) - d)
        assert np.percentile(res, 99) < 1e-3, f"99th percentile plane residual {np.percentile(res, 99):.2e} m"
        # the same through planes.json in the world frame
        Xw = transform_points(T, X)
        nw = np.array([planes[int(i)]["normal"] for i in k])
        ow = np.array([planes[int(i)]["offset"] for i in k])
        assert np.percentile(np.abs((nw * Xw).sum(1) - ow), 99) < 1e-3


@pytest.mark.parametrize("style", ["procedural", "catalogue"])
def test_plane_equation_exact_in_memory(style, tiny_catalog):
    catalog = Catalog.load(tiny_catalog) if style == "catalogue" else None
    seq = render_sequence(seed=5, index=0, n_frames=2, mode="sparse", size=(128, 96), style=style, catalog=catalog)
    for f in seq.frames:
        rays = pixel_rays(seq.K, 96, 128)
        lookup = {int(k): (n, d) for k, n, d in zip(f.ids, f.normals, f.offsets)}
        mask = f.plane_ids > 0
        X = rays[mask] * f.depth[mask, None].astype(np.float64)
        nd = [lookup[int(k)] for k in f.plane_ids[mask]]
        res = np.abs(np.einsum("ij,ij->i", np.array([a for a, _ in nd]), X) - np.array([b for _, b in nd]))
        assert np.percentile(res, 99) < 1e-4
        assert (f.offsets > 0).all()
        # normals point away from the camera: every visible plane's pixels have n . ray > 0
        for k, n in zip(f.ids, f.normals):
            assert (rays[f.plane_ids == k] @ n > 0).all()


def test_per_frame_planes_agree_with_planes_json(seq_dir):
    _, _, frames, planes = load(seq_dir)
    for T, _, ids, f in frames:
        counts = np.bincount(ids.ravel())
        visible = [int(k) for k in np.flatnonzero(counts) if k > 0]
        assert [p["id"] for p in f["planes"]] == visible
        for p in f["planes"]:
            assert p["area"] == counts[p["id"]]
            w = planes[p["id"]]
            n_c, d_c = transform_plane(invert(T), np.array(w["normal"]), np.array(w["offset"]))
            np.testing.assert_allclose(p["normal"], n_c, atol=1e-9)
            assert abs(p["offset"] - d_c) < 1e-9 and p["offset"] > 0


def test_pairs_json_agrees_with_frames(seq_dir):
    _, K, frames, _ = load(seq_dir)
    pairs = json.loads((seq_dir / "pairs.json").read_text())
    assert pairs["mode"] == "video" and len(pairs["pairs"]) == len(frames) - 1
    for p in pairs["pairs"]:
        Ta, da, ia, _ = frames[p["a"]]
        Tb, db, ib, _ = frames[p["b"]]
        assert p["b"] == p["a"] + 1
        rel = relative_pose(Ta, Tb)
        np.testing.assert_allclose(p["cam_a_from_cam_b"], rel, atol=1e-12)
        assert p["plane_ids"] == sorted(set(np.unique(ia)) & set(np.unique(ib)) - {0})
        assert abs(pair_overlap(da, db, K, rel) - p["overlap"]) < 0.02  # mm-quantised depth vs float
        assert p["overlap"] >= 0.70


@pytest.mark.parametrize("style", ["procedural", "catalogue"])
def test_same_surface_same_radiance_across_views(style, tiny_catalog):
    """Textures live in each plane's own coordinates: a surface point has the same radiance in every view (up to
    the mild highlights of glossy catalogue surfaces)."""
    from seqplanes.geometry import intrinsics_from_fov
    from seqplanes.synth.furnish import build_room
    from seqplanes.synth.render import RoomRenderer
    from seqplanes.synth.trajectories import make_trajectory
    from seqplanes.synth.writer import texel_for

    room = build_room(21, style, Catalog.load(tiny_catalog) if style == "catalogue" else None)
    W, H = 160, 120
    K = intrinsics_from_fov(65, W, H)
    r = RoomRenderer(room, texel=texel_for(K))
    poses = make_trajectory("video", room, r, K, W, H, 4, np.random.default_rng(0))
    ra, rb = r.radiance(poses[0], K, W, H), r.radiance(poses[3], K, W, H)
    da, ga = r.probe(poses[0], K, W, H)
    db, gb = r.probe(poses[3], K, W, H)
    uv, z = project_points(K, transform_points(relative_pose(poses[3], poses[0]), depth_to_points(da, K)))
    u, v = np.floor(uv[..., 0]).astype(int), np.floor(uv[..., 1]).astype(int)
    ok = (z > 0) & (u >= 0) & (v >= 0) & (u < W) & (v < H)
    uu, vv = np.where(ok, u, 0), np.where(ok, v, 0)
    ok &= (gb[vv, uu] == ga) & (np.abs(db[vv, uu] - z) < 0.01)
    rel = np.abs(ra[ok] - rb[vv[ok], uu[ok]]).mean(1) / (ra[ok].mean(1) + 1e-6)
    assert ok.sum() > 3000
    assert np.median(rel) < 0.05, f"median relative radiance difference {np.median(rel):.3f}"
