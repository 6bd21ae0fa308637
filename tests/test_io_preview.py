"""Preview: the camera-0 view of an exact scene reproduces frame 0's plane segmentation in track colours; the
bird's-eye view sees the floor through a ceiling that faces away; the PNG is written atomically."""

from dataclasses import replace

import numpy as np
from _io_helpers import PLANES, room
from PIL import Image

from seqplanes import geometry
from seqplanes.io import preview
from seqplanes.io.palette import track_color
from seqplanes.types import PlaneTrack


def _nearest_track(image: np.ndarray, track_ids) -> np.ndarray:
    """Per pixel, the track whose colour direction is closest (shading only scales a colour)."""
    pal = np.stack([track_color(t) for t in track_ids]).astype(float)
    pal /= np.linalg.norm(pal, axis=1, keepdims=True)
    px = image.reshape(-1, 3).astype(float)
    px /= np.maximum(np.linalg.norm(px, axis=1, keepdims=True), 1e-9)
    return np.asarray(track_ids)[np.argmax(px @ pal.T, axis=1)].reshape(image.shape[:2])


def test_camera_view_matches_the_frame_segmentation():
    scene, _ = room(n_frames=3, width=96, height=72)
    img = preview.render_planes(scene, scene.world_from_cam[0], scene.K, scene.width, scene.height)
    seg = scene.frame_planes[0].segmentation
    want = np.full(seg.shape, -1)
    for t in scene.tracks:
        for f, k in t.observations:
            if f == 0:
                want[seg == k] = t.track_id
    got = _nearest_track(img, [t.track_id for t in scene.tracks])
    inside = want >= 0
    assert inside.mean() > 0.9
    assert (got[inside] == want[inside]).mean() > 0.98


def test_birds_eye_sees_the_floor_through_the_ceiling():
    scene, _ = room(n_frames=3)
    name, n, d, quad = next(p for p in PLANES if p[0] == "ceiling")
    to_world = geometry.invert(scene.gt_world_from_cam[0])
    n_w, d_w = geometry.transform_plane(to_world, np.array(n, float), d)
    ceiling = PlaneTrack(track_id=99, normal=n_w, offset=float(d_w), observations=((0, 99),),
                         vertices=geometry.transform_points(to_world, np.array(quad, float)),
                         faces=np.array([[0, 1, 2], [0, 2, 3]]), color=np.array([255, 255, 255], np.uint8),
                         area_m2=16.0)
    scene = replace(scene, tracks=scene.tracks + (ceiling,))
    pose = preview.birds_eye_pose(scene)
    # the view is above the scene: its centre is higher (along the cameras' up) than every camera
    up = preview.scene_up(scene.world_from_cam)
    assert pose[:3, 3] @ up > (scene.world_from_cam[:, :3, 3] @ up).max()
    K = geometry.intrinsics_from_fov(55, 160, 120)
    img = preview.render_planes(scene, pose, K, 160, 120)
    ids = [t.track_id for t in scene.tracks]
    got = _nearest_track(img, ids)
    background = np.all(img == preview.BACKGROUND, axis=-1)
    floor = scene.tracks[0].track_id  # room() lists the floor first
    assert (got[~background] == 99).mean() < 0.01, "the ceiling faces away from the viewer and must not show"
    assert (got[~background] == floor).mean() > 0.2


def test_dollhouse_falls_back_to_two_sided_planes():
    scene, _ = room(n_frames=3)
    pose = preview.birds_eye_pose(scene)
    K = geometry.intrinsics_from_fov(55, 160, 120)
    img, two_sided = preview.render_dollhouse(scene, pose, K, 160, 120)
    assert not two_sided  # the room's floor and walls face the cameras: culling keeps most of them
    # cameras moved below the floor (y points down) see the floor from underneath: from above it faces away
    below = scene.world_from_cam.copy()
    below[:, 1, 3] += 5.0
    under = replace(scene, world_from_cam=below, tracks=scene.tracks[:1], gt_world_from_cam=None)
    pose = preview.birds_eye_pose(under)
    culled = preview.render_planes(under, pose, K, 160, 120)
    img, two_sided = preview.render_dollhouse(under, pose, K, 160, 120)
    assert two_sided and preview._drawn(culled) == 0 and preview._drawn(img) > 1000


def test_preview_png(tmp_path):
    scene, frames = room(n_frames=3, width=64, height=48)
    path = preview.render_preview(scene, tmp_path / "scene.png", first_image=frames.images[0], panel_width=200)
    assert [p.name for p in tmp_path.iterdir()] == ["scene.png"]
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size == (3 * 200 + 8, 150 + 22)
    # without the frame: two panels; a one-frame scene works too
    path = preview.render_preview(replace(scene, names=scene.names[:1], world_from_cam=scene.world_from_cam[:1],
                                          gt_world_from_cam=None, pairs=()), tmp_path / "one.png", panel_width=100)
    with Image.open(path) as im:
        assert im.size == (2 * 100 + 4, 75 + 22)


def test_look_at_is_an_opencv_camera():
    T = preview.look_at(np.array([0.0, -5.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) > 0
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)  # z looks at the target
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # y points down (against up)
