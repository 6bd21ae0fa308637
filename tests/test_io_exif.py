"""io.frames and what a capture carries (issue 26): EXIF focal lengths (JPEG, HEIC) to K exactly, the EXIF orientation,
HEIC as an input, and the order of the intrinsics sources."""

import json
import math
import shutil

import numpy as np
import pytest
from _io_helpers import exif_bytes as _exif
from _io_helpers import exif_jpeg as _jpeg
from _io_helpers import pixel_blocks as _blocks
from PIL import Image

from seqplanes.errors import InputError
from seqplanes.io.frames import FULL_FRAME_DIAGONAL_MM, read_frames


def _K(fx, fy, w, h):
    return np.array([[fx, 0, w / 2], [0, fy, h / 2], [0, 0, 1.0]])


# --------------------------------------------------------------------------------------------------
# EXIF
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(72, 48), (64, 48), (48, 64)])  # 3:2, 4:3, portrait 3:4
def test_exif_35mm_focal_gives_K_exactly(tmp_path, size):
    for i in range(2):
        _jpeg(tmp_path / f"{i}.jpg", size, seed=i, FOCAL_35MM=26)
    f = read_frames(tmp_path)
    w, h = size
    # the diagonal convention: a 36 x 24 mm frame's diagonal field of view
    focal = 26 * math.hypot(w, h) / math.hypot(36, 24)
    np.testing.assert_allclose(f.K, _K(focal, focal, w, h), rtol=1e-12)
    assert f.intrinsics_source == "exif FocalLengthIn35mmFilm=26"
    assert FULL_FRAME_DIAGONAL_MM == pytest.approx(43.2666, abs=1e-4)
    if w * 2 == h * 3:  # on 3:2 images the 36 mm width convention agrees
        assert f.K[0, 0] == pytest.approx(26 / 36 * w, rel=1e-12)


def test_iphone_8_numbers_follow_the_diagonal_convention():
    # iPhone 8 main camera: 3.99 mm on 4032 x 3024 pixels of 1.22 um (4.92 x 3.69 mm); it writes 28 mm
    f_px = 3.99 / 1.22e-3
    diagonal = FULL_FRAME_DIAGONAL_MM * f_px / math.hypot(4032, 3024)
    width = 36 * f_px / 4032
    assert round(diagonal) == 28 and round(width) == 29


def test_exif_orientation_turns_the_frame_and_K(tmp_path):
    # stored 64 x 48 with orientation 6 (turn 90 deg clockwise): shown 48 x 64; the focal plane is 2x denser in
    # stored x than in stored y, so after the turn fy (stored x) is twice fx
    stored = _jpeg(tmp_path / "a.jpg", (64, 48), orientation=6, FOCAL_LENGTH=4.0, PLANE_X=200.0, PLANE_Y=100.0,
                   PLANE_UNIT=4)
    f = read_frames(tmp_path)
    assert (f.width, f.height) == (48, 64)
    image = f.images[0]
    assert image.shape == (64, 48, 3)
    # turned clockwise, as people see it (not anticlockwise)
    diff = lambda k: np.abs(image.astype(int) - np.rot90(stored, k).astype(int)).mean()  # noqa: E731
    assert diff(-1) < 8 < 40 < diff(1), (diff(-1), diff(1))
    np.testing.assert_allclose(f.K, _K(400.0, 800.0, 48, 64))
    assert f.intrinsics_source == "exif FocalLength=4mm FocalPlaneXResolution=200/mm"


def test_focal_plane_resolution_of_a_resized_copy(tmp_path):
    # 5 mm lens, 2540 pixels per inch on the sensor's 1280-pixel-wide image; this copy is 64 pixels wide
    _jpeg(tmp_path / "a.jpg", (64, 48), FOCAL_LENGTH=5.0, PLANE_X=2540.0, PLANE_Y=2540.0, PLANE_UNIT=2,
          PIXEL_X=1280, PIXEL_Y=960)
    f = read_frames(tmp_path)
    np.testing.assert_allclose(f.K, _K(25.0, 25.0, 64, 48))  # 5 mm * 100 px/mm / 20


def test_35mm_focal_wins_over_the_focal_plane(tmp_path):
    _jpeg(tmp_path / "a.jpg", (72, 48), FOCAL_35MM=36, FOCAL_LENGTH=5.0, PLANE_X=1.0, PLANE_UNIT=4)
    assert read_frames(tmp_path).K[0, 0] == pytest.approx(72.0)


