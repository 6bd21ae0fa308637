"""The one reader and writer of predictions files (``.npz``, ``seqplanes.predictions/1``, docs/formats.md).

A predictions file holds a :class:`~seqplanes.types.SequencePredictions`: what ``pipeline.predict`` made of a
sequence (per-frame summaries and planes, verified pair predictions, keypoint plane hits), so ``pipeline.fuse``
(``seqplanes fuse FILE.npz``) can re-run fusion without the network or the images. Plain numpy arrays only (read with
``allow_pickle=False``); ragged per-frame / per-pair arrays are concatenated with a length per item; strings and
options go into one JSON string, ``meta``; mask outlines are stored as WKB bytes (exact coordinates).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import shapely
from shapely.errors import ShapelyError
from shapely.geometry import MultiPolygon, Polygon

from seqplanes import validate
from seqplanes.errors import InputError
from seqplanes.io.atomic import atomic_path
from seqplanes.io.paths import refuse_special_file
from seqplanes.types import (
    FramePlanes,
    FrameSummary,
    MatchedPixels,
    PairPrediction,
    PlaneHits,
    PoseEvidence,
    SequencePredictions,
)

FORMAT = "seqplanes.predictions/1"
_EV_INT = ("num_matches", "inliers_keypoints", "inliers_network", "scale_points")
_EV_FLOAT = ("parallax_px", "scale_m")
_EV_STR = ("source", "reason", "scale_source")
_PLANE_ARRAYS = ("normals", "offsets", "scores", "query_index", "areas")


def _concat(arrays: Sequence[np.ndarray], shape: tuple[int, ...], dtype) -> np.ndarray:
    arrays = [np.asarray(a) for a in arrays]
    if not arrays:
        return np.zeros((0, *shape), dtype)
    return np.concatenate([a.reshape(-1, *shape) for a in arrays])


def _split(array: np.ndarray, lengths: np.ndarray) -> list[np.ndarray]:
    lengths = np.asarray(lengths, np.int64)
    if (lengths < 0).any():
        raise ValueError("negative lengths")
    ends = np.cumsum(lengths)
    if len(ends) and ends[-1] != len(array):
        raise ValueError(f"lengths add up to {ends[-1]}, the array holds {len(array)}")
    return np.split(array, ends[:-1]) if len(lengths) else []


def _summary_arrays(summaries: Sequence[FrameSummary]) -> dict[str, np.ndarray]:
    wkb = [shapely.to_wkb(g) for s in summaries for g in s.outlines]
    return {
        "summary_K": _concat([s.K for s in summaries], (3, 3), np.float64),
        "summary_size": np.array([(s.width, s.height) for s in summaries], np.int64).reshape(-1, 2),
        "summary_planes": np.array([s.num_planes for s in summaries], np.int64),
        "summary_normals": _concat([s.normals for s in summaries], (3,), np.float64),
        "summary_offsets": _concat([s.offsets for s in summaries], (), np.float64),
        "summary_weights": _concat([s.weights for s in summaries], (), np.float64),
        "summary_areas": _concat([s.areas for s in summaries], (), np.int64),
        "summary_colors": _concat([s.colors for s in summaries], (3,), np.float64),
        "outline_wkb": np.frombuffer(b"".join(wkb), np.uint8),
        "outline_bytes": np.array([len(b) for b in wkb], np.int64),
    }


def _planes_arrays(planes: Sequence[FramePlanes]) -> dict[str, np.ndarray]:
    out = {
        "planes_count": np.array([p.num_planes for p in planes], np.int64),
        "planes_shape": np.array([p.segmentation.shape for p in planes], np.int64).reshape(-1, 2),
        "planes_K": _concat([p.K for p in planes], (3, 3), np.float64),
        "planes_segmentation": _concat([p.segmentation for p in planes], (), np.int32),
        "planes_depth": _concat([p.depth for p in planes], (), np.float32),
    }
    for name in _PLANE_ARRAYS:
        out[f"planes_{name}"] = _concat([getattr(p, name) for p in planes], (3,) if name == "normals" else (),
                                        np.float64)
    return out


def _pair_arrays(pairs: Sequence[PairPrediction], hits: dict) -> tuple[dict[str, np.ndarray], list]:
    evidence = [p.evidence for p in pairs]
    inliers = [e.inliers if e is not None and e.inliers is not None else None for e in evidence]
    pair_hits = [hits.get((p.a, p.b)) for p in pairs]
    arrays = {
        "pair_ab": np.array([(p.a, p.b) for p in pairs], np.int64).reshape(-1, 2),
        "pair_pose": _concat([p.cam_a_from_cam_b for p in pairs], (4, 4), np.float64),
        "pair_match_count": np.array([len(np.asarray(p.matches).reshape(-1, 2)) for p in pairs], np.int64),
        "pair_matches": _concat([p.matches for p in pairs], (2,), np.int64),
        "pair_scores": _concat([p.match_scores for p in pairs], (), np.float64),
        "evidence_int": np.array([[getattr(e, k) if e else 0 for k in _EV_INT] for e in evidence],
                                 np.int64).reshape(-1, len(_EV_INT)),
        "evidence_float": np.array([[getattr(e, k) if e else np.nan for k in _EV_FLOAT] for e in evidence],
                                   np.float64).reshape(-1, len(_EV_FLOAT)),
        "inlier_count": np.array([-1 if m is None else len(m) for m in inliers], np.int64),
        "inliers_a": _concat([m.xy_a for m in inliers if m is not None], (2,), np.float64),
        "inliers_b": _concat([m.xy_b for m in inliers if m is not None], (2,), np.float64),
        "hit_pairs": np.array([h is not None for h in pair_hits], bool),
        "hit_k_a": _concat([h.k_a for h in pair_hits if h is not None], (), np.int64),
        "hit_k_b": _concat([h.k_b for h in pair_hits if h is not None], (), np.int64),
    }
    for p, h, m in zip(pairs, pair_hits, inliers):
        if h is not None and (m is None or len(h.k_a) != len(m)):
            raise ValueError(f"the plane hits of pair ({p.a}, {p.b}) are not its evidence's inliers")
    strings = [None if e is None else {k: getattr(e, k) for k in _EV_STR} for e in evidence]
    return arrays, strings


def write_predictions(predictions: SequencePredictions, path: str | Path) -> Path:
    """Write ``predictions`` to ``path`` (``.npz``, compressed) atomically; returns the path."""
    p = predictions
    pair_arrays, evidence = _pair_arrays(p.pairs, p.hits)
    track_arrays, track_evidence = _pair_arrays(p.track_pairs, {})
    meta = {"format": FORMAT, "names": list(p.names), "width": int(p.width), "height": int(p.height),
            "intrinsics_source": p.intrinsics_source, "predictor": p.predictor, "verified": bool(p.verified),
            "options": p.options, "timings": {k: float(v) for k, v in p.timings.items()}, "evidence": evidence,
            "track_evidence": track_evidence}
    arrays = {"meta": np.array(json.dumps(meta)), "K": np.asarray(p.K, np.float64),
              **_summary_arrays(p.summaries), **pair_arrays, **{f"track_{k}": v for k, v in track_arrays.items()}}
    if p.frame_planes:
        arrays |= _planes_arrays(p.frame_planes)
    if p.gt_world_from_cam is not None:
        arrays["gt_world_from_cam"] = np.asarray(p.gt_world_from_cam, np.float64)
    path = Path(path)
    with atomic_path(path, "predictions file") as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def _summaries(z, n: int) -> tuple[FrameSummary, ...]:
    counts = z["summary_planes"]
    if len(counts) != n or (counts < 0).any():
        raise ValueError(f"{len(counts)} frame summaries for {n} frames")
    geoms = shapely.from_wkb([bytes(b) for b in _split(z["outline_wkb"], z["outline_bytes"])])
    per_frame = [_split(z[f"summary_{k}"], counts) for k in ("normals", "offsets", "weights", "areas", "colors")]
    outlines = _split(np.asarray(geoms, dtype=object), counts)
    return tuple(
        FrameSummary(K=K, width=int(w), height=int(h), normals=nn, offsets=d, weights=wt, outlines=tuple(o),
                     colors=c, areas=a)
        for K, (w, h), nn, d, wt, a, c, o in zip(z["summary_K"], z["summary_size"], *per_frame, outlines, strict=True)
    )


def _frame_planes(z) -> tuple[FramePlanes, ...]:
    if "planes_count" not in z:
        return ()
    counts, shapes = z["planes_count"], z["planes_shape"]
    if (shapes < 1).any() or (shapes > 65536).any():
        raise ValueError("planes_shape holds image sizes outside 1..65536")
    pixels = np.prod(shapes, axis=1) if len(shapes) else np.zeros(0, np.int64)
    seg, depth = _split(z["planes_segmentation"], pixels), _split(z["planes_depth"], pixels)
    per = {k: _split(z[f"planes_{k}"], counts) for k in _PLANE_ARRAYS}
    return tuple(
        FramePlanes(segmentation=seg[i].reshape(shapes[i]), depth=depth[i].reshape(shapes[i]), K=z["planes_K"][i],
                    **{k: per[k][i] for k in _PLANE_ARRAYS})
        for i in range(len(counts))
    )


def _pairs(z, evidence: list) -> tuple[tuple[PairPrediction, ...], dict]:
    ab = z["pair_ab"]
    matches = _split(z["pair_matches"], z["pair_match_count"])
    scores = _split(z["pair_scores"], z["pair_match_count"])
    counts = z["inlier_count"]
    with_inliers = np.maximum(counts, 0)
    xy_a, xy_b = _split(z["inliers_a"], with_inliers), _split(z["inliers_b"], with_inliers)
    hit_counts = np.where(z["hit_pairs"], with_inliers, 0)
    k_a, k_b = _split(z["hit_k_a"], hit_counts), _split(z["hit_k_b"], hit_counts)
    if len(evidence) != len(ab):
        raise ValueError(f"{len(evidence)} evidence entries for {len(ab)} pairs")
    pairs, hits = [], {}
    for i, (a, b) in enumerate(ab.tolist()):
        ev = None
        if evidence[i] is not None:
            inl = MatchedPixels(xy_a[i], xy_b[i]) if counts[i] >= 0 else None
            ev = PoseEvidence(**{k: str(evidence[i][k]) for k in _EV_STR},
                              **dict(zip(_EV_INT, (int(v) for v in z["evidence_int"][i]))),
                              **dict(zip(_EV_FLOAT, (float(v) for v in z["evidence_float"][i]))), inliers=inl)
            if z["hit_pairs"][i]:
                if inl is None:
                    raise ValueError(f"pair ({a}, {b}) has plane hits but no inliers")
                hits[(a, b)] = PlaneHits(a, b, inl, k_a[i], k_b[i])
        pairs.append(PairPrediction(a=a, b=b, cam_a_from_cam_b=z["pair_pose"][i], matches=matches[i],
                                    match_scores=scores[i], evidence=ev))
    return tuple(pairs), hits


# --------------------------------------------------------------------------------------------------
# reader: the archive (sizes from the zip directory, members one by one), then every value validated
# --------------------------------------------------------------------------------------------------

_HINT = "give a .npz written by seqplanes reconstruct --save-predictions"
_AGAIN = "write it again with seqplanes reconstruct --save-predictions"
# Unpacked, a predictions file may be at most this many times its size on disk (or _MIN_UNPACKED_LIMIT): ours
# unpack to about twice their size (3 synthetic frames with kept planes: 98 kB in 44 kB; the segmentations compress
# ~40x, their depth and the summaries 1-5x); deflate reaches ~1000x on a zip bomb. Checked from the zip directory
# before anything is decompressed; a member never unpacks beyond what the directory says (zipfile stops there and
# checks the CRC), so memory follows the file, not the bomb.
MAX_UNPACKED_RATIO = 100
_MIN_UNPACKED_LIMIT = 256_000_000
# The metadata JSON nests 3 levels deep (meta -> options -> verify); this leaves room for new options.
MAX_META_DEPTH = 32
# A translation, plane offset or coordinate beyond this (a million km) is no scene we fuse: such values overflow
# to inf and NaN in fusion's products and squares (issue 28: a pair translation of 1e308).
MAX_METRES = 1e9
_MEMBER = re.compile(r"[A-Za-z0-9_]{1,64}\.npy")
_JSON_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)

# what each array must be: dtype it is read as (values must cast to it safely) and shape; "n" = frames, "m" = pairs,
# None = any length (the per-item counts are checked where the array is split)
_SCHEMA = {
    "K": (np.float64, (3, 3)),
    "summary_K": (np.float64, ("n", 3, 3)), "summary_size": (np.int64, ("n", 2)), "summary_planes": (np.int64, ("n",)),
    "summary_normals": (np.float64, (None, 3)), "summary_offsets": (np.float64, (None,)),
    "summary_weights": (np.float64, (None,)), "summary_areas": (np.int64, (None,)),
    "summary_colors": (np.float64, (None, 3)), "outline_wkb": (np.uint8, (None,)), "outline_bytes": (np.int64, (None,)),
    "pair_ab": (np.int64, ("m", 2)), "pair_pose": (np.float64, ("m", 4, 4)), "pair_match_count": (np.int64, ("m",)),
    "pair_matches": (np.int64, (None, 2)), "pair_scores": (np.float64, (None,)),
    "evidence_int": (np.int64, ("m", len(_EV_INT))), "evidence_float": (np.float64, ("m", len(_EV_FLOAT))),
    "inlier_count": (np.int64, ("m",)), "inliers_a": (np.float64, (None, 2)), "inliers_b": (np.float64, (None, 2)),
    "hit_pairs": (np.bool_, ("m",)), "hit_k_a": (np.int64, (None,)), "hit_k_b": (np.int64, (None,)),
}
_OPTIONAL = {
    "gt_world_from_cam": (np.float64, ("n", 4, 4)),
    "planes_count": (np.int64, ("n",)), "planes_shape": (np.int64, ("n", 2)), "planes_K": (np.float64, ("n", 3, 3)),
    "planes_segmentation": (np.int32, (None,)), "planes_depth": (np.float32, (None,)),
    "planes_normals": (np.float64, (None, 3)), "planes_offsets": (np.float64, (None,)),
    "planes_scores": (np.float64, (None,)), "planes_query_index": (np.int64, (None,)),
    "planes_areas": (np.int64, (None,)),
}


def _refused(path: Path, problem: str, fix: str = _HINT) -> InputError:
    return InputError(f"predictions file {path}: {problem}; {fix}")


def _directory(zf: zipfile.ZipFile, path: Path) -> dict[str, zipfile.ZipInfo]:
    """The members by array name: each a ``NAME.npy`` once, all together within the unpacked-size limit."""
    members: dict[str, zipfile.ZipInfo] = {}
    for info in zf.infolist():
        if not _MEMBER.fullmatch(info.filename):
            raise _refused(path, f"the member {info.filename!r} is not a .npy array (a predictions file holds only "
                                 "NAME.npy members)")
        if info.filename[:-4] in members:
            raise _refused(path, f"the member {info.filename!r} appears twice")
        members[info.filename[:-4]] = info
    unpacked = sum(i.file_size for i in members.values())
    limit = max(_MIN_UNPACKED_LIMIT, MAX_UNPACKED_RATIO * path.stat().st_size)
    if unpacked > limit:
        raise _refused(path, f"its members unpack to {unpacked / 1e6:.0f} MB, above the limit of {limit / 1e6:.0f} MB "
                             f"({MAX_UNPACKED_RATIO} times its size on disk, at least {_MIN_UNPACKED_LIMIT / 1e6:.0f} "
                             "MB): a zip bomb, or not ours")
    return members


def _unpack(zf: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path) -> bytearray:
    """The bytes of one member (never more than the directory declared: zipfile stops there and checks the CRC)."""
    buf = bytearray(info.file_size)
    try:
        with zf.open(info) as f:
            got = f.readinto(buf)
            if got != info.file_size or f.read(1):
                raise zipfile.BadZipFile(f"{got} bytes, the directory says {info.file_size}")
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, RuntimeError, NotImplementedError) as e:
        raise _refused(path, f"the member {info.filename!r} is corrupt ({e})", _AGAIN) from None
    return buf


def _parse_npy(buf: bytearray, name: str, path: Path) -> np.ndarray:
    """A member's bytes as an array: the .npy header checked against the bytes that follow it before any array
    is made, so no header claims more memory than the member holds; object arrays (pickles) refused."""
    head = io.BytesIO(buf)
    try:
        version = np.lib.format.read_magic(head)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"npy format version {version}")
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(head)
    except (ValueError, SyntaxError, TypeError) as e:
        raise _refused(path, f"the member {name!r} is not a plain .npy array ({e})", _AGAIN) from None
    if dtype.hasobject:
        raise _refused(path, f"the member {name!r} holds pickled Python objects, which are never loaded")
    count, data = math.prod(shape), len(buf) - head.tell()
    if count * dtype.itemsize != data:
        raise _refused(path, f"the member {name!r} is corrupt (its header says {shape} {dtype}, it holds {data} "
                             "bytes of data)", _AGAIN)
    return np.frombuffer(buf, dtype, count, offset=head.tell()).reshape(shape, order="F" if fortran else "C")


def _meta(array: np.ndarray | None, path: Path) -> dict:
    """The metadata object, or ``InputError`` (no metadata, another format or version, too deep, not JSON)."""
    meta = None
    if array is not None and array.dtype.kind == "U" and array.ndim == 0:
        text = str(array[()])
        if _json_depth(text) > MAX_META_DEPTH:
            raise _refused(path, f"its metadata nests deeper than {MAX_META_DEPTH} levels")
        try:
            meta = json.loads(text)
        except ValueError as e:
            raise _refused(path, f"its metadata is not valid JSON ({e})", _AGAIN) from None
    found = meta.get("format") if isinstance(meta, dict) else None
    if found != FORMAT:
        what = f"format {found!r}" if isinstance(found, str) else "no seqplanes predictions format"
        raise InputError(f"{path} has {what}, this version reads {FORMAT!r}; {_HINT}")
    return meta


def _json_depth(text: str) -> int:
    """How deep ``text`` nests brackets outside its strings (linear; json.loads recurses per level)."""
    codes = np.frombuffer(_JSON_STRING.sub("", text).encode("utf-8", "surrogatepass"), np.uint8)
    step = (codes == ord("[")).astype(np.int64) + (codes == ord("{")) - (codes == ord("]")) - (codes == ord("}"))
    return int(np.cumsum(step).max(initial=0))


def _typed(arrays: dict[str, np.ndarray], n: int, path: Path) -> dict[str, np.ndarray]:
    """Every array of the schema, cast to its dtype, with its shape checked (``n`` frames, ``m`` pairs)."""
    missing = sorted(set(_SCHEMA) - set(arrays))
    if missing:
        raise _refused(path, f"it is damaged or inconsistent (the arrays {', '.join(missing)} are missing)", _AGAIN)
    if ("planes_count" in arrays) != all(k in arrays for k in _OPTIONAL if k.startswith("planes_")):
        raise _refused(path, "it holds some of the planes_* arrays but not all")
    sizes = {"n": n, "m": len(arrays["pair_ab"]) if arrays["pair_ab"].ndim else -1}
    out = {}
    for key, (dtype, shape) in (_SCHEMA | _OPTIONAL).items():
        if key not in arrays:
            continue
        a = arrays[key]
        want = tuple(sizes.get(s, s) for s in shape)
        if a.ndim != len(want) or any(w is not None and w != s for w, s in zip(want, a.shape)):
            expected = ", ".join("any" if w is None else str(w) for w in want)
            raise _refused(path, f"the array {key} has shape {a.shape}, expected ({expected}) for {n} frames", _AGAIN)
        if not np.can_cast(a.dtype, dtype, "safe"):
            raise _refused(path, f"the array {key} is {a.dtype}, expected {np.dtype(dtype)}")
        out[key] = a.astype(dtype, copy=False)
    return out


_PAIR_KEYS = ("pair_ab", "pair_pose", "pair_match_count", "pair_matches", "pair_scores", "evidence_int",
              "evidence_float", "inlier_count", "inliers_a", "inliers_b", "hit_pairs", "hit_k_a", "hit_k_b")


def _track_pairs(raw: dict[str, np.ndarray], meta: dict, n: int, path: Path) -> tuple:
    """The bundle adjustment's track pairs (``track_`` + the pair arrays, ``meta["track_evidence"]``; files written
    before them have none), typed and shaped as the pairs are."""
    if "track_evidence" not in meta:
        return ()
    if not isinstance(meta["track_evidence"], list):
        raise _refused(path, "the metadata's track_evidence must be a list")
    sub = {k: raw.get(f"track_{k}") for k in _PAIR_KEYS}
    missing = [f"track_{k}" for k, v in sub.items() if v is None]
    if missing:
        raise _refused(path, f"it is damaged or inconsistent (the arrays {', '.join(missing)} are missing)", _AGAIN)
    m = len(sub["pair_ab"]) if sub["pair_ab"].ndim else -1
    typed = {}
    for key in _PAIR_KEYS:
        dtype, shape = _SCHEMA[key]
        a = sub[key]
        want = tuple({"m": m, "n": n}.get(d, d) for d in shape)
        if a.ndim != len(want) or any(w is not None and w != d for w, d in zip(want, a.shape)):
            raise _refused(path, f"the array track_{key} has shape {a.shape}", _AGAIN)
        if not np.can_cast(a.dtype, dtype, "safe"):
            raise _refused(path, f"the array track_{key} is {a.dtype}, expected {np.dtype(dtype)}")
        typed[key] = a.astype(dtype, copy=False)
    return _pairs(typed, list(meta["track_evidence"]))[0]


def _read_arrays(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """``(metadata, arrays)`` of the archive, the metadata's format checked first."""
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
    except PermissionError:
        raise InputError(f"predictions file {path} cannot be read (permission denied); {_HINT}") from None
    except OSError as e:
        raise InputError(f"predictions file {path} cannot be read ({e.strerror}); {_HINT}") from None
    if magic == b"\x93NUMPY":
        raise InputError(f"{path} is a single .npy array, not a predictions file; {_HINT}")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        raise InputError(f"{path} is not a predictions file (not an .npz archive); {_HINT}") from None
    with zf:
        members = _directory(zf, path)
        meta = None
        if "meta" in members:
            buf = _unpack(zf, members["meta"], path)  # corrupt: refused as such
            with contextlib.suppress(InputError):  # a pickled or foreign array: no metadata of ours
                meta = _parse_npy(buf, "meta.npy", path)
        meta = _meta(meta, path)
        known = (_SCHEMA.keys() | _OPTIONAL.keys() | {f"track_{k}" for k in _PAIR_KEYS}) & members.keys()
        # (newer optional arrays are left alone)
        return meta, {k: _parse_npy(_unpack(zf, members[k], path), members[k].filename, path)
                      for k in sorted(known)}


