"""``scene.glb``: a ``types.Scene`` as a glTF 2.0 binary (plane meshes, camera frustums, trajectory, extras).

Every trimesh call of the project lives here, and so does the one OpenCV-to-OpenGL axis flip (see ``GL_FROM_CV``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from seqplanes import geometry
from seqplanes.io import palette
from seqplanes.io.atomic import atomic_path
from seqplanes.types import PlaneTrack, Scene

# glTF is y-up with cameras looking along -z (OpenGL); our world is an OpenCV camera frame (y down, z forward).
# The exporter maps every world point X_cv to X_gl = GL_FROM_CV @ X_cv, i.e. (x, y, z) -> (x, -y, -z): a rotation
# by 180 degrees about x (det +1, so triangle winding and handedness are kept). A camera node's transform is then
# GL_FROM_CV @ world_from_cam @ GL_FROM_CV: the node's local frame is that camera's OpenGL frame (x right, y up,
# looking along -z), as glTF cameras are, and its frustum lines are given in that local frame.
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])

AXES_NOTE = (
    "glTF axes (x right, y up, -z forward). World = the reconstruction's OpenCV world (camera 0: x right, y down, "
    "z forward) rotated by diag(1, -1, -1): X_gltf = diag(1,-1,-1) X_world. Camera nodes: transform = "
    "F world_from_cam F with F = diag(1,-1,-1,1)."
)

# the texture atlas is a photograph: JPEG at this quality is ~1/10 of its PNG (docs/architecture.md, Textured planes)
JPEG_QUALITY = 90

# RGBA of io.palette's colours (opaque)
_CAMERA_RGBA, _FIRST_CAMERA_RGBA, _TRAJECTORY_RGBA = (np.array([*rgb, 255], np.uint8) for rgb in (
    palette.CAMERA_COLOR, palette.FIRST_CAMERA_COLOR, palette.TRAJECTORY_COLOR))


def frustum_segments_cv(K: np.ndarray, width: int, height: int, depth: float) -> np.ndarray:
    """Line segments ``[9, 2, 3]`` of a camera frustum in its own OpenCV frame: 4 edges from the centre to the
    image corners at z = ``depth``, the image rectangle, and a tick above the top edge that marks "up" (-y)."""
    c = geometry.frustum_corners(K, width, height, depth)  # TL, TR, BR, BL
    o = np.zeros(3)
    segs = [(o, c[i]) for i in range(4)] + [(c[i], c[(i + 1) % 4]) for i in range(4)]
    top_mid = (c[0] + c[1]) / 2
    segs.append((top_mid, top_mid + np.array([0.0, -0.25 * np.linalg.norm(c[1] - c[0]), 0.0])))
    return np.array(segs, dtype=np.float64)


def _flip_points(X_cv: np.ndarray) -> np.ndarray:
    return np.asarray(X_cv, dtype=np.float64).reshape(-1, 3) * GL_FROM_CV.diagonal()[:3]


def _atlas_material(scene: Scene, image_format: str, jpeg_quality: int):
    """The one PBR material of the textured planes: the scene's atlas as base colour, or None (no atlas)."""
    from PIL import Image
    from trimesh.visual.material import PBRMaterial

    if scene.texture is None:
        return None

    class AtlasMaterial(PBRMaterial):
        # trimesh hashes a material's image bytes once per mesh to find duplicates (~1 s per plane for a 4096 px
        # atlas); every plane shares this one, so hash it once
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self._hash = super().__hash__()

        def __hash__(self):
            return self._hash

    image = Image.fromarray(np.ascontiguousarray(scene.texture.image, dtype=np.uint8))
    if image_format == "jpeg":  # trimesh writes an image that says it is a JPEG as image/jpeg, with its encoderinfo
        image.format = "JPEG"
        image.encoderinfo = {"quality": int(jpeg_quality)}
    return AtlasMaterial(baseColorTexture=image, baseColorFactor=[255, 255, 255, 255], metallicFactor=0.0,
                         roughnessFactor=1.0, doubleSided=True, name="atlas")


