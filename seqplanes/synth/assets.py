"""Sweet Home 3D catalogues as room assets: finds the installed furniture and texture catalogues, parses their
properties files and loads (and caches) OBJ models and texture images with their physical sizes.

Where catalogues are looked for, first hit wins: an explicit folder (``synth --assets DIR``), the
``SEQPLANES_ASSETS`` environment variable (a folder, or ``none`` to use none), ``data/assets/`` of the repository,
``~/.cache/seqplanes/assets`` (what ``make assets`` fills) and ``/usr/share/sweethome3d`` (the Debian packages
installed with apt). In a folder every ``*.jar`` / ``*.zip`` / ``*.sh3f`` archive that holds a
``DefaultFurnitureCatalog.properties``, ``PluginFurnitureCatalog.properties`` or their textures counterparts is
read with ``zipfile`` (no Java involved): ``sweethome3d.jar`` of the ``sweethome3d`` package carries the default
catalogues, ``sweethome3d-furniture`` adds ``furniture/*.sh3f`` libraries in the same format.

The assets are Emmanuel Puybaret / eTeks' Sweet Home 3D catalogues, "GNU GPL / CC-BY 3.0" at the user's choice
(the contributed libraries carry their own licences, named in each catalogue); they are read where installed
and never copied into this repository.

Models made from a piece (``objects.catalog_model``: parsed, fitted, planes clustered, supports found; ~0.3-0.8 s
each) are also kept on disk across processes and sessions, so the contributed library's hundreds of models are
made once per machine: ``SEQPLANES_MODEL_CACHE`` names the folder (default ``~/.cache/seqplanes/models``; ``off``
keeps them in memory only). An entry is keyed by the archive's path, size and modification time, the piece and the
code that made it (a hash of its source files), so a changed catalogue or engine never reads a stale model; it is
stored without pickle (arrays in ``.npz``, structure and sha256 in a JSON index), so a planted file cannot run
code, and one that fails a check is made again.

Model frame of a loaded piece (``PieceMesh``): metres, x along the width, y along the depth with the piece's front
at +y, z up; the catalogue box is ``[-w/2, w/2] x [-d/2, d/2] x [0, h]`` (Sweet Home 3D scales a model's bounding
box to the catalogue size; so do we). Sweet Home 3D's own model frame is y up with the front at +z.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import logging
import os
import re
import sys
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger("seqplanes")

ENV_VAR = "SEQPLANES_ASSETS"
DISABLED = "none"  # SEQPLANES_ASSETS=none: use no catalogue (procedural rooms)
_CATALOG_NAME = re.compile(r"(^|/)(Default|Plugin)(Furniture|Textures)Catalog\.properties$")
_ARCHIVE_SUFFIXES = (".jar", ".zip", ".sh3f", ".sh3t")
_OBJ_LOADER = "com/eteks/sweethome3d/j3d/OBJLoader.class"  # holds the default OBJ material library
_RECTANGLE = "M0,0 v1 h1 v-1 z"  # Sweet Home 3D's cut-out shape of a rectangular door or window


def default_locations() -> list[Path]:
    """Folders searched when neither an explicit folder nor ``SEQPLANES_ASSETS`` is given, in order: ``data/assets``
    of the repository, ``~/.cache/seqplanes/assets`` (where ``make assets`` unpacks) and the apt install."""
    return [Path(__file__).resolve().parents[2] / "data" / "assets", Path.home() / ".cache" / "seqplanes" / "assets",
            Path("/usr/share/sweethome3d")]


# --------------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CatalogPiece:
    """One furniture entry of a catalogue; lengths in metres (the properties files give centimetres)."""

    id: str
    name: str
    category: str
    tags: tuple[str, ...]
    width: float  # x
    depth: float  # y (front at +y)
    height: float  # z
    elevation: float  # default height of the box bottom above the floor
    door_or_window: bool
    movable: bool
    model: str  # entry of the archive holding the OBJ file
    archive: str  # the archive (path)
    model_rotation: tuple[float, ...] | None = None  # 3x3 row-major, applied in Sweet Home 3D's model frame
    wall_thickness: float | None = None  # doors and windows: thickness of the wall they sit in
    wall_distance: float = 0.0  # doors and windows: from the back of the box to the wall's outer side
    cut_out_shape: str | None = None  # SVG path of the hole in the wall (unit square), None = rectangle
    light: tuple[float, float, float] | None = None  # light source in model-frame metres (lights only)
    light_rgb: tuple[float, float, float] | None = None  # its colour in [0, 1]
    staircase: bool = False
    license: str = ""
    model_size: int = 0  # bytes of the (uncompressed) OBJ file

    @property
    def rectangular_opening(self) -> bool:
        """A door or window whose hole in the wall is its whole box face (the ones rooms use)."""
        return self.door_or_window and (self.cut_out_shape is None or self.cut_out_shape.strip() == _RECTANGLE)


@dataclass(frozen=True)
class CatalogTexture:
    """One texture entry: an image covering ``width x height`` metres of surface."""

    id: str
    name: str
    category: str  # Floor, Wall, Sky, ...
    image: str  # entry of the archive
    archive: str
    width: float
    height: float


@dataclass(frozen=True)
class ObjMaterial:
    """A material of an OBJ model: linear diffuse albedo, opacity, specular strength, optional texture image."""

    name: str
    diffuse: np.ndarray  # [3] linear albedo
    opacity: float = 1.0  # MTL "d" (1 = opaque)
    specular: float = 0.0  # mean of MTL "Ks"
    shininess: float = 0.0  # MTL "Ns"
    texture: str | None = None  # archive entry of map_Kd


@dataclass(frozen=True)
class PieceMesh:
    """A catalogue model in the model frame of the module docstring (metres, front +y, z up, box-fitted)."""

    vertices: np.ndarray  # [V, 3] float64
    triangles: np.ndarray  # [T, 3] int64 (counter-clockwise seen from the outside, as in the OBJ file)
    tri_material: np.ndarray  # [T] int64 index into materials
    tri_group: np.ndarray  # [T] int64 index into groups
    corner_normals: np.ndarray  # [T, 3, 3] float32 vertex normals of the file (NaN where it has none)
    corner_uv: np.ndarray | None  # [T, 3, 2] float32 texture coordinates (NaN where missing), None if none at all
    materials: tuple[ObjMaterial, ...]
    groups: tuple[str, ...]

    @property
    def glass(self) -> np.ndarray:
        """``[T]`` bool: triangles of see-through materials or of Sweet Home 3D window panes."""
        op = np.array([m.opacity for m in self.materials] + [1.0])[self.tri_material]
        pane = np.array(["window_pane" in g.lower() for g in self.groups] + [False])[self.tri_group]
        return (op < 0.6) | pane

    def subset(self, keep: np.ndarray) -> PieceMesh:
        """The same mesh with only triangles ``keep`` (``[T]`` bool)."""
        keep = np.asarray(keep, bool)
        return PieceMesh(vertices=self.vertices, triangles=self.triangles[keep], tri_material=self.tri_material[keep],
                         tri_group=self.tri_group[keep], corner_normals=self.corner_normals[keep],
                         corner_uv=None if self.corner_uv is None else self.corner_uv[keep],
                         materials=self.materials, groups=self.groups)


@dataclass
class Catalog:
    """Pieces and textures of one or more catalogue archives, with cached model and image loading.

    ``Catalog.load(folder)`` (or :func:`find_catalog`) builds it; entries are sorted by (archive, id), so the same
    files give the same catalogue and rooms built from it are reproducible.
    """

    pieces: tuple[CatalogPiece, ...]
    textures: tuple[CatalogTexture, ...]
    archives: tuple[str, ...]
    default_materials: dict[str, ObjMaterial] = field(default_factory=dict, repr=False)
    _cache: dict = field(default_factory=dict, repr=False)

    @classmethod
    def load(cls, folder: str | os.PathLike) -> Catalog:
        """Read every catalogue archive found under ``folder`` (or ``folder`` itself if it is an archive);
        raises ``FileNotFoundError`` when there is none."""
        archives = find_archives(folder)
        if not archives:
            raise FileNotFoundError(f"no Sweet Home 3D catalogue (sweethome3d.jar, *.sh3f) under {folder}")
        pieces: list[CatalogPiece] = []
        textures: list[CatalogTexture] = []
        defaults: dict[str, ObjMaterial] = {}
        for path in archives:
            with zipfile.ZipFile(path) as z:
                sizes = {i.filename: i.file_size for i in z.infolist()}
                names = list(sizes)
                for name in sorted(n for n in names if _CATALOG_NAME.search(n)):
                    props = parse_properties(z.read(name).decode("latin-1"))
                    if "Furniture" in name:
                        pieces += _pieces_of(props, str(path), sizes)
                    else:
                        textures += _textures_of(props, str(path), set(names))
                if _OBJ_LOADER in names and not defaults:
                    defaults = parse_mtl(default_material_library(z.read(_OBJ_LOADER)), "", str(path))
        pieces.sort(key=lambda p: (p.archive, p.id))
        textures.sort(key=lambda t: (t.archive, t.id))
        return cls(pieces=tuple(pieces), textures=tuple(textures), archives=tuple(str(a) for a in archives),
                   default_materials=defaults)

    @property
    def fingerprint(self) -> str:
        """Short hash of the archives' names, sizes and entry ids (recorded with the rooms built from it)."""
        h = hashlib.sha1()
        for a in self.archives:
            h.update(f"{Path(a).name}:{os.path.getsize(a)};".encode())
        for p in self.pieces:
            h.update(p.id.encode())
        return h.hexdigest()[:12]

    def read(self, archive: str, entry: str) -> bytes:
        """Bytes of ``entry`` of ``archive`` (cached)."""
        key = ("bytes", archive, entry)
        if key not in self._cache:
            # one open archive per process (reading a large catalogue's directory costs tens of ms; a forked
            # data-loader worker must not share its parent's file position)
            zkey = ("zip", archive, os.getpid())
            z = self._cache.get(zkey)
            if z is None:
                z = self._cache[zkey] = zipfile.ZipFile(archive)
            self._cache[key] = z.read(entry)
        return self._cache[key]

    def mesh(self, piece: CatalogPiece) -> PieceMesh:
        """The piece's model in the module's model frame, fitted to the catalogue box (cached)."""
        key = ("mesh", piece.archive, piece.id)
        if key not in self._cache:
            text = self.read(piece.archive, piece.model).decode("latin-1")
            folder = piece.model.rsplit("/", 1)[0] + "/" if "/" in piece.model else ""
            mtl: dict[str, ObjMaterial] = {}
            for lib in re.findall(r"^mtllib\s+(.+?)\s*$", text, flags=re.M):
                entry = _join(folder, lib)
                try:
                    mtl |= parse_mtl(self.read(piece.archive, entry).decode("latin-1"), folder, piece.archive)
                except KeyError:
                    log.debug("%s: missing material library %s", piece.archive, entry)
            raw = parse_obj(text, {**self.default_materials, **mtl})
            self._cache[key] = fit_to_box(raw, piece)
        return self._cache[key]

    def texture_image(self, archive: str, entry: str) -> np.ndarray:
        """``[h, w, 3]`` float32 linear RGB of an image entry (sRGB decoded, at most ``TEXTURE_MAX_SIDE`` pixels
        a side; cached). An image that cannot be decoded or is larger than ``TEXTURE_MAX_PIXELS`` is named in a
        warning and drawn in a flat colour (a uniform mid grey); ``KeyError`` when the archive has no ``entry``."""
        key = ("image", archive, entry)
        if key not in self._cache:
            data = self.read(archive, entry)
            try:
                self._cache[key] = decode_texture(data)
            except TextureError as e:
                log.warning("catalogue texture %s in %s %s: drawn in a flat colour", entry, archive, e)
                self._cache[key] = np.full((8, 8, 3), 0.5, np.float32)
        return self._cache[key]

    def mean_color(self, archive: str, entry: str) -> np.ndarray:
        """``[3]`` linear mean colour of an image entry (how a textured OBJ material is shown without its uv)."""
        key = ("mean", archive, entry)
        if key not in self._cache:
            try:
                self._cache[key] = self.texture_image(archive, entry).reshape(-1, 3).mean(axis=0)
            except (KeyError, OSError):
                self._cache[key] = np.full(3, 0.5, np.float32)
        return self._cache[key]

    def cached(self, key: tuple, make):
        """A value derived from the catalogue (e.g. a piece's planar regions), computed once per catalogue."""
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def persisted(self, archive: str, key: tuple, make, version: str):
        """:meth:`cached`, and kept on disk (module docstring: ``SEQPLANES_MODEL_CACHE``) for every later process:
        ``make()`` of ``key`` (a tuple of strings) derived from ``archive`` by code identified by ``version``. The
        value is stored without pickle (:func:`write_cache_entry`); an entry that fails its checks is made again and
        rewritten, one that cannot be written is only kept in memory."""
        if key in self._cache:
            return self._cache[key]
        folder = model_cache_dir()
        stem = None
        if folder is not None:
            try:
                st = os.stat(archive)
            except OSError:
                folder = None
            else:
                ident = "\0".join((os.path.abspath(archive), str(st.st_size), str(st.st_mtime_ns), version, *key))
                stem = folder / hashlib.sha1(ident.encode()).hexdigest()
                found = read_cache_entry(stem)
                if found is not _MISSING:
                    self._cache[key] = found
                    return found
        value = self._cache[key] = make()
        if stem is not None:
            write_cache_entry(stem, value)
        return value