def _check_meta(meta: dict, path: Path) -> None:
    """The metadata's fields: types, unique non-empty frame names, an image size within the limits."""
    where = f"predictions file {path}"

    def need(key, kind, what):
        if key not in meta:
            raise _refused(path, f"the metadata has no {key!r}")
        if isinstance(meta[key], bool) is not (kind is bool) or not isinstance(meta[key], kind):
            raise _refused(path, f"the metadata's {key!r} must be {what}, got {type(meta[key]).__name__}")
        return meta[key]

    names = need("names", list, "a list of frame names")
    if not names:
        raise _refused(path, "it holds no frames")
    first: dict[str, int] = {}
    for i, name in enumerate(names):
        if not isinstance(name, str) or not name:
            raise _refused(path, f"frame {i}'s name must be a non-empty string, got {name!r}")
        if first.setdefault(name, i) != i:
            raise _refused(path, f"frame {i}'s name {name!r} repeats frame {first[name]}; frame names must be unique")
    validate.image_size(meta.get("width"), meta.get("height"), f"{where} (width, height)")
    for key in ("intrinsics_source", "predictor"):
        need(key, str, "a string")
    need("verified", bool, "true or false")
    extra = need("options", dict, "an object").get("extra_pairs", [])
    if not isinstance(extra, list) or any(isinstance(k, bool) or not isinstance(k, int) or k < 2 for k in extra):
        raise _refused(path, f"the metadata's options.extra_pairs must be frame offsets >= 2, got {extra!r}")
    for key, value in need("timings", dict, "an object").items():
        validate.number(value, f"{where}: the timing {key!r}", low=0)
    for i, e in enumerate(need("evidence", list, "a list")):
        if e is not None and not (isinstance(e, dict) and all(isinstance(e.get(k), str) for k in _EV_STR)):
            raise _refused(path, f"the evidence of pair {i} must be null or an object with the strings "
                                 f"{', '.join(_EV_STR)}")


