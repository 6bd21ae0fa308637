"""A tiny Sweet Home 3D catalogue written by the tests themselves (the layout of Debian's sweethome3d.jar: properties
files, OBJ models, an MTL file, texture images, an OBJLoader.class holding default materials), so tests need no
installed package. Models are written in Sweet Home 3D's frame: x width, y up, z depth with the front at +z."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
from PIL import Image

IO = "com/eteks/sweethome3d/io/"
RES = IO + "resources/"

# outward-wound quads of a unit box (corner offsets in x, y, z), named for the side they face
_QUADS = {
    "+y": ((0, 1, 0), (0, 1, 1), (1, 1, 1), (1, 1, 0)),
    "-y": ((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)),
    "+z": ((0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)),
    "-z": ((0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)),
    "+x": ((1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)),
    "-x": ((0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)),
}


def obj_boxes(boxes: list[tuple], header: str = "") -> str:
    """OBJ text of boxes ``(lo (x, y, z), hi, material, group)`` in Sweet Home 3D's frame; faces are quads, every
    other box uses negative (relative) indices, so both index styles are exercised."""
    lines = [header] if header else []
    n = 0
    for b, (lo, hi, mat, group) in enumerate(boxes):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        lines.append(f"g {group}")
        lines.append(f"usemtl {mat}")
        for quad in _QUADS.values():
            for c in quad:
                p = lo + (hi - lo) * np.array(c, float)
                lines.append(f"v {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}")
            if b % 2:
                lines.append("f -4 -3 -2 -1")
            else:
                lines.append(f"f {n + 1} {n + 2} {n + 3} {n + 4}")
            n += 4
    return "\n".join(lines) + "\n"


def obj_cylinder(radius: float, height: float, mat: str, segments: int = 24) -> str:
    lines = ["g cup", f"usemtl {mat}"]
    az = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    for z in (0.0, height):
        for a in az:
            lines.append(f"v {radius * np.cos(a):.6f} {z:.6f} {radius * np.sin(a):.6f}")
    for a in az:
        lines.append(f"vn {np.cos(a):.6f} 0 {np.sin(a):.6f}")
    for k in range(segments):
        k1 = (k + 1) % segments
        # side quads wound outward (seen from outside: bottom k -> top k -> top k1 -> bottom k1)
        lines.append(f"f {k + 1}//{k + 1} {segments + k + 1}//{k + 1} {segments + k1 + 1}//{k1 + 1} {k1 + 1}//{k1 + 1}")
    return "\n".join(lines) + "\n"


def _table(w=1.2, d=0.8, h=0.74, t=0.04, leg=0.05):
    boxes = [((-w / 2, h - t, -d / 2), (w / 2, h, d / 2), "flblonde", "top")]
    for sx in (-1, 1):
        for sz in (-1, 1):
            x, z = sx * (w / 2 - leg), sz * (d / 2 - leg)
            boxes.append(((x - leg / 2, 0, z - leg / 2), (x + leg / 2, h - t, z + leg / 2), "dkgrey", f"leg{sx}{sz}"))
    return boxes


def _chair():
    return [((-0.22, 0.42, -0.22), (0.22, 0.46, 0.22), "flblonde", "seat"),
            ((-0.22, 0.46, -0.22), (0.22, 0.9, -0.19), "flblonde", "back"),  # back at -z (the rear)
            ((-0.22, 0.0, -0.22), (-0.18, 0.42, -0.18), "dkgrey", "leg1"),
            ((0.18, 0.0, -0.22), (0.22, 0.42, -0.18), "dkgrey", "leg2"),
            ((-0.22, 0.0, 0.18), (-0.18, 0.42, 0.22), "dkgrey", "leg3"),
            ((0.18, 0.0, 0.18), (0.22, 0.42, 0.22), "dkgrey", "leg4")]


def _bookcase(w=0.9, d=0.35, h=1.9, t=0.02, shelves=5):
    boxes = [((-w / 2, 0, -d / 2), (-w / 2 + t, h, d / 2), "flblonde", "side1"),
             ((w / 2 - t, 0, -d / 2), (w / 2, h, d / 2), "flblonde", "side2"),
             ((-w / 2 + t, 0, -d / 2), (w / 2 - t, h, -d / 2 + t), "flblonde", "back")]
    for k in range(shelves):
        y = k * (h - t) / (shelves - 1)
        boxes.append(((-w / 2 + t, y, -d / 2 + t), (w / 2 - t, y + t, d / 2), "flblonde", f"shelf{k}"))
    return boxes


def _window(w=1.0, h=1.2, d=0.3):
    f = 0.06
    return [((-w / 2, 0, -d / 2), (w / 2, f, d / 2), "white", "frame"),
            ((-w / 2, h - f, -d / 2), (w / 2, h, d / 2), "white", "frame"),
            ((-w / 2, f, -d / 2), (-w / 2 + f, h - f, d / 2), "white", "frame"),
            ((w / 2 - f, f, -d / 2), (w / 2, h - f, d / 2), "white", "frame"),
            ((-w / 2 + f, f, -0.005), (w / 2 - f, h - f, 0.005), "flltgrey", "sweethome3d_window_pane_1")]


def _door(w=0.9, h=2.05, d=0.12):
    f = 0.05
    return [((-w / 2, 0, -d / 2), (-w / 2 + f, h, d / 2), "white", "frame"),
            ((w / 2 - f, 0, -d / 2), (w / 2, h, d / 2), "white", "frame"),
            ((-w / 2, h - f, -d / 2), (w / 2, h, d / 2), "white", "frame"),
            ((-w / 2 + f, 0, -0.02), (w / 2 - f, h - f, 0.02), "door_mat", "sweethome3d_opening_on_hinge_1_door")]


PIECES = [
    # (id, name, category, w, d, h cm, obj entry, extra properties)
    ("table", "Table", "Living room", 120, 80, 74, "table.obj", {}),
    ("chair", "Chair", "Living room", 44, 44, 90, "chair.obj", {}),
    ("bed", "Bed 140x190", "Bedroom", 150, 200, 60, "bed.obj", {}),
    ("bedside", "Bedside table", "Bedroom", 40, 40, 50, "box.obj", {}),
    ("wardrobe", "Wardrobe", "Bedroom", 100, 55, 190, "box.obj", {}),
    ("bookcase", "Bookcase", "Living room", 90, 35, 190, "bookcase.obj", {}),
    ("sofa", "Sofa", "Living room", 180, 85, 85, "sofa.obj", {}),
    ("desk", "Desk", "Living room", 130, 65, 75, "table.obj", {}),
    ("cabinet", "Kitchen cabinet", "Kitchen", 60, 60, 85, "box.obj", {}),
    ("cooker", "Cooker", "Kitchen", 60, 60, 85, "box.obj", {}),
    ("mug", "Mug", "Kitchen", 9, 9, 10, "cup.obj", {}),
    ("vase", "Vase", "Living room", 15, 15, 30, "cup.obj", {}),
    ("door", "Door", "Doors and windows", 90, 12, 205, "door.obj",
     {"doorOrWindow": "true", "doorOrWindowWallThickness": "8", "doorOrWindowWallDistance": "2",
      "doorOrWindowCutOutShape": "M0,0 v1 h1 v-1 z", "movable": "false"}),
    ("window", "Window", "Doors and windows", 100, 30, 120, "window.obj",
     {"doorOrWindow": "true", "doorOrWindowWallThickness": "25", "elevation": "90", "movable": "false"}),
    ("round", "Round window", "Doors and windows", 90, 25, 90, "window.obj",
     {"doorOrWindow": "true", "doorOrWindowCutOutShape": "M0,0.5 a0.5,0.5 0 1,0 1,0 a0.5,0.5 0 1,0 -1,0 z"}),
    ("stairs", "Staircase", "Staircases", 80, 200, 300, "box.obj", {"staircaseCutOutShape": "M0,0 v1 h1 v-1 z"}),
]

TEXTURES = [("wood", "Wooden floor", "Floor", 40, 40), ("bricks", "Small bricks", "Wall", 23, 15),
            ("rough", "Roughcast", "Wall", 20, 20), ("sky", "Blue sky", "Sky", 100, 40)]

DEFAULTS_MTL = ("newmtl white\nKd 1.0 1.0 1.0\nillum 1\n\nnewmtl flblonde\nKd 0.5714 0.3283 0.0443\nillum 1\n\n"
                "newmtl dkgrey\nKd 0.049 0.049 0.049\nKs 0.3 0.3 0.3\nNs 60\nillum 2\n\n"
                "newmtl flltgrey\nKd 0.8245 0.8245 0.8245\nillum 1\n")


def fake_obj_loader_class(mtl: str = DEFAULTS_MTL) -> bytes:
    """A class-file constant pool holding ``mtl`` as a UTF-8 constant, like Sweet Home 3D's OBJLoader.class."""
    def utf8(s: str) -> bytes:
        b = s.encode()
        return b"\x01" + len(b).to_bytes(2, "big") + b

    pool = [utf8("com/eteks/Fake"), b"\x07" + (1).to_bytes(2, "big"), b"\x05" + (7).to_bytes(8, "big"), utf8(mtl)]
    count = 1 + 4 + 1  # the long takes two slots
    return b"\xca\xfe\xba\xbe" + b"\x00\x00\x00\x34" + count.to_bytes(2, "big") + b"".join(pool) + b"\x00\x21"