TEXTURE_MAX_PIXELS = 64 * 2**20  # larger texture images are not decoded (12000 x 12000 took 10.5 GB as float32)
TEXTURE_MAX_SIDE = 2048  # longer ones are decoded smaller (JPEG at 1/2 .. 1/8 scale), then reduced to this


class TextureError(ValueError):
    """A catalogue texture image that is not decoded (what is wrong, as the end of a sentence naming it)."""


def decode_texture(data: bytes) -> np.ndarray:
    """``[h, w, 3]`` float32 linear RGB of an encoded image, its longer side at most ``TEXTURE_MAX_SIDE``;
    ``TextureError`` when it cannot be decoded or has more than ``TEXTURE_MAX_PIXELS`` (checked on the header,
    before anything is decoded)."""
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our own limit is lower
            im = Image.open(io.BytesIO(data))
        with im:
            im.draft("RGB", (TEXTURE_MAX_SIDE, TEXTURE_MAX_SIDE))  # JPEG: decode at a reduced scale
            w, h = im.size
            if w * h > TEXTURE_MAX_PIXELS:
                raise TextureError(f"is {w}x{h} pixels, more than the {TEXTURE_MAX_PIXELS // 2**20} megapixels a "
                                   "texture may have")
            rgb = im.convert("RGB")
            factor = -(-max(w, h) // TEXTURE_MAX_SIDE)
            if factor > 1:
                rgb = rgb.reduce(factor)
            return srgb_to_linear(np.asarray(rgb, np.float32) / 255.0)
    except TextureError:
        raise
    except Image.UnidentifiedImageError:
        raise TextureError("is not an image file Pillow reads (PNG, JPEG, ...)") from None
    except Exception as e:  # noqa: BLE001 - Pillow fails in many ways on a damaged file (OSError, SyntaxError, ...)
        raise TextureError(f"cannot be decoded ({type(e).__name__}: {str(e)[:100]})") from None


MODEL_CACHE_VAR = "SEQPLANES_MODEL_CACHE"


def model_cache_dir() -> Path | None:
    """Where :meth:`Catalog.persisted` keeps models: ``$SEQPLANES_MODEL_CACHE`` (``off``: nowhere), else
    ``~/.cache/seqplanes/models``."""
    env = os.environ.get(MODEL_CACHE_VAR, "").strip()
    if env.lower() == "off":
        return None
    return Path(env) if env else Path.home() / ".cache" / "seqplanes" / "models"


def source_version(*modules) -> str:
    """A short hash of the source files of ``modules``: what identifies the code behind a persisted value."""
    h = hashlib.sha1()
    for m in modules:
        h.update(Path(m.__file__).read_bytes())
    return h.hexdigest()[:16]



# --------------------------------------------------------------------------------------------------
# the model cache's files: no pickle
# --------------------------------------------------------------------------------------------------
# An entry is two files: ``<stem>.npz`` (the value's arrays, read with allow_pickle=False) and its index
# ``<stem>.json``: the format, the sha256 and size of the .npz, each array's dtype and shape and the value's structure
# as a JSON tree (None, bools, numbers, strings, lists, tuples, str-keyed dicts, numpy arrays and scalars, and
# dataclasses of seqplanes' own, by module and name). Reading one builds nothing but those: whoever can write to
# the folder can make a room look odd, never run code. The .pkl entries of earlier versions are never read.

CACHE_FORMAT = "seqplanes.model-cache/1"
_CACHE_MAX_BYTES = 1 << 30  # an entry larger than this is not ours (the largest models take a few MB)
_MISSING = object()  # read_cache_entry: no usable entry


def write_cache_entry(stem: Path, value) -> bool:
    """Store ``value`` as ``stem.npz`` + ``stem.json`` (each written to a temporary and renamed, the index last);
    False (logged at debug level) when the value holds a type the format cannot or the folder is not writable."""
    arrays: list[np.ndarray] = []
    try:
        tree = _encode(value, arrays)
    except TypeError as e:
        log.debug("model cache: %s kept in memory only (%s)", stem.name, e)
        return False
    buf = io.BytesIO()
    np.savez(buf, **{f"a{k}": a for k, a in enumerate(arrays)})
    data = buf.getvalue()
    index = {"format": CACHE_FORMAT, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data),
             "arrays": [[a.dtype.str, list(a.shape)] for a in arrays], "tree": tree}
    try:
        stem.parent.mkdir(parents=True, exist_ok=True)
        _replace_file(stem.with_suffix(".npz"), data)
        _replace_file(stem.with_suffix(".json"), json.dumps(index, allow_nan=False).encode())
    except OSError as e:
        log.debug("model cache %s not writable (%s): kept in memory", stem.parent, e)
        return False
    return True