def test_heic_is_a_readable_input_with_its_exif(tmp_path):
    from pillow_heif import register_heif_opener

    register_heif_opener()
    pixels = _blocks((64, 48))
    for i in range(2):
        Image.fromarray(pixels).save(tmp_path / f"{i}.heic", exif=_exif(FOCAL_35MM=24), quality=95)
    f = read_frames(tmp_path)
    assert f.names == ("0.heic", "1.heic") and (f.width, f.height) == (64, 48)
    np.testing.assert_allclose(f.K, _K(24 * 80 / FULL_FRAME_DIAGONAL_MM, 24 * 80 / FULL_FRAME_DIAGONAL_MM, 64, 48))
    assert np.abs(f.images[1].astype(int) - pixels).mean() < 6  # lossy, but the same picture


def test_truncated_or_fake_heic_is_refused_with_one_line(tmp_path):
    from pillow_heif import register_heif_opener

    register_heif_opener()
    Image.fromarray(_blocks((64, 48))).save(tmp_path / "full.heic")
    data = (tmp_path / "full.heic").read_bytes()
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "a.heic").write_bytes(data[:-10])  # the header holds, the pixels are cut
    with pytest.raises(InputError, match="cannot decode image .*a.heic") as e:
        read_frames(tmp_path / "cut", fov_deg=60).images[0]
    assert "\n" not in str(e.value)
    (tmp_path / "fake").mkdir()
    (tmp_path / "fake" / "a.heic").write_bytes(bytes(300))
    with pytest.raises(InputError, match="a.heic is not a readable PNG or JPEG image"):
        read_frames(tmp_path / "fake", fov_deg=60)


def test_corrupt_exif_holds_no_focal_and_warns_nothing(tmp_path, recwarn):
    good = _exif(FOCAL_35MM=26)
    Image.fromarray(_blocks((64, 48))).save(tmp_path / "a.jpg", exif=good[: len(good) - 6])  # cut inside the tag
    f = read_frames(tmp_path, intrinsics_required=False)
    assert f.K is None and not [w for w in recwarn if "EXIF" in str(w.message)]


def test_zoom_between_shots_is_refused(tmp_path):
    _jpeg(tmp_path / "a.jpg", FOCAL_35MM=26)
    _jpeg(tmp_path / "b.jpg", FOCAL_35MM=52)
    with pytest.raises(InputError, match="EXIF focal lengths differ.*a.jpg.*b.jpg"):
        read_frames(tmp_path)


def test_zero_or_missing_exif_focal_is_no_focal(tmp_path):
    _jpeg(tmp_path / "a.jpg", FOCAL_35MM=0, FOCAL_LENGTH=4.0)  # 0 = unknown; a focal length without a sensor size
    with pytest.raises(InputError, match="no focal length in their EXIF.*`fov_deg`"):
        read_frames(tmp_path)
    f = read_frames(tmp_path, intrinsics_required=False)
    assert f.K is None and f.intrinsics_source == ""


def test_implausible_exif_focal_is_ignored_with_a_warning(tmp_path, caplog):
    _jpeg(tmp_path / "a.jpg", FOCAL_35MM=65535)  # a 0.03 deg field of view: no camera
    with caplog.at_level("WARNING", logger="seqplanes"):
        f = read_frames(tmp_path, intrinsics_required=False)
    assert f.K is None and "ignoring it" in caplog.text and "field of view" in caplog.text


def test_frames_without_exif_beside_frames_with_it(tmp_path, caplog):
    _jpeg(tmp_path / "a.jpg", (72, 48), FOCAL_35MM=36)
    Image.fromarray(_blocks((72, 48), 1)).save(tmp_path / "b.png")
    with caplog.at_level("WARNING", logger="seqplanes"):
        f = read_frames(tmp_path)
    assert f.K[0, 0] == pytest.approx(72.0) and "1 of the 2 frames carry an EXIF focal length" in caplog.text


# --------------------------------------------------------------------------------------------------
# the order of the sources: --intrinsics > --fov > cameras.json > EXIF > estimated (features/calibration.py)
# --------------------------------------------------------------------------------------------------


def test_order_of_the_intrinsics_sources(tmp_path):
    bare = tmp_path / "bare"
    bare.mkdir()
    for i in range(3):
        _jpeg(bare / f"{i}.jpg", (64, 48), seed=i, FOCAL_35MM=30)
    (tmp_path / "K.txt").write_text("50 51 32 24")
    assert read_frames(bare, intrinsics=tmp_path / "K.txt").K[1, 1] == 51
    assert read_frames(bare, fov_deg=60).intrinsics_source == "--fov 60"
    exif = read_frames(bare, intrinsics_required=False)
    assert exif.intrinsics_source == "exif FocalLengthIn35mmFilm=30"
    seq = tmp_path / "seq"
    shutil.copytree(bare, seq / "rgb")
    (seq / "cameras.json").write_text(json.dumps({"width": 64, "height": 48, "K": _K(40, 40, 32, 24).tolist(),
                                                  "frames": [{"name": f"{i}.jpg"} for i in range(3)]}))
    f = read_frames(seq)
    assert f.intrinsics_source == "cameras.json" and f.K[0, 0] == 40
