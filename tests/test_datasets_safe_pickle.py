"""The restricted unpickler: it reads what the datasets' pickles hold and refuses everything else."""

import codecs
import collections
import os
import pickle
import sys

import numpy as np
import pytest
import torch
from _datasets_fixtures import fake_detectron2

from seqplanes.datasets import safe_pickle
from seqplanes.errors import InputError


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_habitat_observation_dict_round_trips(protocol):
    rng = np.random.default_rng(0)
    obs = {
        "color_sensor": rng.integers(0, 255, (4, 5, 4), dtype=np.uint8),
        "depth_sensor": rng.random((4, 5), dtype=np.float32),
        "semantic_sensor": rng.integers(0, 9, (4, 5)).astype(np.uint32),
        "extra": (np.float32(1.5), [1, 2], {3}, frozenset({4}), collections.OrderedDict(a=1), b"xy", 2 + 1j),
    }
    out = safe_pickle.loads(pickle.dumps(obs, protocol=protocol))
    for key in ("color_sensor", "depth_sensor", "semantic_sensor"):
        assert out[key].dtype == obs[key].dtype
        np.testing.assert_array_equal(out[key], obs[key])
    assert out["extra"] == obs["extra"]


@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_nopesac_annotation_pickle_with_bitmasks(monkeypatch, protocol):
    BitMasks = fake_detectron2(monkeypatch)
    masks = np.zeros((3, 6, 8), dtype=bool)
    masks[0, :3] = masks[1, 3:, :4] = masks[2, 3:, 4:] = True
    K = np.array([[577.0, 0, 319.5], [0, 578.0, 239.5], [0, 0, 1]])
    data = pickle.dumps({"plane_masks": BitMasks(torch.from_numpy(masks.astype(np.float32))), "camera_K": K},
                        protocol=protocol)
    monkeypatch.delitem(sys.modules, "detectron2.structures.masks")  # reading must not need detectron2
    out = safe_pickle.loads(data)
    assert isinstance(out["plane_masks"], safe_pickle.MaskStack)
    assert tuple(out["plane_masks"].image_size) == (6, 8)
    np.testing.assert_array_equal(out["plane_masks"].numpy(), masks)
    np.testing.assert_array_equal(out["camera_K"], K)


class _Evil:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


def test_malicious_reduce_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    data = pickle.dumps({"plane_masks": _Evil(marker)})
    with pytest.raises(safe_pickle.UnsafePickleError, match=r"(posix|os|nt)\.system.*not allowed"):
        safe_pickle.loads(data)
    assert not marker.exists()
    # it is an InputError (the CLI reports it with exit 2) and an UnpicklingError
    assert issubclass(safe_pickle.UnsafePickleError, InputError)
    assert issubclass(safe_pickle.UnsafePickleError, pickle.UnpicklingError)


class _Reduce:
    def __init__(self, fn, args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return (self.fn, self.args)


@pytest.mark.parametrize("fn, args", [(eval, ("1+1",)), (np.load, ("x.npy",)), (getattr, ("", "join")),
                                      (__import__, ("os",)), (torch.load, ("x.pt",))])
def test_other_callables_are_refused(fn, args):
    with pytest.raises(safe_pickle.UnsafePickleError, match="not allowed"):
        safe_pickle.loads(pickle.dumps(_Reduce(fn, args)))


def test_malicious_pickle_hidden_in_a_torch_storage_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    inner = pickle.dumps(_Evil(marker))
    data = pickle.dumps(_Reduce(torch.storage._load_from_bytes, (inner,)))
    with pytest.raises(safe_pickle.UnsafePickleError, match="weights-only"):
        safe_pickle.loads(data)
    assert not marker.exists()
    with pytest.raises(safe_pickle.UnsafePickleError, match="as bytes"):
        safe_pickle.loads(pickle.dumps(_Reduce(torch.storage._load_from_bytes, ("text",))))


def test_tensor_rebuild_rejects_hooks_and_non_storages():
    with pytest.warns(UserWarning, match="TypedStorage"):
        storage = torch.arange(4, dtype=torch.float32).storage()  # as pickled tensors carry them
    hooks = collections.OrderedDict(a=1)
    with pytest.raises(safe_pickle.UnsafePickleError, match="backward hooks"):
        safe_pickle.loads(pickle.dumps(_Reduce(torch._utils._rebuild_tensor_v2,
                                               (storage, 0, (4,), (1,), False, hooks))))
    with pytest.raises(safe_pickle.UnsafePickleError, match="torch storage"):
        safe_pickle.loads(pickle.dumps(_Reduce(torch._utils._rebuild_tensor_v2, ([1, 2], 0, (2,), (1,)))))
    t = safe_pickle.loads(pickle.dumps(torch.arange(6, dtype=torch.int64).reshape(2, 3)[:, 1:]))
    assert t.tolist() == [[1, 2], [4, 5]]


def test_codecs_only_latin1():
    with pytest.raises(safe_pickle.UnsafePickleError, match="latin-1"):
        safe_pickle.loads(pickle.dumps(_Reduce(codecs.encode, ("abc", "rot13"))))


def test_reconstructor_only_for_bitmasks():
    import copyreg

    with pytest.raises(safe_pickle.UnsafePickleError, match="only allowed for BitMasks"):
        safe_pickle.loads(pickle.dumps(_Reduce(copyreg._reconstructor, (set, object, None))))


def test_bitmasks_state_is_checked(monkeypatch):
    BitMasks = fake_detectron2(monkeypatch)
    m = BitMasks(torch.zeros(1, 2, 2))
    m.command = "rm -rf"
    with pytest.raises(safe_pickle.UnsafePickleError, match="unexpected attributes"):
        safe_pickle.loads(pickle.dumps(m))


def test_persistent_ids_and_garbage_are_refused(tmp_path):
    import io

    class P(pickle.Pickler):
        def persistent_id(self, obj):
            return "x" if isinstance(obj, str) else None

    buf = io.BytesIO()
    P(buf).dump(["a"])
    with pytest.raises(safe_pickle.UnsafePickleError, match="persistent ids"):
        safe_pickle.loads(buf.getvalue())
    with pytest.raises(safe_pickle.UnsafePickleError, match="not a readable pickle"):
        safe_pickle.loads(b"not a pickle at all")
    with pytest.raises(InputError, match="does not exist"):
        safe_pickle.load(tmp_path / "missing.pkl")
    path = tmp_path / "ok.pkl"
    path.write_bytes(pickle.dumps({"camera_K": np.eye(3)}))
    np.testing.assert_array_equal(safe_pickle.load(path)["camera_K"], np.eye(3))
