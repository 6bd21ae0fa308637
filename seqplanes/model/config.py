"""Frozen configuration dataclasses of the PlaneRecTR++ network, one per module, and the named presets.

A config is stored (as JSON) in every weights file, so a file rebuilds its own model (see ``weights.py``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Literal, get_args

from seqplanes.errors import InputError

Preset = Literal["tiny", "small", "cpu", "paper"]
PRESETS: tuple[str, ...] = get_args(Preset)  # the names ModelConfig.preset takes, smallest first

_MAX_INT = 1 << 16  # no width, count or size of this network comes near; a config from a file may say anything
_ZERO_ALLOWED = {"PixelDecoderConfig.num_layers"}  # the fpn decoder ignores it


def _check_fields(config) -> None:
    """Every field holds its declared type (ints in [1, 65536], finite floats), so a config read from a file fails
    here with a ``ValueError`` naming the field, not later inside a layer constructor."""
    for f in dataclasses.fields(config):
        value, where = getattr(config, f.name), f"{type(config).__name__}.{f.name}"
        if f.type == "int" or f.type.startswith("tuple[int"):
            low = 0 if where in _ZERO_ALLOWED else 1
            for v in value if f.type.startswith("tuple") else (value,):
                if isinstance(v, bool) or not isinstance(v, int) or not low <= v <= _MAX_INT:
                    raise ValueError(f"{where} must be an integer in [{low}, {_MAX_INT}], got {value!r}")
        elif f.type == "float" and (isinstance(value, bool) or not isinstance(value, int | float)
                                    or not math.isfinite(value)):
            raise ValueError(f"{where} must be a finite number, got {value!r}")
        elif f.type in ("str", "bool") and not isinstance(value, str if f.type == "str" else bool):
            raise ValueError(f"{where} must be a {f.type}, got {value!r}")


@dataclass(frozen=True)
class BackboneConfig:
    """ResNet backbone (strides 4, 8, 16, 32)."""

    depth: int = 50  # 18, 34 (basic blocks) or 50 (bottlenecks)
    width: int = 64  # stem / first-stage channels; 64 is torchvision's ResNet (needed to load ImageNet weights)
    norm: str = "frozen_bn"  # "frozen_bn" (ImageNet weights, small batches), "bn" or "gn" (from scratch)

    def __post_init__(self):
        _check_fields(self)
        if self.depth not in (18, 34, 50):
            raise ValueError(f"backbone.depth must be 18, 34 or 50, got {self.depth}")
        if self.width < 8 or self.width % 8:
            raise ValueError(f"backbone.width must be a positive multiple of 8, got {self.width}")
        if self.norm not in ("frozen_bn", "bn", "gn"):
            raise ValueError(f"backbone.norm must be 'frozen_bn', 'bn' or 'gn', got {self.norm!r}")


@dataclass(frozen=True)
class PixelDecoderConfig:
    """Pixel decoder: Mask2Former's multi-scale deformable-attention encoder, or a plain convolutional FPN."""

    kind: str = "deformable"  # "deformable" (the released configs) or "fpn" (the paper text's conv decoder)
    num_layers: int = 6  # deformable encoder layers (ignored by "fpn")
    heads: int = 8  # deformable attention heads
    points: int = 4  # sampling points per head and level
    ffn: int = 1024  # encoder feed-forward width

    def __post_init__(self):
        _check_fields(self)
        if self.kind not in ("deformable", "fpn"):
            raise ValueError(f"pixel_decoder.kind must be 'deformable' or 'fpn', got {self.kind!r}")
        if self.kind == "deformable" and self.num_layers < 1:
            raise ValueError(f"pixel_decoder.num_layers must be >= 1 for the deformable decoder, got {self.num_layers}")


@dataclass(frozen=True)
class DecoderConfig:
    """Mask2Former masked-attention query decoder."""

    num_layers: int = 9  # cycles over the 3 coarse scales (stride 32, 16, 8)
    heads: int = 8
    ffn: int = 2048
    num_queries: int = 30  # N plane queries (paper: 30 for pairs, 20 single-view)

    def __post_init__(self):
        _check_fields(self)
        if self.num_layers < 1 or self.num_queries < 1:
            raise ValueError(f"decoder needs num_layers >= 1 and num_queries >= 1, got {self}")


@dataclass(frozen=True)
class HeadConfig:
    """Per-query prediction heads (class, p = n/d, mask and depth embeddings)."""

    mlp_layers: int = 3  # layers of the mask / depth embedding MLPs
    depth_init: float = 2.0  # plane-level depth (metres) the depth head predicts where the dot product is 0

    def __post_init__(self):
        _check_fields(self)
        if self.mlp_layers < 1 or self.depth_init <= 0:
            raise ValueError(f"heads need mlp_layers >= 1 and depth_init > 0, got {self}")


