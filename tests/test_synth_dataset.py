"""torch datasets: the exact sample format of docs/architecture.md, targets consistent with the geometry,
determinism in (seed, index), the sequence-folder reader, and the collate functions."""

import numpy as np
import pytest
import torch

from seqplanes.geometry import pixel_rays
from seqplanes.samples import collate_frames, collate_pairs, frame_sample
from seqplanes.synth.dataset import SequenceFolderDataset, SynthFrameDataset, SynthPairDataset
from seqplanes.synth.writer import synth_dataset

W, H = 128, 96
FRAME_KEYS = {"image", "K", "depth", "masks", "labels", "params", "plane_ids", "world_from_cam"}


def check_frame(s, max_planes, min_area):
    assert set(s) == FRAME_KEYS
    M = len(s["labels"])
    assert s["image"].shape == (3, H, W) and s["image"].dtype == torch.float32
    assert 0 <= s["image"].min() and s["image"].max() <= 1
    assert s["K"].shape == (3, 3) and s["K"].dtype == torch.float32
    assert s["depth"].shape == (H, W) and s["depth"].dtype == torch.float32
    assert s["masks"].shape == (M, H, W) and s["masks"].dtype == torch.bool
    assert s["labels"].dtype == torch.int64 and s["plane_ids"].shape == (M,) and s["plane_ids"].dtype == torch.int64
    assert s["params"].shape == (M, 3) and s["params"].dtype == torch.float32
    assert s["world_from_cam"].shape == (4, 4) and s["world_from_cam"].dtype == torch.float32
    labels = s["labels"].tolist()
    planes = [k for k, lab in enumerate(labels) if lab == 1]
    assert planes == list(range(len(planes))) and labels[len(planes):] in ([], [0])  # planes first, then non-plane
    assert len(planes) <= max_planes
    areas = s["masks"].sum((1, 2))
    assert (areas[planes] >= min_area).all() and (areas[planes][:-1] >= areas[planes][1:]).all()  # largest first
    assert (s["masks"].sum(0) <= 1).all()  # instances are disjoint
    assert (s["plane_ids"][planes] > 0).all() and len(set(s["plane_ids"].tolist())) == M
    if labels[-1:] == [0]:
        assert s["plane_ids"][-1] == 0 and (s["params"][-1] == 0).all()
    # planar depth from p = n/d reproduces the depth on every plane's pixels
    rays = torch.as_tensor(pixel_rays(s["K"].double().numpy(), H, W))
    for k in planes:
        m = s["masks"][k]
        z = 1.0 / (rays[m] @ s["params"][k].double())
        assert (z - s["depth"][m].double()).abs().max() < 1e-3
    return planes


def test_frame_dataset_samples():
    ds = SynthFrameDataset(seed=3, length=10, size=(W, H), max_planes=6, min_area=40)
    assert len(ds) == 10
    for i in range(4):
        planes = check_frame(ds[i], 6, 40)
        assert len(planes) >= 3  # usable views see several planes
    with pytest.raises(IndexError):
        ds[10]


def test_default_min_area_is_one_percent():
    ds = SynthFrameDataset(seed=3, length=2, size=(W, H))
    assert ds.min_area == round(0.01 * W * H) and ds.max_planes == 20
    check_frame(ds[0], 20, ds.min_area)


def test_frame_dataset_is_deterministic_in_seed_and_index():
    a = SynthFrameDataset(seed=9, length=20, size=(W, H), views_per_room=4)
    b = SynthFrameDataset(seed=9, length=20, size=(W, H), views_per_room=4)
    order = [5, 1, 13]
    first = {i: a[i] for i in order}
    for i in reversed(order):  # a fresh dataset, other access order, other cache state
        s = b[i]
        for k in FRAME_KEYS:
            assert torch.equal(s[k], first[i][k]), (i, k)
    c = SynthFrameDataset(seed=10, length=20, size=(W, H), views_per_room=4)
    assert not torch.equal(c[5]["image"], first[5]["image"])


@pytest.mark.parametrize("mode", ["video", "sparse"])
def test_frame_dataset_trajectory_modes(mode):
    ds = SynthFrameDataset(seed=1, length=4, size=(W, H), mode=mode, views_per_room=4)
    poses = np.stack([ds[i]["world_from_cam"].double().numpy() for i in range(4)])
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert (steps < 0.25).all() if mode == "video" else (steps > 0).all()


