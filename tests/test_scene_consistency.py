"""A Scene that agrees with itself (issue 27, item 3): the files one reconstruction writes draw the same planes.

Read back as a user's viewer reads them, the rerun recording (``rerun.chunk.RrdReader``: each frame's camera,
segmentation and planar depth) and the GLB (``trimesh.load_scene``: each track's mesh): every pixel the recording
gives a track, back-projected with the recording's own camera, lies on that track's mesh plane, and nearly all of
them inside its mesh; scene.json holds the GLB's planes and meshes. The scene is the pipeline's with the default
bundle adjustment rescaling the frames' planes (planes 10% too far), where the frames' own planes sit off their
track's plane by the rescale and the merge (before this test: median 2.6 cm, up to 27 cm).
"""

import numpy as np
import pytest
import trimesh
from rerun.chunk import RrdReader
from test_pipeline import OffsetPlanes, in_memory

from seqplanes.io.export import ScenePaths, write_all
from seqplanes.io.rerun_log import UNTRACKED
from seqplanes.io.scene_json import read_scene_json
from seqplanes.pipeline import ReconstructOptions, reconstruct
from seqplanes.predictors.oracle import OraclePredictor
from seqplanes.synth.writer import render_sequence

GL_FROM_CV = np.diag([1.0, -1.0, -1.0])  # the GLB's axes (io/glb.py): points are stored as diag(1, -1, -1) X


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    seq = render_sequence(0, 0, 8, "video", (256, 192))
    frames, args = in_memory(seq)
    scene = reconstruct(frames, OffsetPlanes(OraclePredictor(*args, min_area=16), 1.1), ReconstructOptions())
    assert scene.info["bundle"]["frames_rescaled"] > 0  # the frames' planes were moved by the bundle adjustment
    paths = ScenePaths.beside(tmp_path_factory.mktemp("scene") / "scene.glb", rrd=True)
    write_all(scene, frames, paths)
    return scene, paths


def _per_frame(path, entity: str) -> dict[int, dict]:
    """``{frame: {column: value}}`` of one entity of an .rrd."""
    out: dict[int, dict] = {}
    for chunk in RrdReader(str(path)).store().stream():
        if chunk.entity_path != entity or "frame" not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name:
                for f, v in zip(batch.column("frame").to_pylist(), batch.column(name).to_pylist()):
                    if v is not None:
                        out.setdefault(f, {})[name] = v
    return out


def _image(columns: dict, archetype: str, dtype) -> np.ndarray:
    buf, fmt = columns[f"{archetype}:buffer"], columns[f"{archetype}:format"]
    fmt = fmt[0] if isinstance(fmt, list) else fmt
    buf = buf[0] if isinstance(buf[0], list) else buf
    return np.array(buf, np.uint8).view(dtype).reshape(fmt["height"], fmt["width"])


def _recorded_points(path) -> dict[int, list[np.ndarray]]:
    """``{track_id: [world points [m, 3] of one frame]}``: the recording's segmentation and depth of every frame,
    back-projected with its pinhole and camera transform."""
    cams = _per_frame(path, "/world/camera")
    segs = _per_frame(path, "/world/camera/seg")
    depths = _per_frame(path, "/world/camera/depth")
    assert set(depths) == set(segs) == set(cams) and len(depths) >= 2
    out: dict[int, list[np.ndarray]] = {}
    for i in sorted(depths):
        depth = _image(depths[i], "DepthImage", np.float32)
        seg = _image(segs[i], "SegmentationImage", np.uint16)
        K = np.array(cams[i]["Pinhole:image_from_camera"], np.float64).reshape(3, 3).T  # stored column-major
        R = np.array(cams[i]["Transform3D:mat3x3"], np.float64).reshape(3, 3).T
        t = np.array(cams[i]["Transform3D:translation"], np.float64).reshape(3)
        v, u = np.nonzero((depth > 0) & (seg > 0) & (seg != UNTRACKED))
        X = (np.column_stack([u + 0.5, v + 0.5, np.ones(len(u))]) @ np.linalg.inv(K).T) * depth[v, u, None]
        W = X @ R.T + t
        for c in np.unique(seg[v, u]):
            out.setdefault(int(c) - 1, []).append(W[seg[v, u] == c])
    return out


