"""The Sweet Home 3D catalogue reader on a tiny catalogue the tests write (tests/_catalog_fixture.py): discovery and
the fallback, properties, OBJ / MTL parsing, the default material library, fitting to the catalogue box, textures."""

import logging
import os
import zipfile

import numpy as np
import pytest
from _catalog_fixture import DEFAULTS_MTL, PIECES, TEXTURES, fake_obj_loader_class

from seqplanes.synth import assets
from seqplanes.synth.assets import (
    Catalog,
    catalog_location,
    default_material_library,
    find_archives,
    find_catalog,
    parse_mtl,
    parse_obj,
    parse_properties,
)
from seqplanes.synth.materials import albedo_map, image_pyramid, photo_material
from seqplanes.synth.planar import face_normals_areas


@pytest.fixture(scope="module")
def catalog(tiny_catalog):
    return Catalog.load(tiny_catalog.parent)


def piece(catalog, name):
    return next(p for p in catalog.pieces if p.name == name)


def test_properties_parser():
    text = ("# comment\n! other comment\nname#1=Bed 140x190\nkey\\:with\\=escapes = value with spaces  \n"
            "long=first \\\n    second\nunicode=caf\\u00e9\ncolon: yes\nspaced value here\n\n")
    p = parse_properties(text)
    assert p["name#1"] == "Bed 140x190"
    assert p["key:with=escapes"] == "value with spaces"
    assert p["long"] == "first second"
    assert p["unicode"] == "café"
    assert p["colon"] == "yes" and p["spaced"] == "value here"
    assert not any(k.startswith(("#", "!")) for k in p)


def test_catalog_entries_in_metres(catalog, tiny_catalog):
    assert catalog.archives == (str(tiny_catalog),)
    names = {p.name for p in catalog.pieces}
    assert names == {n for _, n, *_ in PIECES}  # the locale file adds nothing
    bed = piece(catalog, "Bed 140x190")
    assert (bed.width, bed.depth, bed.height) == (1.5, 2.0, 0.6) and bed.category == "Bedroom"
    assert bed.model == "com/eteks/sweethome3d/io/resources/bed.obj" and not bed.door_or_window
    door, window = piece(catalog, "Door"), piece(catalog, "Window")
    assert door.door_or_window and not door.movable and door.rectangular_opening
    assert door.wall_thickness == pytest.approx(0.08) and door.wall_distance == pytest.approx(0.02)
    assert window.elevation == pytest.approx(0.9) and window.rectangular_opening  # no shape given: a rectangle
    assert not piece(catalog, "Round window").rectangular_opening
    assert piece(catalog, "Staircase").staircase
    assert bed.license == "CC-BY 3.0 test" and bed.model_size > 0
    tex = {t.name: t for t in catalog.textures}
    assert set(tex) == {n for _, n, *_ in TEXTURES}
    assert (tex["Small bricks"].width, tex["Small bricks"].height) == (0.23, 0.15)
    assert tex["Blue sky"].category == "Sky"
    assert [p.id for p in catalog.pieces] == sorted(p.id for p in catalog.pieces)  # a stable order
    assert catalog.fingerprint == Catalog.load(tiny_catalog).fingerprint  # the folder or the archive itself


def test_default_material_library_from_the_class_file(catalog):
    assert set(catalog.default_materials) == {"white", "flblonde", "dkgrey", "flltgrey"}
    text = default_material_library(fake_obj_loader_class())
    assert text == DEFAULTS_MTL
    assert default_material_library(b"not a class file") == ""
    m = parse_mtl(text)["flblonde"]
    # Kd is an sRGB-encoded colour: linear albedo is darker, hue kept
    np.testing.assert_allclose(m.diffuse, assets.srgb_to_linear(np.array([0.5714, 0.3283, 0.0443])), atol=1e-6)
    assert parse_mtl(text)["dkgrey"].specular == pytest.approx(0.3) and parse_mtl(text)["dkgrey"].shininess == 60


def test_mtllib_overrides_and_unknown_names(catalog):
    bed = catalog.mesh(piece(catalog, "Bed 140x190"))
    by_name = {m.name: m for m in bed.materials}
    np.testing.assert_allclose(by_name["mattress"].diffuse, assets.srgb_to_linear(np.array([0.8, 0.8, 0.75])),
                               atol=1e-6)  # from bed.mtl beside the OBJ
    assert by_name["flblonde"].diffuse[0] > by_name["flblonde"].diffuse[2]  # from OBJLoader.class
    mesh = parse_obj("usemtl nowhere\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", {})
    m = mesh.materials[0]
    assert m.name == "nowhere" and np.ptp(m.diffuse) < 0.1 and 0.05 < m.diffuse.mean() < 0.8  # a neutral tone
    assert parse_obj("usemtl nowhere\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", {}).materials[0].diffuse.tolist() == \
        m.diffuse.tolist()  # derived from the name: the same every time


