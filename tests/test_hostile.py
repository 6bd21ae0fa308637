"""Hostile input over every sub-command (issue 13): each case builds its inputs in a fresh folder, runs the command
and checks the exit code, the words of the one-line message, that no traceback is printed, and that the folder is
exactly as before (every input file hashed before and after; no output, temporary or empty folder left behind).

The table is ``CASES``; the cases that need more than the table (SIGTERM in a real process, stale temporaries,
warnings, COLMAP's own log lines, the bug report) follow it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from seqplanes import cli

ROOT = Path(__file__).resolve().parents[1]
TUM = ROOT / "examples" / "tum_fr3_office_17"


# ------------------------------------------------------------------------------------------------
# shared inputs (built once) and helpers
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Inputs:
    seq: Path  # a synthetic sequence folder, 3 frames of 64x48 (rgb/, cameras.json, planes/, ...)
    weights: Path  # tiny random network
    nan_weights: Path  # the same with every parameter NaN (a diverged run)
    scene: Path  # scene.json of an oracle reconstruction of ``seq``
    predictions: Path  # the predictions that reconstruction saved (--save-predictions)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Inputs:
    import torch

    from seqplanes.model import weights
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network
    from seqplanes.synth.writer import synth_dataset

    root = tmp_path_factory.mktemp("hostile_inputs")
    seq = synth_dataset(root / "data", sequences=1, frames=3, mode="video", size=(64, 48), seed=3)[0]
    torch.manual_seed(0)
    net = Network(ModelConfig.tiny()).eval()
    w = weights.save(net, root / "tiny.safetensors", {"input_size": "64x64"})
    with torch.no_grad():
        for p in net.parameters():
            p.fill_(float("nan"))
    nan_w = weights.save(net, root / "nan.safetensors", {"input_size": "64x64"})
    assert cli.main(["reconstruct", str(seq), "-o", str(root / "scene" / "scene.glb"), "--oracle", "-q",
                     "--save-predictions", str(root / "scene" / "predictions.npz")]) == 0
    return Inputs(seq=seq, weights=w, nan_weights=nan_w, scene=root / "scene" / "scene.json",
                  predictions=root / "scene" / "predictions.npz")


def snapshot(folder: Path) -> dict[str, tuple]:
    """Everything under ``folder`` (symlinks not followed): ``{relative path: ("dir",) | ("link", target) |
    ("file", sha256) | ("special", mode)}``."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder, followlinks=False):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(folder))
            if p.is_symlink():
                out[rel] = ("link", os.readlink(p))
            elif p.is_dir():
                out[rel] = ("dir",)
            elif p.is_file():
                out[rel] = ("file", hashlib.sha256(p.read_bytes()).hexdigest())
            else:  # a pipe: reading it would block
                out[rel] = ("special", p.stat().st_mode)
    return out


def copy_seq(inputs: Inputs, tmp: Path, name: str = "seq") -> Path:
    return Path(shutil.copytree(inputs.seq, tmp / name))


def edit_cameras(seq: Path, edit: Callable[[dict], None]) -> Path:
    cams = json.loads((seq / "cameras.json").read_text())
    edit(cams)
    (seq / "cameras.json").write_text(json.dumps(cams))
    return seq


def edit_json(seq: Path, name: str, edit: Callable[[dict], None]) -> Path:
    """``seq`` with its ``name`` (cameras.json, planes.json, pairs.json) changed by ``edit``."""
    data = json.loads((seq / name).read_text())
    edit(data)
    (seq / name).write_text(json.dumps(data))
    return seq


def edit_scene(inputs: Inputs, tmp: Path, edit: Callable[[dict], None]) -> Path:
    data = json.loads(inputs.scene.read_text())
    edit(data)
    path = tmp / "scene.json"
    path.write_text(json.dumps(data))
    return path


def bare(inputs: Inputs, tmp: Path, size: tuple[int, int] | None = None) -> Path:
    """A bare folder of the sequence's frames (no cameras.json), optionally resized."""
    from PIL import Image

    d = tmp / "bare"
    d.mkdir()
    for p in sorted((inputs.seq / "rgb").iterdir()):
        im = Image.open(p)
        (im.resize(size) if size else im).save(d / p.name)
    return d


def text_file(tmp: Path, name: str, text: str) -> Path:
    (tmp / name).write_text(text)
    return tmp / name