def test_pair_dataset_samples():
    ds = SynthPairDataset(seed=2, length=4, size=(W, H), max_planes=30)
    for i in range(2):
        p = ds[i]
        assert set(p) == {"a", "b", "cam_a_from_cam_b", "corr", "overlap"}
        check_frame(p["a"], 30, ds.min_area)
        check_frame(p["b"], 30, ds.min_area)
        rel = torch.linalg.inv(p["a"]["world_from_cam"].double()) @ p["b"]["world_from_cam"].double()
        assert p["cam_a_from_cam_b"].shape == (4, 4) and p["cam_a_from_cam_b"].dtype == torch.float32
        assert (p["cam_a_from_cam_b"].double() - rel).abs().max() < 1e-5
        assert 0.10 <= p["overlap"] <= 0.50
        corr = p["corr"]
        assert corr.dtype == torch.int64 and corr.shape[1] == 2 and len(corr) >= 1
        ids_a, ids_b = p["a"]["plane_ids"], p["b"]["plane_ids"]
        assert (ids_a[corr[:, 0]] == ids_b[corr[:, 1]]).all() and (ids_a[corr[:, 0]] > 0).all()
        shared = set(ids_a.tolist()) & set(ids_b.tolist()) - {0}
        assert len(corr) == len(shared)
        # a shared plane seen from both cameras: p_a = n_a/d_a must map onto p_b through the relative pose
        R, t = rel[:3, :3], rel[:3, 3]
        for ka, kb in corr.tolist():
            pa = p["a"]["params"][ka].double()
            pb = p["b"]["params"][kb].double()
            da = 1 / pa.norm()
            n_b = R.T @ (pa * da)
            d_b = da - (pa * da) @ t
            assert (n_b / d_b - pb).abs().max() < 1e-4 * pb.norm() + 1e-5


def test_catalogue_rooms_in_the_datasets(tiny_catalog):
    """Furnished catalogue rooms give the same sample format, deterministic in (seed, index) whatever the access
    order; a pair's two frames share one drifting camera."""
    a = SynthFrameDataset(seed=9, length=8, size=(W, H), views_per_room=4, style="catalogue", assets=tiny_catalog)
    b = SynthFrameDataset(seed=9, length=8, size=(W, H), views_per_room=4, style="catalogue", assets=tiny_catalog)
    assert a.style == "catalogue"
    first = {i: a[i] for i in (5, 1)}
    for i in (1, 5):
        s = b[i]
        check_frame(s, 20, a.min_area)
        for k in FRAME_KEYS:
            assert torch.equal(s[k], first[i][k]), (i, k)
    # what a data-loader worker gets: no rooms, no catalogue (no open archives); it builds the same samples
    import pickle

    worker = pickle.loads(pickle.dumps(a))
    assert worker._rooms._resolved is None and not worker._rooms._cache
    assert torch.equal(worker[5]["image"], first[5]["image"])
    procedural = SynthFrameDataset(seed=9, length=8, size=(W, H), views_per_room=4)
    assert procedural.style == "procedural" and not torch.equal(procedural[1]["image"], first[1]["image"])
    pairs = SynthPairDataset(seed=2, length=2, size=(W, H), mode="video", style="catalogue", assets=tiny_catalog)
    p = pairs[0]
    check_frame(p["a"], 30, pairs.min_area)
    assert p["overlap"] >= 0.7 and len(p["corr"]) >= 1
    with pytest.raises(ValueError, match="style"):
        SynthFrameDataset(seed=1, length=2, size=(W, H), style="cartoon")
    with pytest.raises(FileNotFoundError):  # asked for catalogue rooms, none installed (SEQPLANES_ASSETS=none)
        SynthFrameDataset(seed=1, length=2, size=(W, H), style="catalogue")


def test_collate():
    frames = SynthFrameDataset(seed=4, length=3, size=(W, H))
    batch = collate_frames([frames[0], frames[1], frames[2]])
    assert batch["image"].shape == (3, 3, H, W) and batch["K"].shape == (3, 3, 3)
    assert batch["depth"].shape == (3, H, W) and batch["world_from_cam"].shape == (3, 4, 4)
    assert len(batch["targets"]) == 3 and set(batch["targets"][0]) == {"masks", "labels", "params", "plane_ids"}
    pairs = SynthPairDataset(seed=4, length=2, size=(W, H), mode="video")
    pb = collate_pairs([pairs[0], pairs[1]])
    assert pb["a"]["image"].shape == (2, 3, H, W) and pb["cam_a_from_cam_b"].shape == (2, 4, 4)
    assert len(pb["corr"]) == 2 and all(c.shape[1] == 2 for c in pb["corr"])
    assert (pb["overlap"] >= 0.7).all()
    with pytest.raises(ValueError):
        collate_frames([])


