"""The job API (seqplanes.jobs): reconstruct_folder gives a Python user what `seqplanes reconstruct` gives, in one
call; outputs are written all together or not at all; bad input writes nothing."""

import numpy as np
import pytest
import trimesh

import seqplanes
from seqplanes import jobs
from seqplanes.errors import InputError
from seqplanes.io import export, scene_json


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from seqplanes.synth.writer import synth_dataset

    return synth_dataset(tmp_path_factory.mktemp("synth") / "data", sequences=1, frames=3, mode="video",
                         size=(128, 96), seed=3)[0]


def test_package_exports_the_job_api():
    assert seqplanes.reconstruct_folder is jobs.reconstruct_folder and "reconstruct_folder" in dir(seqplanes)
    with pytest.raises(AttributeError):
        seqplanes.no_such_job  # noqa: B018


def _documented_snippets() -> dict[str, str]:
    """The Python a user copies: the code of the package's and the job module's docstrings (indented lines) and
    the README's python blocks."""
    import inspect
    import re
    from pathlib import Path

    snippets = {}
    for name, doc in (("seqplanes", seqplanes.__doc__), ("seqplanes.jobs", jobs.__doc__)):
        snippets[name] = inspect.cleandoc("\n".join(line for line in doc.splitlines() if line.startswith("    ")))
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for i, block in enumerate(re.findall(r"```python\n(.*?)```", readme, re.S)):
        snippets[f"README.md block {i}"] = block
    return snippets


def test_documented_calls_bind_to_the_signatures():
    """Regression (issue 27): the jobs docstring called ``reconstruct_folder(..., rrd=True)``, a TypeError. Every
    call of a seqplanes function in the documented snippets binds to that function's signature."""
    import ast
    import inspect

    bound = set()
    for where, code in _documented_snippets().items():
        tree = ast.parse(code)
        namespace: dict = {}
        for node in tree.body:  # the snippet's imports only: nothing else is run
            if isinstance(node, ast.Import | ast.ImportFrom):
                exec(compile(ast.Module([node], []), where, "exec"), namespace)
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            parts, f = [], node.func
            while isinstance(f, ast.Attribute):
                parts.insert(0, f.attr)
                f = f.value
            if not isinstance(f, ast.Name) or f.id not in namespace:
                continue  # print(...), or a method of a value the snippet made
            obj = namespace[f.id]
            for part in parts:
                obj = getattr(obj, part)
            if not getattr(obj, "__module__", "").startswith("seqplanes"):
                continue
            call = ast.unparse(node)
            try:
                inspect.signature(obj).bind(*node.args, **{k.arg: k.value for k in node.keywords})
            except TypeError as e:
                raise AssertionError(f"{where}: {call}: {e}") from None
            bound.add(".".join([f.id, *parts]))
    assert {"seqplanes.reconstruct_folder", "seqplanes.ScenePaths.beside", "jobs.load_predictor", "fuse"} <= bound


def test_reconstruct_folder_writes_what_it_returns(synthetic, tmp_path):
    paths = export.ScenePaths.beside(tmp_path / "out" / "scene.glb", rrd=True, preview=tmp_path / "out" / "p.png")
    assert paths.glb.name == "scene.glb" and paths.json.name == "scene.json" and paths.rrd.name == "scene.rrd"
    scene = seqplanes.reconstruct_folder(synthetic, paths, oracle=True)
    for p in (paths.glb, paths.json, paths.rrd, paths.preview):
        assert p.is_file() and p.stat().st_size > 0
    back = scene_json.read_scene_json(paths.json)
    assert back.names == scene.names and len(back.tracks) == len(scene.tracks) > 0
    np.testing.assert_allclose(back.world_from_cam, scene.world_from_cam, atol=1e-9)
    # the oracle's poses are exact and the default options then keep them; the report compares with the ground truth
    assert scene.info["predictor_name"] == "oracle" and scene.info["pose_errors"]["ate"] < 1e-6
    assert {"reading", "writing", "total"} <= set(scene.timings) and back.timings["writing"] > 0
    assert len(trimesh.load_scene(paths.glb, file_type="glb").graph.nodes_geometry) > scene.num_frames


def test_bad_input_writes_nothing(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError):
        jobs.reconstruct_folder(tmp_path / "empty", tmp_path / "new" / "scene.glb")
    assert not (tmp_path / "new").exists()  # the output folder it would have created is gone again
    with pytest.raises(InputError, match="oracle"):  # a folder of images is no synthetic sequence
        from PIL import Image

        (tmp_path / "imgs").mkdir()
        for i in range(2):
            Image.fromarray(np.full((48, 64, 3), 60 * i, np.uint8)).save(tmp_path / "imgs" / f"{i}.png")
        jobs.reconstruct_folder(tmp_path / "imgs", tmp_path / "o" / "scene.glb", oracle=True, fov_deg=60)
    assert not (tmp_path / "o").exists()


def test_output_inside_input_is_refused(synthetic):
    with pytest.raises(InputError):
        jobs.reconstruct_folder(synthetic, synthetic / "rgb", oracle=True)


def test_a_failing_exporter_leaves_the_old_scene(synthetic, tmp_path, monkeypatch):
    out = tmp_path / "scene.glb"
    jobs.reconstruct_folder(synthetic, out, oracle=True)
    before = {p: p.read_bytes() for p in (out, out.with_suffix(".json"))}

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(export.preview, "render_preview", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        jobs.reconstruct_folder(synthetic, export.ScenePaths.beside(out, preview=tmp_path / "p.png"), oracle=True)
    assert {p: p.read_bytes() for p in before} == before  # neither file was replaced
    assert sorted(q.name for q in tmp_path.iterdir()) == ["scene.glb", "scene.json"]  # no temporaries left


def test_saved_predictions_fuse_to_the_same_scene(synthetic, tmp_path):
    paths = export.ScenePaths.beside(tmp_path / "a" / "scene.glb", predictions=tmp_path / "a" / "pred.npz")
    first = jobs.reconstruct_folder(synthetic, paths, oracle=True)
    assert paths.predictions.is_file()
    again = seqplanes.fuse_predictions(paths.predictions, tmp_path / "b" / "scene.glb")
    np.testing.assert_allclose(again.world_from_cam, first.world_from_cam, atol=1e-12)
    assert [t.observations for t in again.tracks] == [t.observations for t in first.tracks]
    assert again.info["pose_errors"]["ate"] < 1e-6  # the ground truth travels with the predictions
    with pytest.raises(InputError):  # the predictions file is an input: it cannot be an output
        jobs.fuse_predictions(paths.predictions, export.ScenePaths.beside(
            tmp_path / "c" / "scene.glb", predictions=paths.predictions))


def test_evaluate_pairs_and_scene_of_the_ground_truth_are_perfect(synthetic):
    """The benchmark calls score the oracle perfectly (a check of the benchmark through the library entry points)."""
    summary = seqplanes.evaluate_pairs(seqplanes.synthetic_pairs(1000, 3, (128, 96), "video"), oracle=True)
    assert summary["pairs"] == 3 and summary["pose"]["rotation"]["median_deg"] < 1e-6
    assert summary["config"]["predictor"] == "oracle (ground truth)" and summary["config"]["poses"] == "network"
    scene = seqplanes.evaluate_scene(synthetic, oracle=True)
    assert scene["poses"]["rotation_median_deg"] < 1e-6 and scene["single_view_depth"]["delta1_covered"] > 0.99
    with pytest.raises(InputError, match="`stride`"):  # library errors name the parameter
        seqplanes.evaluate_scene(synthetic, oracle=True, stride=0)
