"""Textured planes (fusion/texture.py): the texture of a plane, rendered back into a frame with the ground-truth pose,
shows that frame's pixels; occluders stay off the planes behind them; the atlas keeps its size cap; the GLB carries
the atlas and texture coordinates through trimesh; the rerun recording carries each plane's texture;
``--no-texture`` keeps the flat colours."""

import json
import struct
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from _io_helpers import room
from rerun.chunk import RrdReader

from seqplanes import cli, geometry, jobs
from seqplanes.errors import InputError
from seqplanes.eval.texture_metrics import flat_colours, rendered_error, uv_map
from seqplanes.fusion.texture import TextureOptions, blend, shelf_pack, texture_planes
from seqplanes.io import glb, rerun_log
from seqplanes.io.export import ScenePaths
from seqplanes.io.frames import read_frames
from seqplanes.pipeline import ReconstructOptions, texture
from seqplanes.types import Frames, PlaneTrack, Scene


@pytest.fixture(scope="module")
def textured_room():
    """The hand-built box room (exact planes and poses, value-noise texture) at 160x120, textured."""
    scene, frames = room(n_frames=5, width=160, height=120, textured=True)
    return texture(scene, frames), frames


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from seqplanes.synth.writer import synth_dataset

    root = tmp_path_factory.mktemp("synth")
    return synth_dataset(root / "data", sequences=1, frames=4, mode="video", size=(256, 192), seed=1)[0]


@pytest.fixture(scope="module")
def oracle_scene(synthetic, tmp_path_factory):
    """A furnished synthetic room reconstructed by the ground-truth predictor and textured (its frame segments decide
    which frames see a texel), as `reconstruct` writes it."""
    out = tmp_path_factory.mktemp("oracle") / "scene.glb"
    scene = jobs.reconstruct_folder(synthetic, ScenePaths.beside(out, rrd=True), oracle=True)
    return scene, read_frames(synthetic), out


def _gt_planes(frames):
    return lambda i: np.asarray(frames.gt_plane_ids[i]) > 0


def test_texture_rendered_into_each_frame_shows_its_pixels(textured_room):
    scene, frames = textured_room
    assert scene.texture is not None and all(t.uv is not None and len(t.uv) == len(t.vertices) for t in scene.tracks)
    got = rendered_error(scene, frames.images)
    # measured 3.7 (3.3-4.1 per frame, 0-255): the value noise is near the pixel scale at 160x120, and it is
    # resampled twice; the atlas shifted by one texel scores ~7, by three ~12
    assert got["mae"] < 4.5 and max(got["per_frame"].values()) < 5.0, got
    assert got["coverage"] > 0.99
    shifted = replace(scene, texture=replace(scene.texture, image=np.roll(scene.texture.image, 3, axis=1)))
    assert rendered_error(shifted, frames.images)["mae"] > 2.5 * got["mae"]
    assert scene.report.texture["planes"] == len(scene.tracks) and "texture" in scene.timings


@pytest.mark.parametrize("visibility", ["both", "depth", "labels"])
def test_texture_of_a_furnished_room_matches_its_frames(oracle_scene, visibility):
    """Ground-truth planes of a furnished synthetic room (furniture in front of walls): each way of telling which
    frames see a texel (the default z-test and segments, the z-test alone, the segments alone) gives a texture that,
    rendered into each frame, matches it on the ground-truth plane pixels."""
    scene, frames, _ = oracle_scene
    assert scene.report.texture["visibility"] == "both" and scene.report.texture["seen"] > 0.9  # as written
    if visibility != "both":
        scene = texture(replace(scene, texture=None), frames, TextureOptions(visibility=visibility))
        assert scene.report.texture["visibility"] == visibility
    got = rendered_error(scene, frames.images, mask=_gt_planes(frames))
    flat = rendered_error(flat_colours(scene), frames.images, mask=_gt_planes(frames))
    shifted = rendered_error(replace(scene, texture=replace(scene.texture, image=np.roll(
        scene.texture.image, 3, axis=0))), frames.images, mask=_gt_planes(frames))
    # measured at 256x192 (0-255): 4.40-4.45 with each mode; the flat colours --no-texture shows 9.6, the atlas
    # shifted by 3 texels 6.3-6.4
    assert got["coverage"] > 0.95 and got["mae"] < 5.5 and got["mae"] < 0.55 * flat["mae"], (got, flat)
    assert shifted["mae"] > 1.3 * got["mae"], shifted