def png_header_only(path: Path, width: int, height: int) -> Path:
    """A PNG whose header claims ``width x height`` (valid CRCs, a few bytes of pixel data)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))
    return path


def symlink_loop(tmp: Path) -> Path:
    (tmp / "loop_a").symlink_to(tmp / "loop_b")
    (tmp / "loop_b").symlink_to(tmp / "loop_a")
    return tmp / "loop_a"


def must_not_run(what: str):
    def fail(*args, **kwargs):
        raise AssertionError(f"{what} ran: the bad argument was not caught before the work")
    return fail


def fake_sigint_during_import(*args, **kwargs):
    """What Ctrl-C while importing open3d looks like: the KeyboardInterrupt surfaces as an ImportError."""
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)
    except KeyboardInterrupt:
        raise ImportError("open3d: initialisation interrupted") from None
    raise AssertionError("SIGINT was not delivered")


def sigterm_while_writing(scene, frames=None, path=None, **kwargs):
    """A recording half written when SIGTERM arrives."""
    Path(path).write_bytes(b"partial recording" * 1000)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(5)
    raise AssertionError("SIGTERM was not delivered")


def nan_normals(original):
    def encode(self, index, image, K):
        planes, enc = original(self, index, image, K)
        return replace(planes, normals=np.full_like(planes.normals, np.nan)), enc
    return encode


# ------------------------------------------------------------------------------------------------
# the table
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    id: str
    cls: str  # the class of issue 13 it belongs to
    build: Callable[[Inputs, Path, Path], list[str]]  # (inputs, case folder, output folder) -> argv
    words: tuple[str, ...]  # all must appear in stderr
    code: int = 2
    patch: Callable[[pytest.MonkeyPatch], None] | None = None


def _patch(target: str, value) -> Callable[[pytest.MonkeyPatch], None]:
    def apply(mp: pytest.MonkeyPatch) -> None:
        if target == "oracle.encode":
            from seqplanes.predictors.oracle import OraclePredictor

            mp.setattr(OraclePredictor, "encode", value(OraclePredictor.encode))
        else:
            mp.setattr(target, value)
    return apply


def _rec(seq_argv: Callable[[Inputs, Path], list[str]], *extra: str, out: str = "scene.glb"):
    """reconstruct ``seq_argv`` -o OUT/out ``extra`` (OUT/ replaced by the output folder) -q."""
    def build(inputs: Inputs, tmp: Path, out_dir: Path) -> list[str]:
        args = [a.replace("OUT/", f"{out_dir}/").replace("TMP/", f"{tmp}/") for a in extra]
        return ["reconstruct", *seq_argv(inputs, tmp), "-o", str(out_dir / out), *args, "-q"]
    return build


def _fuse(predictions: Callable[[Inputs, Path], Path], *extra: str, out: str = "scene.glb"):
    """fuse ``predictions`` -o OUT/out ``extra`` (OUT/ replaced by the output folder) -q."""
    def build(inputs, tmp, out_dir):
        args = [str(out_dir / a[4:]) if a.startswith("OUT/") else a for a in extra]
        return ["fuse", str(predictions(inputs, tmp)), "-o", str(out_dir / out), *args, "-q"]
    return build


def _npz(tmp: Path, name: str, **arrays) -> Path:
    np.savez(tmp / name, **arrays)
    return tmp / name


def _predictions_edited(inputs: Inputs, tmp: Path, **changes) -> Path:
    """A copy of the saved predictions with some arrays replaced (a function: of the old array; None: removed)."""
    with np.load(inputs.predictions) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v(arrays[k]) if callable(v) else v
    return _npz(tmp, "edited.npz", **arrays)


def _meta_format(inputs: Inputs, tmp: Path, fmt: str) -> Path:
    with np.load(inputs.predictions) as z:
        meta = json.loads(str(z["meta"][()]))
    return _predictions_edited(inputs, tmp, meta=np.array(json.dumps(meta | {"format": fmt})))


def _seq(inputs, tmp):
    return [str(copy_seq(inputs, tmp)), "--oracle"]


def _bare_k(k_text: str, size=None):
    def argv(inputs, tmp):
        return [str(bare(inputs, tmp, size)), "--oracle", "--intrinsics", str(text_file(tmp, "K.txt", k_text))]
    return argv


def _bad_cameras(edit):
    def argv(inputs, tmp):
        return [str(edit_cameras(copy_seq(inputs, tmp), edit)), "--oracle"]
    return argv


def _bad_json(name, edit):
    """A copy of the sequence with ``name`` edited (no flags: the reader of the sub-command decides)."""
    def argv(inputs, tmp):
        return [str(edit_json(copy_seq(inputs, tmp), name, edit))]
    return argv


def _eval_data(seq_argv):
    """``evaluate --oracle --data SEQ``: read by ``SequenceFolderDataset`` through ``io.sequence_folder``."""
    def build(inputs, tmp, out_dir):
        return ["evaluate", "--oracle", "--data", *seq_argv(inputs, tmp), "--size", "64x48", "-q"]
    return build


def _train_data(seq_argv):
    """``train --data SEQ --phase pair``: the training reader of sequence folders (refused before a step)."""
    def build(inputs, tmp, out_dir):
        return [*_TRAIN, "--out", str(out_dir), "--phase", "pair", "--data", *seq_argv(inputs, tmp)]
    return build


def _export(edit):
    def build(inputs, tmp, out_dir):
        return ["export-colmap", str(edit_scene(inputs, tmp, edit)), str(out_dir / "model")]
    return build


def _set_frame(i, key, value):
    def edit(d):
        d["frames"][i][key] = value
    return edit


def _scaled_pose(d):
    T = np.array(d["frames"][1]["world_from_cam"])
    T[:3, :3] *= 1.5
    d["frames"][1]["world_from_cam"] = T.tolist()


_TRAIN = ["train", "--model-size", "tiny", "--steps", "1", "--size", "64x64", "--batch", "1", "-q"]
_EVAL = ["evaluate", "--oracle", "--pairs", "1", "--size", "64x64", "-q"]
_NO_TRAIN = _patch("seqplanes.train.loop.train", must_not_run("training"))
_NO_EVAL = _patch("seqplanes.eval.benchmark.evaluate_pairs", must_not_run("the evaluation"))
_NO_BENCH = _patch("seqplanes.eval.flops.bench", must_not_run("the benchmark"))

CASES = [
    # --- tracebacks that must be one line + exit 2 -------------------------------------------------------
    Case("reconstruct-input-symlink-loop", "traceback",
         lambda i, t, o: ["reconstruct", str(symlink_loop(t)), "-o", str(o / "s.glb"), "--oracle", "-q"],
         ("symlink loop",)),
    Case("reconstruct-output-in-symlink-loop", "traceback",
         lambda i, t, o: ["reconstruct", str(copy_seq(i, t)), "-o", str(symlink_loop(t) / "s.glb"), "--oracle",
                          "-q"], ("symlink loop",)),
    Case("synth-output-symlink-loop", "traceback",
         lambda i, t, o: ["synth", "-o", str(symlink_loop(t) / "x"), "--frames", "1", "--size", "32x24", "-q"],
         ("symlink loop",)),
    Case("png-header-claims-30000x30000", "traceback",
         lambda i, t, o: ["reconstruct", str(png_header_only(t / "big" / "a.png", 30000, 30000).parent), "-o",
                          str(o / "s.glb"), "--fov", "60", "--oracle", "-q"], ("a.png", "64 megapixels")),
    Case("png-above-our-limit-below-pillows", "traceback",
         lambda i, t, o: ["reconstruct", str(png_header_only(t / "big" / "a.png", 9000, 8000).parent), "-o",
                          str(o / "s.glb"), "--fov", "60", "--oracle", "-q"], ("9000x8000", "64 megapixels")),
    Case("reconstruct-nan-weights", "traceback",
         lambda i, t, o: ["reconstruct", str(copy_seq(i, t)), "-o", str(o / "s.glb"), "--weights",
                          str(shutil.copy(i.nan_weights, t)), "-q"], ("non-finite", "tensor")),
    Case("evaluate-nan-weights", "traceback",
         lambda i, t, o: ["evaluate", "--weights", str(shutil.copy(i.nan_weights, t)), "--pairs", "1", "--size",
                          "64x64", "-q"], ("non-finite",), patch=_NO_EVAL),
    Case("non-finite-predictions", "traceback", _rec(_seq), ("non-finite", "frame 0", "normals"),
         patch=_patch("oracle.encode", nan_normals)),
    Case("intrinsics-is-a-pipe", "traceback",  # reading it would block forever
         lambda i, t, o: ["reconstruct", str(bare(i, t)), "--oracle", "--intrinsics", str(_fifo(t / "K.txt")), "-o",
                          str(o / "s.glb"), "-q"], ("K.txt", "not a regular file")),
    Case("reconstruct-threads-negative", "traceback", _rec(_seq, "--threads", "-1"), ("--threads", ">= 1")),
    Case("reconstruct-colmap-runs-zero", "traceback", _rec(_seq, "--colmap", "--colmap-runs", "0"),
         ("--colmap-runs", "at least 1")),
    Case("bench-threads-zero", "traceback",
         lambda i, t, o: ["bench", "--presets", "tiny", "--sizes", "64x64", "--threads", "0", "-q"],
         ("--threads",), patch=_NO_BENCH),
    Case("evaluate-threads-negative", "traceback", lambda i, t, o: [*_EVAL, "--threads", "-3"], ("--threads",)),
    Case("train-threads-negative", "traceback", lambda i, t, o: [*_TRAIN, "--out", str(o), "--threads", "-1"],
         ("--threads",), patch=_NO_TRAIN),
    Case("evaluate-json-is-a-folder", "traceback", lambda i, t, o: [*_EVAL, "--json", str(t)], ("is a folder",),
         patch=_NO_EVAL),
    Case("bench-json-is-a-folder", "traceback",
         lambda i, t, o: ["bench", "--presets", "tiny", "--sizes", "64x64", "--json", str(t), "-q"],
         ("is a folder",), patch=_NO_BENCH),
    Case("evaluate-device-cuda-without-cuda", "traceback",
         lambda i, t, o: ["evaluate", "--weights", str(shutil.copy(i.weights, t)), "--pairs", "1", "--size", "64x64",
                          "--device", "cuda", "-q"], ("cuda", "no usable CUDA"),
         patch=lambda mp: (_NO_EVAL(mp), mp.setattr("torch.cuda.is_available", lambda: False))),
    Case("evaluate-device-unknown", "traceback",
         lambda i, t, o: ["evaluate", "--weights", str(shutil.copy(i.weights, t)), "--pairs", "1", "--size", "64x64",
                          "--device", "gpu", "-q"], ("'gpu'", "not a torch device"), patch=_NO_EVAL),
    Case("train-device-unknown", "traceback", lambda i, t, o: [*_TRAIN, "--out", str(o), "--device", "tpu"],
         ("'tpu'",), patch=_NO_TRAIN),
    Case("train-lr-nan", "traceback", lambda i, t, o: [*_TRAIN, "--out", str(o), "--lr", "nan"],
         ("--lr", "finite"), patch=_NO_TRAIN),
    Case("train-lr-negative", "traceback", lambda i, t, o: [*_TRAIN, "--out", str(o), "--lr", "-1"],
         ("--lr", "> 0"), patch=_NO_TRAIN),
    Case("train-clip-inf", "traceback", lambda i, t, o: [*_TRAIN, "--out", str(o), "--clip", "inf"],
         ("--clip", "finite"), patch=_NO_TRAIN),
    Case("train-max-minutes-negative", "traceback", lambda i, t, o: [*_TRAIN, "--out", str(o), "--max-minutes", "-1"],
         ("--max-minutes",)),
    Case("train-synth-seed-negative", "traceback", lambda i, t, o: [*_TRAIN, "--out", str(o), "--synth-seed", "-1"],
         ("--synth-seed",), patch=_NO_TRAIN),
    Case("synth-seed-negative", "traceback",
         lambda i, t, o: ["synth", "-o", str(o), "--seed", "-1", "--frames", "1", "--size", "32x24", "-q"],
         ("--seed",)),
    Case("synth-size-huge", "traceback",
         lambda i, t, o: ["synth", "-o", str(o), "--frames", "1", "--size", "30000x30000", "-q"], ("megapixels",)),
    Case("evaluate-synth-seed-negative", "traceback", lambda i, t, o: [*_EVAL, "--synth-seed", "-5"],
         ("--synth-seed",), patch=_NO_EVAL),
    Case("ctrl-c-while-preview-imports-open3d", "traceback", _rec(_seq, "--preview", "OUT/s.png"), ("interrupted",),
         code=130, patch=_patch("seqplanes.io.preview.render_preview", fake_sigint_during_import)),
    # --- an input overwritten ---------------------------------------------------------------------------
    Case("rrd-is-the-intrinsics-file", "overwrite", _rec(_bare_k("50 50 32 24"), "--rrd", "TMP/K.txt"),
         ("--intrinsics file", "destroy the input")),
    Case("preview-is-the-intrinsics-file", "overwrite", _rec(_bare_k("50 50 32 24"), "--preview", "TMP/K.txt"),
         ("--intrinsics file",)),
    Case("scene-json-beside-glb-is-the-intrinsics-file", "overwrite",
         lambda i, t, o: ["reconstruct", str(bare(i, t)), "--oracle", "--intrinsics",
                          str(text_file(t, "K.json", "50 50 32 24")), "-o", str(t / "K.glb"), "-q"],
         ("scene.json output", "--intrinsics file")),
    Case("preview-is-the-tum-poses", "overwrite",
         lambda i, t, o: ["reconstruct", str(Path(shutil.copytree(TUM / "rgb", t / "rgb"))), "--intrinsics",
                          str(shutil.copy(TUM / "K.txt", t)), "--gt-poses-tum",
                          str(shutil.copy(TUM / "poses_at_frames.txt", t)), "-o", str(o / "s.glb"), "--preview",
                          str(t / "poses_at_frames.txt"), "--weights", str(shutil.copy(i.weights, t)), "-q"],
         ("--gt-poses-tum file",), patch=_patch("seqplanes.model.weights.load", must_not_run("loading weights"))),
    Case("rrd-is-the-weights", "overwrite",
         lambda i, t, o: ["reconstruct", str(copy_seq(i, t)), "-o", str(o / "s.glb"), "--weights",
                          str(shutil.copy(i.weights, t)), "--rrd", str(t / "tiny.safetensors"), "-q"],
         ("--weights file",)),
    Case("preview-inside-the-colmap-model", "overwrite",
         lambda i, t, o: ["reconstruct", str(copy_seq(i, t)), "-o", str(o / "s.glb"), "--oracle", "--colmap-model",
                          str(Path(shutil.copytree(i.scene.parent, t / "model"))), "--preview",
                          str(t / "model" / "p.png"), "-q"], ("inside the --colmap-model folder",)),
    Case("output-inside-the-input-folder", "overwrite",
         lambda i, t, o: ["reconstruct", str(copy_seq(i, t)), "-o", str(t / "seq" / "rgb" / "s.glb"), "--oracle",
                          "-q"], ("inside the input folder",)),
    Case("evaluate-json-is-the-weights", "overwrite",
         lambda i, t, o: ["evaluate", "--weights", str(shutil.copy(i.weights, t)), "--pairs", "1", "--size", "64x64",
                          "--json", str(t / "tiny.safetensors"), "-q"], ("--weights file",), patch=_NO_EVAL),
    Case("evaluate-plots-inside-the-data", "overwrite",
         lambda i, t, o: [*_EVAL, "--data", str(copy_seq(i, t)), "--plots", str(t / "seq")],
         ("inside the --data folder",), patch=_NO_EVAL),
    Case("export-colmap-into-the-scene-folder", "overwrite",
         lambda i, t, o: ["export-colmap", str(shutil.copy(i.scene, t)), str(t)], ("contains the scene file",)),
    Case("train-out-contains-the-data", "overwrite",
         lambda i, t, o: [*_TRAIN, "--data", str(copy_seq(i, t / "runs")), "--out", str(t / "runs")],
         ("contains the --data folder",), patch=_NO_TRAIN),
    Case("rrd-is-a-pipe", "overwrite",  # a FIFO stands in for a device: the rename would replace even /dev/null
         lambda i, t, o: ["reconstruct", str(copy_seq(i, t)), "-o", str(o / "s.glb"), "--oracle", "--rrd",
                          str(_fifo(t / "pipe.rrd")), "-q"], ("device or a pipe",)),
    Case("rrd-is-a-hard-link-of-the-intrinsics", "overwrite",
         lambda i, t, o: ["reconstruct", str(bare(i, t)), "--oracle", "--intrinsics",
                          str(text_file(t, "K.txt", "50 50 32 24")), "-o", str(o / "s.glb"), "--rrd",
                          str(_hard_link(t / "K.rrd", t / "K.txt")), "-q"], ("--intrinsics file",)),
    # --- outputs silently lost --------------------------------------------------------------------------
    Case("rrd-is-the-scene-json", "lost", _rec(_seq, "--rrd", "OUT/scene.json"), ("same file",)),
    Case("preview-is-the-glb", "lost", _rec(_seq, "--preview", "OUT/scene.glb"), ("same file",)),
    Case("rrd-is-the-preview", "lost", _rec(_seq, "--rrd", "OUT/x.png", "--preview", "OUT/x.png"), ("same file",)),
    Case("rrd-links-to-the-glb", "lost",
         lambda i, t, o: ["reconstruct", str(copy_seq(i, t)), "-o", str(t / "scene.glb"), "--oracle", "--rrd",
                          str(_link(t / "alias.rrd", t / "scene.glb")), "-q"], ("same file",)),
    Case("evaluate-json-is-a-plot", "lost", lambda i, t, o: [*_EVAL, "--plots", str(o), "--json",
                                                             str(o / "depth_recall.png")], ("same file",),
         patch=_NO_EVAL),
    # --- fuse: predictions files that are not ours ---------------------------------------------------------
    Case("fuse-missing-file", "smaller", _fuse(lambda i, t: t / "none.npz"), ("none.npz", "does not exist")),
    Case("fuse-folder", "smaller", _fuse(lambda i, t: t), ("is a folder",)),
    Case("fuse-not-npz", "traceback", _fuse(lambda i, t: text_file(t, "p.npz", "not a zip")),
         ("p.npz", "not a predictions file")),
    Case("fuse-single-npy", "traceback", _fuse(lambda i, t: _npy(t / "p.npz")), ("single .npy array",)),
    Case("fuse-foreign-npz", "traceback", _fuse(lambda i, t: _npz(t, "other.npz", x=np.zeros(3))),
         ("other.npz", "no seqplanes predictions format")),
    Case("fuse-pickled-npz", "traceback",
         _fuse(lambda i, t: _npz(t, "pickled.npz", meta=np.array([{"format": "x"}], dtype=object))),
         ("pickled.npz", "no seqplanes predictions format")),
    Case("fuse-newer-version", "traceback", _fuse(lambda i, t: _meta_format(i, t, "seqplanes.predictions/2")),
         ("'seqplanes.predictions/2'", "reads 'seqplanes.predictions/1'")),
    Case("fuse-array-missing", "traceback", _fuse(lambda i, t: _predictions_edited(i, t, pair_matches=None)),
         ("edited.npz", "damaged or inconsistent", "pair_matches")),
    Case("fuse-match-out-of-range", "traceback",
         _fuse(lambda i, t: _predictions_edited(i, t, pair_matches=lambda m: np.full_like(m, 99))),
         ("edited.npz", "planes its frames do not have")),
    Case("fuse-output-is-the-input", "lost", lambda i, t, o: ["fuse", str(shutil.copy(i.predictions, t / "p.glb")),
                                                              "-o", str(t / "p.glb"), "-q"],
         ("would destroy the input",)),
    Case("save-predictions-is-the-glb", "lost", _rec(_seq, "--save-predictions", "OUT/scene.glb"),
         ("must end in .npz",)),
    Case("save-predictions-inside-the-input", "lost",
         lambda i, t, o: ["reconstruct", str(copy_seq(i, t)), "-o", str(o / "scene.glb"), "--oracle",
                          "--save-predictions", str(t / "seq" / "rgb" / "p.npz"), "-q"], ("inside",)),
    # --- a bad cameras.json entry -----------------------------------------------------------------------
    Case("cameras-entry-not-on-disk", "cameras.json",
         _rec(_bad_cameras(lambda c: c["frames"].append({"name": "000099.png"}))), ("'000099.png'", "no image")),
    Case("cameras-entry-duplicated", "cameras.json",
         _rec(_bad_cameras(lambda c: c["frames"].append(dict(c["frames"][0])))), ("'000000.png'", "repeats")),
    Case("cameras-entry-outside-rgb", "cameras.json",
         _rec(_bad_cameras(lambda c: c["frames"].append({"name": "../cameras.json"}))), ("'../cameras.json'",
                                                                                      "not a file name")),
    Case("cameras-pose-nan", "cameras.json",
         _rec(_bad_cameras(lambda c: c["frames"][1]["world_from_cam"][0].__setitem__(3, float("nan")))),
         ("000001.png", "non-finite")),
    Case("cameras-K-inf", "cameras.json",
         _rec(_bad_cameras(lambda c: c["K"][0].__setitem__(0, float("inf")))), ("cameras.json", "non-finite")),
    # --- cameras.json / planes.json / pairs.json read by the datasets and the oracle (io.sequence_folder) ----------
    Case("evaluate-data-cameras-pose-nan", "sequence-json",
         _eval_data(_bad_json("cameras.json",
                              lambda c: c["frames"][1]["world_from_cam"][0].__setitem__(3, float("nan")))),
         ("cameras.json", "000001.png", "non-finite")),
    Case("evaluate-data-cameras-entry-not-on-disk", "sequence-json",
         _eval_data(_bad_json("cameras.json", lambda c: c["frames"].append({"name": "000099.png"}))),
         ("'000099.png'", "no image")),
    Case("train-data-cameras-no-K", "sequence-json",
         _train_data(_bad_json("cameras.json", lambda c: c.pop("K"))), ("cameras.json", "has no 'K'"),
         patch=_NO_TRAIN),
    Case("evaluate-data-planes-normal-nan", "sequence-json",
         _eval_data(_bad_json("planes.json", lambda p: p["planes"][0].__setitem__("normal", [float("nan"), 0, 1]))),
         ("planes.json", "planes[0]", "normal")),
    Case("reconstruct-oracle-planes-no-offset", "sequence-json",
         _rec(lambda i, t: [*_bad_json("planes.json", lambda p: p["planes"][2].pop("offset"))(i, t), "--oracle"]),
         ("planes.json", "planes[2]", "offset")),
    Case("evaluate-data-pairs-outside", "sequence-json",
         _eval_data(_bad_json("pairs.json", lambda p: p["pairs"].append({"a": 1, "b": 7, "overlap": 0.5}))),
         ("pairs.json", "(1, 7)", "outside")),
    Case("train-data-pairs-not-a-list", "sequence-json",
         _train_data(_bad_json("pairs.json", lambda p: p.__setitem__("pairs", {"a": 0}))), ("pairs.json", "'pairs'"),
         patch=_NO_TRAIN),
    # --- SIGTERM: cleaned up, exit 143 --------------------------------------------------------------------
    Case("sigterm-while-writing-the-recording", "sigterm", _rec(_seq, "--rrd", "OUT/scene.rrd"), ("terminated",),
         code=143, patch=_patch("seqplanes.io.rerun_log.log_scene", sigterm_while_writing)),
    # --- invalid files written by export-colmap ------------------------------------------------------------
    Case("export-nan-pose", "invalid-written",
         _export(lambda d: d["frames"][1]["world_from_cam"][0].__setitem__(0, float("nan"))), ("non-finite",)),
    Case("export-negative-focal", "invalid-written", _export(lambda d: d["K"][0].__setitem__(0, -500.0)),
         ("focal lengths must be positive",)),
    Case("export-duplicate-names", "invalid-written", _export(_set_frame(1, "name", "000000.png")),
         ("'000000.png'", "unique")),
    Case("export-non-rigid-pose", "invalid-written", _export(_scaled_pose), ("not a rigid transform",)),
    Case("export-pair-frame-out-of-range", "invalid-written",
         _export(lambda d: d["pairs"][0].__setitem__("b", 7)), ("pairs[0] b",)),
    # --- smaller ------------------------------------------------------------------------------------------
    Case("intrinsics-nan", "smaller", _rec(_bare_k("50 nan 32 24")), ("K.txt", "non-finite")),
    Case("intrinsics-2x2", "smaller", _rec(_bare_k("50 0\n0 50\n")), ("K.txt", "rows of 2, 2")),
    Case("output-named-only-.glb", "smaller", _rec(_seq, out="x/.glb"), ("no file name before .glb",)),
    Case("reconstruct-empty-input", "smaller", lambda i, t, o: ["reconstruct", "", "-o", str(o / "s.glb"), "--oracle",
                                                                "-q"], ("INPUT is empty",)),
    Case("reconstruct-empty-output", "smaller", lambda i, t, o: ["reconstruct", str(copy_seq(i, t)), "-o", "",
                                                                 "--oracle", "-q"], ("--output is empty",)),
    Case("synth-empty-output", "smaller", lambda i, t, o: ["synth", "-o", "", "--frames", "1", "-q"],
         ("--out is empty",)),
    Case("export-colmap-empty-scene", "smaller", lambda i, t, o: ["export-colmap", "", str(o)], ("SCENE is empty",)),
    Case("train-out-non-empty-non-run", "smaller",
         lambda i, t, o: [*_TRAIN, "--out", str(text_file(t, "notes.txt", "mine").parent)],
         ("not a seqplanes run folder", "notes.txt"), patch=_NO_TRAIN),
    Case("frames-1x1-pixel", "smaller", _rec(lambda i, t: [str(bare(i, t, (1, 1))), "--fov", "60", "--oracle"]),
         ("1x1", "at least 8 pixels")),
    Case("principal-point-far-outside", "smaller", _rec(_bare_k("50 50 500 24")), ("far outside",)),
    Case("focal-length-1e12", "smaller", _rec(_bare_k("1e12 1e12 32 24")), ("field of view",)),
    Case("empty-output-folder-removed", "smaller",
         _rec(lambda i, t: [str(_truncated_frame(copy_seq(i, t))), "--oracle"], out="new/deeper/s.glb"),
         ("000001.png", "cannot decode")),
]


def _npy(path: Path) -> Path:
    with open(path, "wb") as f:
        np.save(f, np.zeros(3))
    return path


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _hard_link(link: Path, target: Path) -> Path:
    os.link(target, link)
    return link


def _link(link: Path, target: Path) -> Path:
    link.symlink_to(target)
    return link


def _truncated_frame(seq: Path) -> Path:
    """Frame 1 re-encoded as a JPEG cut short: its header is sound, so the run starts and fails while decoding."""
    from PIL import Image

    p = seq / "rgb" / "000001.png"
    Image.open(p).save(p, format="JPEG")
    data = p.read_bytes()
    p.write_bytes(data[: 2 * len(data) // 3])
    return seq


@contextlib.contextmanager
def started_from_a_terminal():
    """SIGINT as in a command started from a terminal (Python's KeyboardInterrupt handler), whatever the suite was
    started with: a background start (``make test &`` from a script) inherits SIGINT ignored, which the CLI rightly
    leaves ignored (test_an_ignored_sigint_stays_ignored), so a Ctrl-C case would see no Ctrl-C."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_input(case: Case, inputs, tmp_path, capsys, monkeypatch):
    case_dir = tmp_path / "case"
    case_dir.mkdir()
    out_dir = tmp_path / "out"  # never created by the builders: whatever appears there is a leftover
    argv = case.build(inputs, case_dir, out_dir)
    if case.patch:
        case.patch(monkeypatch)
    monkeypatch.chdir(case_dir)
    before = snapshot(tmp_path)
    with started_from_a_terminal():
        rc = cli.main(argv)
    out, err = capsys.readouterr()
    assert rc == case.code, (argv, out, err)
    for word in case.words:
        assert word in err, (word, err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert snapshot(tmp_path) == before, "an input changed or an output, temporary or folder was left behind"


def test_every_class_and_sub_command_is_covered(inputs, tmp_path):
    assert {c.cls for c in CASES} == {"traceback", "overwrite", "lost", "cameras.json", "sequence-json", "sigterm",
                                      "invalid-written", "smaller"}
    commands = set()
    for c in CASES:
        (tmp_path / c.id).mkdir()
        commands.add(c.build(inputs, tmp_path / c.id, tmp_path / "out")[0])
    assert commands == {"synth", "train", "bench", "reconstruct", "fuse", "export-colmap", "evaluate"}


# ------------------------------------------------------------------------------------------------
# beyond the table
# ------------------------------------------------------------------------------------------------


def test_an_ignored_sigint_stays_ignored(monkeypatch):
    """A command started with SIGINT ignored (a background job of a script, whose shell ignores SIGINT so that a Ctrl-C
    at the terminal leaves it running) keeps it ignored while it runs and after, as the caller chose."""
    seen = []
    monkeypatch.setattr(cli, "build_parser", lambda: _parser_running(lambda args: seen.append(
        signal.getsignal(signal.SIGINT))))
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        assert cli.main(["probe"]) == 0
        assert seen == [signal.SIG_IGN] and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)
    with started_from_a_terminal():  # from a terminal: the CLI's own handler while it runs, Python's after
        assert cli.main(["probe"]) == 0
        assert seen[1] not in (signal.SIG_IGN, signal.default_int_handler)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def _parser_running(func):
    """A parser with one sub-command, ``probe``, that runs ``func(args)``."""
    import argparse

    parser = argparse.ArgumentParser(prog="seqplanes")
    parser.add_argument("--verbose", action="store_true")
    parser.add_argument("--debug", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("probe").set_defaults(func=func)
    return parser


def test_sigterm_in_a_real_process_cleans_up_and_exits_143(inputs, tmp_path):
    """The real signal path: a separate Python process, SIGTERM while the recording is half written."""
    seq = copy_seq(inputs, tmp_path)
    out = tmp_path / "out"
    code = (
        "import os, signal, sys, time\n"
        "from pathlib import Path\n"
        "from seqplanes import cli\n"
        "from seqplanes.io import rerun_log\n"
        "def log_scene(scene, frames=None, path=None, **kw):\n"
        "    Path(path).write_bytes(b'x' * 100000)\n"
        "    print('writing', flush=True)\n"
        "    time.sleep(60)\n"
        "rerun_log.log_scene = log_scene\n"
        f"sys.exit(cli.main(['reconstruct', {str(seq)!r}, '-o', {str(out / 's.glb')!r}, '--oracle', '--rrd', "
        f"{str(out / 's.rrd')!r}, '-q']))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, cwd=tmp_path)
    try:
        assert proc.stdout.readline().strip() == "writing"
        assert [p.name for p in out.iterdir() if ".tmp" in p.name], "the temporaries exist while writing"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 143, err
    assert err.strip() == "terminated"
    assert not out.exists(), "temporaries or the output folder were left behind"


def test_a_later_run_removes_stale_temporaries_of_ours_only(inputs, tmp_path, capsys):
    from seqplanes.io import atomic

    out = tmp_path / "out"
    out.mkdir()
    dead = int(Path("/proc/sys/kernel/pid_max").read_text()) + 1  # no process can have this id
    host = atomic._HOST
    stale = [out / f".scene.glb.p{dead}-{host}.abcd1234.tmp.glb", out / f".scene.rrd.p{dead}-{host}.zz_9y8x7.tmp.rrd"]
    (out / f".old.p{dead}-{host}.q1w2e3r4.tmp").mkdir()  # a stale atomic_dir temporary
    stale.append(out / f".old.p{dead}-{host}.q1w2e3r4.tmp")
    kept = [out / f".scene.glb.p{os.getpid()}-{host}.abcd1234.tmp.glb",  # a live process (this one)
            out / f".scene.glb.p{dead}-ffffff.abcd1234.tmp.glb" if host != "ffffff" else out / "x.tmp",  # other host
            out / ".scene.glb.abcd1234.tmp.glb",  # no pid: not provably ours
            out / "notes.tmp.txt"]
    for p in stale[:2] + kept:
        p.write_bytes(b"partial")
    rc = cli.main(["reconstruct", str(copy_seq(inputs, tmp_path)), "-o", str(out / "scene.glb"), "--oracle",
                   "--rrd", str(out / "scene.rrd"), "-q"])
    assert rc == 0, capsys.readouterr().err
    assert not any(p.exists() for p in stale)
    assert all(p.exists() for p in kept)
    assert {"scene.glb", "scene.json", "scene.rrd"} <= {p.name for p in out.iterdir()}


def test_principal_point_just_outside_the_image_warns_and_runs(inputs, tmp_path, capsys, caplog):
    # cx = 70 on a 64-wide image: what a crop of a wider frame gives, so a warning, not an error
    seq = edit_cameras(copy_seq(inputs, tmp_path), lambda c: c["K"][0].__setitem__(2, 70.0))
    with caplog.at_level("WARNING", logger="seqplanes"):
        rc = cli.main(["reconstruct", str(seq), "-o", str(tmp_path / "o" / "s.glb"), "--oracle", "-q"])
    assert rc == 0, capsys.readouterr().err
    assert any("principal point (70, " in r.getMessage() and "outside" in r.getMessage() for r in caplog.records)
    assert (tmp_path / "o" / "s.json").is_file()


def test_quiet_silences_colmaps_own_error_lines(inputs, tmp_path, capfd):
    """COLMAP cannot reconstruct 3 tiny frames and says so on stderr through glog; --quiet must silence that too."""
    seq = copy_seq(inputs, tmp_path)
    assert cli.main(["reconstruct", str(seq), "-o", str(tmp_path / "a" / "s.glb"), "--oracle", "--colmap"]) == 0
    loud = capfd.readouterr().err
    assert "Failed to create any sparse model" in loud  # the line exists without --quiet
    assert cli.main(["reconstruct", str(seq), "-o", str(tmp_path / "b" / "s.glb"), "--oracle", "--colmap", "-q"]) == 0
    assert capfd.readouterr().err == ""


def test_an_unexpected_error_is_one_line_with_the_saved_traceback(inputs, tmp_path, capsys, monkeypatch):
    import tempfile

    def broken(*args, **kwargs):
        raise ZeroDivisionError("deep inside fusion")

    monkeypatch.setattr("seqplanes.pipeline.chain_poses", broken)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    seq = copy_seq(inputs, tmp_path)
    rc = cli.main(["reconstruct", str(seq), "-o", str(tmp_path / "out" / "s.glb"), "--oracle", "-q"])
    err = capsys.readouterr().err
    assert rc == 1
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "internal error (ZeroDivisionError: deep inside fusion)" in err and "this is a bug, please report it" in err
    saved = list((tmp_path / "tmp").glob("seqplanes-error-*.txt"))
    assert len(saved) == 1 and str(saved[0]) in err
    text = saved[0].read_text()
    assert "Traceback" in text and "in broken" in text
    assert "command: seqplanes reconstruct" in text and "ZeroDivisionError: deep inside fusion" in text
    assert not (tmp_path / "out").exists(), "the output folder created for the run was left behind"
    # --debug: the traceback itself, no file
    with pytest.raises(ZeroDivisionError):
        cli.main(["--debug", "reconstruct", str(seq), "-o", str(tmp_path / "out" / "s.glb"), "--oracle", "-q"])
    assert len(list((tmp_path / "tmp").glob("seqplanes-error-*.txt"))) == 1


def test_debug_shows_the_traceback_of_an_input_error(tmp_path, capsys):
    assert cli.main(["--debug", "synth", "-o", str(tmp_path / "o"), "--seed", "-1", "-q"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("seqplanes synth: error: --seed")


def test_non_finite_predictions_are_refused_at_the_pipeline_boundary():
    """The library itself (no CLI): a predictor that returns a NaN pair pose."""
    from _io_helpers import room

    from seqplanes import pipeline
    from seqplanes.errors import InputError

    scene, frames = room(n_frames=2, width=32, height=24)

    class Predictor:
        def encode(self, index, image, K):
            return scene.frame_planes[index], index

        def pair(self, a, enc_a, b, enc_b, planes_a, planes_b):
            p = scene.pairs[0]
            return replace(p, cam_a_from_cam_b=np.full((4, 4), np.nan))

    with pytest.raises(InputError, match=r"non-finite .* pair \(0, 1\) \(pose\)"):
        pipeline.reconstruct(frames, Predictor())


def test_folders_created_for_outputs_are_removed_when_the_run_fails(tmp_path):
    from seqplanes.io.atomic import check_writable_dir, remove_created_dirs_on_error

    with pytest.raises(RuntimeError), remove_created_dirs_on_error():
        check_writable_dir(tmp_path / "a" / "b" / "c" / "out.json")
        check_writable_dir(tmp_path / "kept" / "x.json")
        (tmp_path / "kept" / "mine.txt").write_text("not ours to delete")
        assert (tmp_path / "a" / "b" / "c").is_dir()
        raise RuntimeError("the run fails before writing")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept"]  # a, a/b, a/b/c removed; kept/ has a file
    with remove_created_dirs_on_error():
        check_writable_dir(tmp_path / "ok" / "out.json")
    assert (tmp_path / "ok").is_dir()  # a run that succeeds keeps its folders


def test_device_names_on_a_machine_with_one_gpu(monkeypatch):
    """validate.device's CUDA branch without a GPU here: torch is told it has exactly one."""
    from seqplanes import validate
    from seqplanes.errors import InputError

    monkeypatch.setattr("torch.cuda.is_available", lambda: True)
    monkeypatch.setattr("torch.cuda.device_count", lambda: 1)
    assert validate.device("cuda") == "cuda" and validate.device("cuda:0") == "cuda:0"
    assert validate.device("cpu") == "cpu"
    with pytest.raises(InputError, match="only 1 CUDA device"):
        validate.device("cuda:3", "--device")
    with pytest.raises(InputError, match="not a torch device"):
        validate.device("cuda:x", "--device")