def read_cache_entry(stem: Path):
    """The value :func:`write_cache_entry` stored at ``stem``, or ``_MISSING`` when there is none or it fails a
    check (format, size, sha256, dtypes and shapes, structure): the caller then makes it again."""
    try:
        index = json.loads(_read_limited(stem.with_suffix(".json"), 64 << 20))
        if not isinstance(index, dict) or index.get("format") != CACHE_FORMAT:
            raise ValueError(f"not a {CACHE_FORMAT} index")
        data = _read_limited(stem.with_suffix(".npz"), _CACHE_MAX_BYTES)
        if len(data) != index["bytes"] or hashlib.sha256(data).hexdigest() != index["sha256"]:
            raise ValueError("the arrays' file does not match its sha256")
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = [z[f"a{k}"] for k in range(len(index["arrays"]))]
        for a, (dtype, shape) in zip(arrays, index["arrays"], strict=True):
            if a.dtype.str != dtype or list(a.shape) != shape:
                raise ValueError(f"an array is {a.dtype.str} {list(a.shape)}, its index says {dtype} {shape}")
        return _decode(index["tree"], arrays)
    except FileNotFoundError:
        return _MISSING
    except Exception as e:  # noqa: BLE001 - whatever is wrong with an entry, it is made again (never trusted)
        log.debug("model cache entry %s unusable (%s: %s): made again", stem, type(e).__name__, e)
        return _MISSING


