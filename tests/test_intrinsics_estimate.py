"""calibration: the focal length estimated from the frames when the capture carries none (issue 26), against synthetic
ground truth and examples/room with K hidden; frames that give no estimate refused with one line (exit 2, nothing
written); reconstruct end to end with K from EXIF and estimated."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from _io_helpers import _raycast, textured_image
from _io_helpers import exif_bytes as _exif
from _io_helpers import exif_jpeg as _jpeg
from PIL import Image

from seqplanes import cli, geometry
from seqplanes.errors import InputError
from seqplanes.features import calibration
from seqplanes.features.sift import SiftOptions
from seqplanes.io.frames import FULL_FRAME_DIAGONAL_MM, read_frames

ROOM = Path(__file__).resolve().parents[1] / "examples" / "room"


def _K(fx, fy, w, h):
    return np.array([[fx, 0, w / 2], [0, fy, h / 2], [0, 0, 1.0]])


# --------------------------------------------------------------------------------------------------
# the estimate
# --------------------------------------------------------------------------------------------------


def _synthetic_frames(n=6, size=(160, 120), fov=55.0, translate=True):
    """A textured box room seen from ``n`` poses sweeping yaw and pitch at its floor-back-wall corner (or turning
    about one centre, ``translate=False``); ``(images, K)``."""
    w, h = size
    K = geometry.intrinsics_from_fov(fov, w, h)
    images = []
    for i in range(n):
        s = i / (n - 1)
        R = geometry.so3_exp([np.radians(-20 + 8 * np.sin(2 * np.pi * s)), np.radians(-20 + 40 * s),
                              np.radians(3 * np.cos(2 * np.pi * s))])
        t = [-0.6 + 1.2 * s, 0.3 - 0.2 * np.sin(np.pi * s), 0.4 * s] if translate else [0.0, 0.3, 0.2]
        T = geometry.make_pose(R, t)
        ids, depth = _raycast(T, K, w, h)
        images.append(textured_image(T, K, w, h, ids, depth))
    return images, K


SMALL = calibration.CalibrationOptions(sift=SiftOptions(max_features=512, num_threads=2))


@pytest.fixture(scope="module")
def synthetic():
    return _synthetic_frames()


def test_focal_estimated_within_5_percent_on_a_synthetic_sequence(synthetic):
    images, K = synthetic
    e = calibration.estimate_intrinsics(images, 160, 120, SMALL)
    assert abs(e.focal_px / K[0, 0] - 1) < 0.05, (e.focal_px, K[0, 0], e)
    np.testing.assert_allclose(e.K[:, 2], [80, 60, 1])
    assert e.frames == 6 and e.pairs >= SMALL.min_pairs and e.spread < SMALL.max_spread
    assert e.source.startswith("estimated from 6 frames (")


@pytest.mark.parametrize("change, outcome", [
    ({"focal_range": (2.0, 4.0)}, "end of the range"),  # the true focal (1.0x the longer side) lies below it
    ({"max_spread": 1e-9}, "pairs disagree"),
    ({"max_refine_change": 1e-9}, "essential sweep"),  # the bundle adjustment's value is not taken
    ({"refine": False}, "essential sweep"),
])
def test_each_branch_of_the_estimate(synthetic, change, outcome):
    import dataclasses

    images, K = synthetic
    options = dataclasses.replace(SMALL, **change)
    if outcome == "essential sweep":
        e = calibration.estimate_intrinsics(images, 160, 120, options)
        assert e.method == outcome and e.focal_px == e.sweep_focal_px and abs(e.focal_px / K[0, 0] - 1) < 0.05
    else:
        with pytest.raises(InputError, match=outcome + ".*`fov_deg`"):
            calibration.estimate_intrinsics(images, 160, 120, options)


def test_sweep_focal_finds_the_focal_of_exact_fundamental_matrices():
    K = _K(250.0, 250.0, 160, 120)
    Fs = []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        R, t = geometry.so3_exp(rng.normal(0, 0.2, 3)), rng.normal(0, 1, 3)
        E = np.cross(np.eye(3), t / np.linalg.norm(t)) @ R
        Fs.append(np.linalg.inv(K).T @ E @ np.linalg.inv(K))
    focal, spread, inside = calibration.sweep_focal(Fs, [100] * 4, 160, 120)
    assert inside and abs(focal / 250 - 1) < 2e-3 and spread < 5e-3
    # outside the searched range: the minimum sits at its end
    assert not calibration.sweep_focal(Fs, [100] * 4, 160, 120, focal_range=(2.0, 4.0))[2]


def test_focal_estimated_within_5_percent_on_examples_room_with_K_hidden():
    frames = read_frames(ROOM)
    e = calibration.estimate_intrinsics(frames.images, frames.width, frames.height)
    assert abs(e.focal_px / frames.K[0, 0] - 1) < 0.05, (e.focal_px, frames.K[0, 0], e)
    # the bundle adjustment registered every frame, so its value is the one kept; the sweep alone was close too
    assert e.method == "bundle adjustment" and e.registered == len(frames)
    assert abs(e.sweep_focal_px / frames.K[0, 0] - 1) < 0.05


def test_essential_criterion_is_zero_at_the_true_focal_only():
    K = _K(300.0, 300.0, 160, 120)
    R, t = geometry.so3_exp([0.1, -0.2, 0.05]), np.array([0.3, 0.1, 0.05])
    E = np.cross(np.eye(3), t / np.linalg.norm(t)) @ R  # [t]x R
    F = np.linalg.inv(K).T @ E @ np.linalg.inv(K)
    c = calibration.essential_criterion(F, np.array([200.0, 300.0, 450.0]), 80, 60)
    assert c[1] < 1e-9 and c[0] > 0.01 and c[2] > 0.01


def test_frames_with_a_K_are_not_estimated_again(tmp_path):
    _jpeg(tmp_path / "a.jpg", FOCAL_35MM=30)
    frames = read_frames(tmp_path, intrinsics_required=False)
    out, estimate = calibration.with_intrinsics(frames)
    assert out is frames and estimate is None and frames.intrinsics_source == "exif FocalLengthIn35mmFilm=30"


def test_pure_rotation_gives_no_estimate():
    images, _ = _synthetic_frames(n=5, translate=False)
    with pytest.raises(InputError, match="0 of the pairs.*general two-view geometry.*`fov_deg`"):
        calibration.estimate_intrinsics(images, 160, 120, SMALL)


def test_textureless_frames_give_no_estimate():
    flat = [np.full((48, 64, 3), 128, np.uint8)] * 4
    with pytest.raises(InputError, match="0 of the pairs among 4 frames"):
        calibration.estimate_intrinsics(flat, 64, 48)


@pytest.mark.parametrize("n", [1, 2])
def test_too_few_frames_give_no_estimate(tmp_path, capsys, n):
    """A bare folder of two PNGs without K: one line asking for --fov, exit 2, nothing written."""
    images, _ = _synthetic_frames(n=3)
    src = tmp_path / "pngs"
    src.mkdir()
    for i in range(n):
        Image.fromarray(images[i]).save(src / f"{i}.png")
    out = tmp_path / "out"
    rc = cli.main(["reconstruct", str(src), "-o", str(out / "scene.glb"), "-q"])
    _, err = capsys.readouterr()
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f"{n} frame" in lines[0] and "at least 3" in lines[0] and "--fov" in lines[0], err
    assert not out.exists()


# --------------------------------------------------------------------------------------------------
# end to end
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    import torch

    from seqplanes.model import weights
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network

    torch.manual_seed(0)
    return weights.save(Network(ModelConfig.tiny()).eval(), tmp_path_factory.mktemp("w") / "tiny.safetensors")


def test_reconstruct_jpegs_with_only_exif(tmp_path, capsys, random_weights):
    images, _ = _synthetic_frames(n=3)
    src = tmp_path / "jpegs"
    src.mkdir()
    for i, im in enumerate(images):
        Image.fromarray(im).save(src / f"{i:03d}.jpg", exif=_exif(FOCAL_35MM=33), quality=95)
    out = tmp_path / "out"
    rc = cli.main(["reconstruct", str(src), "-o", str(out / "scene.glb"), "--weights", str(random_weights),
                   "--size", "64x64"])
    stdout, err = capsys.readouterr()
    assert rc == 0, err
    focal = 33 * math.hypot(160, 120) / FULL_FRAME_DIAGONAL_MM
    info = json.loads((out / "scene.json").read_text())
    np.testing.assert_allclose(info["K"], _K(focal, focal, 160, 120))
    assert info["info"]["intrinsics_source"] == "exif FocalLengthIn35mmFilm=33"
    assert info["info"]["intrinsics"] == {"source": "exif FocalLengthIn35mmFilm=33", "fx": focal, "fy": focal,
                                          "cx": 80.0, "cy": 60.0}
    assert f"K from exif FocalLengthIn35mmFilm=33: fx {focal:.1f}, fy {focal:.1f}, cx 80.0, cy 60.0)" in stdout


def test_reconstruct_estimates_K_without_exif(tmp_path, capsys, random_weights):
    images, K = _synthetic_frames()
    src = tmp_path / "pngs"
    src.mkdir()
    for i, im in enumerate(images):
        Image.fromarray(im).save(src / f"{i:03d}.png")
    out = tmp_path / "out"
    rc = cli.main(["reconstruct", str(src), "-o", str(out / "scene.glb"), "--weights", str(random_weights),
                   "--size", "64x64"])
    stdout, err = capsys.readouterr()
    assert rc == 0, err
    info = json.loads((out / "scene.json").read_text())
    intr = info["info"]["intrinsics"]
    assert intr["source"].startswith("estimated from 6 frames (") and intr["estimate"]["frames"] == 6
    assert abs(intr["fx"] / K[0, 0] - 1) < 0.05 and intr["fx"] == intr["fy"] == info["K"][0][0]
    assert "K from estimated from 6 frames" in stdout and "calibration" in stdout
