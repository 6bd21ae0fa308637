"""Rooms furnished from the (tiny, test-written) catalogue: room types choose their furniture, pieces keep their
catalogue sizes and turn about the vertical only, stand as people place them, never interpenetrate; doors and
windows sit in holes in the walls; planes of meshes are exact; photographic materials; window light; the camera's
exposure drifts along a video."""

import collections
import math

import numpy as np
import open3d as o3d
import pytest

from seqplanes.synth.assets import Catalog
from seqplanes.synth.furnish import (
    ROOM_TYPES,
    boxes_overlap,
    build_room,
    catalog_roles,
    make_furnished_room,
    piece_role,
    resolve_style,
)
from seqplanes.synth.render import CameraDrift, RoomRenderer
from seqplanes.synth.scenes import point_in_polygon, polygon_edge_distance

SEEDS = range(4)


@pytest.fixture(scope="module")
def catalog(tiny_catalog):
    return Catalog.load(tiny_catalog)


@pytest.fixture(scope="module")
def rooms(catalog):
    return {t: [make_furnished_room(s, catalog, room_type=t) for s in SEEDS] for t in ROOM_TYPES}


def all_rooms(rooms):
    return [r for rs in rooms.values() for r in rs]


def pieces_by_id(catalog):
    return {p.id: p for p in catalog.pieces}


def test_roles_of_catalogue_pieces(catalog):
    roles = {p.name: piece_role(p) for p in catalog.pieces}
    assert roles["Bed 140x190"] == "bed" and roles["Bedside table"] == "bedside" and roles["Sofa"] == "sofa"
    assert roles["Wardrobe"] == "wardrobe" and roles["Bookcase"] == "bookcase" and roles["Desk"] == "desk"
    assert roles["Table"] == "table" and roles["Chair"] == "chair"
    assert roles["Kitchen cabinet"] == roles["Cooker"] == "kitchen_base"
    assert roles["Mug"] == roles["Vase"] == "small"
    assert roles["Door"] == "door" and roles["Window"] == "window"
    assert roles["Round window"] == roles["Staircase"] == "skip"  # not a rectangular hole; a staircase
    assert set(catalog_roles(catalog)) == set(roles.values()) - {"skip"}


def test_room_types_choose_their_furniture(rooms):
    need = {"bedroom": "bed", "living": "sofa", "kitchen": "kitchen_base", "office": "desk"}
    for t, rs in rooms.items():
        if t == "corridor":
            continue
        for r in rs:
            roles = collections.Counter(p.role for p in r.placements)
            assert roles[need[t]] >= 1, (t, roles)
            assert roles["door"] >= 1 and r.info["room_type"] == t and r.info["style"] == "catalogue"
            assert r.info["furniture"] >= 3, (t, roles)
    offices = [collections.Counter(p.role for p in r.placements) for r in rooms["office"]]
    assert sum(c["chair"] for c in offices) >= len(offices)  # desks come with chairs
    # clutter: objects on supports in every room, books on bookcase shelves somewhere
    assert all(r.info["objects"] >= 1 for r in all_rooms(rooms))
    assert any(p.role == "books" for r in all_rooms(rooms) for p in r.placements)


def local_vertices(room, p):
    """Vertices of a placement's surfaces in its own frame (undoing its yaw and position)."""
    V = np.concatenate([s.vertices for s in room.surfaces if s.obj == p.name])
    c, s = math.cos(-p.yaw), math.sin(-p.yaw)
    d = V - np.array([p.center[0], p.center[1], p.z0])
    return np.c_[c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]]


def test_pieces_at_catalogue_size_turned_about_the_vertical(rooms, catalog):
    by_id = pieces_by_id(catalog)
    n = 0
    for r in all_rooms(rooms):
        for p in r.placements:
            piece = by_id.get(p.source)
            if piece is None or p.role in ("door", "window"):
                continue
            assert p.size == (piece.width, piece.depth, piece.height)
            X = local_vertices(r, p)
            lo, hi = X.min(axis=0), X.max(axis=0)
            # the drawn model fills its catalogue box exactly: any tilt would change these extents
            np.testing.assert_allclose(lo, [-piece.width / 2, -piece.depth / 2, 0.0], atol=1e-6)
            np.testing.assert_allclose(hi, [piece.width / 2, piece.depth / 2, piece.height], atol=1e-6)
            n += 1
    assert n > 50