def _read_limited(path: Path, limit: int) -> bytes:
    with open(path, "rb") as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise ValueError(f"{path.name} is larger than {limit} bytes")
    return data


def _replace_file(path: Path, data: bytes) -> None:
    """``path`` holding ``data``, atomically: a concurrent reader sees the old file or the new, whole."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=path.suffix)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _encode(v, arrays: list[np.ndarray]):
    """``v`` as a JSON tree, its arrays appended to ``arrays`` (``TypeError`` for a type the format has not)."""
    if v is None or isinstance(v, bool | str):
        return v
    if isinstance(v, int | float) and not isinstance(v, np.generic):
        return v if isinstance(v, int) or np.isfinite(v) else {"float": repr(float(v))}
    if isinstance(v, np.ndarray | np.generic):
        a = np.asarray(v)
        if a.dtype.kind not in "biufc":
            raise TypeError(f"arrays of dtype {a.dtype} are not stored")
        arrays.append(a)
        return {"array": len(arrays) - 1, "scalar": isinstance(v, np.generic)}
    if isinstance(v, tuple | list):
        return {type(v).__name__: [_encode(x, arrays) for x in v]}
    if isinstance(v, dict) and all(isinstance(k, str) for k in v):
        return {"dict": {k: _encode(x, arrays) for k, x in v.items()}}
    if dataclasses.is_dataclass(v) and not isinstance(v, type) and type(v).__module__.startswith("seqplanes."):
        return {"dataclass": f"{type(v).__module__}:{type(v).__qualname__}",
                "fields": {f.name: _encode(getattr(v, f.name), arrays) for f in dataclasses.fields(v)}}
    raise TypeError(f"a {type(v).__name__} is not stored")


def _decode(t, arrays: list[np.ndarray]):
    """The value :func:`_encode` turned into ``t``; ``ValueError`` for anything it would not have written."""
    if t is None or isinstance(t, bool | int | float | str):
        return t
    if not isinstance(t, dict):
        raise ValueError(f"unexpected node {str(t)[:60]}")
    if "array" in t:
        a = arrays[int(t["array"])]
        return a[()] if t.get("scalar") else a
    if "dataclass" in t:
        cls = _cached_dataclass(t["dataclass"])
        return cls(**{str(k): _decode(x, arrays) for k, x in t["fields"].items()})
    (kind, body), = t.items()  # ValueError unless one item
    if kind == "float":
        return float(body)
    if kind in ("tuple", "list"):
        items = [_decode(x, arrays) for x in body]
        return tuple(items) if kind == "tuple" else items
    if kind == "dict":
        return {str(k): _decode(x, arrays) for k, x in body.items()}
    raise ValueError(f"unexpected node kind {kind!r}")


def _cached_dataclass(name: str) -> type:
    """The dataclass ``module:qualname`` of an already imported ``seqplanes`` module (nothing is imported)."""
    module, _, qualname = str(name).partition(":")
    cls = sys.modules.get(module) if module.startswith("seqplanes.") else None
    for part in qualname.split("."):
        cls = getattr(cls, part, None)
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ValueError(f"{name!r} is not a dataclass of seqplanes")
    return cls


# --------------------------------------------------------------------------------------------------
# finding catalogues
# --------------------------------------------------------------------------------------------------


def find_archives(folder: str | os.PathLike) -> list[Path]:
    """Catalogue archives under ``folder`` (at most five levels deep), sorted; ``folder`` may be an archive."""
    folder = Path(folder)
    if folder.is_file():
        cands = [folder]
    elif folder.is_dir():
        cands = sorted(p for depth in range(5) for p in folder.glob("/".join(["*"] * (depth + 1)))
                       if p.suffix.lower() in _ARCHIVE_SUFFIXES and p.is_file())
    else:
        return []
    out = []
    for p in cands:
        try:
            with zipfile.ZipFile(p) as z:
                if any(_CATALOG_NAME.search(n) for n in z.namelist()):
                    out.append(p)
        except (zipfile.BadZipFile, OSError):
            continue
    return out


def catalog_location(assets: str | os.PathLike | None = None) -> Path | None:
    """The folder (or archive) catalogues come from: ``assets`` if given, else ``$SEQPLANES_ASSETS``, else the
    first default location holding a catalogue; None when there is none (or ``SEQPLANES_ASSETS=none``)."""
    if assets is not None:
        return Path(assets)
    env = os.environ.get(ENV_VAR)
    if env:
        return None if env.strip().lower() == DISABLED else Path(env)
    for loc in default_locations():
        if find_archives(loc):
            return loc
    return None


@functools.lru_cache(maxsize=4)
def _load_cached(location: str) -> Catalog:
    return Catalog.load(location)


_warned: set[str] = set()
_found: dict[tuple, str] = {}


def find_catalog(assets: str | os.PathLike | None = None, required: bool = False) -> Catalog | None:
    """The catalogue of :func:`catalog_location` (loaded once per process), or None with one warning naming the
    fix when none is installed. ``required`` (an explicit ``assets`` folder) turns "none" into
    ``FileNotFoundError``."""
    key = (None if assets is None else str(assets), os.environ.get(ENV_VAR))
    found = _found.get(key)
    if found is not None:  # searched before in this process (searching opens every archive it finds)
        return _load_cached(found)
    loc = catalog_location(assets)
    if loc is not None and find_archives(loc):
        _found[key] = str(loc.resolve())
        return _load_cached(_found[key])
    if required or assets is not None:
        raise FileNotFoundError(f"no Sweet Home 3D catalogue (sweethome3d.jar, *.sh3f) under {loc}")
    reason = f"{ENV_VAR}={os.environ.get(ENV_VAR)}" if os.environ.get(ENV_VAR) else "none installed"
    if reason not in _warned:
        _warned.add(reason)
        if os.environ.get(ENV_VAR, "").strip().lower() != DISABLED:
            log.warning("no Sweet Home 3D furniture catalogue found (%s): synthetic rooms use the procedural "
                        "furniture and materials; run `make assets` (Debian's sweethome3d package, unpacked into "
                        "~/.cache/seqplanes/assets) or point --assets / %s at a folder holding sweethome3d.jar",
                        reason, ENV_VAR)
    return None


# --------------------------------------------------------------------------------------------------
# properties files
# --------------------------------------------------------------------------------------------------


_ESCAPES = {"t": "\t", "n": "\n", "r": "\r", "f": "\f"}


def _unescape(s: str) -> str:
    out, i = [], 0
    while i < len(s):
        c = s[i]
        if c == "\\" and i + 1 < len(s):
            n = s[i + 1]
            if n == "u" and i + 6 <= len(s):
                try:
                    out.append(chr(int(s[i + 2:i + 6], 16)))
                    i += 6
                    continue
                except ValueError:
                    pass
            out.append(_ESCAPES.get(n, n))
            i += 2
            continue
        out.append(c)
        i += 1
    return "".join(out)


def parse_properties(text: str) -> dict[str, str]:
    """A Java ``.properties`` text as a dict: ``key=value``, ``key: value`` or ``key value``; ``#`` / ``!``
    comments, backslash line continuations and escapes (``\\uXXXX``)."""
    lines = text.splitlines()
    out: dict[str, str] = {}
    i = 0
    while i < len(lines):
        line = lines[i].lstrip()
        i += 1
        if not line or line[0] in "#!":
            continue
        while line.endswith("\\") and not line.endswith("\\\\") and i < len(lines):
            line = line[:-1] + lines[i].lstrip()
            i += 1
        m = re.match(r"((?:\\.|[^=:\s\\])*)\s*[=:\s]?\s*(.*)$", line)
        if m:
            out[_unescape(m.group(1))] = _unescape(m.group(2).rstrip())
    return out


def _entry(path: str) -> str:
    """An archive entry from a catalogue path (``/com/...``, ``jar:file:...!/x/y.obj``, ``x/y.obj``)."""
    if "!/" in path:
        path = path.split("!/", 1)[1]
    return path.lstrip("/")


def _join(folder: str, name: str) -> str:
    parts = []
    for p in (folder + name.replace("\\", "/")).split("/"):
        if p == "..":
            if parts:
                parts.pop()
        elif p and p != ".":
            parts.append(p)
    return "/".join(parts)


def _float(props: dict, key: str, default: float | None = None) -> float | None:
    """A finite number of the properties, else ``default`` (``nan`` and ``inf`` are read as missing)."""
    try:
        v = float(props[key])
    except (KeyError, ValueError):
        return default
    return v if np.isfinite(v) else default


_SIZE_CM = (0.01, 1e5)  # usable sizes of a piece or a texture, centimetres (0.1 mm .. 1 km)


def _sizes_ok(*cm: float | None) -> bool:
    return all(v is not None and _SIZE_CM[0] <= v <= _SIZE_CM[1] for v in cm)


def _indices(props: dict, field_name: str) -> list[int]:
    return sorted(int(k.split("#", 1)[1]) for k in props if k.startswith(field_name + "#")
                  and k.split("#", 1)[1].isdigit())


def _color(text: str | None) -> tuple[float, float, float] | None:
    if not text or not re.fullmatch(r"#?[0-9a-fA-F]{6}", text.strip()):
        return None
    v = int(text.strip().lstrip("#"), 16)
    return ((v >> 16 & 255) / 255.0, (v >> 8 & 255) / 255.0, (v & 255) / 255.0)


def _pieces_of(props: dict, archive: str, names: dict[str, int]) -> list[CatalogPiece]:
    lic = props.get("license", "")
    out = []
    for i in _indices(props, "model"):
        g = lambda k, d=None: props.get(f"{k}#{i}", d)  # noqa: B023 - used inside this iteration only
        model = _entry(g("model", ""))
        w, d, h = (_float(props, f"{k}#{i}") for k in ("width", "depth", "height"))
        if model not in names or None in (w, d, h):
            continue
        if not _sizes_ok(w, d, h):
            log.warning("catalogue piece %s in %s has an unusable size %s x %s x %s cm: left out",
                        g("id", f"#{i}"), archive, w, d, h)
            continue
        rot = None
        if g("modelRotation"):
            try:
                vals = tuple(float(x) for x in g("modelRotation").split())
                rot = vals if len(vals) == 9 else None
            except ValueError:
                rot = None
        light = None
        if g("lightSourceX") is not None:
            lx, ly, lz = (_float(props, f"lightSource{a}#{i}", 0.0) / 100.0 for a in "XYZ")
            light = (lx, ly, lz)
        thick = _float(props, f"doorOrWindowWallThickness#{i}")
        out.append(CatalogPiece(
            id=g("id", f"{Path(archive).name}#{i}"), name=g("name", ""), category=g("category", ""),
            tags=tuple(t.strip().lower() for t in g("tags", "").split(",") if t.strip()),
            width=w / 100.0, depth=d / 100.0, height=h / 100.0,
            elevation=(_float(props, f"elevation#{i}", 0.0) or 0.0) / 100.0,
            door_or_window=g("doorOrWindow", "false").strip().lower() == "true",
            movable=g("movable", "true").strip().lower() == "true", model=model, archive=archive,
            model_rotation=rot, wall_thickness=None if thick is None else thick / 100.0,
            wall_distance=(_float(props, f"doorOrWindowWallDistance#{i}", 0.0) or 0.0) / 100.0,
            cut_out_shape=g("doorOrWindowCutOutShape"), light=light, light_rgb=_color(g("lightSourceColor")),
            staircase=g("staircaseCutOutShape") is not None, license=lic,
            model_size=int(names[model])))
    return out


def _textures_of(props: dict, archive: str, names: set[str]) -> list[CatalogTexture]:
    out = []
    for i in _indices(props, "image"):
        image = _entry(props.get(f"image#{i}", ""))
        w, h = _float(props, f"width#{i}"), _float(props, f"height#{i}")
        if image not in names or None in (w, h):
            continue
        if not _sizes_ok(w, h):
            log.warning("catalogue texture %s in %s has an unusable size %s x %s cm: left out",
                        props.get(f"id#{i}", f"#{i}"), archive, w, h)
            continue
        out.append(CatalogTexture(id=props.get(f"id#{i}", f"{Path(archive).name}#{i}"), name=props.get(f"name#{i}", ""),
                                  category=props.get(f"category#{i}", ""), image=image, archive=archive,
                                  width=w / 100.0, height=h / 100.0))
    return out


# --------------------------------------------------------------------------------------------------
# OBJ and MTL
# --------------------------------------------------------------------------------------------------


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def default_material_library(class_bytes: bytes) -> str:
    """The MTL text Sweet Home 3D's ``OBJLoader`` falls back on for ``usemtl`` names no ``mtllib`` defines (Java
    3D's default materials: white, flblonde, bone2, ...), read from the constant pool of its class file."""
    b = class_bytes
    if b[:4] != b"\xca\xfe\xba\xbe":
        return ""
    n = int.from_bytes(b[8:10], "big")
    i, k, texts = 10, 1, []
    sizes = {3: 4, 4: 4, 5: 8, 6: 8, 7: 2, 8: 2, 9: 4, 10: 4, 11: 4, 12: 4, 15: 3, 16: 2, 17: 4, 18: 4, 19: 2, 20: 2}
    while k < n and i < len(b):
        tag = b[i]
        if tag == 1:
            ln = int.from_bytes(b[i + 1:i + 3], "big")
            s = b[i + 3:i + 3 + ln].decode("utf-8", errors="replace")
            if "newmtl" in s:
                texts.append(s)
            i += 3 + ln
        elif tag in sizes:
            i += 1 + sizes[tag]
            k += 1 if tag in (5, 6) else 0  # longs and doubles take two slots
        else:  # an unknown tag: stop rather than misread
            break
        k += 1
    return "\n".join(texts)