def test_obj_polygons_indices_normals_uv():
    text = ("mtllib x.mtl\no thing\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
            "vn 0 0 1\ng quad\nusemtl a\nf 1/1/1 2/2/1 3/3/1 4/4/1\ng tri\nusemtl b\nf -4//1 -3//1 -1//1\n")
    mesh = parse_obj(text, {})
    assert mesh.triangles.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 3]]  # quad fanned, negative indices resolved
    assert mesh.tri_material.tolist() == [0, 0, 1] and [m.name for m in mesh.materials] == ["a", "b"]
    assert [mesh.groups[g] for g in mesh.tri_group] == ["quad", "quad", "tri"]
    np.testing.assert_allclose(mesh.corner_normals[:, :, 2], 1.0)
    np.testing.assert_allclose(mesh.corner_uv[1], [[0, 0], [1, 1], [0, 1]])
    assert np.isnan(mesh.corner_uv[2]).all()  # the second face gives no uv
    with pytest.raises(ValueError, match="no faces"):
        parse_obj("v 0 0 0\n", {})


def test_models_fit_the_catalogue_box_front_at_plus_y(catalog):
    for p in catalog.pieces:
        m = catalog.mesh(p)
        lo, hi = m.vertices.min(axis=0), m.vertices.max(axis=0)
        np.testing.assert_allclose(lo, [-p.width / 2, -p.depth / 2, 0.0], atol=1e-9)
        np.testing.assert_allclose(hi, [p.width / 2, p.depth / 2, p.height], atol=1e-9)
    # the chair's back is at the rear (Sweet Home 3D's -z): ours is -y, the front +y
    chair = catalog.mesh(piece(catalog, "Chair"))
    back = chair.tri_group == chair.groups.index("back")
    assert chair.vertices[chair.triangles[back]][..., 1].max() < -0.15
    # the frame change is a rotation: outward windings of the closed box stay outward
    box = catalog.mesh(piece(catalog, "Wardrobe"))
    n, area = face_normals_areas(box.vertices, box.triangles)
    centres = box.vertices[box.triangles].mean(axis=1) - box.vertices.mean(axis=0)
    assert (np.einsum("ij,ij->i", n, centres) > 0).all() and np.isclose(area.sum(), 2 * (1 * .55 + 1 * 1.9 + .55 * 1.9))


def test_window_panes_are_glass(catalog):
    w = catalog.mesh(piece(catalog, "Window"))
    glass = w.glass
    assert glass.sum() == 12  # the pane box's six faces, two triangles each
    assert all("window_pane" in w.groups[g] for g in w.tri_group[glass])
    assert not catalog.mesh(piece(catalog, "Table")).glass.any()


def test_textures_linear_and_physical(catalog):
    tex = next(t for t in catalog.textures if t.name == "Small bricks")
    img = catalog.texture_image(tex.archive, tex.image)
    assert img.shape == (32, 32, 3) and img.dtype == np.float32 and 0 <= img.min() and img.max() <= 1
    # sRGB 150 -> linear 0.305, sRGB 200 -> 0.578 (the brick and mortar colours written by the fixture)
    assert np.isclose(img[..., 0].min(), assets.srgb_to_linear(np.array(150 / 255)), atol=1e-3)
    levels = image_pyramid(img)
    assert [lv.shape[0] for lv in levels] == [32, 16, 8, 4]
    mat = photo_material(levels, (tex.width, tex.height), np.ones(3))
    # one image covers 23 x 15 cm: texels one period apart along u agree
    t = tex.width / 32
    a = albedo_map(mat, 0.0, 0.0, 64, 8, t)
    np.testing.assert_allclose(a[:, :32], a[:, 32:], atol=1e-5)
    # anchored to the plane: two overlapping grids agree where they overlap
    A = albedo_map(mat, 0.37, -0.21, 40, 30, 0.004)
    B = albedo_map(mat, 0.37 + 10 * 0.004, -0.21 + 5 * 0.004, 40, 30, 0.004)
    np.testing.assert_allclose(A[5:, 10:], B[:25, :30], atol=1e-5)
    # a coarse texel reads a coarser mip level: the mean stays, the contrast falls
    coarse = albedo_map(mat, 0.0, 0.0, 16, 16, tex.width / 4)
    assert abs(coarse.mean() - img.mean()) < 0.05 and coarse.std() < a.std()
    with pytest.raises(ValueError, match="positive size"):
        photo_material(levels, (0.0, 1.0), np.ones(3))


def test_find_archives_and_locations(tmp_path, tiny_catalog, monkeypatch):
    assert find_archives(tiny_catalog.parent) == [tiny_catalog]
    nested = tmp_path / "a" / "b" / "c"
    nested.mkdir(parents=True)
    (nested / "sweethome3d.jar").write_bytes(tiny_catalog.read_bytes())
    with zipfile.ZipFile(tmp_path / "a" / "other.zip", "w") as z:  # a zip without a catalogue is not one
        z.writestr("readme.txt", "hello")
    (tmp_path / "a" / "broken.jar").write_bytes(b"not a zip")
    assert find_archives(tmp_path) == [nested / "sweethome3d.jar"]
    assert find_archives(tmp_path / "missing") == []
    monkeypatch.setenv(assets.ENV_VAR, str(tmp_path))
    assert catalog_location() == tmp_path
    assert catalog_location(tiny_catalog.parent) == tiny_catalog.parent  # an explicit folder wins
    monkeypatch.setenv(assets.ENV_VAR, "none")
    assert catalog_location() is None
    monkeypatch.delenv(assets.ENV_VAR)
    monkeypatch.setattr(assets, "default_locations", lambda: [tmp_path / "nothing", tmp_path])
    assert catalog_location() == tmp_path  # the first default location holding a catalogue


