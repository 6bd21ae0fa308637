"""Hostile input, round 2 (issue 28), the state a run keeps and the files it exports: the catalogue's model cache,
catalogue textures, training state (divergence, resume, run files) and the names export-colmap writes.

The table (``CASES``) runs through the first round's runner (``test_hostile.test_hostile_input``: exit code, the
words of the one-line message, no traceback, every file under the case folder as before); what needs more than the
table (a planted pickle, a run that keeps its last good checkpoint, a read back with pycolmap) follows it.
"""

from __future__ import annotations

import json
import pickle
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import test_hostile as th
import torch
from test_hostile import Case, edit_scene, png_header_only

from seqplanes import cli

inputs = th.inputs  # the first round's module fixture (a sequence, a tiny network, an oracle scene)

_TRAIN = ["train", "--model-size", "tiny", "--size", "64x64", "--batch", "1", "-q", "--threads", "1"]


# ------------------------------------------------------------------------------------------------
# shared inputs: the first round's, and a finished two-step training run (a checkpoint at each step)
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Inputs2:
    scene: Path  # scene.json of the first round's oracle reconstruction
    run: Path  # a finished run: checkpoints/step_00000001 and step_00000002, metrics, summary, weights


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("round2") / "run"
    assert cli.main([*_TRAIN, "--out", str(run), "--steps", "2", "--checkpoint-every", "1", "--log-every", "1"]) == 0
    return run


@pytest.fixture(scope="module")
def inputs2(inputs, finished_run) -> Inputs2:
    return Inputs2(scene=inputs.scene, run=finished_run)


def copy_run(i: Inputs2, tmp: Path, keep_checkpoints: int = 2) -> Path:
    """A copy of the finished run holding its newest ``keep_checkpoints`` checkpoints."""
    run = Path(shutil.copytree(i.run, tmp / "run"))
    for old in sorted((run / "checkpoints").iterdir())[:-keep_checkpoints]:
        shutil.rmtree(old)
    return run


def _resume(edit: callable, keep_checkpoints: int = 2):
    """``train --resume`` a copy of the finished run after ``edit(run folder)``."""
    def build(i: Inputs2, tmp: Path, out: Path) -> list[str]:
        run = copy_run(i, tmp, keep_checkpoints)
        edit(run)
        return ["train", "--resume", str(run), "-q", "--threads", "1"]
    return build


def _write(name: str, data: bytes):
    def edit(run: Path) -> None:
        (run / name).write_bytes(data)
    return edit


def _latest_state(run: Path) -> Path:
    return sorted((run / "checkpoints").iterdir())[-1] / "state.pt"