def _plane_mesh(track: PlaneTrack, atlas=None):
    """The glTF mesh of one track: textured with ``atlas`` (the material of :func:`_atlas_material`) where the track
    has texture coordinates, else its vertex colours."""
    import trimesh
    from trimesh.visual.material import PBRMaterial

    V = _flip_points(track.vertices)
    F = np.asarray(track.faces, dtype=np.int64).reshape(-1, 3)
    mesh = trimesh.Trimesh(V, F, process=False)
    if atlas is not None and track.uv is not None and len(track.uv) == len(V):
        # trimesh's texture coordinates start at the image's bottom-left (it writes glTF's, from the top-left, as
        # 1 - v); ours start at the top-left
        uv = np.asarray(track.uv, dtype=np.float64).reshape(-1, 2) * [1.0, -1.0] + [0.0, 1.0]
        mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=atlas)
    else:
        if track.vertex_colors is not None and len(track.vertex_colors) == len(V):
            rgb = np.asarray(track.vertex_colors, dtype=np.uint8).reshape(-1, 3)
        else:
            rgb = np.tile(np.asarray(track.color, dtype=np.uint8).reshape(1, 3), (len(V), 1))
        # a plane is seen from both sides (rooms are looked into from outside): double-sided, matte, white base so
        # the vertex colours are what shows
        material = PBRMaterial(baseColorFactor=[255, 255, 255, 255], metallicFactor=0.0, roughnessFactor=1.0,
                               doubleSided=True, name=f"plane_{track.track_id}")
        mesh.visual = trimesh.visual.TextureVisuals(material=material)
        mesh.visual.vertex_attributes["color"] = np.concatenate([rgb, np.full((len(V), 1), 255, np.uint8)], axis=1)
    mesh.metadata.update(
        track_id=int(track.track_id),
        normal_world_cv=np.asarray(track.normal, dtype=float).tolist(),
        offset=float(track.offset),
        area_m2=float(track.area_m2),
        num_observations=len(track.observations),
    )
    return mesh


def _path(segments: np.ndarray, color: np.ndarray):
    import trimesh

    path = trimesh.load_path(np.asarray(segments, dtype=np.float64))
    path.colors = np.tile(color, (len(path.entities), 1))
    return path


def build_glb_scene(scene: Scene, extras: dict | None = None, *, image_format: str = "jpeg",
                    jpeg_quality: int = JPEG_QUALITY):
    """The ``trimesh.Scene`` written by :func:`write_glb`: nodes ``plane_<track_id>`` (textured from the scene's
    atlas, one material ``atlas`` for all, where the scene has one; else vertex colours), ``points`` (the coloured
    points of the surfaces no plane explains, when the scene has them), ``camera_<i>``, ``trajectory``; scene
    extras = ``extras`` (the CLI passes the scene.json summary without meshes,
    ``scene_json.scene_to_dict(scene, geometry=False)``) plus the axis note. The atlas is embedded as
    ``image_format`` ``jpeg`` (at ``jpeg_quality``) or ``png``."""
    import trimesh

    if image_format not in ("jpeg", "png"):
        raise ValueError(f"image_format must be jpeg or png, got {image_format!r}")
    extras = {**(extras or {}), "axes": AXES_NOTE}
    out = trimesh.Scene(metadata=extras)
    atlas = _atlas_material(scene, image_format, jpeg_quality)
    for track in scene.tracks:
        if len(track.faces) == 0:
            continue  # glTF has no empty meshes; the track is still listed in the extras
        name = f"plane_{track.track_id}"
        out.add_geometry(_plane_mesh(track, atlas), node_name=name, geom_name=name)

    if scene.points is not None and len(scene.points):
        cloud = trimesh.PointCloud(_flip_points(scene.points), colors=np.concatenate(
            [scene.point_colors, np.full((len(scene.points), 1), 255, np.uint8)], axis=1))
        out.add_geometry(cloud, node_name="points", geom_name="points")
    depth = palette.frustum_depth(scene)
    local = frustum_segments_cv(scene.K, scene.width, scene.height, depth).reshape(-1, 3)
    local_gl = _flip_points(local).reshape(-1, 2, 3)
    poses = np.asarray(scene.world_from_cam, dtype=np.float64)
    for i, world_from_cam in enumerate(poses):
        color = _FIRST_CAMERA_RGBA if i == 0 else _CAMERA_RGBA
        node_transform = GL_FROM_CV @ world_from_cam @ GL_FROM_CV
        out.add_geometry(_path(local_gl, color), node_name=f"camera_{i}", geom_name=f"camera_{i}_frustum",
                         transform=node_transform)
    if len(poses) >= 2:
        centres = _flip_points(poses[:, :3, 3])
        segs = np.stack([centres[:-1], centres[1:]], axis=1)
        out.add_geometry(_path(segs, _TRAJECTORY_RGBA), node_name="trajectory", geom_name="trajectory")
    return out


def write_glb(scene: Scene, path: str | Path, *, extras: dict | None = None, image_format: str = "jpeg",
              jpeg_quality: int = JPEG_QUALITY) -> Path:
    """Write ``scene`` as a GLB at ``path`` atomically (temporary file beside it, then rename); ``extras`` go
    into the glTF scene's extras, the texture atlas as ``image_format`` (see :func:`build_glb_scene`)."""
    path = Path(path)
    data = build_glb_scene(scene, extras, image_format=image_format, jpeg_quality=jpeg_quality).export(
        file_type="glb")
    with atomic_path(path, "scene.glb") as tmp:
        Path(tmp).write_bytes(data)
    return path