def test_no_interpenetration(rooms):
    """Placed boxes are disjoint, except an object inside its support's box, standing on the support surface
    with its height under the free space measured there."""
    checked = 0
    for r in all_rooms(rooms):
        by_name = {p.name: p for p in r.placements}
        for i, a in enumerate(r.placements):
            for b in r.placements[i + 1:]:
                if not boxes_overlap(a, b, gap=-1e-6):
                    continue
                child, parent = (a, b) if a.support == b.name else (b, a)
                assert child.support == parent.name, f"{a.name} and {b.name} interpenetrate"
                assert child.z0 == pytest.approx(child.support_z) and child.support_z >= parent.z0
                assert child.size[2] <= child.support_clearance - 0.01 + 1e-9
                assert point_in_polygon(child.footprint(), parent.footprint(grow=1e-6)).all()
                checked += 1
        for p in r.placements:
            if p.support is not None:
                assert p.support in by_name
    assert checked > 10  # shelves and table tops hold objects


def test_pieces_against_walls_face_the_room(rooms):
    n = 0
    for r in all_rooms(rooms):
        poly = r.floor_polygon
        for p in r.placements:
            if p.role not in ("bed", "wardrobe", "bookcase", "sofa", "kitchen_base", "desk"):
                continue
            c, s = math.cos(p.yaw), math.sin(p.yaw)
            front = np.array([-s, c])  # the local +y axis
            back_mid = np.asarray(p.center) - front * p.size[1] / 2
            assert polygon_edge_distance(back_mid[None], poly)[0] < 0.02 + 1e-6, p.name  # back to the wall
            assert point_in_polygon((np.asarray(p.center) + front * (p.size[1] / 2 + 0.2))[None], poly)[0]
            n += 1
    assert n >= 16


def gap(a, b):
    """Smallest distance between two placements' footprints (0 if they touch)."""
    pa, pb = a.footprint(), b.footprint()
    return min(polygon_edge_distance(pa, pb).min(), polygon_edge_distance(pb, pa).min())


def test_chairs_face_their_table(rooms):
    n = 0
    for r in all_rooms(rooms):
        tables = [p for p in r.placements if p.role in ("table", "desk")]
        for p in r.placements:
            if p.role != "chair" or not tables:
                continue
            front = np.array([-math.sin(p.yaw), math.cos(p.yaw)])
            back_mid = np.asarray(p.center) - front * p.size[1] / 2
            if polygon_edge_distance(back_mid[None], r.floor_polygon)[0] < 0.05:
                continue  # a chair standing against a wall, not at a table or desk
            t = min(tables, key=lambda q: gap(p, q))
            assert gap(p, t) < 0.1, p.name  # a free-standing chair is at a table
            to_table = np.subtract(t.center, p.center)
            assert front @ to_table / np.linalg.norm(to_table) > 0.7, p.name
            n += 1
    assert n >= 4


def test_walls_have_holes_for_doors_and_windows(rooms):
    n = 0
    for r in all_rooms(rooms)[:8]:
        renderer = RoomRenderer(r, texel=0.05)
        inside = np.r_[r.floor_polygon.mean(axis=0), 1.2]
        for p in r.placements:
            if p.role not in ("door", "window"):
                continue
            target = np.array([p.center[0], p.center[1], p.z0 + p.size[2] / 2])
            # from 0.6 m in front of the opening, straight at its centre
            front = np.array([-math.sin(p.yaw), math.cos(p.yaw), 0.0])
            origin = target + front * 0.6
            rays = np.r_[origin, target - origin][None].astype(np.float32)
            hit = renderer.scene.cast_rays(o3d.core.Tensor(rays))
            gid, _ = renderer._surface_hits(hit)
            kind = r.surfaces[int(gid[0])].kind
            assert kind != "wall", (p.name, kind)  # the opening's model, or the view behind it
            n += 1
        # closed rooms: rays in every direction from the middle hit something
        d = np.random.default_rng(0).normal(size=(500, 3))
        rays = np.c_[np.tile(inside, (500, 1)), d].astype(np.float32)
        assert np.isfinite(renderer.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()).all()
    assert n >= 8


