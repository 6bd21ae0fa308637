"""Video files as input (issue 26): PyAV decoding with timestamps and display rotation, frame selection by content
(slow and fast pans, blur, duplicates) and by stride / fps, bad videos refused with one line (exit 2) and nothing
written, and `seqplanes reconstruct clip.mp4` end to end with video_frame / time_s in scene.json and the recording."""

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from seqplanes import cli
from seqplanes.errors import InputError
from seqplanes.io import scene_json
from seqplanes.io.frames import read_frames
from seqplanes.io.keyframes import BLURRED, DUPLICATE, KeyframeOptions, KeyframeSelector, MotionTracker, sharpness
from seqplanes.io.video import _display_rotation, decode_frames, is_video_file, probe_video, write_video

ROOM = Path(__file__).resolve().parents[1] / "examples" / "room"


@pytest.fixture(autouse=True)
def own_tempdir(tmp_path, monkeypatch):
    """The frame cache goes to a folder of this test, so a test can check that nothing is left behind."""
    cache = tmp_path / "tmp"
    cache.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(cache))
    return cache


def texture(height: int = 400, width: int = 1200, seed: int = 0) -> np.ndarray:
    """A large random colour texture to pan over (``[H, W, 3]`` uint8): fine detail in brightness, colour that
    varies slowly, as in photographs (and as 4:2:0 video keeps)."""
    rng = np.random.default_rng(seed)
    luma = ndimage.gaussian_filter(rng.uniform(0, 1, (height, width)), 1.5)
    tint = ndimage.gaussian_filter(rng.uniform(0, 1, (height, width, 3)), (20, 20, 0))
    luma = (luma - luma.min()) / np.ptp(luma)
    tint = (tint - tint.mean((0, 1))) / np.ptp(tint)
    return np.clip(40 + 170 * luma[..., None] + 120 * tint, 0, 255).astype(np.uint8)


def pan(n: int, px_per_frame: float, size=(128, 96), seed: int = 0) -> list[np.ndarray]:
    """``n`` frames of a camera panning right over :func:`texture` at ``px_per_frame`` (sub-pixel shifts)."""
    tex = texture(seed=seed).astype(np.float64)
    w, h = size
    out = []
    for i in range(n):
        x0 = 20 + i * px_per_frame
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        image = np.stack([ndimage.map_coordinates(tex[..., c], [yy + 40, xx + x0], order=1) for c in range(3)], -1)
        out.append(np.clip(image, 0, 255).astype(np.uint8))
    return out


# --------------------------------------------------------------------------------------------------
# decoding
# --------------------------------------------------------------------------------------------------


def test_a_video_decodes_to_its_frames_and_timestamps(tmp_path):
    frames = pan(12, 2.0)
    path = write_video(tmp_path / "clip.mp4", frames, fps=30)
    decoded = list(decode_frames(path))
    assert [d.index for d in decoded] == list(range(12))
    assert np.allclose([d.time_s for d in decoded], np.arange(12) / 30, atol=1e-3)
    for d, original in zip(decoded, frames):
        rgb = d.frame.to_ndarray(format="rgb24")
        assert rgb.shape == original.shape
        assert np.abs(rgb.astype(int) - original).mean() < 4  # H.264 at crf 18 and 4:2:0 chroma
    info = probe_video(path)
    assert (info.width, info.height, info.rotation_deg, info.frame_count) == (128, 96, 0, 12)
    assert info.frame_rate == pytest.approx(30)


def test_variable_frame_rate_keeps_each_frames_time(tmp_path):
    times = np.cumsum([0.0, 0.033, 0.1, 0.02, 0.25, 0.04, 0.5])
    path = write_video(tmp_path / "vfr.mkv", pan(len(times), 1.0), times_s=times)
    frames = read_frames(path, fov_deg=60, stride=1)
    assert [s.video_frame for s in frames.sources] == list(range(len(times)))
    assert np.allclose([s.time_s for s in frames.sources], times, atol=2e-3)
    frames.images.close()