def _glb_meshes(path) -> dict[int, trimesh.Trimesh]:
    loaded = trimesh.load_scene(path, file_type="glb")
    out = {}
    for name in loaded.graph.nodes_geometry:
        if name.startswith("plane_"):
            transform, geom = loaded.graph[name]
            mesh = loaded.geometry[geom].copy()
            mesh.apply_transform(transform)
            out[int(name.removeprefix("plane_"))] = trimesh.Trimesh(mesh.vertices @ GL_FROM_CV.T, mesh.faces,
                                                                    process=False)
    return out


def _inside(points: np.ndarray, mesh: trimesh.Trimesh, normal: np.ndarray) -> np.ndarray:
    """``[m]`` bool: whether each point (on the mesh's plane) falls in one of its triangles."""
    e1 = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    to2d = np.stack([e1, e2], 1)
    p, tri = points @ to2d, mesh.vertices[mesh.faces] @ to2d  # [m, 2], [F, 3, 2]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]

    def side(q, r, s):  # [m, F] sign of the cross product (r - q) x (s - q)
        return (r[None, :, 0] - q[None, :, 0]) * (s[:, None, 1] - q[None, :, 1]) - \
               (r[None, :, 1] - q[None, :, 1]) * (s[:, None, 0] - q[None, :, 0])

    d1, d2, d3 = side(a, b, p), side(b, c, p), side(c, a, p)
    eps = 1e-9
    hit = ((d1 >= -eps) & (d2 >= -eps) & (d3 >= -eps)) | ((d1 <= eps) & (d2 <= eps) & (d3 <= eps))
    return hit.any(1)


def test_the_recordings_planes_lie_on_the_glbs_meshes(written):
    scene, paths = written
    meshes = _glb_meshes(paths.glb)
    assert set(meshes) == {t.track_id for t in scene.tracks if len(t.faces)}
    recorded = _recorded_points(paths.rrd)
    checked = inside = total = 0
    rng = np.random.default_rng(0)
    for track_id, per_frame in recorded.items():
        if track_id not in meshes:  # a track without a mesh (extent clipped away) has nothing to lie on
            continue
        mesh = meshes[track_id]
        centre = mesh.vertices.mean(0)
        normal = np.linalg.svd(mesh.vertices - centre)[2][-1]
        assert np.abs((mesh.vertices - centre) @ normal).max() < 1e-4  # a plane's mesh is flat
        for X in per_frame:
            depth = np.linalg.norm(X - scene.world_from_cam[0, :3, 3], axis=1).max()
            # on the mesh's plane, to the float32 precision of the recorded depth
            assert np.abs((X - centre) @ normal).max() < 1e-5 * max(depth, 1.0) + 1e-5, track_id
            sample = X[rng.choice(len(X), min(len(X), 300), replace=False)]
            inside += int(_inside(sample, mesh, normal).sum())
            total += len(sample)
            checked += 1
    assert checked >= 20 and total >= 2000
    # and within its extent: the recording's segments are the outlines the mesh is the union of (the few pixels
    # outside are the mesh's 1 cm simplification and the edges of the nearest-pixel segmentation)
    assert inside / total > 0.95, inside / total


def test_scene_json_holds_the_glbs_planes(written):
    scene, paths = written
    meshes = _glb_meshes(paths.glb)
    back = read_scene_json(paths.json)
    assert [t.track_id for t in back.tracks] == [t.track_id for t in scene.tracks]
    for t in back.tracks:
        if len(t.faces):
            np.testing.assert_allclose(meshes[t.track_id].vertices, t.vertices, atol=1e-5)
            np.testing.assert_array_equal(meshes[t.track_id].faces, t.faces)
            assert np.abs(np.asarray(t.vertices) @ t.normal - t.offset).max() < 1e-5
