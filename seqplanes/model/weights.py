"""Network weights as safetensors files that carry their own model config (metadata), so a file rebuilds
its model. The package ships one file, the default (``seqplanes/weights/seqplanes-cpu.safetensors``, model card
``seqplanes-cpu.md``); earlier releases live in the repository's ``weights/`` folder, which a checkout finds by
name (``--weights seqplanes-cpu-v7`` or ``--weights v7``) and an installed wheel does not hold."""

from __future__ import annotations

import json
import os
import re
from contextlib import nullcontext
from pathlib import Path

import torch

from seqplanes.errors import InputError
from seqplanes.io.atomic import atomic_path
from seqplanes.model.config import PRESETS, ModelConfig
from seqplanes.model.network import Network

FORMAT = "seqplanes.weights/1"
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
# earlier releases, kept in the repository (not package data): <repository>/weights/<name>.safetensors
RELEASES_DIR = Path(__file__).resolve().parents[2] / "weights"
DEFAULT_WEIGHTS = "seqplanes-cpu"
# names of the earlier releases in RELEASES_DIR, and the short names (their training round) that also pick them
RELEASES: tuple[str, ...] = ("seqplanes-cpu-v2", "seqplanes-cpu-v6", "seqplanes-cpu-v7")
ALIASES = {"v2": "seqplanes-cpu-v2", "v6": "seqplanes-cpu-v6", "v7": "seqplanes-cpu-v7", "v8": DEFAULT_WEIGHTS}
RELEASES_WHERE = "the weights/ folder of a seqplanes repository checkout"
# the network input size of weights whose metadata records none (files written before training recorded it)
FALLBACK_INPUT_SIZE = (256, 192)


def shipped_weights() -> list[str]:
    """Names of the weights shipped with the package (package data)."""
    return sorted(p.stem for p in WEIGHTS_DIR.glob("*.safetensors")) if WEIGHTS_DIR.is_dir() else []


def release_weights() -> list[str]:
    """Names of the earlier releases found in :data:`RELEASES_DIR` (none in an installed wheel)."""
    return sorted(p.stem for p in RELEASES_DIR.glob("*.safetensors")) if RELEASES_DIR.is_dir() else []


def resolve(name_or_path: str | os.PathLike) -> Path:
    """A file path as given if it exists, else a weights name: shipped (package data), then an earlier release
    (:data:`RELEASES_DIR`), short names of :data:`ALIASES` included; ``InputError`` (one line) naming the options,
    or, for a release this install does not hold, where to get its file."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    text = str(name_or_path)
    if re.fullmatch(r"[\w.-]+", text) and not text.endswith(".safetensors"):
        name = ALIASES.get(text, text)
        for folder in (WEIGHTS_DIR, RELEASES_DIR):
            found = folder / f"{name}.safetensors"
            if found.is_file():
                return found
        if name in RELEASES:
            raise InputError(f"weights {text!r} ({name}) is an earlier release that this install does not hold: get "
                             f"{name}.safetensors from {RELEASES_WHERE} and pass its path")
    names = ", ".join(shipped_weights() + release_weights()) or "none installed"
    raise InputError(f"weights {text!r} is neither an existing file nor a shipped or released weights name "
                     f"(available: {names}); pass a .safetensors path written by seqplanes")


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
    check_metadata(meta, str(path))
    return meta


def check_metadata(meta: dict, where: str) -> tuple[ModelConfig, tuple[int, int] | None]:
    """``(model config, input size or None)`` from a weights file's metadata, every field checked: the format
    version, the config (JSON of a valid :class:`ModelConfig`), the ``dtype`` and the optional ``input_size``
    (``"WxH"``, positive multiples of 32). ``InputError`` naming ``where`` otherwise."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise InputError(f"{where} is not a seqplanes weights file (format {got!r}, expected "
                         f"{FORMAT!r}); export it with seqplanes.model.weights.save")
    try:
        config = ModelConfig.from_json(meta["config"])
    except (KeyError, ValueError, TypeError, AttributeError, RecursionError) as e:
        raise InputError(f"{where} has an invalid model config ({str(e)[:200]}); it was written by an incompatible "
                         "version") from None
    if meta.get("dtype", "float32") not in ("float32", "float16"):
        raise InputError(f"{where} has dtype {meta.get('dtype')!r} in its metadata; expected float32 or float16")
    return config, _parse_input_size(meta.get("input_size"), where)


def _parse_input_size(text, where: str) -> tuple[int, int] | None:
    if not text:
        return None
    try:
        W, H = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise InputError(f"{where} has a malformed input_size {text!r} in its metadata") from None
    if W <= 0 or H <= 0 or W % 32 or H % 32:
        raise InputError(f"{where} has input_size {text!r} in its metadata; expected positive multiples of 32")
    return W, H


def input_size(name_or_path: str | os.PathLike) -> tuple[int, int] | None:
    """The ``(W, H)`` the weights were trained at (metadata ``input_size``, ``"WxH"``), or None if not recorded."""
    return _parse_input_size(read_metadata(name_or_path).get("input_size"), str(resolve(name_or_path)))


def trained_input_size(name_or_path: str | os.PathLike) -> tuple[int, int]:
    """The ``(W, H)`` to feed these weights: their :func:`input_size`, else :data:`FALLBACK_INPUT_SIZE`."""
    return input_size(name_or_path) or FALLBACK_INPUT_SIZE


def load(name_or_path: str | os.PathLike = DEFAULT_WEIGHTS, device: str | torch.device = "cpu") -> Network:
    """Rebuild the network from the file's stored config and load its tensors with ``strict=True``
    (float16 files are cast to float32). Returns the network in eval mode. Never unpickles anything.

    The file's tensor names and shapes are compared with its config on the meta device first (a config that
    claims a huge model costs nothing; one of the presets is built directly), and every tensor must be finite: a
    NaN or inf (a diverged training run) is refused here, naming the tensor, rather than surfacing as a failure deep
    in fusion."""
    from safetensors.torch import load_file

    path = resolve(name_or_path)
    config, _ = check_metadata(read_metadata(path), str(path))
    try:
        state = load_file(str(path))
    except Exception as e:  # noqa: BLE001
        raise InputError(f"cannot read the tensors of {path} ({e}); the file is corrupt, re-export it") from e
    # a preset's size is known, so it is built as it is (on the meta device a build imports torch._dynamo for its
    # random initialisers: ~2 s of every command's start); any other config is checked on the meta device first
    network = Network(config) if any(config == ModelConfig.preset(name) for name in PRESETS) else None
    with torch.device("meta") if network is None else nullcontext():
        probe = Network(config) if network is None else network
    expected = {k: tuple(v.shape) for k, v in probe.state_dict().items()}
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = [k for k in expected if k in state and tuple(state[k].shape) != expected[k]]
    if missing or unexpected or wrong:
        detail = "; ".join(f"{label}: {', '.join(keys[:3])}{' ...' if len(keys) > 3 else ''}" for label, keys in
                           (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)) if keys)
        raise InputError(f"the tensors of {path} do not match its own config ({detail}); re-export it")
    for k, v in state.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise InputError(f"{path} holds non-finite values (NaN or inf) in tensor {k!r}: the training diverged or "
                             "the file is corrupt; use an earlier checkpoint or other weights")
    network = Network(config) if network is None else network
    target = network.state_dict()
    state = {k: v.to(target[k].dtype) for k, v in state.items()}
    try:
        network.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise InputError(f"the tensors of {path} do not match its own config ({str(e)[:300]}); re-export it") from e
    return network.to(device).eval()