@dataclass(frozen=True)
class PairHeadConfig:
    """Inter-frame pair head (paper sec. 4): dual-softmax correspondences, bilinear attention, pose MLP."""

    qk_heads: int = 1  # 1 = unsplit Q, K (the paper's choice); = v_heads for the split ablation
    v_heads: int = 4  # V split into heads of hidden / v_heads channels
    cross_embed: bool = True  # learned per-query positional embedding + one cross-attention block before C
    mlp_hidden: tuple[int, ...] = (512, 512)  # hidden widths of the pose MLP

    def __post_init__(self):
        if not isinstance(self.mlp_hidden, list | tuple):
            raise ValueError(f"PairHeadConfig.mlp_hidden must be a list of widths, got {self.mlp_hidden!r}")
        object.__setattr__(self, "mlp_hidden", tuple(self.mlp_hidden))
        _check_fields(self)
        if self.v_heads < 1 or self.qk_heads not in (1, self.v_heads):
            raise ValueError(f"pair.qk_heads must be 1 or equal to pair.v_heads, got {self.qk_heads}, {self.v_heads}")


_SECTIONS = {
    "backbone": BackboneConfig,
    "pixel_decoder": PixelDecoderConfig,
    "decoder": DecoderConfig,
    "heads": HeadConfig,
    "pair": PairHeadConfig,
}