def test_mesh_planes_are_exact_and_curved_parts_non_plane(rooms):
    kinds = collections.Counter()
    for r in all_rooms(rooms):
        ids = [s.plane_id for s in r.surfaces if s.is_plane]
        assert len(set(ids)) == len(ids) and sorted(ids) == list(range(1, len(ids) + 1))
        for s in r.surfaces:
            if s.is_plane:
                assert np.abs(s.vertices @ s.normal - s.offset).max() < 3.1e-4  # the clustering tolerance
                kinds[s.kind] += 1
            elif s.kind in ("object", "mug", "vase", "curtain"):
                assert s.is_mesh and s.vertex_normals.shape == s.vertices.shape
    for k in ("table", "wardrobe", "bookcase", "bed", "door", "window", "reveal", "wall", "floor"):
        assert kinds[k] > 0, k
    # a table top is one plane facing up, at the table's height
    r = rooms["kitchen"][0]
    table = next(p for p in r.placements if p.role == "table")
    tops = [s for s in r.surfaces if s.obj == table.name and s.is_plane and s.normal[2] < -0.99]
    assert any(abs(-s.offset - table.z1) < 1e-6 for s in tops)


def test_photographic_and_procedural_materials(rooms, catalog):
    more = [make_furnished_room(s, catalog) for s in range(10, 18)]  # other seeds: other materials
    fams = collections.Counter((s.kind, s.material.family) for r in all_rooms(rooms) + more for s in r.surfaces
                               if s.kind in ("floor", "wall"))
    assert fams[("floor", "photo")] >= 2 and fams[("wall", "paint")] >= 10
    assert any(f != "photo" for (k, f) in fams if k == "floor")  # mixed with the procedural families
    # colour and brightness vary between copies of one piece
    tints = [s.tri_albedo.mean(axis=0) for r in all_rooms(rooms) for s in r.surfaces
             if s.kind == "chair" and s.tri_albedo is not None]
    assert np.std([t.sum() for t in tints]) > 0.01


def test_window_light_and_lights(rooms):
    for r in all_rooms(rooms):
        windows = sum(1 for p in r.placements if p.role == "window")
        outside = ~point_in_polygon(r.lights[:, :2], r.floor_polygon)
        assert outside.sum() == windows  # one daylight source behind each window
        assert 1 <= (~outside).sum() <= 3
        assert (r.light_rgb > 0).all()
    assert any(p.role == "window" for r in all_rooms(rooms) for p in r.placements)


def test_same_seed_same_room_and_styles(catalog):
    a, b = make_furnished_room(7, catalog), make_furnished_room(7, catalog)
    assert len(a.surfaces) == len(b.surfaces)
    for s, t in zip(a.surfaces, b.surfaces):
        assert s.kind == t.kind and np.array_equal(s.vertices, t.vertices) and s.plane_id == t.plane_id
    assert a.placements == b.placements
    c = make_furnished_room(8, catalog)
    assert c.placements != a.placements
    assert build_room(7, "catalogue", catalog).placements == a.placements
    assert build_room(7, "procedural").info.get("style", "procedural") == "procedural"
    with pytest.raises(ValueError, match="needs a catalogue"):
        build_room(7, "catalogue", None)
    with pytest.raises(ValueError, match="room_type"):
        make_furnished_room(7, catalog, room_type="garage")
    with pytest.raises(ValueError, match="style"):
        resolve_style("fancy")
    assert resolve_style("procedural") == ("procedural", None)
    assert resolve_style("auto") == ("procedural", None)  # SEQPLANES_ASSETS=none in the tests


def test_camera_exposure_drifts_along_a_video():
    cam = CameraDrift(np.random.default_rng(3))
    for _ in range(5):
        cam.next(0.2)
    before = cam.exposures[-1]
    scale, gains = cam.next(0.8)  # the view turns to something 4x brighter
    target = before / 4
    assert target < scale < before  # it moves towards the new exposure, not all the way
    for _ in range(30):
        cam.next(0.8)
    assert abs(math.log(cam.exposures[-1] / target)) < 0.6  # it settles near it (bias wanders slowly)
    steps = np.abs(np.diff(np.log(cam.exposures[20:])))
    assert steps.max() < 0.15  # at constant brightness: small steps, unlike independent per-frame jitter
    assert gains.shape == (3,) and abs(gains.mean() - 1) < 1e-6
    # the same generator gives the same camera
    a, b = CameraDrift(np.random.default_rng(5)), CameraDrift(np.random.default_rng(5))
    assert [a.next(0.3)[0] for _ in range(4)] == [b.next(0.3)[0] for _ in range(4)]


