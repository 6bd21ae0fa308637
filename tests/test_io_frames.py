"""io.frames: sequence folders and bare folders, intrinsics sources, stride/max-frames, lazy loading, and an
InputError naming the file and the fix for every bad input."""

import json
from pathlib import Path

import numpy as np
import pytest
from _io_helpers import room, write_sequence
from PIL import Image

from seqplanes import geometry
from seqplanes.errors import InputError
from seqplanes.io.frames import ImageSource, read_frames, read_intrinsics_file, read_tum_poses
from seqplanes.io.sequence_folder import natural_key

TUM = Path(__file__).resolve().parents[1] / "examples" / "tum_fr3_office_17"


def _images(folder: Path, names, size=(32, 24), fmt=None):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for n in names:
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(folder / n, format=fmt)
    return folder


def test_sequence_folder_with_poses(tmp_path):
    _, frames = room(n_frames=3)
    seq = write_sequence(tmp_path / "seq", frames)
    (seq / "planes").mkdir()
    for n in frames.names:
        Image.fromarray(np.full((frames.height, frames.width), 7, np.uint16)).save(seq / "planes" / n)
    f = read_frames(seq)
    assert f.names == frames.names and len(f) == 3 and f.intrinsics_source == "cameras.json"
    np.testing.assert_allclose(f.K, frames.K)
    np.testing.assert_allclose(f.gt_world_from_cam, frames.gt_world_from_cam, atol=1e-12)
    assert isinstance(f.images, ImageSource) and len(f.images) == 3
    np.testing.assert_array_equal(f.images[1], frames.images[1])
    np.testing.assert_array_equal(f.images[-1], frames.images[2])
    assert f.gt_plane_ids is not None and f.gt_plane_ids[0].dtype == np.uint16 and f.gt_plane_ids[0][0, 0] == 7


def test_partial_poses_give_no_ground_truth(tmp_path):
    _, frames = room(n_frames=3)
    seq = write_sequence(tmp_path / "seq", frames)
    cams = json.loads((seq / "cameras.json").read_text())
    del cams["frames"][1]["world_from_cam"]
    (seq / "cameras.json").write_text(json.dumps(cams))
    assert read_frames(seq).gt_world_from_cam is None


def test_natural_sort_jpeg_stride_and_max_frames(tmp_path):
    names = ["f10.jpg", "f2.png", "f1.jpeg", "F3.JPG", "f20.png", "notes.txt"]
    d = _images(tmp_path / "imgs", [n for n in names if not n.endswith(".txt")])
    (d / "notes.txt").write_text("not an image")
    f = read_frames(d, fov_deg=60)
    assert f.names == ("f1.jpeg", "f2.png", "F3.JPG", "f10.jpg", "f20.png")
    assert f.intrinsics_source == "--fov 60"
    np.testing.assert_allclose(f.K, geometry.intrinsics_from_fov(60, 32, 24))
    assert f.images[3].shape == (24, 32, 3) and f.images[3].dtype == np.uint8
    assert read_frames(d, fov_deg=60, stride=2).names == ("f1.jpeg", "F3.JPG", "f20.png")
    assert read_frames(d, fov_deg=60, stride=2, max_frames=2).names == ("f1.jpeg", "F3.JPG")
    assert sorted(["a10", "a9", "a100"], key=natural_key) == ["a9", "a10", "a100"]


