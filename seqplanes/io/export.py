"""All of a reconstruction's outputs in one transaction: scene.glb, scene.json, the rerun recording, the preview
and the saved predictions.

:func:`write_all` writes every file of :class:`ScenePaths` to a temporary sibling first (``io.atomic``) and renames
them only once all were written (``io.atomic.atomic_group``: under a lock of the output folders, so two runs
writing the same scene never mix their files), so a run that fails (or is interrupted) half way leaves none of them,
and an existing scene is never replaced by a partial one. Each exporter (``glb``, ``scene_json``, ``rerun_log``,
``preview``) knows only the :class:`~seqplanes.types.Scene` (and the frames where it draws images).
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path

from seqplanes.io import glb, preview, rerun_log, scene_json
from seqplanes.io.atomic import atomic_group, check_writable_dir
from seqplanes.io.paths import file_name_with_suffix
from seqplanes.io.predictions import write_predictions
from seqplanes.progress import Progress
from seqplanes.types import Frames, Scene, SequencePredictions

_LABELS = {"glb": "output", "json": "scene.json output", "rrd": "recording", "preview": "preview picture",
           "predictions": "predictions file"}  # how error messages name each output


@dataclass(frozen=True)
class ScenePaths:
    """Where a reconstruction goes: ``glb`` and ``json`` always, a rerun recording and a preview picture if set."""

    glb: Path  # the scene mesh (binary glTF)
    json: Path  # scene.json beside it (cameras, pairs, tracks, run report)
    rrd: Path | None = None  # rerun recording
    preview: Path | None = None  # PNG: bird's-eye and first-camera views
    predictions: Path | None = None  # the network's and keypoints' predictions (.npz, io/predictions.py)

    @classmethod
    def beside(cls, glb_path: str | os.PathLike, *, rrd: bool | str | os.PathLike = False,
               preview: str | os.PathLike | None = None, predictions: str | os.PathLike | None = None) -> ScenePaths:
        """``glb_path`` (a ``.glb`` file name) with its scene.json beside it; ``rrd=True`` puts the recording beside
        it too (``scene.rrd``), a path puts it there; ``predictions``: a ``.npz`` file name."""
        out = file_name_with_suffix(glb_path, ".glb", "output", " (scene.json is written beside it)")
        rrd_path = out.with_suffix(".rrd") if rrd is True else (Path(rrd) if rrd else None)
        return cls(glb=out, json=scene_json.scene_json_path(out), rrd=rrd_path,
                   preview=Path(preview) if preview else None,
                   predictions=file_name_with_suffix(predictions, ".npz", "predictions file") if predictions else None)

    def by_field(self) -> dict[str, Path]:
        """``{field: path}`` of the files this run writes."""
        return {k: p for k, p in dataclasses.asdict(self).items() if p is not None}

    def files(self) -> dict[str, Path]:
        """``{label: path}`` of the files this run writes, labels as the error messages name them."""
        return {_LABELS[k]: p for k, p in self.by_field().items()}

    def prepare(self) -> None:
        """Create missing output folders and check they are writable (raises ``InputError`` naming the output)."""
        for what, path in self.files().items():
            check_writable_dir(path, what)


def write_all(scene: Scene, frames: Frames | None, paths: ScenePaths, *,
              predictions: SequencePredictions | None = None, spawn_viewer: bool = False,
              progress: Progress | None = None) -> Scene:
    """Write ``scene`` (and, when ``paths.predictions`` is set, the ``predictions`` it was fused from) to every
    file of ``paths`` in one transaction (all or none); ``spawn_viewer`` also streams the recording to a rerun
    viewer. ``frames`` gives the recording its images and the preview its first frame
    (None: both without images, e.g. when fusing saved predictions). Returns the scene as written, its
    ``timings["writing"]`` added."""
    if (paths.predictions is None) != (predictions is None):
        raise ValueError("write_all: give the predictions together with paths.predictions, or neither")
    t = time.perf_counter()
    with atomic_group(paths.by_field(), _LABELS) as tmp:
        if predictions is not None:
            write_predictions(predictions, tmp["predictions"])
        glb.write_glb(scene, tmp["glb"], extras=scene_json.scene_to_dict(scene, geometry=False))
        if "rrd" in tmp or spawn_viewer:
            rerun_log.log_scene(scene, frames, tmp.get("rrd"), spawn=spawn_viewer, progress=progress)
        if "preview" in tmp:
            preview.render_preview(scene, tmp["preview"], first_image=None if frames is None else frames.images[0])
        scene = dataclasses.replace(scene, timings=scene.timings | {"writing": time.perf_counter() - t})
        scene_json.write_scene_json(scene, tmp["json"])
    return scene