def parse_mtl(text: str, folder: str = "", archive: str = "") -> dict[str, ObjMaterial]:
    """Materials of an MTL text by name (Kd as sRGB-encoded colour -> linear albedo; d / Tr; Ks; Ns; map_Kd)."""
    out: dict[str, ObjMaterial] = {}
    cur: dict | None = None

    def flush():
        if cur is not None:
            kd = np.clip(np.asarray(cur.get("Kd", (0.7, 0.7, 0.7)), np.float32), 0.0, 1.0)
            out[cur["name"]] = ObjMaterial(name=cur["name"], diffuse=srgb_to_linear(kd),
                                           opacity=float(cur.get("d", 1.0)),
                                           specular=float(np.mean(cur.get("Ks", (0.0, 0.0, 0.0)))),
                                           shininess=float(cur.get("Ns", 0.0)), texture=cur.get("map_Kd"))

    for line in text.splitlines():
        parts = line.strip().split()
        if not parts or parts[0].startswith("#"):
            continue
        key = parts[0]
        try:
            if key == "newmtl":
                flush()
                cur = {"name": " ".join(parts[1:])}
            elif cur is None:
                continue
            elif key in ("Kd", "Ks") and len(parts) >= 4:
                cur[key] = tuple(float(x) for x in parts[1:4])
            elif key == "d" and len(parts) >= 2:
                cur["d"] = float(parts[-1])
            elif key == "Tr" and len(parts) >= 2:
                cur["d"] = 1.0 - float(parts[-1])
            elif key == "Ns" and len(parts) >= 2:
                cur["Ns"] = float(parts[1])
            elif key == "map_Kd" and len(parts) >= 2:
                cur["map_Kd"] = _join(folder, parts[-1])
        except ValueError:
            continue
    flush()
    return out