def test_segment_visibility_falls_back_to_the_z_test_without_frame_summaries(textured_room):
    scene, frames = textured_room  # the hand-built room has no frame summaries
    assert scene.report.texture["visibility"] == "depth"
    for visibility in ("labels", "both"):
        assert texture(scene, frames, TextureOptions(visibility=visibility)).report.texture["visibility"] == "depth"


def _occluded_wall(visibility: str):
    """A textured back wall at z = 3 and a red panel at z = 1.5 in front of it, three cameras moving sideways: the
    panel hides a different part of the wall in each frame."""
    import open3d as o3d

    W, H = 96, 72
    K = geometry.intrinsics_from_fov(70.0, W, H)
    wall = np.array([[-3, -2, 3], [3, -2, 3], [3, 2, 3], [-3, 2, 3]], float)
    panel = np.array([[-0.3, -0.4, 1.5], [0.3, -0.4, 1.5], [0.3, 0.4, 1.5], [-0.3, 0.4, 1.5]], float)
    faces = np.array([[0, 2, 1], [0, 3, 2]])
    poses = np.stack([geometry.make_pose(np.eye(3), [x, 0, 0]) for x in (-0.6, 0.0, 0.6)])
    images = []
    for T in poses:
        rs = o3d.t.geometry.RaycastingScene()
        for quad in (wall, panel):
            rs.add_triangles(o3d.core.Tensor(quad.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(
            geometry.invert(T)), W, H)
        hit = rs.cast_rays(rays)
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        X = geometry.transform_points(T, geometry.pixel_rays(K, H, W) * hit["t_hit"].numpy()[..., None])
        stripes = 100 + 80 * (np.sin(X[..., 0] * 9) > 0) + 40 * (np.sin(X[..., 1] * 7) > 0)
        img = np.stack([stripes, stripes, stripes], -1)
        img[gid == 1] = (230, 20, 20)
        images.append(img.astype(np.uint8))
    tracks = tuple(PlaneTrack(track_id=i, normal=np.array([0, 0, 1.0]), offset=z, observations=((0, i), (1, i), (2, i)),
                              vertices=q, faces=faces, color=np.array([128, 128, 128], np.uint8), area_m2=1.0)
                   for i, (q, z) in enumerate(((wall, 3.0), (panel, 1.5))))
    scene = Scene(K=K, width=W, height=H, names=("a", "b", "c"), world_from_cam=poses, pairs=(), tracks=tracks)
    frames = Frames(images=images, names=scene.names, K=K, width=W, height=H)
    return texture(scene, frames, TextureOptions(visibility=visibility)), frames


def test_occluders_stay_off_the_planes_behind_them():
    z_tested, frames = _occluded_wall("depth")
    everything, _ = _occluded_wall("none")

    def red_on_wall(scene):
        x, y, w, h = scene.texture.rects[0]
        rgb = scene.texture.image[y:y + h, x:x + w].astype(int)
        return np.mean((rgb[..., 0] > 150) & (rgb[..., 1] < 80))

    # every frame sees the wall behind the panel from somewhere: with the z-test no red reaches the wall's texture,
    # without it the panel is painted onto the wall
    assert red_on_wall(z_tested) < 0.002 and red_on_wall(everything) > 0.01
    assert rendered_error(z_tested, frames.images)["mae"] < 0.5 * rendered_error(everything, frames.images)["mae"]


def test_atlas_keeps_its_size_cap_and_packs_without_overlap(textured_room):
    scene, frames = textured_room
    for cap in (64, 128):
        tracks, atlas, report = texture_planes(scene.tracks, scene.world_from_cam, scene.K, scene.width, scene.height,
                                               frames.images, TextureOptions(max_size=cap))
        H, W = atlas.image.shape[:2]
        assert W <= cap and H <= cap and report.scale < 1 and report.atlas == (W, H)
        boxes = list(atlas.rects.values())
        for i, (x, y, w, h) in enumerate(boxes):
            assert 0 <= x and x + w <= W and 0 <= y and y + h <= H
            for x2, y2, w2, h2 in boxes[i + 1:]:
                assert x + w <= x2 or x2 + w2 <= x or y + h <= y2 or y2 + h2 <= y, "charts overlap"
        for t in tracks:  # each vertex's coordinates fall inside its own chart, inside the padding
            x, y, w, h = atlas.rects[t.track_id]
            px = t.uv * [W, H]
            assert np.all(px >= [x + 1.99, y + 1.99]) and np.all(px <= [x + w - 1.99, y + h - 1.99])
    with pytest.raises(InputError, match="texture.max_size"):
        TextureOptions(max_size=8)
    with pytest.raises(InputError, match="visibility"):
        TextureOptions(visibility="sometimes")


def test_texture_defaults():
    o = ReconstructOptions().texture
    assert o == TextureOptions() and o.enabled and o.max_size == 4096 and o.views == 3 and o.visibility == "both"
    assert o.max_px_per_m == 200.0 and o.oversample == 1.5 and o.max_plane_px == 2048 and o.padding == 2


def test_shelf_pack_places_every_rectangle_inside_its_width():
    rng = np.random.default_rng(0)
    sizes = [tuple(int(v) for v in rng.integers(1, 40, 2)) for _ in range(60)]
    positions, height = shelf_pack(sizes, 100)
    cells = np.zeros((height, 100), int)
    for (x, y), (w, h) in zip(positions, sizes):
        cells[y:y + h, x:x + w] += 1
    assert cells.max() == 1 and cells.sum() == sum(w * h for w, h in sizes)
    with pytest.raises(ValueError):
        shelf_pack([(101, 1)], 100)


def test_blend_weights_change_continuously_as_a_frame_enters_the_best_views():
    colors = np.array([[[200, 0, 0]], [[0, 200, 0]], [[0, 0, 200]]], np.uint8)  # k = 2: best two of three
    before, _ = blend(np.array([[1.0], [0.5], [0.5 - 1e-4]], np.float32), colors)
    after, _ = blend(np.array([[1.0], [0.5], [0.5 + 1e-4]], np.float32), colors[[0, 2, 1]])
    np.testing.assert_allclose(before, after, atol=0.2)  # the third frame overtaking the second changes nothing
    only, seen = blend(np.array([[2.0], [0.0], [0.0]], np.float32), colors)
    np.testing.assert_allclose(only, [[200, 0, 0]]) and seen.all()
    tie, seen = blend(np.array([[1.0], [1.0], [1.0]], np.float32), colors)  # a three-way tie: plain mean of two
    np.testing.assert_allclose(tie, [[100, 100, 0]]) and seen.all()
    none, seen = blend(np.zeros((3, 1), np.float32), colors)
    assert not seen.any()


def _glb_json(path):
    data = path.read_bytes()
    length = struct.unpack("<I", data[12:16])[0]
    return json.loads(data[20:20 + length])


@pytest.mark.parametrize("image_format", ["png", "jpeg"])
def test_textured_glb_round_trips_through_trimesh(textured_room, tmp_path, image_format):
    scene, _ = textured_room
    path = glb.write_glb(scene, tmp_path / "scene.glb", image_format=image_format)
    tree = _glb_json(path)
    assert [i["mimeType"] for i in tree["images"]] == [f"image/{image_format}"]  # one atlas for all planes
    used = {m["primitives"][0]["material"] for m in tree["meshes"] if m["name"].startswith("plane_")}
    assert len(used) == 1 and tree["materials"][used.pop()]["name"] == "atlas"  # one material for all planes
    loaded = trimesh.load_scene(path)
    for t in scene.tracks:
        T, name = loaded.graph[f"plane_{t.track_id}"]
        mesh = loaded.geometry[name]
        np.testing.assert_allclose(mesh.vertices @ T[:3, :3].T + T[:3, 3], t.vertices * [1, -1, -1], atol=1e-5)
        # trimesh reads glTF's top-left coordinates back as bottom-left ones
        np.testing.assert_allclose(mesh.visual.uv * [1, -1] + [0, 1], t.uv, atol=1e-6)
        image = np.asarray(mesh.visual.material.baseColorTexture.convert("RGB"))
        assert image.shape == scene.texture.image.shape
        err = np.abs(image.astype(int) - scene.texture.image).mean()
        assert err == 0 if image_format == "png" else err < 3
        assert "color" not in mesh.visual.vertex_attributes  # glTF would multiply the texture by vertex colours


def test_rerun_recording_carries_each_planes_texture(textured_room, tmp_path):
    scene, frames = textured_room
    path = rerun_log.log_scene(scene, frames, tmp_path / "scene.rrd", recording_id="tex")
    seen = {}
    for chunk in RrdReader(str(path)).store().stream():
        rb = chunk.to_record_batch()
        if chunk.entity_path.startswith("/world/planes/") and "Mesh3D:albedo_texture_buffer" in rb.schema.names:
            fmt = rb.column("Mesh3D:albedo_texture_format").to_pylist()[0][0]
            buf = np.array(rb.column("Mesh3D:albedo_texture_buffer").to_pylist()[0][0], np.uint8)
            uv = np.array(rb.column("Mesh3D:vertex_texcoords").to_pylist()[0])
            seen[chunk.entity_path] = (buf.reshape(fmt["height"], fmt["width"], 3), uv)
    assert set(seen) == {f"/world/planes/plane_{t.track_id}" for t in scene.tracks}
    H, W = scene.texture.image.shape[:2]
    for t in scene.tracks:
        image, uv = seen[f"/world/planes/plane_{t.track_id}"]
        x, y, w, h = scene.texture.rects[t.track_id]
        np.testing.assert_array_equal(image, scene.texture.image[y:y + h, x:x + w])  # its own chart only
        np.testing.assert_allclose(uv * [w, h] + [x, y], t.uv * [W, H], atol=1e-3)


def test_uv_map_is_affine_in_the_plane(textured_room):
    scene, _ = textured_room
    t = scene.tracks[0]
    M = uv_map(t.vertices, t.uv)
    np.testing.assert_allclose(np.column_stack([t.vertices, np.ones(len(t.vertices))]) @ M, t.uv, atol=1e-9)


def test_reconstruct_writes_textures_and_no_texture_keeps_flat_colours(synthetic, oracle_scene, tmp_path, capsys):
    scene, _, out = oracle_scene
    tree = _glb_json(out)
    assert len(tree["images"]) == 1 and tree["images"][0]["mimeType"] == "image/jpeg"
    loaded = trimesh.load_scene(out)
    planes = [g for n, g in loaded.geometry.items() if n.startswith("plane_")]
    assert planes and all(g.visual.uv is not None and g.visual.material.baseColorTexture is not None for g in planes)
    # the recording beside it has the textures too
    chunks = RrdReader(str(out.with_suffix(".rrd"))).store().stream()
    assert any(chunk.entity_path.startswith("/world/planes/") and "Mesh3D:albedo_texture_buffer" in
               chunk.to_record_batch().schema.names for chunk in chunks)

    flat = tmp_path / "flat" / "scene.glb"
    assert cli.main(["reconstruct", str(synthetic), "--oracle", "-o", str(flat), "--no-texture", "-q"]) == 0
    assert "images" not in _glb_json(flat)
    info = json.loads(flat.with_suffix(".json").read_text())["info"]
    assert "texture" not in info and info["options"]["texture"]["enabled"] is False
    loaded = trimesh.load_scene(flat)
    for t in scene.tracks:
        if len(t.faces):
            mesh = loaded.geometry[f"plane_{t.track_id}"]
            np.testing.assert_array_equal(np.asarray(mesh.visual.vertex_attributes["color"])[:, :3],
                                          np.tile(t.color, (len(t.vertices), 1)))

    small = tmp_path / "small" / "scene.glb"
    assert cli.main(["reconstruct", str(synthetic), "--oracle", "-o", str(small), "--texture-size", "64", "-q"]) == 0
    image = trimesh.load_scene(small).geometry[f"plane_{scene.tracks[0].track_id}"].visual.material.baseColorTexture
    assert max(image.size) <= 64
    capsys.readouterr()
    assert cli.main(["reconstruct", str(synthetic), "--oracle", "-o", str(tmp_path / "bad" / "s.glb"),
                     "--texture-size", "8"]) == 2
    assert "--texture-size" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_tiles_out_of_view_hold_no_texel_a_frame_would_weigh():
    # a 200 x 150 texel chart on a floor, seen by cameras turned every way (some of it behind them): every texel that
    # view_weights gives a weight lies in a tile that _tiles_in_view keeps, and tiles are skipped
    from seqplanes.fusion import texture as tx

    rows, cols = (a.ravel().astype(np.float32) for a in np.mgrid[0:150, 0:200])
    tile, corners = tx._tiles(rows.astype(np.int64), cols.astype(np.int64))
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    rng = np.random.default_rng(3)
    skipped = 0
    for _ in range(40):
        # texel (a, b) -> the floor point (a, b) cm, 1.5 m below the camera's origin, then a random rotation
        R = geometry.so3_exp(rng.normal(0, 1.2, 3))
        G = (R @ np.array([[0.01, 0, -1.0], [0, 0.01, -0.75], [0, 0, 1.5]])).astype(np.float32)
        X = G[:, :1] * cols + G[:, 1:2] * rows + G[:, 2:]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (K[:2].astype(np.float32) @ X) / X[2]
        weight = tx.view_weights(X, 1.5, uv, 160, 120, 6.0)
        near = tx._tiles_in_view(G, K, 160, 120, corners)
        assert near[tile[weight > 0]].all()
        skipped += int((~near).sum())
    assert skipped > 0


@pytest.mark.parametrize("workers", [2, 3])
def test_charts_filled_in_worker_processes_and_split_between_them_give_the_same_atlas(oracle_scene, workers):
    """The charts filled in forked processes (the larger ones split into parts of whole tiles, their samples put
    back together) give the atlas and texture coordinates of one worker byte for byte."""
    from seqplanes.fusion import texture as tx

    scene, frames, _ = oracle_scene
    one, many = (texture(replace(scene, texture=None), frames, TextureOptions(workers=w)) for w in (1, workers))
    assert np.array_equal(one.texture.image, many.texture.image)
    assert all(np.array_equal(a.uv, b.uv) for a, b in zip(one.tracks, many.tracks, strict=True))
    charts = tx._charts(list(scene.tracks), scene.world_from_cam, scene.K)
    tx._layout(charts, TextureOptions())
    c = max(charts, key=lambda c: c.shape[0] * c.shape[1])
    rows, cols = np.divmod(np.arange(c.shape[0] * c.shape[1]), c.shape[1])
    c.cells, c.rows, c.cols = np.arange(len(rows)), rows.astype(np.float32), cols.astype(np.float32)
    c.tile, c.tile_corners = tx._tiles(rows, cols)
    c.samples = np.arange(len(rows), dtype=np.uint64)
    parts = tx._split(c, 3)
    assert len(parts) == 3 and np.array_equal(np.sort(np.concatenate([p.part for p in parts])), c.cells)
    for p in parts:  # each part is whole tiles with their own corners
        assert np.array_equal(p.samples, c.samples[p.part])
        assert p.tile_corners.shape[1] == 4 * (p.tile.max() + 1)


def test_an_error_in_a_texture_worker_process_is_raised_here(oracle_scene, monkeypatch):
    import os

    from seqplanes.fusion import texture as tx

    scene, frames, _ = oracle_scene
    parent, sample = os.getpid(), tx._sample_frame

    def failing(*args):
        if os.getpid() != parent:
            raise ValueError("no texture here")
        return sample(*args)

    monkeypatch.setattr(tx, "_sample_frame", failing)
    with pytest.raises(ValueError, match="no texture here"):
        texture(replace(scene, texture=None), frames, TextureOptions(workers=2))