def test_made_objects_planes_and_supports():
    """Objects made here: a box's faces are its planes whether clustered or taken quad by quad, cloth has none,
    a shelf's boards are support surfaces with the free height to the board above."""
    from seqplanes.synth.objects import box_mesh, curtain_mesh, make_model

    box = box_mesh([((-0.3, -0.2, 0.0), (0.3, 0.2, 0.5), 0)], 1, np.full((1, 3), 0.5))
    fast, general = make_model(box, "t", planar="boxes"), make_model(box, "t")
    assert fast.regions.count == general.regions.count == 5  # no bottom on the floor
    np.testing.assert_allclose(sorted(fast.regions.areas), sorted(general.regions.areas))
    assert (fast.regions.labels == general.regions.labels).all()
    assert [s.z for s in fast.supports] == [0.5] and fast.supports[0].clearance == 2.0  # nothing above: capped
    cloth = make_model(curtain_mesh(np.random.default_rng(0), 0.5, 2.0, np.full(3, 0.4)), "c", planar=False)
    assert cloth.regions.count == 0 and (cloth.regions.labels == -1).all()
    shelf = box_mesh([((-0.4, -0.15, z), (0.4, 0.15, z + 0.02), 0) for z in (0.0, 0.4, 0.8)], 1,
                      np.full((1, 3), 0.5), bottoms=True)
    sups = sorted(make_model(shelf, "s").supports, key=lambda s: s.z)
    assert [round(s.z, 3) for s in sups] == [0.42, 0.82]  # the bottom board, 2 cm up, is floor: not a support
    assert [s.clearance for s in sups] == pytest.approx([0.38, 2.0], abs=2e-3)


def test_a_sparse_catalogue_still_gives_closed_rooms(tmp_path):
    """A catalogue with only textures and one chair: no doors, windows or beds to place; rooms are still built,
    closed, with the chair and procedural clutter, and render with exact planes."""
    import zipfile

    from _catalog_fixture import IO, RES, _image, _properties, obj_boxes

    from seqplanes.geometry import intrinsics_from_fov, pixel_rays
    from seqplanes.synth.trajectories import random_view

    chair = {"id": "c#1", "name": "Chair", "category": "Living room", "model": "/" + RES + "chair.obj",
             "width": 44, "depth": 44, "height": 90}
    tex = {"id": "t#1", "name": "Wooden floor", "category": "Floor", "image": "/" + RES + "wood.png", "width": 40,
           "height": 40}
    path = tmp_path / "small.zip"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(IO + "DefaultFurnitureCatalog.properties", _properties([chair], {}))
        z.writestr(IO + "DefaultTexturesCatalog.properties", _properties([tex], {}))
        z.writestr(RES + "chair.obj", obj_boxes([((-0.2, 0, -0.2), (0.2, 0.45, 0.2), "white", "seat")]))
        z.writestr(RES + "wood.png", _image("wood"))
    cat = Catalog.load(path)
    assert not cat.default_materials  # no OBJLoader.class: unknown material names get neutral tones
    for seed in range(3):
        room = make_furnished_room(seed, cat, room_type="office")
        assert room.info["doors"] == room.info["windows"] == 0
        assert not any(p.role in ("door", "window", "desk") for p in room.placements)
        r = RoomRenderer(room, texel=0.04)
        K = intrinsics_from_fov(70, 64, 48)
        T, _ = random_view(room, r, K, 64, 48, np.random.default_rng(seed))
        f = r.render(T, K, 64, 48)
        assert (f.depth > 0).all()
        rays = pixel_rays(K, 48, 64)
        planes = {int(k): (n, d) for k, n, d in zip(f.ids, f.normals, f.offsets)}
        m = f.plane_ids > 0
        X = rays[m] * f.depth[m, None].astype(np.float64)
        res = [abs(planes[int(k)][0] @ x - planes[int(k)][1]) for k, x in zip(f.plane_ids[m], X)]
        assert np.percentile(res, 99) < 1e-3