def _fallback_material(name: str) -> ObjMaterial:
    """A material for a ``usemtl`` name defined nowhere: a light neutral tone derived from the name."""
    h = int(hashlib.sha1(name.encode()).hexdigest()[:6], 16)
    v = 0.35 + 0.4 * ((h & 255) / 255.0)
    return ObjMaterial(name=name, diffuse=srgb_to_linear(np.array([v, v * 0.97, v * 0.93], np.float32)))


def _numbers(rows: list[list[str]], n: int, dtype) -> np.ndarray:
    """Rows of number tokens as ``[len(rows), n]`` (short rows padded with 0)."""
    if not rows:
        return np.zeros((0, n), dtype)
    if all(len(r) == n for r in rows):
        return np.array(rows, dtype=np.float64).astype(dtype)
    return np.array([(list(r) + ["0"] * n)[:n] for r in rows], dtype=np.float64).astype(dtype)


def parse_obj(text: str, materials: dict[str, ObjMaterial]) -> PieceMesh:
    """An OBJ text as a :class:`PieceMesh` in the file's own frame (no fitting): polygons fan-triangulated,
    negative indices resolved, ``usemtl`` names looked up in ``materials`` (unknown ones get a neutral tone),
    ``g`` / ``o`` names kept per triangle. Raises ``ValueError`` on a file without faces."""
    V: list[list[str]] = []
    VT: list[list[str]] = []
    VN: list[list[str]] = []
    face_tokens: list[str] = []  # every face's corner tokens, flattened
    face_len: list[int] = []
    face_mat: list[int] = []
    face_grp: list[int] = []
    face_nv: list[tuple[int, int, int]] = []  # vertex counts when the face was read (for negative indices)
    mat_index: dict[str, int] = {}
    mats: list[ObjMaterial] = []
    grp_index: dict[str, int] = {"": 0}
    cur_mat, cur_grp = -1, 0
    for line in text.splitlines():
        if not line or line[0] == "#":
            continue
        parts = line.split()
        if not parts:
            continue
        key = parts[0]
        if key == "v":
            V.append(parts[1:4])
        elif key == "vt":
            VT.append(parts[1:3])
        elif key == "vn":
            VN.append(parts[1:4])
        elif key == "f":
            if len(parts) < 4:
                continue
            if cur_mat < 0:
                cur_mat = mat_index.setdefault("", len(mats))
                if cur_mat == len(mats):
                    mats.append(materials.get("white", _fallback_material("")))
            face_tokens.extend(parts[1:])
            face_len.append(len(parts) - 1)
            face_mat.append(cur_mat)
            face_grp.append(cur_grp)
            face_nv.append((len(V), len(VT), len(VN)))
        elif key == "usemtl":
            name = " ".join(parts[1:])
            if name not in mat_index:
                mat_index[name] = len(mats)
                mats.append(materials.get(name) or _fallback_material(name))
            cur_mat = mat_index[name]
        elif key in ("g", "o"):
            cur_grp = grp_index.setdefault(" ".join(parts[1:]), len(grp_index))
    if not face_len:
        raise ValueError("OBJ file has no faces")
    # corner indices [C, 3] (vertex, uv, normal), 0 = absent, negative = relative to the counts at that face
    if any("/" in t for t in face_tokens):
        split = [(t.split("/") + ["", ""])[:3] for t in face_tokens]
        idx = np.array([[int(a) if a else 0 for a in c] for c in split], np.int64)
    else:
        idx = np.zeros((len(face_tokens), 3), np.int64)
        idx[:, 0] = np.array(face_tokens, np.int64)
    flen = np.asarray(face_len, np.int64)
    counts = np.repeat(np.asarray(face_nv, np.int64), flen, axis=0)  # [C, 3]
    idx = np.where(idx > 0, idx - 1, np.where(idx < 0, counts + idx, -1))
    # fan triangulation: corners (0, k, k + 1) of each face, k = 1 .. n - 2
    starts = np.concatenate([[0], np.cumsum(flen)[:-1]])
    ntri = np.maximum(flen - 2, 0)
    face_of_tri = np.repeat(np.arange(len(flen)), ntri)
    k = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    c0 = starts[face_of_tri]
    corners = np.stack([c0, c0 + k, c0 + k + 1], axis=1)  # [T, 3] corner ids
    Va = _numbers(V, 3, np.float64)
    T = idx[corners, 0]
    ok = np.all((T >= 0) & (T < len(Va)), axis=1)
    T, corners, face_of_tri = T[ok], corners[ok], face_of_tri[ok]
    VNa = _numbers(VN, 3, np.float32)
    vn = idx[corners, 2]
    normals = np.full((len(T), 3, 3), np.nan, np.float32)
    good = (vn >= 0) & (vn < len(VNa))
    normals[good] = VNa[vn[good]]
    corner_uv = None
    if VT:
        VTa = _numbers(VT, 2, np.float32)
        uv = idx[corners, 1]
        corner_uv = np.full((len(T), 3, 2), np.nan, np.float32)
        g = (uv >= 0) & (uv < len(VTa))
        corner_uv[g] = VTa[uv[g]]
    groups = tuple(sorted(grp_index, key=grp_index.get))
    return PieceMesh(vertices=Va, triangles=T, tri_material=np.asarray(face_mat, np.int64)[face_of_tri],
                     tri_group=np.asarray(face_grp, np.int64)[face_of_tri], corner_normals=normals,
                     corner_uv=corner_uv, materials=tuple(mats), groups=groups)