def _properties(entries: list[dict], header: dict) -> str:
    lines = ["# a tiny catalogue for tests", "! both comment styles"]
    lines += [f"{k}={v}" for k, v in header.items()]
    for i, e in enumerate(entries, 1):
        lines += [f"{k}#{i}={v}" for k, v in e.items()]
        lines.append("")
    return "\n".join(lines) + "\n"


def _image(kind: str, size: int = 32) -> bytes:
    y, x = np.mgrid[0:size, 0:size]
    if kind == "wood":
        a = np.stack([150 + 40 * np.sin(y / 2.0), 100 + 30 * np.sin(y / 2.0), 60 + 0 * x], -1)
    elif kind == "bricks":
        mortar = (y % 8 == 0) | ((x + 8 * ((y // 8) % 2)) % 16 == 0)
        a = np.where(mortar[..., None], [200, 200, 190], [150, 60, 40])
    elif kind == "sky":
        a = np.stack([120 + 2 * y, 170 + 2 * y, 230 + 0 * x], -1)
    else:
        a = 180 + 30 * ((x * 7 + y * 13) % 5)[..., None] / 5 + np.zeros((size, size, 3))
    buf = io.BytesIO()
    Image.fromarray(np.clip(a, 0, 255).astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def write_tiny_catalog(folder: Path, name: str = "sweethome3d.jar") -> Path:
    """Write the tiny catalogue archive into ``folder`` and return its path."""
    folder.mkdir(parents=True, exist_ok=True)
    models = {
        "table.obj": obj_boxes(_table()),
        "chair.obj": obj_boxes(_chair()),
        "bed.obj": obj_boxes([((-0.75, 0, -1.0), (0.75, 0.3, 1.0), "flblonde", "frame"),
                              ((-0.72, 0.3, -0.95), (0.72, 0.5, 0.97), "mattress", "mattress"),
                              ((-0.75, 0, -1.0), (0.75, 0.6, -0.95), "flblonde", "head")],
                             header="mtllib bed.mtl"),
        "box.obj": obj_boxes([((0, 0, 0), (1, 1, 1), "white", "body")]),
        "bookcase.obj": obj_boxes(_bookcase()),
        "sofa.obj": obj_boxes([((-0.9, 0, -0.42), (0.9, 0.42, 0.42), "fabric", "seat"),
                               ((-0.9, 0.42, -0.42), (0.9, 0.85, -0.22), "fabric", "back")], header="mtllib bed.mtl"),
        "cup.obj": obj_cylinder(0.05, 0.1, "white"),
        "door.obj": obj_boxes(_door(), header="mtllib bed.mtl"),
        "window.obj": obj_boxes(_window()),
    }
    pieces = []
    for pid, pname, cat, w, d, h, model, extra in PIECES:
        e = {"id": f"test#{pid}", "name": pname, "category": cat, "model": "/" + RES + model,
             "width": w, "depth": d, "height": h, "movable": "true", "doorOrWindow": "false"}
        e.update(extra)
        pieces.append(e)
    textures = [{"id": f"test#{tid}", "name": tname, "category": cat, "image": "/" + RES + f"textures/{tid}.png",
                 "width": w, "height": h} for tid, tname, cat, w, h in TEXTURES]
    header = {"id": "Test#Catalog", "license": "CC-BY 3.0 test"}
    path = folder / name
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(IO + "DefaultFurnitureCatalog.properties", _properties(pieces, header))
        z.writestr(IO + "DefaultFurnitureCatalog_fr.properties", "name#1=Table (fr)\n")  # a locale: ignored
        z.writestr(IO + "DefaultTexturesCatalog.properties", _properties(textures, header))
        for n, text in models.items():
            z.writestr(RES + n, text)
        z.writestr(RES + "bed.mtl", "newmtl mattress\nKd 0.8 0.8 0.75\n\nnewmtl fabric\nKd 0.3 0.35 0.6\n\n"
                   "newmtl door_mat\nKd 0.6 0.45 0.3\nKs 0.5 0.5 0.5\nNs 80\n")
        for tid, *_ in TEXTURES:
            z.writestr(RES + f"textures/{tid}.png", _image(tid))
        z.writestr("com/eteks/sweethome3d/j3d/OBJLoader.class", fake_obj_loader_class())
    return path
