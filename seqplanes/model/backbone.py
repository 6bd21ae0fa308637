"""ResNet-18/34/50 backbones returning stride 4/8/16/32 feature maps, with torchvision-compatible names.

``load_torchvision_resnet`` maps an ImageNet state dict (torchvision or timm layout, local file) onto them.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from seqplanes.errors import InputError
from seqplanes.model.config import BackboneConfig

# ImageNet statistics of torchvision / timm weights; images reach the model in [0, 1].
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with up to 32 groups of at least 4 channels (32 groups at 128+ channels, as Mask2Former)."""
    groups = max(1, min(32, channels // 4))
    while channels % groups:
        groups -= 1
    return nn.GroupNorm(groups, channels)


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm with fixed statistics and affine terms (buffers), the usual choice for ImageNet-initialised
    detection backbones trained with small batches. Same state-dict keys as ``nn.BatchNorm2d``."""

    def __init__(self, channels: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        for name, init in (("weight", 1.0), ("bias", 0.0), ("running_mean", 0.0), ("running_var", 1.0)):
            self.register_buffer(name, torch.full((channels,), init))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # torchvision BatchNorm2d checkpoints carry num_batches_tracked; it means nothing when frozen.
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "bn":
        return nn.BatchNorm2d(channels)
    if kind == "frozen_bn":
        return FrozenBatchNorm2d(channels)
    return group_norm(channels)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, width: int, stride: int, norm: str):
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 3, stride, 1, bias=False)
        self.bn1 = _norm(norm, width)
        self.conv2 = nn.Conv2d(width, cout, 3, 1, 1, bias=False)
        self.bn2 = _norm(norm, cout)
        self.downsample = _downsample(cin, cout, stride, norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + identity, inplace=True)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, width: int, stride: int, norm: str):
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = _norm(norm, width)
        # stride on the 3x3 conv ("ResNet v1.5"), as torchvision and timm place it
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = _norm(norm, width)
        self.conv3 = nn.Conv2d(width, cout, 1, bias=False)
        self.bn3 = _norm(norm, cout)
        self.downsample = _downsample(cin, cout, stride, norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = F.relu(self.bn2(self.conv2(y)), inplace=True)
        y = self.bn3(self.conv3(y))
        return F.relu(y + identity, inplace=True)


def _downsample(cin: int, cout: int, stride: int, norm: str) -> nn.Module | None:
    if stride == 1 and cin == cout:
        return None
    return nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _norm(norm, cout))


_LAYOUT = {18: (BasicBlock, (2, 2, 2, 2)), 34: (BasicBlock, (3, 4, 6, 3)), 50: (Bottleneck, (3, 4, 6, 3))}


class ResNet(nn.Module):
    """ResNet trunk; ``forward(images [B, 3, H, W] in [0, 1])`` -> ``[res2, res3, res4, res5]`` at strides
    4, 8, 16, 32 with ``out_channels`` channels. ImageNet mean/std normalisation happens here.

    Parameter names follow torchvision (``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer1.0.downsample.0``...),
    so ImageNet weights load by name. Works with ``channels_last`` inputs and modules.
    """

    def __init__(self, config: BackboneConfig):
        super().__init__()
        block, counts = _LAYOUT[config.depth]
        w = config.width
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.conv1 = nn.Conv2d(3, w, 7, 2, 3, bias=False)
        self.bn1 = _norm(config.norm, w)
        cin = w
        self.out_channels: list[int] = []
        for i, n in enumerate(counts):
            width = w * 2**i
            blocks = []
            for j in range(n):
                blocks.append(block(cin, width, 2 if (j == 0 and i > 0) else 1, config.norm))
                cin = width * block.expansion
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
            self.out_channels.append(cin)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # zero-init the last norm of each residual branch: every block starts as identity (Goyal et al.),
        # which keeps a from-scratch ResNet stable at small batch sizes
        for m in self.modules():
            last = getattr(m, "bn3", None) if isinstance(m, Bottleneck) else getattr(m, "bn2", None)
            if isinstance(m, (BasicBlock, Bottleneck)) and isinstance(last, (nn.BatchNorm2d, nn.GroupNorm)):
                nn.init.zeros_(last.weight)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = (images - self.mean) / self.std
        x = F.relu(self.bn1(self.conv1(x)), inplace=True)
        x = F.max_pool2d(x, 3, 2, 1)
        feats = []
        for i in range(4):
            x = getattr(self, f"layer{i + 1}")(x)
            feats.append(x)
        return feats


# --------------------------------------------------------------------------------------------------
# ImageNet weights
# --------------------------------------------------------------------------------------------------

_PREFIXES = ("module.", "backbone.", "model.", "body.", "encoder.")


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise InputError(f"ResNet weights file {path} does not exist; pass a torchvision/timm .pth or .safetensors")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any read failure is a user-fixable bad file
        raise InputError(f"cannot read ResNet weights from {path} ({type(e).__name__}: {e}); "
                         "pass a torchvision/timm state dict saved with torch.save or safetensors") from e
    for key in ("state_dict", "model"):  # common checkpoint wrappers
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError(f"{path} does not hold a flat state dict of tensors; pass a torchvision/timm ResNet")
    return state


def load_torchvision_resnet(model: ResNet, path: str | os.PathLike) -> list[str]:
    """Copy torchvision/timm ResNet weights from a local file into ``model`` (in place).

    Keys are renamed (wrapper prefixes such as ``module.`` stripped; the classifier ``fc.*`` dropped;
    ``num_batches_tracked`` optional) and every shape is checked. Returns the ignored source keys.
    Raises ``InputError`` for an unreadable file, a missing key or a shape mismatch (e.g. a ResNet-50 file
    for a ResNet-18 model, or a reduced-width model), naming the first offending key.
    """
    path = Path(path)
    if any(isinstance(m, nn.GroupNorm) for m in model.modules()):
        raise InputError("ImageNet ResNet weights need backbone.norm 'frozen_bn' or 'bn', not 'gn'")
    source = _read_state_dict(path)
    renamed: dict[str, torch.Tensor] = {}
    ignored: list[str] = []
    for key, value in source.items():
        k = key
        for prefix in _PREFIXES:
            if k.startswith(prefix):
                k = k[len(prefix):]
        if k.startswith("fc."):
            ignored.append(key)
            continue
        renamed[k] = value
    target = model.state_dict()
    for k in target:  # a counter only (BatchNorm2d); absent in timm files, meaningless for our weights
        if k.endswith("num_batches_tracked"):
            renamed.setdefault(k, target[k])
    missing = sorted(set(target) - set(renamed))
    if missing:
        raise InputError(f"ResNet weights {path} lack {len(missing)} key(s) of this backbone, first {missing[0]!r}; "
                         "is it a torchvision/timm ResNet of the same depth?")
    for k, v in target.items():
        if renamed[k].shape != v.shape:
            raise InputError(f"ResNet weights {path}: {k!r} has shape {tuple(renamed[k].shape)}, the backbone expects "
                             f"{tuple(v.shape)}; use weights of the same depth with backbone.width 64")
    ignored += sorted(set(renamed) - set(target))
    model.load_state_dict({k: renamed[k].to(target[k].dtype) for k in target}, strict=True)
    return ignored
