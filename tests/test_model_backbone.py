"""ResNet backbones: strides/channels, and loading torchvision-layout ImageNet state dicts from local files."""

from __future__ import annotations

import pytest
import torch

from seqplanes.errors import InputError
from seqplanes.model.backbone import ResNet, load_torchvision_resnet
from seqplanes.model.config import BackboneConfig


def torchvision_resnet50_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors under torchvision's resnet50 key names and shapes (written out from its layout:
    bottleneck widths 64/128/256/512, blocks 3/4/6/3, stride on conv2, downsample.0/.1, fc 2048 -> 1000)."""
    g = torch.Generator().manual_seed(seed)
    sd: dict[str, torch.Tensor] = {}

    def bn(prefix: str, c: int) -> None:
        sd[f"{prefix}.weight"] = torch.rand(c, generator=g) + 0.5
        sd[f"{prefix}.bias"] = torch.randn(c, generator=g)
        sd[f"{prefix}.running_mean"] = torch.randn(c, generator=g)
        sd[f"{prefix}.running_var"] = torch.rand(c, generator=g) + 0.5
        sd[f"{prefix}.num_batches_tracked"] = torch.tensor(1000)

    sd["conv1.weight"] = torch.randn(64, 3, 7, 7, generator=g) * 0.05
    bn("bn1", 64)
    cin = 64
    for i, (width, blocks) in enumerate(zip((64, 128, 256, 512), (3, 4, 6, 3))):
        for j in range(blocks):
            p = f"layer{i + 1}.{j}"
            sd[f"{p}.conv1.weight"] = torch.randn(width, cin, 1, 1, generator=g) * 0.05
            bn(f"{p}.bn1", width)
            sd[f"{p}.conv2.weight"] = torch.randn(width, width, 3, 3, generator=g) * 0.05
            bn(f"{p}.bn2", width)
            sd[f"{p}.conv3.weight"] = torch.randn(4 * width, width, 1, 1, generator=g) * 0.05
            bn(f"{p}.bn3", 4 * width)
            if j == 0:
                sd[f"{p}.downsample.0.weight"] = torch.randn(4 * width, cin, 1, 1, generator=g) * 0.05
                bn(f"{p}.downsample.1", 4 * width)
            cin = 4 * width
    sd["fc.weight"] = torch.randn(1000, 2048, generator=g) * 0.01
    sd["fc.bias"] = torch.zeros(1000)
    return sd


@pytest.mark.parametrize(("depth", "channels"), [(18, [64, 128, 256, 512]), (34, [64, 128, 256, 512]),
                                                 (50, [256, 512, 1024, 2048])])
def test_strides_and_channels(depth, channels):
    net = ResNet(BackboneConfig(depth=depth, norm="bn")).eval()
    assert net.out_channels == channels
    with torch.no_grad():
        feats = net(torch.rand(1, 3, 96, 128))
    assert [tuple(f.shape) for f in feats] == [(1, c, 96 // s, 128 // s) for c, s in zip(channels, (4, 8, 16, 32))]


def test_half_width_resnet18():
    net = ResNet(BackboneConfig(depth=18, width=32, norm="gn"))
    assert net.out_channels == [32, 64, 128, 256]


def test_resnet50_trunk_has_torchvision_parameter_count():
    net = ResNet(BackboneConfig(depth=50, norm="bn"))
    # torchvision resnet50: 25,557,032 parameters, of which fc holds 2048 * 1000 + 1000
    assert sum(p.numel() for p in net.parameters()) == 25_557_032 - 2_049_000


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
@pytest.mark.parametrize("prefix", ["", "module."])
def test_load_torchvision_layout(tmp_path, suffix, prefix):
    sd = torchvision_resnet50_state_dict()
    path = tmp_path / f"r50{suffix}"
    stored = {prefix + k: v for k, v in sd.items()}
    if suffix == ".pth":
        torch.save(stored, path)
    else:
        from safetensors.torch import save_file

        save_file(stored, str(path))
    net = ResNet(BackboneConfig(depth=50, norm="frozen_bn"))
    ignored = load_torchvision_resnet(net, path)
    assert {k.removeprefix(prefix) for k in ignored} >= {"fc.weight", "fc.bias"}
    target = net.state_dict()
    for k, v in sd.items():
        if k.startswith("fc.") or k.endswith("num_batches_tracked"):
            continue
        assert torch.equal(target[k], v), k
    # the frozen BN applies the loaded statistics
    bn = net.bn1
    x = torch.randn(1, 64, 4, 4)
    ref = (x - sd["bn1.running_mean"][:, None, None]) / torch.sqrt(sd["bn1.running_var"][:, None, None] + 1e-5)
    ref = ref * sd["bn1.weight"][:, None, None] + sd["bn1.bias"][:, None, None]
    assert torch.allclose(bn(x), ref, atol=1e-5)


def test_wrong_shape_is_a_clear_error(tmp_path):
    sd = torchvision_resnet50_state_dict()
    sd["layer2.0.conv2.weight"] = torch.zeros(128, 64, 3, 3)
    torch.save(sd, tmp_path / "bad.pth")
    net = ResNet(BackboneConfig(depth=50, norm="frozen_bn"))
    with pytest.raises(InputError, match=r"layer2\.0\.conv2\.weight.*\(128, 64, 3, 3\).*\(128, 128, 3, 3\)"):
        load_torchvision_resnet(net, tmp_path / "bad.pth")


def test_wrong_depth_and_missing_key_are_clear_errors(tmp_path):
    sd = torchvision_resnet50_state_dict()
    torch.save(sd, tmp_path / "r50.pth")
    with pytest.raises(InputError, match="shape"):
        load_torchvision_resnet(ResNet(BackboneConfig(depth=18, norm="bn")), tmp_path / "r50.pth")
    del sd["layer4.2.bn3.running_var"]
    torch.save(sd, tmp_path / "missing.pth")
    with pytest.raises(InputError, match=r"layer4\.2\.bn3\.running_var"):
        load_torchvision_resnet(ResNet(BackboneConfig(depth=50, norm="bn")), tmp_path / "missing.pth")


def test_unreadable_files_and_groupnorm_are_input_errors(tmp_path):
    net = ResNet(BackboneConfig(depth=50, norm="bn"))
    with pytest.raises(InputError, match="does not exist"):
        load_torchvision_resnet(net, tmp_path / "nope.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="cannot read"):
        load_torchvision_resnet(net, tmp_path / "junk.pth")
    with pytest.raises(InputError, match="gn"):
        load_torchvision_resnet(ResNet(BackboneConfig(depth=50, norm="gn")), tmp_path / "junk.pth")