class _Planted:
    """Unpickled, it creates the file ``path`` (what running someone else's code would look like)."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _wrong_keys(run: Path) -> None:
    torch.save({"step": 2, "weights": torch.zeros(3)}, _latest_state(run))


def _pickled_state(run: Path) -> None:
    torch.save({"step": 2, "elapsed": 1.0, "planted": _Planted(run.parent / "ran")}, _latest_state(run))


def _export(edit, *extra: str):
    def build(i, tmp, out):
        return ["export-colmap", str(edit_scene(i, tmp, edit)), str(out / "model"), *extra]
    return build


def _frame_name(name: str):
    def edit(d):
        d["frames"][1]["name"] = name
    return edit


def _width_10_to_the_30(d):
    d["width"] = 10**30  # an integer: the reader takes it, COLMAP's int cannot


CASES = [
    # --- training state ---------------------------------------------------------------------------------------
    Case("train-lr-1e308", "training", lambda i, t, o: [*_TRAIN, "--out", str(o), "--steps", "1", "--lr", "1e308"],
         ("training diverged at step 1", "not finite", "lower --lr")),
    Case("resume-run-json-empty", "training", _resume(_write("run.json", b"")), ("run.json", "not valid JSON")),
    Case("resume-run-json-garbage", "training", _resume(_write("run.json", bytes(range(256)) * 4)),
         ("run.json", "not valid JSON")),
    Case("resume-run-json-wrong-type", "training",
         _resume(lambda r: (r / "run.json").write_text(json.dumps(
             json.loads((r / "run.json").read_text()) | {"train": {"steps": "two"}}))),
         ("run.json: steps must be",)),
    Case("resume-metrics-binary", "training", _resume(_write("metrics.jsonl", b"\x00\xff\xfe" * 300 + b"\n\x01")),
         ("metrics.jsonl", "line 1", "not a metrics record")),
    Case("resume-state-wrong-keys", "training", _resume(_wrong_keys, keep_checkpoints=1),
         ("state.pt", "not a seqplanes checkpoint state", "'elapsed'")),
    Case("resume-state-pickled", "training", _resume(_pickled_state, keep_checkpoints=1),
         ("state.pt", "Python objects", "refused")),
    # --- exports that lose names ---------------------------------------------------------------------------------
    Case("export-text-name-with-space", "names", _export(_frame_name("frame one.png"), "--text"),
         ("frame 1's name 'frame one.png'", "white space", "binary")),
    Case("export-text-name-with-newline", "names", _export(_frame_name("frame\ntwo.png"), "--text"),
         ("'frame\\ntwo.png'", "white space")),
    Case("export-text-name-with-tab", "names", _export(_frame_name("frame\tone.png"), "--text"), ("white space",)),
    Case("export-binary-name-with-nul", "names", _export(_frame_name("frame\0two.png")), ("NUL",)),
    Case("export-name-lone-surrogate", "names", _export(_frame_name("a\ud800b.png")), ("lone surrogate",)),
    Case("export-width-10-to-the-30", "names", _export(_width_10_to_the_30), ("width", "must be an integer in")),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_input_round2(case: Case, inputs2, tmp_path, capsys, monkeypatch):
    th.test_hostile_input(case, inputs2, tmp_path, capsys, monkeypatch)
    assert not (tmp_path / "case" / "ran").exists(), "a planted pickle ran"


# ------------------------------------------------------------------------------------------------
# training: divergence keeps the last good checkpoint; resume falls back; a finished run keeps its summary
# ------------------------------------------------------------------------------------------------


def test_a_loss_that_turns_nan_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, capsys, monkeypatch):
    from seqplanes.train import losses

    real = losses.Criterion.frames
    calls = []

    def nan_from_step_3(self, out, batch, gen):
        terms = real(self, out, batch, gen)
        calls.append(1)
        return terms | {"total": terms["total"] * float("nan")} if len(calls) >= 3 else terms

    monkeypatch.setattr(losses.Criterion, "frames", nan_from_step_3)
    run = tmp_path / "run"
    rc = cli.main([*_TRAIN, "--out", str(run), "--steps", "4", "--checkpoint-every", "2", "--log-every", "1"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "training diverged at step 3" in err and "step_00000002" in err and "--init" in err
    assert len(err.strip().splitlines()) == 1
    assert [d.name for d in (run / "checkpoints").iterdir()] == ["step_00000002"]
    assert not (run / "weights.safetensors").exists() and not (run / "summary.json").exists()
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and all(np.isfinite(r["total"]) for r in rows)


def test_resume_passes_over_a_truncated_latest_state(inputs2, tmp_path, capsys, caplog):
    run = copy_run(inputs2, tmp_path)
    state = _latest_state(run)
    state.write_bytes(state.read_bytes()[: state.stat().st_size // 2])  # what a full disk leaves
    with caplog.at_level("WARNING", logger="seqplanes"):
        assert cli.main(["train", "--resume", str(run), "-q", "--threads", "1"]) == 0, capsys.readouterr().err
    said = " ".join(r.getMessage() for r in caplog.records)
    assert "step_00000002" in said and "cut short" in said and "resuming from" in said and "step_00000001" in said
    summary = json.loads((run / "summary.json").read_text())
    assert summary["step"] == 2 and summary["checkpoint"].endswith("step_00000002")  # step 2 made again
    assert [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()] == [1, 2]


def test_resuming_a_finished_run_keeps_its_summary(inputs2, tmp_path, capsys):
    run = copy_run(inputs2, tmp_path)
    before = json.loads((run / "summary.json").read_text())
    assert before["last"]["step"] == 2
    assert cli.main(["train", "--resume", str(run), "-q", "--threads", "1"]) == 0
    assert "total=" in capsys.readouterr().out
    after = json.loads((run / "summary.json").read_text())
    assert after["last"] == before["last"] and after["step"] == 2


def test_a_last_metrics_line_cut_by_a_kill_is_still_skipped_but_a_damaged_one_is_not(tmp_path):
    from seqplanes.errors import InputError
    from seqplanes.train.loop import read_metrics

    path = tmp_path / "metrics.jsonl"
    path.write_bytes(b'{"step": 1, "total": 2.5}\n{"step": 2, "total": 2.0}\n{"step": 3, "to')
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2]
    path.write_bytes(b'{"step": 1, "total": 2.5}\n' + b"\0" * 64)  # a crash's zero-filled tail
    assert [r["step"] for r in read_metrics(tmp_path)] == [1]
    path.write_bytes(b'{"step": 1}\n{"step": 2, "tot\n{"step": 3}\n')
    with pytest.raises(InputError, match="line 2"):
        read_metrics(tmp_path)


# ------------------------------------------------------------------------------------------------
# the model cache: nothing in it is ever unpickled
# ------------------------------------------------------------------------------------------------


def _catalog_copy(tiny_catalog: Path, tmp: Path) -> Path:
    archive = tmp / "cat" / tiny_catalog.name
    archive.parent.mkdir()
    shutil.copy2(tiny_catalog, archive)
    return archive


def _same_model(a, b) -> None:
    from seqplanes.synth import assets

    fa, fb = [], []
    assert assets._encode(a, fa) == assets._encode(b, fb)  # the same structure, numbers and strings
    assert len(fa) == len(fb) and all(x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True)
                                      for x, y in zip(fa, fb))


def test_a_pickle_planted_in_the_model_cache_is_never_run_and_the_entry_is_made_again(tiny_catalog, tmp_path,
                                                                                      monkeypatch):
    from seqplanes.synth import assets, objects

    archive = _catalog_copy(tiny_catalog, tmp_path)
    cache = tmp_path / "models"
    monkeypatch.setenv(assets.MODEL_CACHE_VAR, str(cache))
    first = assets.Catalog.load(archive.parent)
    made = objects.catalog_model(first, next(p for p in first.pieces if p.name == "Table"))
    entries = sorted(cache.iterdir())
    assert entries, "the model was not cached"
    marker = tmp_path / "ran"
    for path in entries:  # every file under the name the cache reads: a pickle that creates ``marker``
        path.write_bytes(pickle.dumps(_Planted(marker)))
    again = assets.Catalog.load(archive.parent)
    remade = objects.catalog_model(again, next(p for p in again.pieces if p.name == "Table"))
    assert not marker.exists(), "the model cache unpickled a planted file"
    _same_model(remade, made)
    index = json.loads(next(cache.glob("*.json")).read_text())  # rewritten whole
    assert index["format"] == assets.CACHE_FORMAT


def test_every_catalogue_model_comes_back_from_the_cache_as_it_was_made(tiny_catalog, tmp_path, monkeypatch):
    from seqplanes.synth import assets, objects

    archive = _catalog_copy(tiny_catalog, tmp_path)
    monkeypatch.setenv(assets.MODEL_CACHE_VAR, str(tmp_path / "models"))
    first = assets.Catalog.load(archive.parent)
    made = {p.id: objects.catalog_model(first, p) for p in first.pieces}
    monkeypatch.setattr(assets, "parse_obj", th.must_not_run("parsing a model"))
    again = assets.Catalog.load(archive.parent)
    for p in again.pieces:
        _same_model(objects.catalog_model(again, p), made[p.id])


@pytest.mark.parametrize("damage", ["sha256", "shape", "foreign-class", "npz-pickle"])
def test_a_cache_entry_that_fails_a_check_is_made_again(damage, tmp_path, monkeypatch):
    from seqplanes.synth import assets

    stem = tmp_path / "entry"
    value = {"a": np.arange(6.0).reshape(2, 3), "t": (1, "x", None, float("nan"))}
    assert assets.write_cache_entry(stem, value)
    got = assets.read_cache_entry(stem)
    assert np.array_equal(got["a"], value["a"]) and got["t"][:3] == (1, "x", None) and np.isnan(got["t"][3])
    index = json.loads(stem.with_suffix(".json").read_text())
    if damage == "sha256":
        data = bytearray(stem.with_suffix(".npz").read_bytes())
        data[len(data) // 2] ^= 1  # one bit of the arrays' file
        stem.with_suffix(".npz").write_bytes(bytes(data))
    elif damage == "shape":
        index["arrays"][0][1] = [3, 2]
    elif damage == "foreign-class":
        index["tree"] = {"dataclass": "subprocess:Popen", "fields": {"args": "touch ran"}}
    else:
        np.savez(stem.with_suffix(".npz"), a0=np.array([object()], dtype=object))
    stem.with_suffix(".json").write_text(json.dumps(index))
    assert assets.read_cache_entry(stem) is assets._MISSING
    assert not (tmp_path / "ran").exists()


# ------------------------------------------------------------------------------------------------
# catalogue textures: garbage, huge or absurdly small ones fall back to a flat colour with a warning
# ------------------------------------------------------------------------------------------------


def _catalog_with(tiny_catalog: Path, tmp: Path, textures: bytes | None = None, size_cm: str | None = None) -> Path:
    """The tiny catalogue with every texture image replaced by ``textures`` or every texture width by
    ``size_cm``."""
    from _catalog_fixture import IO, RES

    out = tmp / "cat" / tiny_catalog.name
    out.parent.mkdir()
    with zipfile.ZipFile(tiny_catalog) as zi, zipfile.ZipFile(out, "w") as zo:
        for info in zi.infolist():
            data = zi.read(info.filename)
            if textures is not None and info.filename.startswith(RES + "textures/"):
                data = textures
            if size_cm is not None and info.filename == IO + "DefaultTexturesCatalog.properties":
                data = b"\n".join(line.split(b"=")[0] + b"=" + size_cm.encode() if line.startswith(b"width#")
                                  else line for line in data.split(b"\n"))
            zo.writestr(info, data)
    return out.parent


def _huge_png_header(tmp: Path) -> bytes:
    return png_header_only(tmp / "huge.png", 12000, 12000).read_bytes()


@pytest.mark.parametrize("kind", ["garbage-png", "12000x12000", "size-1e-300"])
def test_catalogue_textures_that_cannot_be_used_fall_back_with_a_warning(kind, tiny_catalog, tmp_path, capsys,
                                                                         caplog):
    if kind == "garbage-png":
        folder = _catalog_with(tiny_catalog, tmp_path, textures=b"\x89PNG not really")
    elif kind == "12000x12000":
        folder = _catalog_with(tiny_catalog, tmp_path, textures=_huge_png_header(tmp_path))
    else:
        folder = _catalog_with(tiny_catalog, tmp_path, size_cm="1e-300")
    out = tmp_path / "out"
    with caplog.at_level("WARNING", logger="seqplanes"):
        rc = cli.main(["synth", "-o", str(out), "--style", "catalogue", "--assets", str(folder), "--frames", "2",
                       "--size", "64x48", "--seed", "4", "-q"])
    assert rc == 0, capsys.readouterr().err
    said = " ".join(r.getMessage() for r in caplog.records)
    words = {"garbage-png": "not an image file", "12000x12000": "12000x12000 pixels", "size-1e-300": "1e-300"}[kind]
    assert words in said and ("flat colour" in said or "left out" in said)
    assert len(list(out.rglob("rgb/*.png"))) == 2


def test_a_texture_is_refused_on_its_header_and_a_large_one_decoded_small(tmp_path, monkeypatch):
    from PIL import Image

    from seqplanes.synth import assets

    monkeypatch.setattr(Image.Image, "load", th.must_not_run("decoding the pixels"))
    with pytest.raises(assets.TextureError, match="12000x12000"):
        assets.decode_texture(_huge_png_header(tmp_path))
    monkeypatch.undo()
    import io

    buf = io.BytesIO()
    Image.new("RGB", (5000, 1200), (128, 64, 32)).save(buf, format="PNG")
    img = assets.decode_texture(buf.getvalue())
    assert img.shape == (400, 1667, 3) and img.dtype == np.float32  # reduced by 3: the longer side <= 2048


# ------------------------------------------------------------------------------------------------
# export-colmap: every name it writes comes back from pycolmap as it was
# ------------------------------------------------------------------------------------------------


NAMES = ["frame one.png", "frame\ttab.png", "frame\nline.png", " lead.png", "#hash.png", "фото_café.png",
         "nbsp\u00a0name.png", "sub/dir/x.png"]


@pytest.mark.parametrize("text", [False, True], ids=["binary", "text"])
def test_colmap_export_keeps_every_name_or_refuses_it(inputs, tmp_path, text, capsys):
    """Names real phone files have, written and read back by pycolmap: each one the format can hold comes back
    as it was; the text format refuses (names the first frame, suggests the binary model) those with white space."""
    import pycolmap

    from seqplanes.errors import InputError
    from seqplanes.io.colmap import check_colmap_names

    spaced = {n for n in NAMES if any(c in n for c in " \t\n\r\v\f")}
    kept = [n for n in NAMES if not (text and n in spaced)]
    scene = json.loads(inputs.scene.read_text())
    n = len(scene["frames"])
    for k in range(0, len(kept), n):  # as many scenes as it takes, a frame per name
        for f, name in zip(scene["frames"], kept[k:k + n]):
            f["name"] = name
        path = tmp_path / f"scene{k}.json"
        path.write_text(json.dumps(scene))
        out = tmp_path / f"model{k}"
        assert cli.main(["export-colmap", str(path), str(out), *(["--text"] if text else [])]) == 0, \
            capsys.readouterr().err
        rec = pycolmap.Reconstruction(str(out))
        assert [rec.images[i].name for i in sorted(rec.images)] == [f["name"] for f in scene["frames"]]
    for name in spaced if text else ():
        with pytest.raises(InputError, match=r"frame 1's name .* white space"):
            check_colmap_names(["ok.png", name], text=True)
