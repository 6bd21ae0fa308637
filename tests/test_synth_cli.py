"""`seqplanes synth`: byte-identical output for a seed, and bad arguments -> exit 2 with nothing left behind."""

import hashlib
import json

import pytest

from seqplanes.cli import main


def digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("style", ["procedural", "catalogue"])
def test_same_seed_gives_byte_identical_output(tmp_path, style, tiny_catalog):
    args = ["synth", "--sequences", "2", "--frames", "3", "--mode", "sparse", "--size", "64x48", "-q",
            "--style", style] + (["--assets", str(tiny_catalog.parent)] if style == "catalogue" else [])
    assert main(args + ["-o", str(tmp_path / "a"), "--seed", "4"]) == 0
    assert main(args + ["-o", str(tmp_path / "b"), "--seed", "4"]) == 0
    assert main(args + ["-o", str(tmp_path / "c"), "--seed", "5"]) == 0
    a, b, c = digest(tmp_path / "a"), digest(tmp_path / "b"), digest(tmp_path / "c")
    assert len(a) == 2 * (3 * 3 + 3)  # per sequence: 3 frames x (rgb, depth, planes) + 3 json files
    assert a == b
    assert a["seq_0000/rgb/000000.png"] != c["seq_0000/rgb/000000.png"]
    assert a["seq_0000/rgb/000000.png"] != a["seq_0001/rgb/000000.png"]
    cams = json.loads((tmp_path / "a" / "seq_0001" / "cameras.json").read_text())
    assert (cams["width"], cams["height"]) == (64, 48) and len(cams["frames"]) == 3
    room = json.loads((tmp_path / "a" / "seq_0000" / "planes.json").read_text())["room"]
    assert room["style"] == style and (style == "procedural" or room["catalog"] and room["room_type"])


def test_auto_style_without_a_catalogue_is_procedural(tmp_path, tiny_catalog, monkeypatch):
    """--style auto: procedural where none is installed (the tests set SEQPLANES_ASSETS=none), the catalogue when
    SEQPLANES_ASSETS points at one."""
    args = ["synth", "--frames", "1", "--size", "32x24", "-q"]
    assert main(args + ["-o", str(tmp_path / "a")]) == 0
    assert json.loads((tmp_path / "a" / "seq_0000" / "planes.json").read_text())["room"]["style"] == "procedural"
    monkeypatch.setenv("SEQPLANES_ASSETS", str(tiny_catalog.parent))
    assert main(args + ["-o", str(tmp_path / "b")]) == 0
    assert json.loads((tmp_path / "b" / "seq_0000" / "planes.json").read_text())["room"]["style"] == "catalogue"


def test_catalogue_style_without_a_catalogue_exits_2(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "out"
    assert main(["synth", "-o", str(out), "--frames", "1", "--size", "32x24", "-q", "--style", "catalogue",
                 "--assets", str(empty)]) == 2
    err = capsys.readouterr().err
    assert "no Sweet Home 3D catalogue" in err and "make assets" in err
    assert not out.exists()


def test_into_an_existing_empty_folder(tmp_path):
    (tmp_path / "out").mkdir()
    assert main(["synth", "-o", str(tmp_path / "out"), "--frames", "1", "--size", "32x24", "-q"]) == 0
    assert (tmp_path / "out" / "seq_0000" / "rgb" / "000000.png").is_file()
    assert json.loads((tmp_path / "out" / "seq_0000" / "pairs.json").read_text())["pairs"] == []  # one frame


@pytest.mark.parametrize("extra,message", [
    (["--size", "0x48"], "size"),
    (["--size", "64x0"], "size"),
    (["--size", "64"], "WxH"),
    (["--sequences", "-1"], "--sequences"),
    (["--sequences", "0"], "--sequences"),
    (["--frames", "-3"], "--frames"),
    (["--mode", "walk"], "--mode"),
    (["--fov", "0"], "--fov"),
    (["--style", "cartoon"], "--style"),
    (["--motion-blur", "2"], "--shutter-samples"),
    (["--shutter-samples", "0"], "--shutter-samples"),
    (["--shutter-samples", "4", "--motion-blur", "-1"], "max_blur_px"),
])
def test_bad_arguments_exit_2_and_write_nothing(tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    assert main(["synth", "-o", str(out), "--size", "32x24", "--frames", "2", "-q"] + extra) == 2
    err = capsys.readouterr().err
    assert "error" in err and message in err
    assert list(tmp_path.iterdir()) == []


def test_unwritable_output_exits_2(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    assert main(["synth", "-o", str(blocker / "out"), "--frames", "2", "--size", "32x24", "-q"]) == 2
    assert "error" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_existing_output_is_refused_and_kept(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    assert main(["synth", "-o", str(out), "--frames", "2", "--size", "32x24", "-q"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["mine.txt"] and (out / "mine.txt").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary folder left beside it


def test_a_shutter_changes_the_colour_only_and_is_recorded(tmp_path):
    args = ["synth", "--frames", "3", "--size", "48x36", "--seed", "3", "--style", "procedural", "-q"]
    assert main(args + ["-o", str(tmp_path / "plain")]) == 0
    assert main(args + ["-o", str(tmp_path / "shut"), "--shutter-samples", "4", "--motion-blur", "2"]) == 0
    plain, shut = digest(tmp_path / "plain"), digest(tmp_path / "shut")
    assert plain.keys() == shut.keys()
    for name in plain:  # ground truth byte-identical, every colour frame different, cameras.json says why
        assert (plain[name] != shut[name]) == (name.startswith("seq_0000/rgb/") or name.endswith("cameras.json"))
    cams = json.loads((tmp_path / "shut" / "seq_0000" / "cameras.json").read_text())
    assert cams["shutter"] == {"samples": 4, "max_blur_px": 2.0, "blur_prob": 0.5}
    assert "shutter" not in json.loads((tmp_path / "plain" / "seq_0000" / "cameras.json").read_text())