def _finite(path: Path, what: str, a, low: float | None = None, high: float | None = None) -> None:
    """``InputError`` unless every value of ``a`` is finite and within ``[low, high]``."""
    a = np.asarray(a, np.float64)
    if not np.isfinite(a).all():
        raise _refused(path, f"{what} has non-finite values (NaN or inf)", _AGAIN)
    if (low is not None and (a < low).any()) or (high is not None and (a > high).any()):
        raise _refused(path, f"{what} has values outside [{low:g}, {high:g}]" if low is not None and high is not None
                       else f"{what} has values {'below' if low is not None else 'above'} "
                            f"{low if low is not None else high:g}", _AGAIN)


def _unit(path: Path, what: str, normals: np.ndarray) -> None:
    _finite(path, what, normals)
    with np.errstate(over="ignore"):  # 1e308 squared is inf: not a unit vector either
        norms = np.linalg.norm(normals, axis=1)
    if len(normals) and np.abs(norms - 1.0).max() > 1e-3:
        raise _refused(path, f"{what} are not unit vectors (a zero or scaled normal)", _AGAIN)


def _pose(path: Path, what: str, T: np.ndarray) -> None:
    validate.rigid_pose(T, f"predictions file {path}", what)
    _finite(path, f"{what}'s translation", T[:3, 3], -MAX_METRES, MAX_METRES)


