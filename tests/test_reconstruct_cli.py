"""`seqplanes reconstruct` and `seqplanes export-colmap` end to end: synthetic sequences (oracle and a network with
random weights), the real TUM frames, single-view input, and every bad input -> exit 2 with no output file."""

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from seqplanes import cli
from seqplanes.io import rerun_log, scene_json

TUM = Path(__file__).resolve().parents[1] / "examples" / "tum_fr3_office_17"


def _tree_digest(folder: Path) -> dict:
    """{relative path: (sha256, mtime)} of every file under ``folder``."""
    return {str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from seqplanes.synth.writer import synth_dataset

    root = tmp_path_factory.mktemp("synth")
    return synth_dataset(root / "data", sequences=1, frames=4, mode="video", size=(128, 96), seed=1)[0]


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    import torch

    from seqplanes.model import weights
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network

    torch.manual_seed(0)
    return weights.save(Network(ModelConfig.tiny()).eval(), tmp_path_factory.mktemp("w") / "tiny.safetensors")


def _run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _check_outputs(out: Path, n_frames: int, rrd: bool = True):
    loaded = trimesh.load_scene(out / "scene.glb", file_type="glb")
    nodes = set(loaded.graph.nodes_geometry)
    scene = scene_json.read_scene_json(out / "scene.json")
    assert scene.num_frames == n_frames
    assert {f"camera_{i}" for i in range(n_frames)} <= nodes
    assert {f"plane_{t.track_id}" for t in scene.tracks if len(t.faces)} <= nodes
    assert ("trajectory" in nodes) == (n_frames > 1)
    assert loaded.metadata["format"] == "seqplanes.scene/1" and len(loaded.metadata["frames"]) == n_frames
    if rrd:
        frames = rerun_log.read_frames_per_entity(out / "scene.rrd")
        for entity in ("/world/camera", "/world/camera/rgb", "/world/camera/seg", "/world/camera/depth"):
            assert frames[entity] == set(range(n_frames)), entity
    assert not [p for p in out.iterdir() if p.name.startswith(".")], "temporary files left behind"
    return scene


def test_oracle_end_to_end(synthetic, tmp_path, capsys):
    before = _tree_digest(synthetic)
    out = tmp_path / "out"
    rc, stdout, err = _run(["reconstruct", str(synthetic), "-o", str(out / "scene.glb"), "--oracle",
                            "--rrd", str(out / "scene.rrd"), "--preview", str(out / "scene.png")], capsys)
    assert rc == 0, err
    assert _tree_digest(synthetic) == before, "the input was modified"
    scene = _check_outputs(out, 4)
    assert sorted(p.name for p in out.iterdir()) == ["scene.glb", "scene.json", "scene.png", "scene.rrd"]
    # ground-truth predictions give ground-truth poses (up to the choice of world = camera 0)
    errors = scene.info["pose_errors"]
    assert errors["ate"] < 1e-6 and errors["rel_rot_deg_median"] < 1e-6 and errors["rel_t_median"] < 1e-6
    assert len(scene.pairs) == 3 and len(scene.tracks) > 0
    assert "4 frames (128x96, K from cameras.json: fx " in stdout and "), 3 pairs" in stdout
    assert "ours vs ground truth: ATE 0.000 m" in stdout
    for stage in ("reading", "encoding", "pairing", "fusion", "writing"):
        assert stage in stdout
    with Image.open(out / "scene.png") as im:
        assert im.format == "PNG" and im.width > im.height


def test_network_end_to_end_with_random_weights(synthetic, random_weights, tmp_path, capsys):
    out = tmp_path / "out"
    rc, stdout, err = _run(["reconstruct", str(synthetic), "-o", str(out / "scene.glb"), "--weights",
                            str(random_weights), "--size", "64x64", "--rrd", str(out / "scene.rrd"), "-q"], capsys)
    assert rc == 0, err
    assert stdout == "" and "frames" not in err  # --quiet: no summary, no progress bars
    scene = _check_outputs(out, 4)
    assert scene.info["predictor_name"] == str(random_weights)
    # the pose errors are reported (random weights: large, but finite)
    assert np.isfinite(scene.info["pose_errors"]["ate"])


def test_real_tum_frames_bare_folder(random_weights, tmp_path, capsys):
    before = _tree_digest(TUM)
    out = tmp_path / "tum"
    rc, stdout, err = _run(["reconstruct", str(TUM / "rgb"), "-o", str(out / "scene.glb"), "--intrinsics",
                            str(TUM / "K.txt"), "--gt-poses-tum", str(TUM / "poses_at_frames.txt"), "--weights",
                            str(random_weights), "--size", "64x64", "--max-frames", "3", "--stride", "2",
                            "--rrd", str(out / "scene.rrd"), "--preview", str(out / "scene.png")], capsys)
    assert rc == 0, err
    assert _tree_digest(TUM) == before
    scene = _check_outputs(out, 3)
    assert scene.names == ("1341847980.722988.png", "1341847982.730674.png", "1341847984.743352.png")
    assert f"K from --intrinsics {TUM / 'K.txt'}" in stdout and "ours vs ground truth" in stdout
    # keypoints run beside the network's encoding by default, and the time line says so (the stages overlap)
    assert "keypoints (beside the encoding) " in stdout and scene.info["options"]["sift"]["beside_encoding"]
    np.testing.assert_allclose(scene.K, [[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])
    assert scene.gt_world_from_cam is not None and scene.gt_world_from_cam.shape == (3, 4, 4)


def test_single_frame_is_a_single_view_reconstruction(synthetic, tmp_path, capsys):
    out = tmp_path / "one"
    rc, stdout, err = _run(["reconstruct", str(synthetic), "-o", str(out / "scene.glb"), "--oracle",
                            "--max-frames", "1", "--rrd", str(out / "scene.rrd")], capsys)
    assert rc == 0, err
    scene = _check_outputs(out, 1)
    assert scene.pairs == () and len(scene.tracks) > 0 and "(single view)" in stdout


def test_rerun_without_display_writes_a_recording(synthetic, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "r"
    rc, stdout, err = _run(["reconstruct", str(synthetic), "-o", str(out / "s.glb"), "--oracle", "--rerun",
                            "--max-frames", "2"], capsys)
    assert rc == 0, err
    assert (out / "s.rrd").is_file() and "rerun " + str(out / "s.rrd") in stdout
    assert rerun_log.read_frames_per_entity(out / "s.rrd")["/world/camera/rgb"] == {0, 1}


def test_export_colmap_round_trip_and_colmap_model(synthetic, tmp_path, capsys):
    import pycolmap

    out = tmp_path / "o"
    assert _run(["reconstruct", str(synthetic), "-o", str(out / "scene.glb"), "--oracle", "-q"], capsys)[0] == 0
    rc, stdout, err = _run(["export-colmap", str(out / "scene.json"), str(tmp_path / "model")], capsys)
    assert rc == 0, err
    scene = scene_json.read_scene_json(out / "scene.json")
    rec = pycolmap.Reconstruction(str(tmp_path / "model"))
    assert rec.num_reg_images() == 4
    for i, name in enumerate(scene.names):
        cam_from_world = np.eye(4)
        cam_from_world[:3] = rec.find_image_with_name(name).cam_from_world().matrix()
        np.testing.assert_allclose(np.linalg.inv(cam_from_world), scene.world_from_cam[i], atol=1e-9)
    # our own model given as the "COLMAP" model: it agrees with us exactly, and with the ground truth
    rc, stdout, err = _run(["reconstruct", str(synthetic), "-o", str(tmp_path / "p" / "scene.glb"), "--oracle",
                            "--colmap-model", str(tmp_path / "model")], capsys)
    assert rc == 0, err
    col = scene_json.read_scene_json(tmp_path / "p" / "scene.json").info["colmap"]
    assert col["registered"] == 4 and col["unregistered"] == []
    assert col["vs_ours"]["ate"] < 1e-6 and col["vs_gt"]["rel_rot_deg_median"] < 1e-6
    assert "COLMAP (model" in stdout and "4/4 frames registered" in stdout
    # an existing non-empty folder is refused
    rc, _, err = _run(["export-colmap", str(out / "scene.json"), str(tmp_path / "model")], capsys)
    assert rc == 2 and "not an empty folder" in err


@pytest.mark.slow
def test_colmap_on_the_real_frames(random_weights, tmp_path, capsys):
    out = tmp_path / "c"
    rc, stdout, err = _run(["reconstruct", str(TUM / "rgb"), "-o", str(out / "scene.glb"), "--intrinsics",
                            str(TUM / "K.txt"), "--gt-poses-tum", str(TUM / "poses_at_frames.txt"), "--weights",
                            str(random_weights), "--size", "64x64", "--max-frames", "4", "--colmap"], capsys)
    assert rc == 0, err
    col = scene_json.read_scene_json(out / "scene.json").info["colmap"]
    assert col["registered"] >= 3, col
    assert col["camera_params"] == [535.4, 539.2, 320.1, 247.6]
    # COLMAP on real frames ~1 s apart: relative rotations within a degree of the motion capture
    assert col["vs_gt"]["rel_rot_deg_median"] < 1.0, col["vs_gt"]
    assert "COLMAP vs ground truth" in stdout
    # the mapper ran three times (seeds 0, 1, 2) on the same features; the summary says how they agree
    assert [r["seed"] for r in col["runs"]] == [0, 1, 2] and col["seed"] in (0, 1, 2)
    assert isinstance(col["consistent"], bool) and "COLMAP's mapper with seeds 0, 1, 2" in stdout


# ------------------------------------------------------------------------------------------------
# bad input: exit code 2, a message naming the file and the fix, and no output at all
# ------------------------------------------------------------------------------------------------


def _png(path: Path, size=(32, 24)):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(path)


def _bad(tmp_path: Path, kind: str, synthetic: Path):
    """(argv after `reconstruct`, a part of the message)."""
    d = tmp_path / "in"
    if kind == "missing_folder":
        return [str(tmp_path / "absent"), "--fov", "60", "--oracle"], "does not exist"
    if kind == "empty_folder":
        d.mkdir()
        return [str(d), "--fov", "60", "--oracle"], "no PNG or JPEG"
    if kind == "corrupt_image":
        _png(d / "a.png")
        (d / "b.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 50)
        return [str(d), "--fov", "60", "--oracle"], "b.png"
    if kind == "mixed_resolutions":
        _png(d / "a.png")
        _png(d / "b.png", (40, 24))
        return [str(d), "--fov", "60", "--oracle"], "mixed resolutions"
    if kind == "no_intrinsics":
        _png(d / "a.png")
        return [str(d), "--oracle"], "--intrinsics"
    if kind == "bad_intrinsics":
        _png(d / "a.png")
        (tmp_path / "K.txt").write_text("500 500")
        return [str(d), "--intrinsics", str(tmp_path / "K.txt"), "--oracle"], "K.txt"
    if kind == "weights_missing":
        return [str(synthetic), "--weights", str(tmp_path / "none.safetensors")], "none.safetensors"
    if kind == "weights_corrupt":
        (tmp_path / "bad.safetensors").write_bytes(os.urandom(300))
        return [str(synthetic), "--weights", str(tmp_path / "bad.safetensors")], "bad.safetensors"
    if kind == "weights_other_format":
        from safetensors.numpy import save_file

        save_file({"x": np.zeros(3, np.float32)}, str(tmp_path / "other.safetensors"), metadata={"format": "pt"})
        return [str(synthetic), "--weights", str(tmp_path / "other.safetensors")], "not a seqplanes weights file"
    if kind == "oracle_without_ground_truth":
        _png(d / "a.png")
        return [str(d), "--fov", "60", "--oracle"], "--oracle needs"
    # the library names its parameters (`stride`, `intrinsics`, `fov_deg`); the CLI shows the flags
    if kind == "stride_zero":
        return [str(synthetic), "--stride", "0", "--oracle"], "error: --stride must be a positive integer"
    raise AssertionError(kind)


BAD = ["missing_folder", "empty_folder", "corrupt_image", "mixed_resolutions", "no_intrinsics", "bad_intrinsics",
       "weights_missing", "weights_corrupt", "weights_other_format", "oracle_without_ground_truth", "stride_zero"]


def test_flag_message_maps_library_parameters_to_flags():
    assert cli.flag_message("`max_frames` must be a positive integer, got 0") == "--max-frames must be a positive " \
        "integer, got 0"
    assert cli.flag_message("`DatasetFrames.max_frames` must be positive") == "--frames must be positive"
    assert cli.flag_message("either `intrinsics` or `fov_deg`") == "either --intrinsics or --fov"
    # a name without a flag keeps its backticks; backticked commands are no parameter names
    assert cli.flag_message("`keep_checkpoints` must be >= 0") == "`keep_checkpoints` must be >= 0"
    assert cli.flag_message("run `make assets` first") == "run `make assets` first"
    assert all(flag.startswith("--") for flag in cli.LIBRARY_FLAGS.values())


@pytest.mark.parametrize("kind", BAD)
def test_bad_input_exits_2_and_writes_nothing(synthetic, tmp_path, capsys, kind):
    argv, needle = _bad(tmp_path, kind, synthetic)
    out = tmp_path / "out"
    rc, stdout, err = _run(["reconstruct", *argv, "-o", str(out / "scene.glb"), "--rrd", str(out / "scene.rrd"),
                            "--preview", str(out / "scene.png")], capsys)
    assert rc == 2, (stdout, err)
    assert needle in err and "seqplanes reconstruct: error:" in err, err
    assert not out.exists(), "no output (not even its folder) after bad input"


@pytest.mark.parametrize("kind", ["parent_is_a_file", "not_glb", "inside_input"])
def test_bad_output_exits_2_and_writes_nothing(synthetic, tmp_path, capsys, kind):
    before = _tree_digest(synthetic)
    if kind == "parent_is_a_file":
        (tmp_path / "file").write_text("x")
        output, needle = tmp_path / "file" / "scene.glb", "cannot create the folder"
    elif kind == "not_glb":
        output, needle = tmp_path / "scene.obj", "must end in .glb"
    else:
        output, needle = synthetic / "scene.glb", "inside the input folder"
    rc, _, err = _run(["reconstruct", str(synthetic), "-o", str(output), "--oracle"], capsys)
    assert rc == 2 and needle in err, err
    assert not output.exists() and not output.with_suffix(".json").exists()
    assert _tree_digest(synthetic) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == (["file"] if kind == "parent_is_a_file" else [])


def test_json_is_the_same_stem(synthetic, tmp_path, capsys):
    rc, _, err = _run(["reconstruct", str(synthetic), "-o", str(tmp_path / "my.scene.glb"), "--oracle", "-q",
                       "--max-frames", "2"], capsys)
    assert rc == 0, err
    data = json.loads((tmp_path / "my.scene.json").read_text())
    assert data["format"] == "seqplanes.scene/1" and len(data["frames"]) == 2


def test_shipped_weights_reconstruct_the_example(tmp_path):
    """The demo path: the default shipped weights on examples/room (3 frames, to stay fast)."""
    import json as _json
    from pathlib import Path as _Path

    import trimesh

    from seqplanes.cli import main
    from seqplanes.model import weights

    assert weights.input_size(weights.DEFAULT_WEIGHTS) == (128, 96)
    example = _Path(__file__).resolve().parents[1] / "examples" / "room"
    out = tmp_path / "scene.glb"
    assert main(["reconstruct", str(example), "-o", str(out), "--max-frames", "3", "--threads", "1", "-q"]) == 0
    scene = _json.loads(out.with_suffix(".json").read_text())
    assert len(scene["frames"]) == 3 and len(scene["pairs"]) == 2
    names = set(trimesh.load_scene(out).graph.nodes_geometry)
    assert {f"camera_{i}" for i in range(3)} <= names
    assert any(n.startswith("plane_") for n in names) and len(scene["tracks"]) > 0
    # the default verifies every pair by keypoints: the poses are the keypoints', within a degree of the truth
    assert [p["pose"]["source"] for p in scene["pairs"]] == ["keypoints", "keypoints"]
    assert scene["info"]["pose_errors"]["rel_rot_deg_median"] < 1.0
    # the command reads the frames again for the multi-view planes (it did not before this test said so)
    assert scene["info"]["multiview"]["frames"] >= 1 and scene["info"]["multiview"]["planes"] > 0
    assert {t["source"] for t in scene["tracks"]} <= {"pixels", "network"}
    # the extents were judged against free space (fusion/visibility.Carver) and scene.json says what was cut
    tracks = scene["info"]["tracks"]
    assert {"carved", "carved_away", "carved_area_share"} <= set(tracks) and 0 <= tracks["carved_area_share"] < 1
    assert tracks["final"] == len(scene["tracks"])
    # every track written has an extent to draw, and the join of one surface's tracks ran (MergeOptions.join_*)
    assert all(len(t["faces"]) > 0 and t["area_m2"] > 0 for t in scene["tracks"])
    assert tracks["coplanar_joined"] >= 0
    from seqplanes.io.scene_json import read_scene_json

    summary = cli.format_summary(read_scene_json(out.with_suffix(".json")), {}, 1.0)
    assert f"{tracks['carved']} cut where they are seen through" in summary
    single = tracks["single_frame_dropped"]  # said where there are any (VisibilityOptions.drop_single_frame)
    assert (f"{single} single-frame planes their neighbours did not confirm" in summary) == (single > 0)
    # every stage the pipeline timed is in one of the groups the summary prints (a missing group made the
    # printed stage times not add up to the total: issue 11)
    grouped = cli._stage_times(scene["timings"])
    assert set(scene["timings"]) - {"total"} <= {k for keys in cli.STAGE_GROUPS.values() for k in keys}
    assert sum(grouped.values()) == pytest.approx(sum(v for k, v in scene["timings"].items() if k != "total"))


def test_fuse_re_runs_fusion_on_saved_predictions(synthetic, tmp_path, capsys):
    """reconstruct --save-predictions, then fuse: the same scene.json with the same options, other fusion options
    without the network (--preset accurate's fusion part and --refine)."""
    out = tmp_path / "out"
    rc, _, err = _run(["reconstruct", str(synthetic), "-o", str(out / "scene.glb"), "--oracle", "-q",
                       "--save-predictions", str(out / "pred.npz")], capsys)
    assert rc == 0, err
    rc, stdout, err = _run(["fuse", str(out / "pred.npz"), "-o", str(tmp_path / "again" / "scene.glb")], capsys)
    assert rc == 0, err
    assert "4 frames" in stdout and "scene.glb" in stdout
    fused = _check_outputs(tmp_path / "again", 4, rrd=False)
    direct = json.loads((out / "scene.json").read_text())
    again = json.loads((tmp_path / "again" / "scene.json").read_text())
    assert all(again[k] == direct[k] for k in ("frames", "pairs", "tracks", "K"))
    assert again["info"]["options"] == direct["info"]["options"] and fused.num_frames == 4
    assert set(again["timings"]) - {"total"} <= {k for keys in cli.STAGE_GROUPS.values() for k in keys}
    rc, _, err = _run(["fuse", str(out / "pred.npz"), "-o", str(tmp_path / "acc" / "scene.glb"), "--preset",
                       "accurate", "--refine", "-q"], capsys)
    assert rc == 0, err
    acc = json.loads((tmp_path / "acc" / "scene.json").read_text())
    assert acc["info"]["options"]["refine"]["enabled"] and "adjust" not in acc["info"]["options"]
    assert acc["info"]["options"]["extra_pairs"] == []  # the saved predictions' pairs, not the preset's
    assert "refine" in acc["info"] and "adjust" not in acc["info"]


def test_program_help_says_what_seqplanes_does(capsys):
    """``seqplanes --help`` describes the program to a user (issue 27: it printed a developer note, "argument parsing,
    logging, threads and progress bars live here and nowhere else"): what it does, its main commands, an example."""
    assert cli.main(["--help"]) == 0
    text = capsys.readouterr().out
    description = text.split("positional arguments:")[0]
    assert "planar 3D scene" in description and "nowhere else" not in text
    words = " ".join(description.split())
    assert all(f"{command} (" in words for command in ("reconstruct", "fuse", "evaluate", "synth", "train"))
    assert "example:\n  seqplanes reconstruct examples/room -o out/scene.glb" in text
    assert max(len(line) for line in description.splitlines()) <= 80


def test_the_cli_runs_the_library_defaults_without_flags(tmp_path):
    """``reconstruct``, ``fuse`` and ``evaluate --scene`` without fusion flags run ``ReconstructOptions()``: a CLI
    default drifting from the library's (an argparse default, a flag mapped the wrong way) fails here."""
    from seqplanes.pipeline import ReconstructOptions

    parser = cli.build_parser()
    out = str(tmp_path / "s.glb")
    reconstruct = parser.parse_args(["reconstruct", str(tmp_path), "-o", out])
    assert cli._reconstruct_options(reconstruct, reconstruct.poses) == ReconstructOptions()
    assert cli._reconstruct_options(parser.parse_args(["fuse", "p.npz", "-o", out])) == ReconstructOptions()
    scene = parser.parse_args(["evaluate", "--data", str(tmp_path), "--scene"])
    assert cli._reconstruct_options(scene, "auto") == ReconstructOptions()
    assert cli._reconstruct_options(reconstruct, "network") != ReconstructOptions()  # the comparison can fail


@pytest.mark.parametrize("command", [["reconstruct", "IN", "-o", "OUT.glb"], ["fuse", "p.npz", "-o", "OUT.glb"],
                                     ["evaluate", "--data", "IN", "--scene"]])
def test_adjust_flag_is_a_deprecated_no_op(command, caplog, capsys):
    """``--adjust`` (the global adjustment, removed: it did not improve on the keypoint bundle adjustment,
    docs/architecture.md) is accepted for one release: the same options as without it, a deprecation warning, and
    no longer in the help."""
    parser = cli.build_parser()
    poses = "auto" if command[0] != "fuse" else None
    without = cli._reconstruct_options(parser.parse_args(command), poses)
    with caplog.at_level("WARNING", logger="seqplanes"):
        for preset in ("default", "accurate"):
            flagged = parser.parse_args([*command, "--adjust", "--preset", preset] if command[0] != "evaluate"
                                        else [*command, "--adjust"])
            assert flagged.adjust
            wanted = without if command[0] == "evaluate" else cli._reconstruct_options(
                parser.parse_args([*command, "--preset", preset]), poses)
            assert cli._reconstruct_options(flagged, poses) == wanted
    warned = [r.getMessage() for r in caplog.records if "deprecated" in r.getMessage()]
    assert warned and all("--adjust" in w and "does nothing" in w for w in warned), warned
    caplog.clear()
    cli._reconstruct_options(parser.parse_args(command), poses)
    assert not [r for r in caplog.records if "deprecated" in r.getMessage()]  # no warning without the flag
    with pytest.raises(SystemExit):
        parser.parse_args([command[0], "--help"])
    assert "--adjust" not in capsys.readouterr().out


def test_no_bridge_flag_turns_the_bridges_off_over_any_preset():
    import argparse

    def options(**flags):
        return cli._reconstruct_options(argparse.Namespace(refine=False, adjust=False, **flags))

    assert options(preset="default").verify.bridge
    off = options(preset="default", no_bridge=True)
    assert not off.verify.bridge and off.verify.gap_bridge_frames == 0 and off.verify.poses == "auto"
    assert not cli._reconstruct_options(argparse.Namespace(refine=False, adjust=False, no_bridge=True,
                                                           preset="accurate"), poses="keypoints").verify.bridge


def test_keep_single_frame_planes_flag_over_any_preset(tmp_path):
    import argparse

    def options(**flags):
        return cli._reconstruct_options(argparse.Namespace(refine=False, adjust=False, **flags))

    assert options(preset="default").merge.drop_unconfirmed and options(preset="accurate").merge.drop_unconfirmed
    kept = options(preset="accurate", keep_single_frame_planes=True)
    assert not kept.merge.drop_unconfirmed and kept.refine.enabled and kept.merge.reassociate
    parsed = cli.build_parser().parse_args(["reconstruct", str(tmp_path), "-o", str(tmp_path / "s.glb"),
                                            "--keep-single-frame-planes"])
    assert parsed.keep_single_frame_planes


_CHURN = """
import resource, sys
import numpy as np
from seqplanes.allocator import keep_freed_memory
print(keep_freed_memory())
for round_ in range(2):  # the first round makes the heap; the second is counted
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):  # arrays of 1.6 MB made and freed, as the multi-view search does
        a = [np.ones(200_000) for _ in range(8)]
        del a
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def test_the_command_line_keeps_freed_memory_for_reuse():
    """``keep_freed_memory`` (called by ``seqplanes.cli.main``): arrays made and freed again are not faulted in page
    by page each time (the default thresholds give ~400 faults per array); a user's MALLOC_* setting wins."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    kept = subprocess.run([sys.executable, "-c", _CHURN], capture_output=True, text=True, env=env, check=True)
    assert kept.stdout.split()[0] == "True" and int(kept.stdout.split()[1]) < 1000
    theirs = subprocess.run([sys.executable, "-c", _CHURN], capture_output=True, text=True, check=True,
                            env=env | {"MALLOC_TRIM_THRESHOLD_": "131072", "MALLOC_MMAP_THRESHOLD_": "131072"})
    assert theirs.stdout.split()[0] == "False" and int(theirs.stdout.split()[1]) > 20 * 8 * 300
