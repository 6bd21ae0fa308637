"""Data made ahead of the step: the shard store gives the on-the-fly dataset's exact pairs, the positional stream
uses every pair of a shard `reuse` times in fresh orders, the producer / consumer protocol cannot deadlock, and
training on shards resumes exactly and runs under torchrun. Also the video / sparse mixture of pair modes."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

from seqplanes.cli import main
from seqplanes.model import weights
from seqplanes.synth.dataset import SynthPairDataset
from seqplanes.synth.shards import ShardStore, produce
from seqplanes.synth.trajectories import make_trajectory
from seqplanes.train.data import ShardedPairs
from seqplanes.train.loop import StepSampler, state_dict_hash

ROOT = Path(__file__).resolve().parents[1]
SIZE = (64, 64)


def _assert_same_sample(x, y, where=""):
    if isinstance(x, dict):
        assert set(x) == set(y), where
        for k in x:
            _assert_same_sample(x[k], y[k], f"{where}.{k}")
    elif isinstance(x, torch.Tensor):
        assert x.dtype == y.dtype and torch.equal(x, y), where
    else:
        assert x == y, where


@pytest.mark.parametrize("mode, options", [("sparse", {}), ("mix", {"video_fraction": 0.5, "max_offset": 3})])
def test_a_shard_holds_the_datasets_exact_pairs(tmp_path, mode, options, one_thread):
    ds = SynthPairDataset(seed=5, length=8, size=SIZE, mode=mode, max_planes=12, **options)
    store = ShardStore.for_dataset(tmp_path, ds, shard_size=4)
    assert store.num_shards == 2
    store.write(1)
    shard = store.read(1)
    assert shard.index.tolist() == [4, 5, 6, 7]
    for j in range(4):
        _assert_same_sample(shard.sample(j, max_planes=12), ds[4 + j], f"pair {4 + j}")
    # a folder made for other data is refused
    other = SynthPairDataset(seed=6, length=8, size=SIZE, mode=mode, max_planes=12, **options)
    with pytest.raises(Exception, match="other data"):
        ShardStore.for_dataset(tmp_path, other, shard_size=4)


def test_positional_stream_uses_each_pair_reuse_times_in_fresh_orders(tmp_path):
    ds = SynthPairDataset(seed=0, length=40, size=SIZE)
    store = ShardStore.for_dataset(tmp_path, ds, shard_size=8)
    data = ShardedPairs(store, reuse=3, max_planes=10, seed=1)
    assert len(data) == store.num_shards * 8 * 3 == 5 * 24
    chunk_of = [data.locate(p) for p in range(0, 2 * 24)]
    assert [c for c, _ in chunk_of] == [0] * 24 + [1] * 24
    for c in (0, 1):
        items = [j for cc, j in chunk_of if cc == c]
        assert Counter(items) == dict.fromkeys(range(8), 3)  # every pair, 3 times
        uses = [items[u * 8:(u + 1) * 8] for u in range(3)]
        assert all(sorted(u) == list(range(8)) for u in uses) and len({tuple(u) for u in uses}) > 1
    # the stream goes on past one pass: chunk 5 is shard 0 again, in a new order
    assert data.locate(5 * 24)[0] == 5 and store.num_shards == 5
    assert [data.locate(5 * 24 + k)[1] for k in range(8)] != [data.locate(k)[1] for k in range(8)]
    # ranks take interleaved positions of the same chunk (StepSampler with positions)
    pos = [[p for p, _ in StepSampler(len(data), 2, 6, 0, rank, 2, positions=True)] for rank in (0, 1)]
    assert pos[0][:4] == [0, 1, 4, 5] and pos[1][:4] == [2, 3, 6, 7]


def test_consumers_never_wait_for_a_shard_no_producer_will_write(tmp_path, one_thread):
    ds = SynthPairDataset(seed=2, length=12, size=SIZE)
    store = ShardStore.for_dataset(tmp_path, ds, shard_size=2)  # 6 shards
    # no producer at all: the consumer renders what it needs
    assert len(store.load_chunk(3, "r", "0.main")) == 2 and store.exists(3)
    # a producer that stopped removed its status: no wait either
    produce(store, "r", first=0, last=5, should_stop=lambda: True)
    assert store.producer_next("r") is None
    assert len(store.load_chunk(7, "r", "0.main")) == 2 and store.exists(1)  # chunk 7 = shard 1
    # a live producer already past a chunk (it deleted or skipped it): the consumer makes it itself
    store._status("r").write_text(json.dumps({"next": 5}))
    assert store.producer_next("r") == 5
    assert len(store.load_chunk(2, "r", "0.main")) == 2 and store.exists(2)


def _shards_on_disk(root: Path) -> list[int]:
    return sorted(int(p.stem.split("_")[1]) for p in root.glob("shard_*.npz"))


def test_producer_stays_ahead_deletes_behind_and_consumers_follow(tmp_path, one_thread):
    ds = SynthPairDataset(seed=4, length=12, size=SIZE)
    store = ShardStore.for_dataset(tmp_path, ds, shard_size=2)  # 6 shards
    stop = threading.Event()
    t = threading.Thread(target=produce, args=(store, "run", 0, 8), kwargs={"ahead": 2, "should_stop": stop.is_set})
    t.start()
    on_disk = []
    try:
        for chunk in range(9):
            shard = store.load_chunk(chunk, "run", "0.main")
            assert shard.index.tolist() == [2 * (chunk % 6), 2 * (chunk % 6) + 1]
            on_disk.append(_shards_on_disk(tmp_path))
            if chunk == 5:  # the producer deletes what is two chunks behind (soon after the consumer moves on)
                deadline = time.time() + 30
                while {0, 1, 2} & set(_shards_on_disk(tmp_path)) and time.time() < deadline:
                    time.sleep(0.05)
                assert not {0, 1, 2} & set(_shards_on_disk(tmp_path))
        t.join(60)
        assert not t.is_alive(), "the producer ends after its last chunk"
    finally:
        stop.set()
        t.join(10)
    # around the consumer: behind it 2 at most, ahead 2 at most (plus one the producer had not yet tidied)
    assert max(len(s) for s in on_disk) <= 6
    assert store.producer_next("run") is None


PLAIN = ["--phase", "pair", "--model-size", "tiny", "--size", "64x64", "--batch", "2", "--threads", "1", "--warmup",
         "2", "-q"]
TINY = [*PLAIN, "--reuse", "2", "--shard-size", "4"]


def _metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_training_on_shards_resumes_exactly(tmp_path):
    ref = tmp_path / "ref"
    assert main(["train", "--out", str(ref), "--steps", "8", "--checkpoint-every", "4", "--log-every", "1",
                 *TINY]) == 0
    assert (ref / "shards" / "store.json").is_file()
    # the same run, then back to its step-4 checkpoint as if killed after writing it, without its shards
    run = tmp_path / "run"
    assert main(["train", "--out", str(run), "--steps", "8", "--checkpoint-every", "4", "--log-every", "1",
                 *TINY]) == 0
    shutil.rmtree(run / "checkpoints" / "step_00000008")
    for p in [run / "summary.json", run / "weights.safetensors", *(run / "shards").glob("shard_*.npz")]:
        p.unlink()
    assert main(["train", "--resume", str(run), "-q", "--threads", "1"]) == 0
    a, b = _metrics(ref), _metrics(run)
    assert [r["step"] for r in b] == list(range(1, 9))
    for ra, rb in zip(a, b):
        for key in ("total", "mask_dice", "pose_r"):
            assert rb[key] == pytest.approx(ra[key], rel=1e-5, abs=1e-7), (ra["step"], key)
    for key in ("data_s", "forward_s", "loss_s", "backward_s", "optim_s"):
        assert a[-1][key] >= 0.0
    assert state_dict_hash(weights.load(ref / "weights.safetensors")) == \
        state_dict_hash(weights.load(run / "weights.safetensors"))


@pytest.mark.slow
def test_two_ranks_train_on_one_producers_shards(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "seqplanes.cli", "train", "--out", str(run), "--steps", "6", "--checkpoint-every", "3",
           "--log-every", "1", "--device", "cpu", *TINY]
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    res = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["step"] == 6 and summary["ranks_identical"]
    # 6 steps x 2 ranks x 2 pairs = 24 positions = 3 chunks of 4 pairs x 2 uses, read by both ranks
    progress = sorted(p.name.split(".")[-2] for p in (run / "shards").glob("progress.*"))
    assert progress == ["0", "1"]
    assert json.loads(next((run / "shards").glob("progress.*")).read_text())["chunk"] == 2


def test_mix_mode_fraction_is_exact_nested_and_video_pairs_span_offsets(one_thread):
    def video_rooms(fraction):
        ds = SynthPairDataset(seed=9, length=4 * 400, size=SIZE, mode="mix", video_fraction=fraction)
        return {i // 4 for i in range(0, len(ds), 4) if ds.pair_mode(i) == "video"}

    quarter, half = video_rooms(0.25), video_rooms(0.5)
    assert abs(len(quarter) - 100) <= 2 and abs(len(half) - 200) <= 2  # low discrepancy: close to exact
    assert quarter <= half  # a larger fraction only adds video rooms
    assert video_rooms(0.0) == set() and len(video_rooms(1.0)) == 400
    with pytest.raises(ValueError, match="video_fraction"):
        SynthPairDataset(seed=0, length=4, size=SIZE, mode="mix")
    # a video pair is frames 0 and d of one scan, d in 1..max_offset drawn from the pair's own stream
    ds = SynthPairDataset(seed=9, length=40, size=SIZE, mode="video", max_offset=5, photometric=False)
    offsets = []
    for i in range(6):
        room, renderer, K, _ = ds._room_for(i)
        rng = np.random.default_rng(np.random.SeedSequence([9, i, 1]))
        d = int(rng.integers(1, 6))
        poses = make_trajectory("video", room, renderer, K, *SIZE, d + 1, rng, ds.targets)
        fa, fb, _ = ds.render(i)
        np.testing.assert_allclose(fa.world_from_cam, poses[0])
        np.testing.assert_allclose(fb.world_from_cam, poses[d])
        offsets.append(d)
    assert len(set(offsets)) > 1
    # max_offset 1 keeps the adjacent pairs of before (no extra draw)
    one = SynthPairDataset(seed=9, length=8, size=SIZE, mode="video")
    room, renderer, K, _ = one._room_for(0)
    rng = np.random.default_rng(np.random.SeedSequence([9, 0, 1]))
    poses = make_trajectory("video", room, renderer, K, *SIZE, 2, rng, one.targets)
    np.testing.assert_allclose(one.render(0)[1].world_from_cam, poses[1])


def test_train_mix_mode_cli_and_its_errors(tmp_path, capsys):
    run = tmp_path / "mix"
    args = PLAIN
    assert main(["train", "--out", str(run), "--steps", "2", "--mode", "mix", "--video-fraction", "0.5", *args]) == 0
    data = json.loads((run / "run.json").read_text())["data"]
    assert data["mode"] == "mix" and data["video_fraction"] == 0.5 and data["max_offset"] is None
    assert main(["train", "--out", str(tmp_path / "x"), "--mode", "mix", *args]) == 2
    assert "--video-fraction" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "y"), "--video-fraction", "0.3", *args]) == 2


def test_shard_options_outside_synthetic_pair_training_are_input_errors(tmp_path, capsys):
    data = tmp_path / "data"  # beside the run folder: an --out inside --data is refused first
    data.mkdir()
    assert main(["train", "--out", str(tmp_path / "a"), "--data", str(data), "--reuse", "2", *PLAIN]) == 2
    assert "synthetic pairs only" in capsys.readouterr().err
    mono = [a if a != "pair" else "mono" for a in PLAIN]
    assert main(["train", "--out", str(tmp_path / "b"), "--reuse", "2", *mono]) == 2
    assert "pair training" in capsys.readouterr().err


@pytest.mark.slow
def test_a_trainer_killed_outright_leaves_no_producer_behind(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "seqplanes.cli", "train", "--out", str(run), "--steps", "100000", *TINY]
    proc = subprocess.Popen(cmd, env=dict(os.environ, PYTHONPATH=str(ROOT)), cwd=tmp_path)
    try:
        deadline = time.time() + 300
        status = None
        while status is None:
            assert proc.poll() is None and time.time() < deadline
            found = list((run / "shards").glob("producer.*.json")) if (run / "shards").is_dir() else []
            if found:
                try:
                    status = json.loads(found[0].read_text())
                except ValueError:
                    pass
            time.sleep(0.1)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        pid = int(status["pid"])
        deadline = time.time() + 60
        while _alive(pid) and time.time() < deadline:
            time.sleep(0.2)
        assert not _alive(pid), "the orphaned producer must end by itself"
    finally:
        if proc.poll() is None:
            proc.kill()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by init) counts as ended
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False