def _check_frames(p: SequencePredictions, path: Path) -> None:
    where = f"predictions file {path}"
    validate.intrinsics_for_image(validate.intrinsics(p.K, f"{where}: K"), p.width, p.height, f"{where}: K")
    if p.gt_world_from_cam is not None:
        for i, T in enumerate(p.gt_world_from_cam):
            if not np.isnan(T).all():  # a frame without ground truth
                _pose(path, f"frame {i}'s gt_world_from_cam", T)
    for i, s in enumerate(p.summaries):
        tag = f"frame {i}'s"
        validate.image_size(s.width, s.height, f"{where}: {tag} summary")
        validate.intrinsics(s.K, f"{where}: {tag} summary")
        _unit(path, f"{tag} plane normals", s.normals)
        _finite(path, f"{tag} plane offsets", s.offsets, -MAX_METRES, MAX_METRES)
        _finite(path, f"{tag} plane weights", s.weights, 0.0)
        _finite(path, f"{tag} plane areas", s.areas, 0.0)
        _finite(path, f"{tag} plane colours", s.colors, 0.0, 255.0)
        for k, outline in enumerate(s.outlines):
            if not isinstance(outline, Polygon | MultiPolygon):
                raise _refused(path, f"{tag} outline {k} is a {outline.geom_type}, not a polygon", _AGAIN)
            _finite(path, f"{tag} outline {k}", shapely.get_coordinates(outline), -MAX_METRES, MAX_METRES)
    for i, f in enumerate(p.frame_planes):
        tag = f"frame {i}'s kept planes"
        validate.image_size(f.segmentation.shape[1], f.segmentation.shape[0], f"{where}: {tag}")
        validate.intrinsics(f.K, f"{where}: {tag}")
        if f.segmentation.size and (f.segmentation.min() < -1 or f.segmentation.max() >= f.num_planes):
            raise _refused(path, f"{tag} segmentation names planes outside -1..{f.num_planes - 1}", _AGAIN)
        _unit(path, f"{tag} normals", f.normals)
        _finite(path, f"{tag} offsets", f.offsets, -MAX_METRES, MAX_METRES)
        _finite(path, f"{tag} depth", f.depth, -MAX_METRES, MAX_METRES)
        _finite(path, f"{tag} scores", f.scores, 0.0, 1.0)