def test_exif_orientation_is_applied(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    pixels = np.zeros((24, 32, 3), np.uint8)
    pixels[0, 0] = 255  # a marker in the stored top-left corner
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display"
    Image.fromarray(pixels).save(d / "portrait.jpg", exif=exif, quality=100)
    f = read_frames(d, fov_deg=60)
    assert (f.width, f.height) == (24, 32)
    img = f.images[0]
    assert img.shape == (32, 24, 3)
    assert img[0, -1].mean() > 100 and img[0, 0].mean() < 60  # the marker moved to the displayed top-right


def test_intrinsics_file_forms(tmp_path):
    d = _images(tmp_path / "imgs", ["0.png"])
    (tmp_path / "k4.txt").write_text("# fx fy cx cy\n500, 510, 16 12\n")
    (tmp_path / "k9.txt").write_text("[[500, 0, 16],\n [0, 510, 12],\n [0, 0, 1]]\n")
    want = np.array([[500, 0, 16], [0, 510, 12], [0, 0, 1.0]])
    for name in ("k4.txt", "k9.txt"):
        f = read_frames(d, intrinsics=tmp_path / name)
        np.testing.assert_array_equal(f.K, want)
        assert f.intrinsics_source == f"--intrinsics {tmp_path / name}"
    # --intrinsics overrides cameras.json
    _, frames = room(n_frames=1)
    seq = write_sequence(tmp_path / "seq", frames)
    (tmp_path / "k.txt").write_text("40 40 32 24")
    assert read_frames(seq, intrinsics=tmp_path / "k.txt").K[0, 0] == 40


def test_tum_poses_from_the_real_example():
    f = read_frames(TUM / "rgb", intrinsics=TUM / "K.txt", gt_poses_tum=TUM / "poses_at_frames.txt", max_frames=3)
    assert f.names[0] == "1341847980.722988.png" and f.gt_world_from_cam.shape == (3, 4, 4)
    # first line: 1341847980.722988 -0.6832 2.6909 1.7373 0.0003 0.8617 -0.5072 -0.0145 (camera-to-world)
    T = f.gt_world_from_cam[0]
    np.testing.assert_allclose(T[:3, 3], [-0.6832, 2.6909, 1.7373])
    q = np.array([0.0003, 0.8617, -0.5072, -0.0145])
    np.testing.assert_allclose(T[:3, :3], geometry.quat_to_matrix(q), atol=1e-12)
    np.testing.assert_allclose(f.K, [[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])
    assert len(read_tum_poses(TUM / "poses_at_frames.txt")) == 17


def _truncated_png(path: Path):
    _images(path.parent, [path.name], size=(32, 24))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _case(tmp_path: Path, kind: str):
    """(args for read_frames, the file the message must name, a word of the fix)."""
    d = tmp_path / "in"
    if kind == "missing":
        return dict(path=tmp_path / "nope", fov_deg=60), "nope", "does not exist"
    if kind == "empty":
        d.mkdir()
        return dict(path=d, fov_deg=60), str(d), "no PNG or JPEG"
    if kind == "not_a_folder":
        _images(d, ["a.png"])
        return dict(path=d / "a.png", fov_deg=60), "a.png", "not a folder"
    if kind == "truncated":
        _images(d, ["a.png"])
        _truncated_png(d / "b.png")
        return dict(path=d, fov_deg=60), "b.png", "corrupt or truncated"
    if kind == "garbage":
        _images(d, ["a.png"])
        (d / "b.jpg").write_bytes(b"\x00" * 200)
        return dict(path=d, fov_deg=60), "b.jpg", "not a readable"
    if kind == "sixteen_bit":
        d.mkdir()
        Image.fromarray(np.zeros((24, 32), np.uint16)).save(d / "depth.png")
        return dict(path=d, fov_deg=60), "depth.png", "8-bit"
    if kind == "mixed":
        _images(d, ["a.png"])
        _images(d, ["b.png"], size=(30, 24))
        return dict(path=d, fov_deg=60), "b.png", "mixed resolutions"
    if kind == "no_intrinsics":
        _images(d, ["a.png"])
        return dict(path=d), str(d), "`intrinsics`"
    if kind == "intrinsics_missing":
        _images(d, ["a.png"])
        return dict(path=d, intrinsics=tmp_path / "K.txt"), "K.txt", "does not exist"
    if kind == "intrinsics_count":
        _images(d, ["a.png"])
        (tmp_path / "K.txt").write_text("1 2 3 4 5")
        return dict(path=d, intrinsics=tmp_path / "K.txt"), "K.txt", "holds 5 numbers"
    if kind == "intrinsics_words":
        _images(d, ["a.png"])
        (tmp_path / "K.txt").write_text("fx=500 fy=500")
        return dict(path=d, intrinsics=tmp_path / "K.txt"), "K.txt", "non-numbers"
    if kind == "intrinsics_negative":
        _images(d, ["a.png"])
        (tmp_path / "K.txt").write_text("-500 500 16 12")
        return dict(path=d, intrinsics=tmp_path / "K.txt"), "K.txt", "positive"
    if kind == "both_intrinsics":
        _images(d, ["a.png"])
        (tmp_path / "K.txt").write_text("500 500 16 12")
        return dict(path=d, intrinsics=tmp_path / "K.txt", fov_deg=60), "`fov_deg`", "not both"
    if kind == "bad_fov":
        _images(d, ["a.png"])
        return dict(path=d, fov_deg=0.0), "`fov_deg`", "between 1 and 179"
    if kind in ("cameras_size", "cameras_json", "cameras_no_rgb"):
        _, frames = room(n_frames=1)
        write_sequence(d, frames)
        if kind == "cameras_size":
            cams = json.loads((d / "cameras.json").read_text())
            cams["width"] = 100
            (d / "cameras.json").write_text(json.dumps(cams))
            return dict(path=d), "cameras.json", "fix width/height"
        if kind == "cameras_json":
            (d / "cameras.json").write_text("{oops")
            return dict(path=d), "cameras.json", "not valid JSON"
        for p in (d / "rgb").iterdir():
            p.rename(d / p.name)
        (d / "rgb").rmdir()
        return dict(path=d), "rgb", "no rgb/ folder"
    if kind == "stride":
        _images(d, ["a.png"])
        return dict(path=d, fov_deg=60, stride=0), "`stride`", "positive"
    if kind == "tum_unmatched":
        _images(d, ["1341847980.000000.png"])
        return dict(path=d, fov_deg=60, gt_poses_tum=TUM / "poses_at_frames.txt"), "poses_at_frames.txt", "no pose"
    raise AssertionError(kind)


BAD = ["missing", "empty", "not_a_folder", "truncated", "garbage", "sixteen_bit", "mixed", "no_intrinsics",
       "intrinsics_missing", "intrinsics_count", "intrinsics_words", "intrinsics_negative", "both_intrinsics",
       "bad_fov", "cameras_size", "cameras_json", "cameras_no_rgb", "stride", "tum_unmatched"]


@pytest.mark.parametrize("kind", BAD)
def test_bad_input_names_the_file_and_the_fix(tmp_path, kind):
    kwargs, name, fix = _case(tmp_path, kind)
    with pytest.raises(InputError) as e:
        read_frames(**kwargs)
    assert name in str(e.value) and fix in str(e.value), str(e.value)


def test_truncated_jpeg_fails_when_decoded_with_the_file_named(tmp_path):
    # JPEG headers carry no checksum, so a cut-off body only shows when decoding; it still names the file
    d = _images(tmp_path / "in", ["a.jpg"], size=(64, 48), fmt="JPEG")
    data = (d / "a.jpg").read_bytes()
    (d / "a.jpg").write_bytes(data[: len(data) // 3])
    f = read_frames(d, fov_deg=60)
    with pytest.raises(InputError, match="a.jpg"):
        f.images[0]


def test_intrinsics_reader_rejects_skew(tmp_path):
    (tmp_path / "K.txt").write_text("500 3 16\n0 500 12\n0 0 1")
    with pytest.raises(InputError, match="no skew"):
        read_intrinsics_file(tmp_path / "K.txt")


@pytest.mark.parametrize(("key", "value", "fix"), [
    ("K", "fx fy cx cy", "matrix of numbers"), ("K", [[500, 0, 16], [0, 500, 12]], "got shape (2, 3)"),
    ("K", [[500, 0, 16], [0, float("nan"), 12], [0, 0, 1]], "finite 3x3"),
    ("world_from_cam", [["a"] * 4] * 4, "matrix of numbers"),
    ("world_from_cam", np.eye(3).tolist(), "got shape (3, 3)"),
])
def test_cameras_json_matrices_must_be_finite_numbers_of_the_right_shape(tmp_path, key, value, fix):
    _, frames = room(n_frames=2)
    seq = write_sequence(tmp_path / "seq", frames)
    cams = json.loads((seq / "cameras.json").read_text())
    if key == "K":
        cams["K"] = value
    else:
        for f in cams["frames"]:
            f["world_from_cam"] = value
    (seq / "cameras.json").write_text(json.dumps(cams))
    with pytest.raises(InputError, match=r"cameras\.json") as e:
        read_frames(seq)
    assert key in str(e.value) and fix in str(e.value), str(e.value)