@dataclass(frozen=True)
class ModelConfig:
    """The whole network. ``hidden`` is the width shared by the pixel decoder, E_pixel, the query decoder
    and E_plane (Mask2Former uses one width for all of them)."""

    hidden: int = 256
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    pixel_decoder: PixelDecoderConfig = field(default_factory=PixelDecoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    heads: HeadConfig = field(default_factory=HeadConfig)
    pair: PairHeadConfig = field(default_factory=PairHeadConfig)

    def __post_init__(self):
        _check_fields(self)
        for name in ("decoder", "pair"):
            heads = getattr(self, name).heads if name == "decoder" else self.pair.v_heads
            if self.hidden % heads:
                raise ValueError(f"hidden={self.hidden} must be divisible by {name} heads ({heads})")
        if self.hidden % 2 or (self.pixel_decoder.kind == "deformable" and self.hidden % self.pixel_decoder.heads):
            raise ValueError(f"hidden={self.hidden} must be even and divisible by pixel_decoder.heads")

    # -- serialisation ------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["pair"]["mlp_hidden"] = list(d["pair"]["mlp_hidden"])
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """Inverse of :meth:`to_dict`; an unknown key (at any level) is a ``ValueError``."""
        return _merge(cls(), d)

    @classmethod
    def from_json(cls, text: str) -> ModelConfig:
        return cls.from_dict(json.loads(text))

    # -- presets: ``preset(**overrides)``; what the caller passes always wins -----------------------

    @classmethod
    def preset(cls, name: Preset, **overrides) -> ModelConfig:
        """The preset called ``name`` (one of :data:`PRESETS`) with ``overrides``; any other name is an
        ``InputError`` listing the presets."""
        if name not in PRESETS:
            raise InputError(f"unknown model preset {name!r}; the presets are {', '.join(PRESETS)}")
        return getattr(cls, name)(**overrides)

    @classmethod
    def paper(cls, **overrides) -> ModelConfig:
        """The released PlaneRecTR++ configuration: ResNet-50, 6-layer deformable pixel decoder, hidden 256,
        9 decoder layers, 8 heads, FFN 2048, N = 30 queries (pass ``decoder={"num_queries": 20}`` for the
        single-view setting), V heads 4, unsplit Q/K, pose MLP (512, 512).

        The backbone uses frozen BatchNorm and expects ImageNet weights
        (``backbone.load_torchvision_resnet(network.backbone, path)``); to train it from scratch pass
        ``backbone={"norm": "gn"}`` (frozen BN at its identity init leaves a ResNet-50 unnormalised)."""
        return _merge(cls(), overrides)

    @classmethod
    def cpu(cls, **overrides) -> ModelConfig:
        """The preset trained on a 2-core CPU: ResNet-18 at half width (32-64-128-256 channels, GroupNorm,
        trained from scratch), hidden 128, the released configs' deformable pixel decoder with 2 layers
        (8 heads, 4 points, FFN 512), 6 query-decoder layers (8 heads, FFN 512), N = 20 queries, pair head
        with unsplit Q/K, 4 V heads (32 x 32 bilinear features) and the (512, 512) pose MLP. 9.8 M parameters.

        Chosen by measurement: forward + backward per image of a pair batch (``net(a, K, b, K)`` on 2 pairs,
        then backward of a loss touching every output of every decoder layer and the pose; 2 threads, torch
        2.13 CPU on the shared 2-core machine, median of 3 after a warm-up):

        ========================================  ======  ===============  ==============
        candidate                                 params  256x192 ms/img   128x96 ms/img
        ========================================  ======  ===============  ==============
        R18 w64, hidden 128, deformable 2, dec 6  18.3 M  138-144          42-43
        R18 w64, hidden 128, FPN, dec 6           18.8 M  102              40
        R18 w32, hidden 128, FPN, dec 6           10.1 M   64              27
        **R18 w32, hidden 128, deformable 2**      9.8 M   93              32
        R18 w64, hidden 192, deformable 3, dec 6  26.8 M  243              64
        ========================================  ======  ===============  ==============

        Half width saves ~35% against full-width ResNet-18 (whose ImageNet weights we cannot use here anyway:
        training is from scratch on synthetic data); keeping the deformable encoder costs ~30 ms/img at
        256x192 over the FPN and keeps the architecture of the released configs. ~0.1 s per image at 256x192
        is ~35k image passes per hour on 2 cores, enough for a few epochs of a synthetic set per hour.
        """
        base = {
            "hidden": 128,
            "backbone": {"depth": 18, "width": 32, "norm": "gn"},
            "pixel_decoder": {"kind": "deformable", "num_layers": 2, "heads": 8, "points": 4, "ffn": 512},
            "decoder": {"num_layers": 6, "heads": 8, "ffn": 512, "num_queries": 20},
            "pair": {"qk_heads": 1, "v_heads": 4, "cross_embed": True, "mlp_hidden": (512, 512)},
        }
        return _merge(_merge(cls(), base), overrides)

    @classmethod
    def small(cls, **overrides) -> ModelConfig:
        """Between ``tiny`` and ``cpu``: the cpu preset's half-width ResNet-18 (image features are what planes need)
        with half its transformer (hidden 64, an FPN pixel decoder, 4 query-decoder layers of FFN 256, 20 queries,
        pose MLP (256, 256)): more optimizer steps per CPU-hour than ``cpu``, more capacity than ``tiny``. Its
        matched comparison with both is in docs/model/history.md, "Model size for the budget"."""
        half_transformer = {
            "hidden": 64,
            "pixel_decoder": {"kind": "fpn", "num_layers": 1, "heads": 4, "ffn": 256},
            "decoder": {"num_layers": 4, "heads": 4, "ffn": 256},
            "pair": {"mlp_hidden": (256, 256)},
        }
        return _merge(cls.cpu(**half_transformer), overrides)

    @classmethod
    def tiny(cls, **overrides) -> ModelConfig:
        """A toy network for tests (a few hundred thousand parameters; overfits one pair in seconds)."""
        base = {
            "hidden": 32,
            "backbone": {"depth": 18, "width": 16, "norm": "gn"},
            "pixel_decoder": {"kind": "fpn", "num_layers": 1, "heads": 4, "points": 2, "ffn": 64},
            "decoder": {"num_layers": 3, "heads": 4, "ffn": 64, "num_queries": 10},
            "pair": {"qk_heads": 1, "v_heads": 4, "cross_embed": True, "mlp_hidden": (64, 64)},
        }
        return _merge(_merge(cls(), base), overrides)


def _merge(config: ModelConfig, overrides: dict) -> ModelConfig:
    """``config`` with ``overrides`` applied: top-level fields, or per section a dict of fields (merged) or a
    section dataclass (replaces the section). Unknown keys raise ``ValueError``."""
    if not isinstance(overrides, dict):
        raise ValueError(f"a model config must be a dict, got {type(overrides).__name__}")
    changes = {}
    for key, value in overrides.items():
        if key in _SECTIONS:
            section_cls = _SECTIONS[key]
            if isinstance(value, section_cls):
                changes[key] = value
                continue
            if not isinstance(value, dict):
                raise ValueError(f"config section {key!r} must be a dict or {section_cls.__name__}, got {value!r}")
            known = {f.name for f in dataclasses.fields(section_cls)}
            unknown = sorted(set(value) - known)
            if unknown:
                raise ValueError(f"unknown key(s) {unknown} in config section {key!r}; known: {sorted(known)}")
            changes[key] = dataclasses.replace(getattr(config, key), **value)
        elif key == "hidden":
            changes[key] = value  # checked (an integer) by ModelConfig itself
        else:
            known = ["hidden", *_SECTIONS]
            raise ValueError(f"unknown model config key {key!r}; known: {known}")
    return dataclasses.replace(config, **changes)
