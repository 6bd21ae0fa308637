"""rerun recording: read back with rerun.chunk.RrdReader, every frame is there for the camera/rgb/seg/depth
entities, the segmentation carries track ids as class ids, planes appear when their tracks are first seen."""

import numpy as np
import pytest
from _io_helpers import room
from rerun.chunk import RrdReader

from seqplanes.io import rerun_log


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    scene, frames = room(n_frames=4)
    path = tmp_path_factory.mktemp("rrd") / "scene.rrd"
    assert rerun_log.log_scene(scene, frames, path, recording_id="test") == path
    return scene, frames, path


def _columns(path, entity, column):
    """{frame: value} of one component column of one entity."""
    out = {}
    for ch in RrdReader(str(path)).store().stream():
        if ch.entity_path != entity or "frame" not in ch.timeline_names:
            continue
        rb = ch.to_record_batch()
        if column in rb.schema.names:
            for f, v in zip(rb.column("frame").to_pylist(), rb.column(column).to_pylist()):
                if v is not None:
                    out[f] = v
    return out


def test_every_frame_for_camera_rgb_seg_depth(recording):
    scene, _, path = recording
    assert [p.name for p in path.parent.iterdir()] == ["scene.rrd"], "temporary file left behind"
    frames = rerun_log.read_frames_per_entity(path)
    for entity in ("/world/camera", "/world/camera/rgb", "/world/camera/seg", "/world/camera/depth", "/log"):
        assert frames[entity] == {0, 1, 2, 3}, entity
    # frame 0 clears the match lines; frames 1.. draw one segment per match of the pair into them
    strips = _columns(path, "/world/matches", "LineStrips3D:strips")
    assert set(strips) == {1, 2, 3}
    for p in scene.pairs:
        assert len(strips[p.b]) == len(p.matches)
    assert frames["/world/trajectory"] == {1, 2, 3}
    assert frames["/world/gt_trajectory"] == {1, 2, 3}
    # each plane mesh appears exactly at the first frame of its track
    for t in scene.tracks:
        assert frames[f"/world/planes/plane_{t.track_id}"] == {min(f for f, _ in t.observations)}
    schema = RrdReader(str(path)).store().schema()
    assert {"rerun.archetypes.Pinhole", "rerun.archetypes.Transform3D", "rerun.archetypes.SegmentationImage",
            "rerun.archetypes.DepthImage", "rerun.archetypes.Mesh3D", "rerun.archetypes.AnnotationContext",
            "rerun.archetypes.EncodedImage"} <= set(schema.archetypes())


def test_pose_and_intrinsics_values(recording):
    scene, _, path = recording
    K = _columns(path, "/world/camera", "Pinhole:image_from_camera")
    t = _columns(path, "/world/camera", "Transform3D:translation")
    R = _columns(path, "/world/camera", "Transform3D:mat3x3")
    for i in range(4):
        np.testing.assert_allclose(np.array(K[i]).reshape(3, 3).T, scene.K, rtol=1e-6)  # stored column-major
        np.testing.assert_allclose(np.array(t[i]).reshape(3), scene.world_from_cam[i][:3, 3], atol=1e-6)
        np.testing.assert_allclose(np.array(R[i]).reshape(3, 3).T, scene.world_from_cam[i][:3, :3], atol=1e-6)


def test_segmentation_holds_track_ids_plus_one(recording):
    scene, _, path = recording
    seg = _columns(path, "/world/camera/seg", "SegmentationImage:buffer")
    fmt = _columns(path, "/world/camera/seg", "SegmentationImage:format")
    for i in range(4):
        f = fmt[i][0] if isinstance(fmt[i], list) else fmt[i]
        ids = np.frombuffer(np.array(seg[i][0] if isinstance(seg[i][0], list) else seg[i], np.uint8).tobytes(),
                            np.uint16).reshape(f["height"], f["width"])
        fp = scene.frame_planes[i]
        want = np.zeros_like(ids)
        for t in scene.tracks:
            for fi, k in t.observations:
                if fi == i:
                    want[fp.segmentation == k] = t.track_id + 1
        np.testing.assert_array_equal(ids, want)


def test_annotation_context_is_static_at_world(recording):
    scene, _, path = recording
    static = [ch for ch in RrdReader(str(path)).store().stream()
              if ch.is_static and ch.entity_path == "/world"]
    names = set()
    for ch in static:
        names.update(ch.to_record_batch().schema.names)
    assert any(n.startswith("AnnotationContext:") for n in names)
    assert any(n.startswith("ViewCoordinates:") for n in names)


def test_scene_without_frames_or_planes_still_logs(tmp_path):
    from dataclasses import replace

    scene, _ = room(n_frames=2)
    path = rerun_log.log_scene(replace(scene, frame_planes=()), None, tmp_path / "bare.rrd")
    frames = rerun_log.read_frames_per_entity(path)
    assert frames["/world/camera"] == {0, 1} and "/world/camera/rgb" not in frames


def test_needs_a_sink():
    scene, _ = room(n_frames=1)
    with pytest.raises(ValueError, match="path"):
        rerun_log.log_scene(scene)