def test_uv_texture_modulation_keeps_the_mean_and_filters_by_footprint():
    from seqplanes.synth.objects import UvTexture

    y, x = np.mgrid[0:16, 0:16]
    checker = np.where((((x // 2) + (y // 2)) % 2 == 0)[..., None], [0.8, 0.2, 0.2], [0.2, 0.2, 0.8])
    tex = UvTexture.from_image(checker)
    assert [lv.shape[:2] for lv in tex.levels] == [(16, 16), (8, 8), (4, 4), (2, 2), (1, 1)]
    np.testing.assert_allclose(tex.levels[-1].astype(np.float32).reshape(3), 1.0, atol=2e-3)  # mean 1
    # at texel centres of level 0 the pattern comes back exactly (over the mean colour 0.5, 0.2, 0.5)
    uv = np.array([[0.5 / 16, 1 - 0.5 / 16], [2.5 / 16, 1 - 0.5 / 16]])  # row 0: texels (0, 0) and (2, 0)
    fine = tex.sample(uv, np.ones(2))
    np.testing.assert_allclose(fine, [[1.6, 1.0, 0.4], [0.4, 1.0, 1.6]], atol=2e-3)
    np.testing.assert_allclose(tex.sample(uv + 1.0, np.ones(2)), fine, atol=1e-5)  # coordinates wrap
    # a pixel spanning the whole image sees the mean
    np.testing.assert_allclose(tex.sample(uv, np.full(2, 20.0)), 1.0, atol=2e-3)
    big = UvTexture.from_image(np.ones((300, 200, 3)) * 0.3)
    assert max(big.levels[0].shape[:2]) <= 128


def test_uv_textured_catalogue_piece_renders_its_image(tmp_path):
    """An OBJ piece with texture coordinates and a map_Kd image: the model keeps the image, the placed surfaces
    carry its uv, and the render shows the pattern on the piece (brighter and darker texels around the same mean
    as the untextured render, which paints it the image's mean colour)."""
    import dataclasses
    import io
    import zipfile

    from _catalog_fixture import IO, RES, _properties
    from PIL import Image

    from seqplanes.geometry import intrinsics_from_fov
    from seqplanes.io.preview import look_at
    from seqplanes.synth.objects import UvTexture, catalog_model

    # a 1.6 x 0.5 x 0.9 m sideboard-like box whose every face maps the whole image
    lo, hi = np.array([-80.0, 0.0, -25.0]), np.array([80.0, 90.0, 25.0])
    corners = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
    faces = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (2, 3, 7, 6), (1, 2, 6, 5), (0, 4, 7, 3)]
    lines = ["mtllib box.mtl", "usemtl checker"]
    lines += [f"v {' '.join(f'{v:.3f}' for v in lo + (hi - lo) * np.array(c))}" for c in corners]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
    lines += [f"f {' '.join(f'{i + 1}/{k + 1}' for k, i in enumerate(f))}" for f in faces]
    y, x = np.mgrid[0:64, 0:64]
    img = np.where((((x // 8) + (y // 8)) % 2 == 0)[..., None], [40, 90, 200], [200, 220, 250]).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    piece = {"id": "s#1", "name": "Sideboard", "category": "Living room", "model": "/" + RES + "box.obj",
             "width": 160, "depth": 50, "height": 90}
    path = tmp_path / "uv.zip"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(IO + "DefaultFurnitureCatalog.properties", _properties([piece], {}))
        z.writestr(IO + "DefaultTexturesCatalog.properties", _properties([], {}))
        z.writestr(RES + "box.obj", "\n".join(lines) + "\n")
        z.writestr(RES + "box.mtl", "newmtl checker\nKd 1 1 1\nmap_Kd checker.png\n")
        z.writestr(RES + "checker.png", buf.getvalue())
    cat = Catalog.load(path)
    model = catalog_model(cat, cat.pieces[0])
    assert len(model.textures) == 1 and isinstance(model.textures[0], UvTexture)
    W, H = 96, 72
    K = intrinsics_from_fov(70, W, H)
    for seed in range(12):
        room = make_furnished_room(seed, cat, room_type="living")
        placed = [p for p in room.placements if p.source == "s#1"]
        mine = [s for s in room.surfaces if placed and s.obj == placed[0].name]
        if not mine:
            continue
        assert all(s.tri_texture is not None and s.textures and s.tri_uv.shape == (len(s.triangles), 3, 2)
                   for s in mine if s.tri_albedo is not None)
        c = np.array([*placed[0].center, 0.45])
        # look from 1.4 m in front of the piece (its front faces the room: +y turned by its yaw)
        front = np.array([-np.sin(placed[0].yaw), np.cos(placed[0].yaw), 0.0])
        eye = c + 1.4 * front + [0, 0, 0.6]
        T = look_at(eye, c, np.array([0.0, 0.0, 1.0]))
        textured = RoomRenderer(room, texel=0.02, nthreads=1)
        plain_room = dataclasses.replace(room, surfaces=tuple(
            dataclasses.replace(s, tri_texture=None, tri_uv=None, textures=()) for s in room.surfaces))
        plain = RoomRenderer(plain_room, texel=0.02, nthreads=1)
        ra, rb = textured.radiance(T, K, W, H), plain.radiance(T, K, W, H)
        _, gid = textured.probe(T, K, W, H)
        on = np.isin(gid, [k for k, s in enumerate(room.surfaces) if s.obj == placed[0].name])
        if on.sum() < 300:
            continue
        lum_a, lum_b = ra[on].mean(1), rb[on].mean(1)
        assert np.std(lum_a / np.maximum(lum_b, 1e-6)) > 0.2  # the checker shows
        assert abs(lum_a.mean() / lum_b.mean() - 1) < 0.15  # around the same mean colour
        untouched = (gid >= 0) & ~on
        np.testing.assert_allclose(ra[untouched], rb[untouched], atol=1e-6)  # nothing else changes
        break
    else:
        pytest.fail("the sideboard was never placed in view")


def test_corridors_are_long_and_narrow_with_several_doors(rooms, catalog):
    """A corridor: 1.5-2.6 m wide, 5-10 m long (straight or an L), 2-5 doors, a few pieces along its walls; drawn
    for about a tenth of the seeds on a stream of its own, so the other seeds keep their rooms."""
    for r in rooms["corridor"]:
        assert r.info["room_type"] == "corridor"
        roles = collections.Counter(p.role for p in r.placements)
        assert roles["door"] >= 2 and roles["window"] <= 1
        poly = r.floor_polygon
        assert len(poly) in (4, 6)
        edges = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)
        assert 5.0 - 1e-6 <= edges.max() <= 10.0 + 1e-6 and 1.5 - 1e-6 <= edges.min() <= 2.6 + 1e-6
        assert roles["bed"] == roles["sofa"] == roles["desk"] == 0
    drawn = [make_furnished_room(s, catalog).info["room_type"] for s in range(40)]
    assert 1 <= drawn.count("corridor") <= 10
    # a seed drawn as another type has the room it had before corridors existed: same type as the draw without one
    from seqplanes.synth import furnish

    kept = [s for s, t in enumerate(drawn) if t != "corridor"][:3]
    with_corridors = {s: make_furnished_room(s, catalog) for s in kept}
    old = furnish.CORRIDOR_SHARE
    try:
        furnish.CORRIDOR_SHARE = 0.0
        for s in kept:
            a, b = with_corridors[s], make_furnished_room(s, catalog)
            assert a.info["room_type"] == b.info["room_type"] == drawn[s]
            np.testing.assert_array_equal(a.floor_polygon, b.floor_polygon)
            assert [p.name for p in a.placements] == [p.name for p in b.placements]
    finally:
        furnish.CORRIDOR_SHARE = old


def test_small_objects_of_every_kind_fit_their_limits():
    """Every kind of small object (bottles with shoulder and neck, cans, cubes among them) is made, inside the
    size it was given, with one material per part and consistent per-triangle arrays."""
    from seqplanes.synth.objects import SMALL_KINDS, small_object

    rng = np.random.default_rng(0)
    seen = collections.Counter()
    for _ in range(400):
        made = small_object(rng, 0.4, 0.4, 0.3)
        if made is None:
            continue
        kind, mesh = made
        seen[kind] += 1
        ext = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
        assert ext[0] <= 0.4 and ext[1] <= 0.4 and ext[2] <= 0.3 and mesh.vertices[:, 2].min() == 0.0
        T = len(mesh.triangles)
        assert len(mesh.tri_material) == len(mesh.tri_group) == len(mesh.corner_normals) == T
        assert mesh.tri_material.max() < len(mesh.materials) and mesh.triangles.max() < len(mesh.vertices)
        if kind == "bottle":
            assert len(mesh.materials) == 3 and 0.23 <= ext[2] <= 0.38  # body, shoulder, neck
    assert set(seen) == set(SMALL_KINDS)