def test_find_catalog_falls_back_with_one_message(tmp_path, tiny_catalog, monkeypatch, caplog):
    monkeypatch.setattr(assets, "_warned", set())
    monkeypatch.setattr(assets, "_found", {})
    monkeypatch.delenv(assets.ENV_VAR)
    monkeypatch.setattr(assets, "default_locations", lambda: [tmp_path / "empty"])
    with caplog.at_level(logging.WARNING, logger="seqplanes"):
        assert find_catalog() is None
        assert find_catalog() is None
    warnings = [r for r in caplog.records if "no Sweet Home 3D furniture catalogue" in r.getMessage()]
    assert len(warnings) == 1 and "make assets" in warnings[0].getMessage()
    caplog.clear()
    monkeypatch.setenv(assets.ENV_VAR, "none")  # asked for none: no message
    with caplog.at_level(logging.WARNING, logger="seqplanes"):
        assert find_catalog() is None
    assert not caplog.records
    with pytest.raises(FileNotFoundError, match="no Sweet Home 3D catalogue"):
        find_catalog(tmp_path / "empty")  # an explicit folder must hold one
    with pytest.raises(FileNotFoundError):
        find_catalog(required=True)
    cat = find_catalog(tiny_catalog.parent)
    assert cat is find_catalog(tiny_catalog.parent)  # loaded once per process
    assert len(cat.pieces) == len(PIECES)


def test_meshes_are_cached_and_read_from_one_open_archive(catalog):
    p = piece(catalog, "Table")
    assert catalog.mesh(p) is catalog.mesh(p)
    assert sum(1 for k in catalog._cache if k[0] == "zip") == 1
    assert catalog.cached(("x",), lambda: [1]) is catalog.cached(("x",), lambda: [2])


def _same_model(a, b):
    assert (a is None) == (b is None)
    for name in ("vertices", "triangles", "tri_material"):
        assert np.array_equal(getattr(a.mesh, name), getattr(b.mesh, name))
    assert np.array_equal(a.regions.labels, b.regions.labels) and np.array_equal(a.albedo, b.albedo)
    assert len(a.supports) == len(b.supports) and a.source == b.source


def test_models_are_made_once_per_machine_and_remade_when_the_catalogue_changes(tiny_catalog, tmp_path,
                                                                                  monkeypatch):
    """``Catalog.persisted``: a fresh process (here: a fresh Catalog) reads a piece's model from the disk cache
    instead of parsing and clustering it again; a changed archive, a corrupt entry or ``off`` make it anew."""
    import shutil

    from seqplanes.synth import assets, objects

    archive = tmp_path / "cat" / tiny_catalog.name
    archive.parent.mkdir()
    shutil.copy2(tiny_catalog, archive)
    cache = tmp_path / "models"
    monkeypatch.setenv(assets.MODEL_CACHE_VAR, str(cache))
    first = Catalog.load(archive.parent)
    made = objects.catalog_model(first, piece(first, "Table"))
    assert made is not None and len(list(cache.glob("*.json"))) == 1

    parsed = []
    real_parse = assets.parse_obj
    monkeypatch.setattr(assets, "parse_obj", lambda *a, **k: parsed.append(1) or real_parse(*a, **k))
    again = Catalog.load(archive.parent)
    _same_model(objects.catalog_model(again, piece(again, "Table")), made)
    assert parsed == []  # from disk: nothing parsed

    entry = next(cache.glob("*.npz"))
    entry.write_bytes(b"not a pickle")  # a damaged entry is made again and rewritten
    third = Catalog.load(archive.parent)
    _same_model(objects.catalog_model(third, piece(third, "Table")), made)
    assert parsed == [1] and entry.read_bytes() != b"not a pickle"

    archive.write_bytes(archive.read_bytes())  # same bytes, new modification time: a changed catalogue
    os.utime(archive, ns=(1, 1))
    fourth = Catalog.load(archive.parent)
    objects.catalog_model(fourth, piece(fourth, "Table"))
    assert parsed == [1, 1] and len(list(cache.glob("*.json"))) == 2

    monkeypatch.setenv(assets.MODEL_CACHE_VAR, "off")
    off = Catalog.load(archive.parent)
    objects.catalog_model(off, piece(off, "Table"))
    assert parsed == [1, 1, 1] and len(list(cache.glob("*.json"))) == 2 and assets.model_cache_dir() is None
