"""Hostile input, round 2 (issue 28), the run-time classes: concurrent writers of one output group, long inputs,
the progress bar under an error line, frames that give no keypoints.

Each test fails on the code before issue 28 (each says how). The table cases reuse ``tests/test_hostile.py``'s
``Case``, ``snapshot`` and module fixture ``inputs``; the cases that need more than a table (two processes, a fake
terminal, a long folder) follow the table.
"""

from __future__ import annotations

import fcntl
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_hostile import Case, copy_seq, inputs, snapshot  # noqa: F401  (inputs: the module fixture)

from seqplanes import cli

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------------
# the table
# ------------------------------------------------------------------------------------------------


_HELD: list[int] = []  # descriptors holding a folder's lock for the case running now (closed after it)


def _locked_output(given, tmp: Path, out_dir: Path) -> list[str]:
    """reconstruct into a folder whose lock another (stuck) writer holds."""
    out_dir.mkdir()
    fd = os.open(out_dir, os.O_RDONLY | os.O_DIRECTORY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    _HELD.append(fd)
    return ["reconstruct", str(copy_seq(given, tmp)), "-o", str(out_dir / "scene.glb"), "--oracle", "-q"]


def _short_lock_wait(mp: pytest.MonkeyPatch) -> None:
    from seqplanes.io import atomic

    mp.setattr(atomic, "LOCK_WAIT_S", 0.3, raising=False)  # raising=False: the old code has no lock to wait for


CASES = [
    # old code: exit 0, scene.glb and scene.json written beside the other writer's (no lock, no wait)
    Case("writer-waits-for-a-stuck-commit-then-fails", "concurrent-writers", _locked_output,
         ("another run", "lock", "out"), patch=_short_lock_wait),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_input_round2(case: Case, inputs, tmp_path, capsys, monkeypatch):  # noqa: F811
    case_dir = tmp_path / "case"
    case_dir.mkdir()
    out_dir = tmp_path / "out"
    try:
        argv = case.build(inputs, case_dir, out_dir)
        if case.patch:
            case.patch(monkeypatch)
        monkeypatch.chdir(case_dir)
        before = snapshot(tmp_path)
        rc = cli.main(argv)
    finally:
        while _HELD:
            os.close(_HELD.pop())
    out, err = capsys.readouterr()
    assert rc == case.code, (argv, out, err)
    for word in case.words:
        assert word in err, (word, err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert snapshot(tmp_path) == before, "an input changed or an output, temporary or folder was left behind"


# ------------------------------------------------------------------------------------------------
# concurrent writers: two real processes, one delayed between its renames
# ------------------------------------------------------------------------------------------------

_WRITER = r"""
import os, sys, time
from pathlib import Path
from seqplanes import cli
from seqplanes.io import glb
role, seq, out, n, sync = sys.argv[1:6]
sync = Path(sync)

def wait_for(name):
    deadline = time.monotonic() + 120
    while not (sync / name).exists() and time.monotonic() < deadline:
        time.sleep(0.02)

if role == "A":  # delayed after the first rename onto an output, until B is writing its own and 2 s more
    real_replace = os.replace
    def replace(src, dst, *args, **kwargs):
        real_replace(src, dst, *args, **kwargs)
        if not Path(dst).name.startswith(".") and not (sync / "A-renamed").exists():
            (sync / "A-renamed").touch()
            wait_for("B-writing")
            time.sleep(2)
    os.replace = replace
else:  # B writes its outputs only once A has renamed its first one
    real_write_glb = glb.write_glb
    def write_glb(*args, **kwargs):
        wait_for("A-renamed")
        result = real_write_glb(*args, **kwargs)
        (sync / "B-writing").touch()
        return result
    glb.write_glb = write_glb
sys.exit(cli.main(["reconstruct", seq, "-o", out, "--oracle", "--max-frames", n, "-q"]))
"""


def _cameras_in_glb(path: Path) -> int:
    import trimesh

    return sum(1 for node in trimesh.load_scene(path, file_type="glb").graph.nodes if str(node).startswith("camera_"))


def test_two_writers_of_one_output_group_never_mix(inputs, tmp_path):  # noqa: F811
    """Writer A (3 frames) is held after its first rename until writer B (2 frames) is writing: before issue 28
    B's scene.json and scene.glb went in between A's two renames (scene.json of B, scene.glb of A, both exit 0).
    Now A's commit holds the folder's lock, so B's whole group lands after it: both files are B's."""
    seq = copy_seq(inputs, tmp_path)
    out = tmp_path / "out" / "scene.glb"
    sync = tmp_path / "sync"
    sync.mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    procs = {role: subprocess.Popen([sys.executable, "-c", _WRITER, role, str(seq), str(out), n, str(sync)],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
             for role, n in (("A", "3"), ("B", "2"))}
    try:
        results = {role: p.communicate(timeout=300) for role, p in procs.items()}
    finally:
        for p in procs.values():
            p.kill()
    for role, p in procs.items():
        assert p.returncode == 0, (role, results[role])
    assert (sync / "A-renamed").exists() and (sync / "B-writing").exists(), "the writers did not overlap"
    scene = json.loads(out.with_suffix(".json").read_text())
    assert len(scene["frames"]) == 2, "scene.json is not the later writer's"
    assert _cameras_in_glb(out) == 2, "scene.glb and scene.json come from different runs"
    assert not [p.name for p in out.parent.iterdir() if ".tmp" in p.name], "temporaries left behind"


def test_an_output_group_is_committed_whole_or_not_at_all(tmp_path):
    """A failure in the block leaves no file and no temporary; a commit writes every file of the group."""
    from seqplanes.io.atomic import atomic_group

    paths = {"a": tmp_path / "x" / "a.txt", "b": tmp_path / "b.txt"}
    (tmp_path / "x").mkdir()
    with pytest.raises(RuntimeError), atomic_group(paths) as tmp:
        for key, p in tmp.items():
            p.write_text(key)
        raise RuntimeError("stop")
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == []
    with atomic_group(paths) as tmp:
        for key, p in tmp.items():
            p.write_text(key)
    assert {k: p.read_text() for k, p in paths.items()} == {"a": "a", "b": "b"}
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["a.txt", "b.txt"]
    umask = os.umask(0)
    os.umask(umask)
    assert {p.stat().st_mode & 0o777 for p in paths.values()} == {0o666 & ~umask}, "mkstemp's 0600 kept"


# ------------------------------------------------------------------------------------------------
# the progress bar's line: error and warning lines start a line of their own
# ------------------------------------------------------------------------------------------------


class FakeTty(io.StringIO):
    """stderr as a terminal: what the progress bars write to it stays in order with everything else."""

    def isatty(self) -> bool:
        return True


def screen_lines(text: str) -> list[str]:
    """The lines a terminal shows for ``text``: ``\\r`` goes back to column 0 and what follows overwrites."""
    lines = []
    for raw in text.split("\n"):
        line = ""
        for part in raw.split("\r"):
            line = part + line[len(part):]
        lines.append(line.rstrip())
    return [line for line in lines if line]


def _with_a_corrupt_second_frame(given, tmp: Path) -> Path:
    """The second frame's PNG signature broken: refused by the header check, inside the "reading" bar's loop (a list
    comprehension, whose frame the traceback keeps, bar included)."""
    seq = copy_seq(given, tmp)
    p = seq / "rgb" / "000001.png"
    p.write_bytes(b"not a PNG" + p.read_bytes()[9:])
    return seq


def as_terminal(monkeypatch) -> FakeTty:
    """sys.stderr a fake terminal and the CLI's own log handler in place (pytest's capture handlers set aside); call
    it in the test itself (pytest sets sys.stderr again between a fixture and the test)."""
    import logging

    tty = FakeTty()
    monkeypatch.setattr(sys, "stderr", tty)
    monkeypatch.setattr(logging.root, "handlers", [])
    monkeypatch.setattr(logging.root, "level", logging.WARNING)
    return tty


def test_an_error_during_a_progress_bar_starts_its_own_line(inputs, tmp_path, monkeypatch):  # noqa: F811
    """Before issue 28 the error came right after the bar's text: 'reading:  33%|... seqplanes reconstruct: error'."""
    seq = _with_a_corrupt_second_frame(inputs, tmp_path)
    terminal = as_terminal(monkeypatch)
    rc = cli.main(["reconstruct", str(seq), "-o", str(tmp_path / "out" / "scene.glb"), "--oracle"])
    text = terminal.getvalue()
    assert rc == 2, text
    assert "reading:" in text, "no progress bar was drawn: the case tests nothing"
    errors = [line for line in screen_lines(text) if "error" in line]
    assert len(errors) == 1 and errors[0].startswith("seqplanes reconstruct: error: "), text
    assert "is not a readable PNG or JPEG image" in errors[0], text


# ------------------------------------------------------------------------------------------------
# long inputs: a warning with the expected time, on its own line under the bar
# ------------------------------------------------------------------------------------------------


def test_a_very_long_input_warns_with_its_expected_time_on_a_line_of_its_own(inputs, tmp_path, monkeypatch):  # noqa: F811
    """The threshold (2000 frames) and the frames the rate is measured on (20) lowered to fit a 3-frame sequence;
    before issue 28 a 100 000-frame folder ran for hours without a word."""
    from seqplanes import pipeline

    monkeypatch.setattr(pipeline, "LONG_INPUT_FRAMES", 2, raising=False)
    monkeypatch.setattr(pipeline, "_RATE_FRAMES", 1, raising=False)
    seq = copy_seq(inputs, tmp_path)
    terminal = as_terminal(monkeypatch)
    rc = cli.main(["reconstruct", str(seq), "-o", str(tmp_path / "out" / "scene.glb"), "--oracle"])
    text = terminal.getvalue()
    assert rc == 0, text
    assert "frames:" in text, "no progress bar was drawn: the case tests nothing"
    warnings = [line for line in screen_lines(text) if "warning" in line]
    assert len(warnings) == 1 and warnings[0].startswith("warning: 3 frames: at the "), text
    assert "frames/s" in warnings[0] and "takes about" in warnings[0], text
    assert "--stride" in warnings[0] and "--max-frames" in warnings[0], "the flags, not the library's names"


# ------------------------------------------------------------------------------------------------
# frames that give no keypoints: their planes are the network's alone
# ------------------------------------------------------------------------------------------------


def _second_frame(kind: str):
    def fill(rgb: np.ndarray) -> np.ndarray:
        if kind == "black":
            return np.zeros_like(rgb)
        if kind == "flat":
            return np.full_like(rgb, (120, 160, 90))
        return np.random.default_rng(0).integers(0, 256, rgb.shape).astype(np.uint8)  # noise
    return fill


@pytest.mark.parametrize("kind", ["black", "flat", "noise"])
def test_a_frame_without_keypoints_is_named_in_a_warning(inputs, tmp_path, capsys, caplog, kind):  # noqa: F811
    """Before issue 28 such frames got the network's (here the oracle's) planes and no word; --poses auto asks for
    keypoints (the oracle's default is its own poses, no keypoints: then nothing is said)."""
    from PIL import Image

    seq = copy_seq(inputs, tmp_path)
    p = seq / "rgb" / "000001.png"
    Image.fromarray(_second_frame(kind)(np.asarray(Image.open(p).convert("RGB")))).save(p)
    with caplog.at_level("WARNING", logger="seqplanes"):
        rc = cli.main(["reconstruct", str(seq), "-o", str(tmp_path / "out" / "scene.glb"), "--oracle", "--poses",
                       "auto", "-q"])
    assert rc == 0, capsys.readouterr().err
    said = [r.getMessage() for r in caplog.records if "no keypoints" in r.getMessage()]
    assert len(said) == 1 and "000001.png" in said[0] and "the network's alone" in said[0], said


def test_frames_with_keypoints_get_no_such_warning(inputs, tmp_path, capsys, caplog):  # noqa: F811
    with caplog.at_level("WARNING", logger="seqplanes"):
        rc = cli.main(["reconstruct", str(copy_seq(inputs, tmp_path)), "-o", str(tmp_path / "out" / "scene.glb"),
                       "--oracle", "--poses", "auto", "-q"])
    assert rc == 0, capsys.readouterr().err
    assert not [r for r in caplog.records if "no keypoints" in r.getMessage()]


def test_per_pixel_planes_do_not_outlive_the_streaming_window(inputs, tmp_path, capsys, monkeypatch):  # noqa: F811
    """Before issue 28 every frame's FramePlanes (segmentation and depth: ~8 bytes per network pixel) stayed alive
    for the whole run whatever the outputs, ~0.2 MB a frame; now, with no recording or predictions file to use
    them, none is alive when fusion starts (and with a recording all are, which it draws)."""
    import gc
    import weakref

    from seqplanes import jobs
    from seqplanes.predictors.oracle import OraclePredictor

    made = []  # weak references to every FramePlanes the predictor made (a frozen dataclass: not hashable)
    encode = OraclePredictor.encode

    def tracked(self, index, image, K):
        planes, enc = encode(self, index, image, K)
        made.append(weakref.ref(planes))
        return planes, enc

    alive_at_fusion = []
    fuse = jobs.fuse

    def counting_fuse(predictions, *args, **kwargs):
        gc.collect()
        alive_at_fusion.append(sum(ref() is not None for ref in made))
        made.clear()
        return fuse(predictions, *args, **kwargs)

    monkeypatch.setattr(OraclePredictor, "encode", tracked)
    monkeypatch.setattr(jobs, "fuse", counting_fuse)
    seq = copy_seq(inputs, tmp_path)
    for extra in ([], ["--rrd", str(tmp_path / "out" / "scene.rrd")]):
        rc = cli.main(["reconstruct", str(seq), "-o", str(tmp_path / "out" / "scene.glb"), "--oracle", "-q", *extra])
        assert rc == 0, capsys.readouterr().err
    assert alive_at_fusion == [0, 3], alive_at_fusion