def _check_pairs(p: SequencePredictions, path: Path) -> None:
    n, planes = p.num_frames, [s.num_planes for s in p.summaries]
    last = (-1, -1)
    for pair in p.pairs:
        tag = f"pair ({pair.a}, {pair.b})"
        if not (0 <= pair.a < pair.b < n):
            raise _refused(path, f"{tag} does not name two frames of {n} in order", _AGAIN)
        if (pair.a, pair.b) <= last:
            raise _refused(path, f"{tag} repeats or is out of order (pairs are sorted by (a, b), each once)", _AGAIN)
        last = (pair.a, pair.b)
        _pose(path, f"{tag}'s cam_a_from_cam_b", pair.cam_a_from_cam_b)
        m = np.asarray(pair.matches)
        if len(m) and (m.min() < 0 or m[:, 0].max() >= planes[pair.a] or m[:, 1].max() >= planes[pair.b]):
            raise _refused(path, f"{tag} matches planes its frames do not have", _AGAIN)
        _finite(path, f"{tag}'s match scores", pair.match_scores, 0.0, 1.0)
        e = pair.evidence
        if e is not None:
            _finite(path, f"{tag}'s evidence counts", [getattr(e, k) for k in _EV_INT], 0.0)
            floats = np.array([getattr(e, k) for k in _EV_FLOAT])
            _finite(path, f"{tag}'s evidence", floats[~np.isnan(floats)], 0.0)  # NaN: not measured
            if e.inliers is not None:
                _finite(path, f"{tag}'s inliers", [e.inliers.xy_a, e.inliers.xy_b], -MAX_METRES, MAX_METRES)
    for pair in p.track_pairs:
        if not (0 <= pair.a < pair.b < n):
            raise _refused(path, f"track pair ({pair.a}, {pair.b}) does not name two frames of {n} in order", _AGAIN)
        _pose(path, f"track pair ({pair.a}, {pair.b})'s pose", pair.cam_a_from_cam_b)
        e = pair.evidence
        if e is not None and e.inliers is not None:
            _finite(path, f"track pair ({pair.a}, {pair.b})'s inliers", [e.inliers.xy_a, e.inliers.xy_b], -MAX_METRES,
                    MAX_METRES)
    for (a, b), h in p.hits.items():
        if (h.k_a < -1).any() or (h.k_b < -1).any() or (h.k_a >= planes[a]).any() or (h.k_b >= planes[b]).any():
            raise _refused(path, f"the plane hits of pair ({a}, {b}) name planes its frames do not have", _AGAIN)
    if p.frame_planes and len(p.frame_planes) != n:
        raise _refused(path, f"{len(p.frame_planes)} frames of kept planes for {n} frames", _AGAIN)