# Sweet Home 3D model frame (x, y up, z front) -> ours (x, y front, z up), turned half a turn about the vertical
# so the front is +y: ours = (-x, z, y). A proper rotation (det +1), so windings and handedness are kept.
_SH3D_TO_OURS = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


def fit_to_box(mesh: PieceMesh, piece: CatalogPiece) -> PieceMesh:
    """Rotate the file's frame into ours (after the catalogue's ``modelRotation``) and scale its bounding box to the
    catalogue's width x depth x height, centred in x and y, bottom at z = 0 (as Sweet Home 3D does)."""
    X = mesh.vertices
    R = _SH3D_TO_OURS.copy()
    if piece.model_rotation is not None:
        R = R @ np.asarray(piece.model_rotation, np.float64).reshape(3, 3)
    X = X @ R.T
    used = np.unique(mesh.triangles)
    lo, hi = X[used].min(axis=0), X[used].max(axis=0)
    size = np.maximum(hi - lo, 1e-9)
    target = np.array([piece.width, piece.depth, piece.height])
    scale = target / size
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    Y = (X - centre) * scale
    # normals transform with the inverse transpose of the (rotation, then scale) map
    N = mesh.corner_normals.reshape(-1, 3).astype(np.float64) @ R.T / scale
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    return PieceMesh(vertices=Y, triangles=mesh.triangles, tri_material=mesh.tri_material, tri_group=mesh.tri_group,
                     corner_normals=N.reshape(mesh.corner_normals.shape).astype(np.float32), corner_uv=mesh.corner_uv,
                     materials=mesh.materials, groups=mesh.groups)
