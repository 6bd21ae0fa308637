"""A restricted unpickler for the datasets' pickles: numpy arrays, builtin containers and their mask stack only.

Pickles can run arbitrary code, and these come from downloads, so every global a pickle names is looked up in
an allow-list and anything else is refused with :class:`UnsafePickleError`. What the files hold (from the
authors' writers): SparsePlanes ``observations/*.pkl`` are Habitat observation dicts of numpy arrays;
NOPE-SAC ``twoView_Anns/*.pkl`` are ``{"plane_masks": detectron2 BitMasks, "camera_K": ndarray}`` where the
BitMasks holds a bool torch tensor pickled the standard way (``torch._utils._rebuild_tensor_v2`` over a
storage serialised by ``torch.save``, which we reload with ``torch.load(weights_only=True)``).
"""

from __future__ import annotations

import _compat_pickle
import collections
import io
import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import torch

from seqplanes.errors import InputError


class UnsafePickleError(InputError, pickle.UnpicklingError):
    """A pickle names a global that is not on the allow-list (or is malformed for the one it names)."""


class MaskStack:
    """Stand-in for detectron2's ``BitMasks``: ``tensor`` ``[N, H, W]`` bool and ``image_size`` ``(H, W)``.

    Only the attributes are restored (no detectron2 code runs); :meth:`numpy` gives the masks as an array.
    """

    def __init__(self, tensor=None, image_size=None):
        self.tensor = tensor
        self.image_size = image_size

    def __setstate__(self, state):
        if not isinstance(state, dict):
            raise UnsafePickleError(f"BitMasks state must be a dict, got {type(state).__name__}")
        unknown = set(state) - {"tensor", "image_size"}
        if unknown:
            raise UnsafePickleError(f"BitMasks state has unexpected attributes {sorted(unknown)}")
        self.tensor = state.get("tensor")
        self.image_size = state.get("image_size")

    def numpy(self) -> np.ndarray:
        """``[N, H, W]`` bool array of the masks."""
        t = self.tensor
        if hasattr(t, "detach"):
            t = t.detach().cpu().numpy()
        arr = np.asarray(t)
        if arr.ndim != 3:
            raise ValueError(f"BitMasks tensor must be [N, H, W], got shape {arr.shape}")
        return arr.astype(bool)


def _load_storage_from_bytes(data: bytes):
    """Safe replacement for ``torch.storage._load_from_bytes`` (which would call ``torch.load`` unrestricted)."""
    if not isinstance(data, (bytes, bytearray)):
        raise UnsafePickleError(f"a torch storage must be given as bytes, got {type(data).__name__}")
    try:
        with warnings.catch_warnings():  # torch warns about legacy TypedStorage and old protocols on every load
            warnings.simplefilter("ignore", UserWarning)
            return torch.load(io.BytesIO(bytes(data)), weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as e:
        raise UnsafePickleError(f"a torch storage inside the pickle was refused by torch's weights-only loader: {e}") \
            from None


def _rebuild_tensor(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    """Safe replacement for ``torch._utils._rebuild_tensor_v2``: a tensor viewing ``storage``.

    ``requires_grad`` is dropped: dataset tensors are inputs, never parameters.
    """
    if not isinstance(storage, (torch.TypedStorage, torch.UntypedStorage)):
        raise UnsafePickleError(f"a tensor must be rebuilt from a torch storage, got {type(storage).__name__}")
    if backward_hooks:
        raise UnsafePickleError("a pickled tensor carries backward hooks; refusing to restore them")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # TypedStorage deprecation
        dtype = storage.dtype if isinstance(storage, torch.TypedStorage) else torch.uint8
        untyped = storage._untyped_storage if isinstance(storage, torch.TypedStorage) else storage
    return torch.empty((0,), dtype=dtype).set_(untyped, int(storage_offset), tuple(size), tuple(stride))


def _encode_latin1(text, encoding="latin1"):
    """``_codecs.encode`` as protocol-2 pickles use it for bytes, limited to latin-1."""
    if encoding not in ("latin1", "latin-1") or not isinstance(text, str):
        raise UnsafePickleError(f"_codecs.encode is only allowed for latin-1 text, got encoding {encoding!r}")
    return text.encode("latin1")


def _reconstructor(cls, base, state):
    """``copyreg._reconstructor`` (protocol 0/1 objects), for allow-listed classes only."""
    if cls is not MaskStack or base is not object or state is not None:
        raise UnsafePickleError(f"copyreg._reconstructor is only allowed for BitMasks, got {cls!r}")
    return MaskStack.__new__(MaskStack)


def _allowed() -> dict[tuple[str, str], object]:
    try:  # numpy >= 2
        from numpy._core import multiarray, numeric
    except ImportError:  # numpy 1.x
        from numpy.core import multiarray, numeric

    allowed = {
        ("builtins", "object"): object,  # only as copyreg._reconstructor's base
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("builtins", "bytearray"): bytearray,
        ("builtins", "complex"): complex,
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("_codecs", "encode"): _encode_latin1,
        ("copyreg", "_reconstructor"): _reconstructor,
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("detectron2.structures.masks", "BitMasks"): MaskStack,
        ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
        ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
        ("torch.storage", "_load_from_bytes"): _load_storage_from_bytes,
        ("torch", "Size"): torch.Size,
    }
    # numpy 1.x pickles name numpy.core, numpy 2.x numpy._core: both resolve to the same few functions.
    for mod in ("numpy.core", "numpy._core"):
        allowed[(f"{mod}.multiarray", "_reconstruct")] = multiarray._reconstruct
        allowed[(f"{mod}.multiarray", "scalar")] = multiarray.scalar
        allowed[(f"{mod}.numeric", "_frombuffer")] = numeric._frombuffer
    return allowed


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` whose ``find_class`` admits only the allow-list; no persistent ids."""

    _ALLOWED: dict | None = None

    def __init__(self, file, *, source: str = "pickle"):
        super().__init__(file, encoding="latin1")
        self.source = source
        if RestrictedUnpickler._ALLOWED is None:
            RestrictedUnpickler._ALLOWED = _allowed()

    def find_class(self, module: str, name: str):
        # Python 2 names (protocol <= 2 pickles written with fix_imports), as pickle's own find_class maps them
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        obj = self._ALLOWED.get((module, name))
        if obj is None:
            raise UnsafePickleError(
                f"{self.source} asks for {module}.{name}, which is not allowed (only numpy arrays, builtin "
                "containers and the datasets' mask stack are); the file is not one of the dataset's pickles "
                "or was modified: re-download it"
            )
        return obj

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self.source} uses persistent ids, which the datasets' pickles never do")


def loads(data: bytes, *, source: str = "pickle"):
    """Unpickle ``data`` with :class:`RestrictedUnpickler`."""
    try:
        return RestrictedUnpickler(io.BytesIO(data), source=source).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, TypeError, ValueError, AttributeError, IndexError) as e:
        raise UnsafePickleError(f"{source} is not a readable pickle ({type(e).__name__}: {e}); re-download it") from e


def load(path: str | os.PathLike):
    """Unpickle the file at ``path`` safely; ``InputError`` if it is missing or refused."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path} does not exist; check the dataset root and layout (docs/datasets.md)") from None
    return loads(data, source=str(path))