@pytest.mark.parametrize("rotation", [90, 180, 270])
def test_display_rotation_turns_frames_upright(tmp_path, rotation):
    upright = pan(3, 4.0, size=(64, 96))  # portrait as the user held the phone: 64 wide, 96 high
    upright[0][:12, :12] = (255, 0, 0)  # a red top-left corner
    stored = [np.rot90(a, k=-rotation // 90) for a in upright]  # as the phone stores it (turned back)
    path = write_video(tmp_path / "portrait.mp4", stored, rotation_deg=rotation)
    frames = read_frames(path, fov_deg=60, stride=1)
    assert (frames.width, frames.height) == (64, 96) and frames.video.rotation_deg == rotation
    for i in range(3):
        assert np.abs(frames.images[i].astype(int) - upright[i]).mean() < 5
    assert frames.images[0][:8, :8, 0].mean() > 200 and frames.images[0][-8:, -8:, 0].mean() < 200
    frames.images.close()


def test_rotation_from_the_legacy_rotate_tag_when_the_frame_has_none():
    class OldFrame:  # PyAV before VideoFrame.rotation
        pass

    assert _display_rotation(OldFrame(), {"rotate": "90"}) == 270  # clockwise 90 = counter-clockwise 270
    assert _display_rotation(OldFrame(), {}) == 0

    class NewFrame:
        rotation = -90

    assert _display_rotation(NewFrame(), {"rotate": "0"}) == 270


def test_probing_finds_a_video_without_its_suffix(tmp_path):
    path = write_video(tmp_path / "clip.mp4", pan(3, 1.0))
    bare = tmp_path / "clip"
    bare.write_bytes(path.read_bytes())
    (tmp_path / "notes").write_text("not a video\n")
    assert is_video_file(bare) and not is_video_file(tmp_path / "notes") and not is_video_file(tmp_path)
    assert len(read_frames(bare, fov_deg=60, stride=1)) == 3


# --------------------------------------------------------------------------------------------------
# selection
# --------------------------------------------------------------------------------------------------


def test_the_motion_measure_is_the_displacement_over_the_diagonal():
    frames = pan(9, 2.5)
    grey = [a.mean(-1) for a in frames]
    tracker = MotionTracker(grey[0])
    for g in grey[1:]:
        tracker.update(g)
    assert tracker.textured and tracker.tracked >= 0.7  # a sixth of the view left it
    assert tracker.motion == pytest.approx(8 * 2.5 / np.hypot(128, 96), rel=0.05)


def _kept(path, **options):
    frames = read_frames(path, fov_deg=60, **options)
    kept = [s.video_frame for s in frames.sources]
    frames.images.close()
    return kept, frames.video


def test_a_slow_pan_keeps_fewer_frames_than_a_fast_one(tmp_path):
    slow = write_video(tmp_path / "slow.mp4", pan(60, 0.5))
    fast = write_video(tmp_path / "fast.mp4", pan(60, 3.0))
    kept_slow, _ = _kept(slow)
    kept_fast, video = _kept(fast)
    assert video.rule == "content" and video.decoded == 60
    step = KeyframeOptions().min_motion * np.hypot(128, 96)  # pixels of pan between kept frames
    for kept, speed in ((kept_slow, 0.5), (kept_fast, 3.0)):
        gap = int(np.ceil(step / speed))  # the first frame that has moved by `step`
        assert kept[0] == 0 and set(np.diff(kept)) <= {gap - 1, gap, gap + 1}, (speed, kept)
        assert len(kept) == pytest.approx(1 + 59 // gap, abs=1)
    assert len(kept_slow) < len(kept_fast)


def test_duplicates_are_dropped(tmp_path):
    frames = pan(20, 3.0)
    twice = write_video(tmp_path / "twice.mp4", [frames[i // 2] for i in range(40)])
    kept, video = _kept(twice)
    assert video.dropped[DUPLICATE] == 20
    assert all(k % 2 == 0 for k in kept)  # the first copy of each frame
    still = write_video(tmp_path / "still.mp4", [frames[0]] * 15)
    kept, video = _kept(still)
    assert kept == [0] and video.dropped[DUPLICATE] == 14


def test_a_blurred_frame_waits_for_a_sharp_one():
    frames = [a.mean(-1) for a in pan(40, 2.0)]

    def run(images):
        selector = KeyframeSelector()
        kept = [i for i, g in enumerate(images) if selector.decide(i, i / 30, g, g).keep]
        return kept, selector.counts

    kept, _ = run(frames)
    assert len(kept) >= 3
    blurred = list(frames)
    blurred[kept[1]] = ndimage.uniform_filter1d(frames[kept[1]], 7, axis=1)
    assert sharpness(blurred[kept[1]]) < KeyframeOptions().blur_ratio * sharpness(frames[kept[1]])
    kept_b, counts = run(blurred)
    assert kept[1] not in kept_b and kept_b[1] == kept[1] + 1 and counts[BLURRED] == 1


def test_stride_fps_and_max_frames_override_the_content_rule(tmp_path):
    path = write_video(tmp_path / "clip.mp4", pan(30, 1.0), fps=30)
    assert _kept(path, stride=5)[0] == [0, 5, 10, 15, 20, 25]
    assert _kept(path, fps=10)[0] == list(range(0, 30, 3))
    assert _kept(path, stride=2, max_frames=4)[0] == [0, 2, 4, 6]
    assert len(_kept(path, max_frames=1)[0]) == 1
    with pytest.raises(InputError, match="either `stride` or `fps`"):
        read_frames(path, fov_deg=60, stride=2, fps=10)


# --------------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------------


def _bad_videos(folder: Path) -> dict[str, Path]:
    import av

    frames = pan(20, 1.0, size=(64, 48))
    data = write_video(folder / "ok.mp4", frames).read_bytes()
    out = {"truncated": folder / "truncated.mp4", "text": folder / "text.mp4", "empty": folder / "empty.mov",
           "audio": folder / "audio.mp4", "undecodable": folder / "undecodable.mp4",
           "cut short": folder / "cut.mp4", "image": folder / "image.mkv"}
    out["truncated"].write_bytes(data[: len(data) // 2])  # the index (moov) is at the end: gone
    out["text"].write_text("this is not a video\n" * 50)
    out["empty"].write_bytes(b"")
    with av.open(str(out["audio"]), "w") as c:
        s = c.add_stream("aac", rate=44100)
        for i in range(5):
            f = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            f.sample_rate, f.pts = 44100, i * 1024
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    broken = bytearray(data)  # every coded byte zeroed: the index is sound, no frame decodes
    i = broken.index(b"mdat")
    size = int.from_bytes(broken[i - 4:i], "big")
    broken[i + 4:i - 4 + size] = bytes(size - 8)
    out["undecodable"].write_bytes(bytes(broken))
    with av.open(str(folder / "fast.mp4"), "w", options={"movflags": "faststart"}) as c:  # index first
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        for a in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(a, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    fast = (folder / "fast.mp4").read_bytes()
    out["cut short"].write_bytes(fast[: int(len(fast) * 0.6)])  # the index lists 20 frames, the data holds ~9
    from PIL import Image

    Image.fromarray(frames[0]).save(out["image"], format="PNG")
    return out


BAD = {"truncated": "not a readable video", "text": "not a readable video", "empty": "not a readable video",
       "audio": "has no video stream (streams: audio)", "undecodable": "cannot decode frame 0",
       "cut short": "truncated", "image": "is a still image, not a video"}


@pytest.fixture(scope="module")
def bad_videos(tmp_path_factory):
    return _bad_videos(tmp_path_factory.mktemp("bad"))


@pytest.mark.parametrize("kind", sorted(BAD))
def test_a_bad_video_is_refused_in_one_line_and_nothing_is_written(bad_videos, kind, tmp_path, capsys,
                                                                   own_tempdir):
    path = bad_videos[kind]
    before = path.read_bytes()
    out = tmp_path / "out"
    rc = cli.main(["reconstruct", str(path), "--fov", "60", "-o", str(out / "scene.glb"), "-q"])
    _, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2 and len(lines) == 1 and BAD[kind] in lines[0] and str(path) in lines[0], err
    assert not out.exists() and not list(own_tempdir.glob("seqplanes-video-*"))
    assert path.read_bytes() == before


def test_without_k_a_video_gets_its_focal_length_from_the_frames(tmp_path, capsys):
    from seqplanes.features import calibration

    room = read_frames(ROOM)
    clip = write_video(tmp_path / "room.mp4", (room.images[i] for i in range(len(room))), fps=10)
    frames = read_frames(clip, stride=1, intrinsics_required=False)
    assert frames.K is None and frames.intrinsics_source == ""
    estimated, estimate = calibration.with_intrinsics(frames)
    assert estimate is not None and estimated.K[0, 0] == pytest.approx(room.K[0, 0], rel=0.05)
    assert estimated.K[0, 2] == pytest.approx(320) and estimated.K[1, 2] == pytest.approx(240)
    frames.images.close()
    with pytest.raises(InputError, match="no intrinsics for the video"):  # where K is required (the evaluation)
        read_frames(clip, stride=1)
    # a pan too short to estimate from: one line asking for the field of view, nothing written
    short = write_video(tmp_path / "short.mp4", pan(4, 1.0))
    rc = cli.main(["reconstruct", str(short), "-o", str(tmp_path / "out" / "scene.glb"), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot estimate the focal length" in err and "--fov" in err and len(err.splitlines()) == 1
    rc = cli.main(["reconstruct", str(ROOM), "--fps", "5", "-o", str(tmp_path / "out" / "scene.glb"), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "--fps chooses frames of a video" in err
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------------------
# end to end
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    import torch

    from seqplanes.model import weights
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network

    torch.manual_seed(0)
    return weights.save(Network(ModelConfig.tiny()).eval(), tmp_path_factory.mktemp("w") / "tiny.safetensors")


def test_reconstruct_a_video_records_each_frames_source(tmp_path, random_weights, capsys, own_tempdir):
    room = read_frames(ROOM)
    clip = write_video(tmp_path / "room.mp4", (room.images[i] for i in range(len(room))), fps=10)
    K = tmp_path / "K.txt"
    K.write_text(" ".join(repr(float(v)) for v in (room.K[0, 0], room.K[1, 1], room.K[0, 2], room.K[1, 2])))
    out = tmp_path / "out"
    rc = cli.main(["reconstruct", str(clip), "--intrinsics", str(K), "--stride", "3", "--weights",
                   str(random_weights), "--size", "128x96", "-o", str(out / "scene.glb"), "--rrd",
                   str(out / "scene.rrd")])
    printed, err = capsys.readouterr()
    assert rc == 0 and "video: 4 of 10 decoded frames kept (--stride 3)" in printed, err
    data = json.loads((out / "scene.json").read_text())
    assert [f["video_frame"] for f in data["frames"]] == [0, 3, 6, 9]
    assert np.allclose([f["time_s"] for f in data["frames"]], [0.0, 0.3, 0.6, 0.9], atol=1e-3)
    video = data["info"]["video"]
    assert video["file"] == str(clip) and video["decoded"] == 10 and video["kept"] == 4 and video["rule"] == "stride"
    assert data["info"]["intrinsics_source"] == f"--intrinsics {K}"
    scene = scene_json.read_scene_json(out / "scene.json")
    assert [s.video_frame for s in scene.frame_sources] == [0, 3, 6, 9]
    assert np.allclose(scene.K, room.K)
    from rerun.chunk import RrdReader

    times = set()
    for chunk in RrdReader(str(out / "scene.rrd")).store().stream():
        if chunk.entity_path == "/world/camera" and "time" in chunk.timeline_names:
            times.update(t.total_seconds() for t in chunk.to_record_batch().column("time").to_pylist())
    assert np.allclose(sorted(times), [0.0, 0.3, 0.6, 0.9], atol=1e-3)
    assert not list(own_tempdir.glob("seqplanes-video-*")), list(own_tempdir.iterdir())  # the frame cache is gone


def test_scene_json_without_video_fields_still_reads_and_half_given_is_refused(tmp_path):
    room = read_frames(ROOM, max_frames=2)
    from seqplanes.types import FrameSource, Scene

    scene = Scene(K=room.K, width=room.width, height=room.height, names=room.names,
                  world_from_cam=np.stack([np.eye(4)] * 2), pairs=(), tracks=(),
                  frame_sources=(FrameSource(4, 0.125), FrameSource(9, 0.3)))
    data = scene_json.scene_to_dict(scene)
    assert scene_json.scene_from_dict(data).frame_sources == scene.frame_sources
    for f in data["frames"]:
        f.pop("video_frame"), f.pop("time_s")
    assert scene_json.scene_from_dict(data).frame_sources == ()
    data["frames"][1]["video_frame"], data["frames"][1]["time_s"] = 3, 0.1
    with pytest.raises(InputError, match="frame 0 has no video_frame"):
        scene_json.scene_from_dict(data)


def test_evaluate_a_video_of_a_sequence_matches_its_frames_by_video_frame(tmp_path, capsys):
    from seqplanes.synth.writer import synth_dataset

    seq = synth_dataset(tmp_path / "data", sequences=1, frames=7, mode="video", size=(128, 96), seed=3)[0]
    frames = read_frames(seq)
    clip = write_video(tmp_path / "seq.mp4", (frames.images[i] for i in range(len(frames))))
    out = tmp_path / "eval.json"
    rc = cli.main(["evaluate", "--data", str(seq), "--scene", "--video", str(clip), "--stride", "3", "--oracle",
                   "--size", "128x96", "--json", str(out), "-q"])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads(out.read_text())
    assert summary["frames_used"] == 3 and summary["stride"] is None and summary["config"]["video"] == str(clip)
    names = [f["name"] for f in summary["single_view_depth"]["per_frame"]]
    assert names == [frames.names[i] for i in (0, 3, 6)]
    assert summary["poses"]["ate_m"] < 1e-6  # the oracle's exact poses, against the frames it was given
    assert summary["single_view_depth"]["delta1_covered"] > 0.99
    rc = cli.main(["evaluate", "--data", str(seq), "--scene", "--fps", "5", "--oracle", "--size", "128x96", "-q"])
    assert rc == 2 and "--fps chooses frames of a video: give --video too" in capsys.readouterr().err