def test_frame_sample_rules():
    """Explicit arrays: min-area, max-planes, ordering and the non-plane instance."""
    ids = np.zeros((10, 10), np.int64)
    ids[:5] = 3  # 50 px
    ids[5:8] = 7  # 30 px
    ids[8, :4] = 9  # 4 px: below min_area, belongs to no instance
    depth = np.ones((10, 10), np.float32)
    params = {3: np.array([0, 0, 1.0]), 7: np.array([0, 0.5, 1.0]), 9: np.array([1.0, 0, 1.0])}
    img = np.zeros((10, 10, 3), np.uint8)
    s = frame_sample(img, np.eye(3), depth, ids, np.eye(4), params, max_planes=5, min_area=5)
    assert s["plane_ids"].tolist() == [3, 7, 0] and s["labels"].tolist() == [1, 1, 0]
    assert s["masks"].sum((1, 2)).tolist() == [50, 30, 16]
    s = frame_sample(img, np.eye(3), depth, ids, np.eye(4), params, max_planes=1, min_area=5)
    assert s["plane_ids"].tolist() == [3, 0]
    with pytest.raises(ValueError):
        frame_sample(img[:5], np.eye(3), depth, ids, np.eye(4), params, 5, 5)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("seqs") / "data"
    synth_dataset(root, sequences=2, frames=3, mode="sparse", size=(W, H), seed=6)
    return root


def test_sequence_folder_frames(folder):
    ds = SequenceFolderDataset(folder, pairs=False, max_planes=20)
    assert len(ds) == 6
    for i in (0, 4):
        check_frame(ds[i], 20, round(0.01 * W * H))
    ds1 = SequenceFolderDataset(folder / "seq_0001", pairs=False)  # a single sequence folder works too
    assert len(ds1) == 3 and torch.equal(ds1[0]["image"], ds[3]["image"])


def test_sequence_folder_pairs_and_resize(folder):
    ds = SequenceFolderDataset(folder, pairs=True)
    assert len(ds) == 4
    p = ds[1]
    assert 0.10 <= p["overlap"] <= 0.50 and len(p["corr"]) >= 1
    small = SequenceFolderDataset(folder, pairs=True, size=(64, 48))[1]
    assert small["a"]["image"].shape == (3, 48, 64) and small["a"]["masks"].shape[1:] == (48, 64)
    torch.testing.assert_close(small["a"]["K"][:2], p["a"]["K"][:2] / 2)
    assert abs(small["overlap"] - p["overlap"]) < 0.05
    torch.testing.assert_close(small["cam_a_from_cam_b"], p["cam_a_from_cam_b"])


def test_bad_dataset_arguments(tmp_path):
    with pytest.raises(ValueError):
        SynthFrameDataset(seed=0, length=-1)
    with pytest.raises(ValueError):
        SynthFrameDataset(seed=0, length=2, size=(0, 10))
    with pytest.raises(ValueError):
        SynthPairDataset(seed=0, length=2, mode="random")
    with pytest.raises(FileNotFoundError):
        SequenceFolderDataset(tmp_path)


@pytest.mark.parametrize("kind", ["pair", "frame"])
def test_a_room_without_usable_views_is_replaced_deterministically(monkeypatch, kind):
    """A training run once died on a room whose view search failed: such a room is now replaced by another,
    the same one every time, and samples of rooms that work are unchanged."""
    import seqplanes.synth.dataset as sd
    from seqplanes.synth.trajectories import NoUsableView

    def make():
        if kind == "pair":
            return sd.SynthPairDataset(seed=3, length=8, size=(64, 48))  # 4 pairs per room
        return sd.SynthFrameDataset(seed=3, length=16, size=(64, 48))  # 8 views per room

    other = 4 if kind == "pair" else 8  # first sample of the second room
    image = (lambda s: s["a"]["image"]) if kind == "pair" else (lambda s: s["image"])
    before, other_before = image(make()[0]), image(make()[other])
    bad_room = make()._room_for(0)[0].seed
    name = "make_trajectory" if kind == "pair" else "random_view"
    real = getattr(sd, name)

    def failing(*args, **kw):
        room = args[1] if kind == "pair" else args[0]
        if room.seed == bad_room:
            raise NoUsableView(f"room {room.seed}: no usable view found")
        return real(*args, **kw)

    monkeypatch.setattr(sd, name, failing)
    first, second = image(make()[0]), image(make()[0])
    assert torch.equal(first, second)  # deterministic replacement
    assert not torch.equal(first, before)  # another room stands in
    assert torch.equal(image(make()[other]), other_before)  # working rooms keep their samples
