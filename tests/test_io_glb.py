"""scene.glb: node names, the OpenCV-to-OpenGL flip, frustum geometry, colours and extras survive trimesh loading."""

import numpy as np
import trimesh
from _io_helpers import room

from seqplanes import geometry
from seqplanes.io import glb, palette, scene_json


def test_nodes_extras_and_atomic_write(tmp_path):
    scene, _ = room(n_frames=4)
    path = glb.write_glb(scene, tmp_path / "scene.glb", extras=scene_json.scene_to_dict(scene, geometry=False))
    assert [p.name for p in tmp_path.iterdir()] == ["scene.glb"], "temporary file left behind"
    loaded = trimesh.load_scene(path, file_type="glb")
    nodes = set(loaded.graph.nodes_geometry)
    expected = {f"plane_{t.track_id}" for t in scene.tracks} | {f"camera_{i}" for i in range(4)} | {"trajectory"}
    assert nodes == expected
    extras = loaded.metadata
    assert extras["format"] == "seqplanes.scene/1" and len(extras["frames"]) == 4
    assert len(extras["tracks"]) == len(scene.tracks) and "vertices" not in extras["tracks"][0]
    assert "diag(1,-1,-1)" in extras["axes"]


def test_plane_vertices_are_flipped_world_points(tmp_path):
    scene, _ = room(n_frames=3)
    loaded = trimesh.load_scene(glb.write_glb(scene, tmp_path / "scene.glb"), file_type="glb")
    for t in scene.tracks:
        name = f"plane_{t.track_id}"
        T, geom = loaded.graph[name]
        mesh = loaded.geometry[geom]
        V = mesh.vertices @ T[:3, :3].T + T[:3, 3]
        np.testing.assert_allclose(V, t.vertices * [1, -1, -1], atol=1e-5)
        # vertex colours (own or the track's mean) and a double-sided material
        want = t.vertex_colors if t.vertex_colors is not None else np.tile(t.color, (len(V), 1))
        np.testing.assert_array_equal(np.asarray(mesh.visual.vertex_attributes["color"])[:, :3], want)
        assert mesh.visual.material.doubleSided


def test_camera_nodes_sit_at_the_flipped_poses_and_look_forward(tmp_path):
    scene, _ = room(n_frames=3)
    loaded = trimesh.load_scene(glb.write_glb(scene, tmp_path / "scene.glb"), file_type="glb")
    depth = palette.frustum_depth(scene)
    for i, world_from_cam in enumerate(scene.world_from_cam):
        T, geom = loaded.graph[f"camera_{i}"]
        np.testing.assert_allclose(T, glb.GL_FROM_CV @ world_from_cam @ glb.GL_FROM_CV, atol=1e-9)
        # the frustum's image corners land where the OpenCV camera's corners are, flipped into glTF
        local = np.asarray(loaded.geometry[geom].vertices)
        world_gl = local @ T[:3, :3].T + T[:3, 3]
        corners_cv = geometry.transform_points(world_from_cam, geometry.frustum_corners(
            scene.K, scene.width, scene.height, depth))
        for c in corners_cv * [1, -1, -1]:
            assert np.min(np.linalg.norm(world_gl - c, axis=1)) < 1e-5
        # in glTF the camera looks along its local -z: the corners have negative local z
        assert (local[:, 2] <= 1e-9).all() and local[:, 2].min() < -0.9 * depth
    centre_gl = loaded.graph["trajectory"][0]
    np.testing.assert_allclose(centre_gl, np.eye(4))


def test_single_frame_scene_has_no_trajectory(tmp_path):
    scene, _ = room(n_frames=1)
    loaded = trimesh.load_scene(glb.write_glb(scene, tmp_path / "one.glb"), file_type="glb")
    assert "trajectory" not in set(loaded.graph.nodes_geometry)
    assert "camera_0" in set(loaded.graph.nodes_geometry)


def test_frustum_corners_project_to_image_corners():
    K = geometry.intrinsics_from_fov(60, 80, 60)
    C = geometry.frustum_corners(K, 80, 60, 2.0)
    uv, z = geometry.project_points(K, C)
    np.testing.assert_allclose(z, 2.0)
    np.testing.assert_allclose(uv, [[0, 0], [80, 0], [80, 60], [0, 60]], atol=1e-9)