def read_predictions(path: str | Path) -> SequencePredictions:
    """Read a predictions file written by :func:`write_predictions`, validating all of it (docs/formats.md, "Saved
    predictions"): ``InputError`` naming the file and the problem when it is missing, not an npz, another format or
    version, larger unpacked than :data:`MAX_UNPACKED_RATIO` allows, corrupt, or inconsistent or out of range."""
    path = Path(path)
    refuse_special_file(path, "predictions file")
    if not path.exists():
        raise InputError(f"predictions file {path} does not exist; {_HINT}")
    if path.is_dir():
        raise InputError(f"predictions file {path} is a folder; {_HINT}")
    meta, raw = _read_arrays(path)
    _check_meta(meta, path)
    names = tuple(meta["names"])
    z = _typed(raw, len(names), path)
    try:
        pairs, hits = _pairs(z, list(meta["evidence"]))
        predictions = SequencePredictions(
            K=z["K"], width=int(meta["width"]), height=int(meta["height"]), names=names,
            summaries=_summaries(z, len(names)), pairs=pairs, hits=hits, frame_planes=_frame_planes(z),
            gt_world_from_cam=z.get("gt_world_from_cam"), intrinsics_source=meta["intrinsics_source"],
            predictor=meta["predictor"], verified=meta["verified"], options=meta["options"],
            timings={k: float(v) for k, v in meta["timings"].items()},
            track_pairs=_track_pairs(raw, meta, len(names), path),
        )
    except (ValueError, IndexError, ShapelyError) as e:
        raise _refused(path, f"it is damaged or inconsistent ({type(e).__name__}: {e})", _AGAIN) from None
    _check_frames(predictions, path)
    _check_pairs(predictions, path)
    return predictions
