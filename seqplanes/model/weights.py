"""Network weights as safetensors files that carry their own model config (metadata), so a file rebuilds
its model; shipped weights live in ``seqplanes/weights/<name>.safetensors`` (model card ``<name>.md``)."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import torch

from seqplanes.errors import InputError
from seqplanes.io.atomic import atomic_path
from seqplanes.model.config import ModelConfig
from seqplanes.model.network import Network

FORMAT = "seqplanes.weights/1"
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
DEFAULT_WEIGHTS = "seqplanes-cpu"


def shipped_weights() -> list[str]:
    """Names of the weights shipped with the package."""
    return sorted(p.stem for p in WEIGHTS_DIR.glob("*.safetensors")) if WEIGHTS_DIR.is_dir() else []


def resolve(name_or_path: str | os.PathLike) -> Path:
    """A file path as given if it exists, else a shipped weights name; ``InputError`` naming both options."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    text = str(name_or_path)
    if re.fullmatch(r"[\w.-]+", text) and not text.endswith(".safetensors"):
        shipped = WEIGHTS_DIR / f"{text}.safetensors"
        if shipped.is_file():
            return shipped
    names = ", ".join(shipped_weights()) or "none installed"
    raise InputError(f"weights {text!r} is neither an existing file nor a shipped weights name "
                     f"(shipped: {names}); pass a .safetensors path written by seqplanes")


def save(network: Network, path: str | os.PathLike, metadata: dict | None = None, fp16: bool = False) -> Path:
    """Write ``network``'s state dict (float16 if ``fp16``) and config to ``path`` atomically.

    ``metadata`` entries are stored as strings (non-strings as JSON); ``format``, ``config`` and ``dtype``
    are reserved. Returns the path.
    """
    from safetensors.torch import save_file

    extra = dict(metadata or {})
    reserved = {"format", "config", "dtype"} & set(extra)
    if reserved:
        raise ValueError(f"metadata keys {sorted(reserved)} are reserved by the weights format")
    state = {}
    for k, v in network.state_dict().items():
        v = v.detach().cpu()
        state[k] = (v.half() if fp16 and v.is_floating_point() else v).contiguous()
    meta = {k: v if isinstance(v, str) else json.dumps(v) for k, v in extra.items()}
    meta.update(format=FORMAT, config=network.config.to_json(), dtype="float16" if fp16 else "float32")
    with atomic_path(path, "weights file") as tmp:
        save_file(state, str(tmp), metadata=meta)
    return Path(path)


def read_metadata(name_or_path: str | os.PathLike) -> dict[str, str]:
    """The metadata of a seqplanes weights file (``InputError`` if it is not one)."""
    from safetensors import safe_open

    path = resolve(name_or_path)
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as e:  # noqa: BLE001 - any parse failure means a corrupt or foreign file
        raise InputError(f"{path} is not a readable safetensors file ({e}); re-download or re-export it") from e
    if meta.get("format") != FORMAT:
        raise InputError(f"{path} is not a seqplanes weights file (format {meta.get('format')!r}, expected "
                         f"{FORMAT!r}); export it with seqplanes.model.weights.save")
    return meta


def input_size(name_or_path: str | os.PathLike) -> tuple[int, int] | None:
    """The ``(W, H)`` the weights were trained at (metadata ``input_size``, ``"WxH"``), or None if not recorded."""
    text = read_metadata(name_or_path).get("input_size")
    if not text:
        return None
    try:
        W, H = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"{resolve(name_or_path)} has a malformed input_size {text!r} in its metadata") from None
    return W, H


def load(name_or_path: str | os.PathLike = DEFAULT_WEIGHTS, device: str | torch.device = "cpu") -> Network:
    """Rebuild the network from the file's stored config and load its tensors with ``strict=True``
    (float16 files are cast to float32). Returns the network in eval mode. Never unpickles anything."""
    from safetensors.torch import load_file

    path = resolve(name_or_path)
    meta = read_metadata(path)
    try:
        config = ModelConfig.from_json(meta["config"])
    except (KeyError, ValueError, TypeError) as e:
        raise InputError(f"{path} has an invalid model config ({e}); it was written by an incompatible version") from e
    network = Network(config)
    try:
        state = load_file(str(path))
    except Exception as e:  # noqa: BLE001
        raise InputError(f"cannot read the tensors of {path} ({e}); the file is corrupt, re-export it") from e
    target = network.state_dict()
    state = {k: v.to(target[k].dtype) if k in target else v for k, v in state.items()}
    try:
        network.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise InputError(f"the tensors of {path} do not match its own config ({str(e)[:300]}); re-export it") from e
    return network.to(device).eval()
