"""Weights files (safetensors + config metadata) and the NetworkPredictor wrapper."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from seqplanes import geometry
from seqplanes.errors import InputError
from seqplanes.model import weights
from seqplanes.model.config import ModelConfig
from seqplanes.model.network import Network
from seqplanes.predictors.network import NetworkPredictor, resize_image


def _net(seed: int = 0, **overrides) -> Network:
    torch.manual_seed(seed)
    net = Network(ModelConfig.tiny(**overrides)).eval()
    with torch.no_grad():  # move the pose head off its near-identity init so the comparison is meaningful
        for p in net.pair_head.mlp.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return net


def _outputs(net: Network):
    g = torch.Generator().manual_seed(3)
    x = torch.rand(2, 3, 64, 96, generator=g)
    K = torch.tensor([[80.0, 0, 48], [0, 80, 32], [0, 0, 1]]).expand(2, 3, 3)
    with torch.no_grad():
        return net(x, K, x.flip(-1), K)


def test_round_trip_is_exact(tmp_path):
    net = _net(pixel_decoder={"kind": "deformable"})
    path = weights.save(net, tmp_path / "w.safetensors", metadata={"steps": 12, "note": "test"})
    meta = weights.read_metadata(path)
    assert meta["format"] == "seqplanes.weights/1" and meta["dtype"] == "float32"
    assert json.loads(meta["steps"]) == 12 and meta["note"] == "test"
    assert ModelConfig.from_json(meta["config"]) == net.config
    loaded = weights.load(path)
    assert loaded.config == net.config and not loaded.training
    a, b = _outputs(net), _outputs(loaded)
    for key in ("mask_logits", "params", "logits", "depth_maps"):
        assert torch.equal(a["a"][key], b["a"][key])
    assert torch.equal(a["pair"]["cam_a_from_cam_b"], b["pair"]["cam_a_from_cam_b"])


def test_fp16_file_is_smaller_and_close(tmp_path):
    net = _net()
    p32 = weights.save(net, tmp_path / "w32.safetensors")
    p16 = weights.save(net, tmp_path / "w16.safetensors", fp16=True)
    assert p16.stat().st_size < 0.6 * p32.stat().st_size
    assert weights.read_metadata(p16)["dtype"] == "float16"
    loaded = weights.load(p16)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    a, b = _outputs(net), _outputs(loaded)
    assert torch.allclose(a["a"]["mask_logits"], b["a"]["mask_logits"], atol=0.05, rtol=0.02)
    assert torch.allclose(a["pair"]["cam_a_from_cam_b"], b["pair"]["cam_a_from_cam_b"], atol=0.02)


def test_bad_files_are_input_errors(tmp_path):
    from safetensors.torch import save_file

    with pytest.raises(InputError, match="neither an existing file nor a shipped"):
        weights.load(tmp_path / "missing.safetensors")
    with pytest.raises(InputError, match="neither an existing file nor a shipped"):
        weights.load("no-such-weights-name")
    (tmp_path / "corrupt.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{garbage")
    with pytest.raises(InputError, match="not a readable safetensors"):
        weights.load(tmp_path / "corrupt.safetensors")
    save_file({"x": torch.zeros(2)}, str(tmp_path / "other.safetensors"), metadata={"format": "pt"})
    with pytest.raises(InputError, match="not a seqplanes weights file"):
        weights.load(tmp_path / "other.safetensors")
    # a file whose tensors do not fit its own config
    net = _net()
    state = {k: v.contiguous() for k, v in net.state_dict().items()}
    meta = {"format": weights.FORMAT, "config": ModelConfig.tiny(hidden=64).to_json()}
    save_file(state, str(tmp_path / "mismatch.safetensors"), metadata=meta)
    with pytest.raises(InputError, match="do not match its own config"):
        weights.load(tmp_path / "mismatch.safetensors")
    meta["config"] = json.dumps({"hidden": 32, "colour": "red"})
    save_file(state, str(tmp_path / "badcfg.safetensors"), metadata=meta)
    with pytest.raises(InputError, match="invalid model config"):
        weights.load(tmp_path / "badcfg.safetensors")


def test_a_preset_is_built_directly_and_any_other_config_on_the_meta_device(tmp_path):
    """Loading the shipped weights (the ``cpu`` preset) builds the network once, without the meta-device check
    whose random initialisers import ``torch._dynamo`` (~2 s of every command's start); a preset's file whose
    tensors do not fit it is still refused, and so is a custom config's (checked on the meta device)."""
    import subprocess
    import sys

    from safetensors.torch import save_file

    code = ("import sys; from seqplanes.model import weights; net = weights.load(); "
            "print(net.config == weights.ModelConfig.cpu(), 'torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["True", "False"]
    state = {k: v.contiguous() for k, v in _net().state_dict().items()}  # a tiny network's tensors ...
    for config in (ModelConfig.cpu(), ModelConfig.tiny(hidden=48)):  # ... under a preset's and a custom config
        save_file(state, str(tmp_path / "w.safetensors"), metadata={"format": weights.FORMAT,
                                                                   "config": config.to_json()})
        with pytest.raises(InputError, match="do not match its own config"):
            weights.load(tmp_path / "w.safetensors")


def test_shipped_names_resolve(tmp_path, monkeypatch):
    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path)
    weights.save(_net(), tmp_path / "mine.safetensors")
    assert weights.shipped_weights() == ["mine"]
    assert weights.resolve("mine") == tmp_path / "mine.safetensors"
    assert isinstance(weights.load("mine"), Network)


def test_reserved_metadata_keys_are_refused(tmp_path):
    with pytest.raises(ValueError, match="reserved"):
        weights.save(_net(), tmp_path / "w.safetensors", metadata={"config": "x"})


# -- predictor -----------------------------------------------------------------------------------------


def test_resize_image_keeps_values_and_shape():
    img = np.full((48, 64, 3), 200, dtype=np.uint8)
    x = resize_image(img, (32, 32))
    assert tuple(x.shape) == (1, 3, 32, 32) and torch.allclose(x, torch.full_like(x, 200 / 255))
    with pytest.raises(ValueError, match="uint8"):
        resize_image(img.astype(np.float32), (32, 32))


def test_network_predictor_encode_and_pair():
    net = _net()
    pred = NetworkPredictor(net, input_size=(96, 64), theta=0.0)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    K = np.array([[150.0, 0, 80], [0, 150, 60], [0, 0, 1]])
    planes, enc = pred.encode(0, img, K)
    np.testing.assert_allclose(planes.K, geometry.scale_intrinsics(K, 96 / 160, 64 / 120))
    assert planes.segmentation.shape == (64, 96)
    assert planes.num_planes >= 0 and len(planes.query_index) == planes.num_planes
    planes_b, enc_b = pred.encode(1, img[:, ::-1].copy(), K)
    pair = pred.pair(0, enc, 1, enc_b, planes, planes_b)
    assert (pair.a, pair.b) == (0, 1) and pair.cam_a_from_cam_b.shape == (4, 4)
    R = pair.cam_a_from_cam_b[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-5)
    assert pair.matches.shape[1] == 2 and len(pair.match_scores) == len(pair.matches)
    assert (pair.matches[:, 0] < planes.num_planes).all() and (pair.matches[:, 1] < planes_b.num_planes).all()
    # the same frame through the predictor equals the network on the resized image
    x = resize_image(img, (96, 64))
    with torch.no_grad():
        ref = net.encode(x, torch.tensor(planes.K, dtype=torch.float32)[None])["plane_embed"]
    assert torch.allclose(enc["plane_embed"], ref)


def test_network_predictor_rejects_bad_sizes():
    with pytest.raises(InputError, match="multiples of 32"):
        NetworkPredictor(_net(), input_size=(100, 64))
    with pytest.raises(InputError, match="theta"):
        NetworkPredictor(_net(), theta=1.5)


def test_input_size_metadata_sets_the_predictor_default(tmp_path):
    from seqplanes.cli import network_input_size

    net = Network(ModelConfig.tiny())
    with_size = weights.save(net, tmp_path / "a.safetensors", {"input_size": "128x96"})
    without = weights.save(net, tmp_path / "b.safetensors")
    assert weights.input_size(with_size) == (128, 96)
    assert weights.input_size(without) is None
    assert network_input_size(None, with_size) == (128, 96)
    assert network_input_size(None, without) == (256, 192)
    assert network_input_size("320x224", with_size) == (320, 224)
    assert weights.trained_input_size(with_size) == (128, 96)
    assert weights.trained_input_size(without) == weights.FALLBACK_INPUT_SIZE == (256, 192)
    # the shipped weights record theirs, so nothing that loads them falls back to 256x192
    assert weights.trained_input_size(weights.DEFAULT_WEIGHTS) == (128, 96)
    bad = weights.save(net, tmp_path / "c.safetensors", {"input_size": "big"})
    with pytest.raises(InputError, match="input_size"):
        weights.input_size(bad)


def test_every_weights_file_has_a_card_and_sees_the_example_room():
    """Each weights file (the shipped default and, in a checkout, the earlier releases) loads with its trained size,
    has its model card beside it, and gives planar depth that agrees with the ground truth of examples/room's first
    frame (measured: coverage 0.93, delta1 on covered pixels 0.73 for v6 and 0.74 for v7, 0.92 / 0.77 for v8, 0.99 /
    0.53 for v2, trained on procedural rooms only; an untrained network covers 0.23 of it at 0.29)."""
    from pathlib import Path

    import numpy as np

    from seqplanes.eval.metrics import depth_scores
    from seqplanes.geometry import nearest_resize
    from seqplanes.io.frames import read_frames
    from seqplanes.predictors.network import NetworkPredictor

    assert weights.shipped_weights() == [weights.DEFAULT_WEIGHTS]
    assert weights.release_weights() == sorted(weights.RELEASES)
    frames = read_frames(Path(__file__).resolve().parents[1] / "examples" / "room", max_frames=1)
    for name in weights.shipped_weights() + weights.release_weights():
        assert weights.resolve(name).with_suffix(".md").is_file(), name
        size = weights.trained_input_size(name)
        assert size == (128, 96)
        planes, _ = NetworkPredictor(weights.load(name), input_size=size).encode(0, frames.images[0], frames.K)
        gt = nearest_resize(np.asarray(frames.gt_depth[0]), *size)
        s = depth_scores(np.asarray(planes.depth), gt)
        assert s.coverage > 0.8 and s.delta1_covered > 0.45, (name, s.coverage, s.delta1_covered)


def test_the_wheel_ships_one_weights_file():
    """pyproject's package data names exactly one .safetensors, the default, and the package's weights folder holds
    only it and its card (what the wheel packs); the earlier releases sit in the repository's weights/ folder."""
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    root = Path(__file__).resolve().parents[1]
    patterns = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    shipped = [f for f in patterns["seqplanes"] if f.endswith(".safetensors")]
    assert shipped == [f"weights/{weights.DEFAULT_WEIGHTS}.safetensors"]
    assert not any("*" in f for f in patterns["seqplanes"] if f.startswith("weights/"))
    assert sorted(p.name for p in weights.WEIGHTS_DIR.iterdir() if not p.name.startswith(".")) == [
        f"{weights.DEFAULT_WEIGHTS}.md", f"{weights.DEFAULT_WEIGHTS}.safetensors"]
    assert weights.RELEASES_DIR == root / "weights"
    for name in weights.RELEASES:
        assert (root / "weights" / f"{name}.safetensors").is_file(), name


@pytest.mark.parametrize("name", ["seqplanes-cpu-v7", "v7", "seqplanes-cpu-v6", "v6", "seqplanes-cpu-v2", "v2"])
def test_an_earlier_release_resolves_by_name_from_the_release_folder(name):
    path = weights.resolve(name)
    assert path.parent == weights.RELEASES_DIR and path.name == f"{weights.ALIASES.get(name, name)}.safetensors"
    assert weights.read_metadata(name)["version"] == name[-1]
    assert weights.resolve("v8") == weights.WEIGHTS_DIR / f"{weights.DEFAULT_WEIGHTS}.safetensors"


def test_a_release_missing_from_the_install_says_where_to_get_it(tmp_path, monkeypatch):
    """An installed wheel holds no release folder: a release name is then a one-line error naming the file and
    where it lives; an unknown name lists the names there are."""
    monkeypatch.setattr(weights, "RELEASES_DIR", tmp_path / "absent")
    for name in ("v7", "seqplanes-cpu-v7"):
        with pytest.raises(InputError, match="earlier release that this install does not hold") as e:
            weights.resolve(name)
        assert "seqplanes-cpu-v7.safetensors" in str(e.value) and "weights/ folder" in str(e.value)
        assert "\n" not in str(e.value)
    with pytest.raises(InputError, match=r"available: seqplanes-cpu\)") as e:
        weights.resolve("v5")
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("name, says", [("no-such-weights", "neither an existing file"),
                                        ("v7", "earlier release that this install does not hold")])
def test_a_weights_name_that_is_not_there_exits_2_through_the_cli(name, says, tmp_path, monkeypatch, capsys):
    from seqplanes.cli import main

    monkeypatch.setattr(weights, "RELEASES_DIR", tmp_path / "absent")
    rc = main(["reconstruct", str(Path(__file__).resolve().parents[1] / "examples" / "room"), "-o",
               str(tmp_path / "s.glb"), "--weights", name, "-q"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and says in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "s.glb").exists()
