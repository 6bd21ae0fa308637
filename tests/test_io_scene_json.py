"""scene.json: the contract fields of docs/formats.md, exact round trip, and clear errors for bad files."""

import json

import numpy as np
import pytest
from _io_helpers import assert_same_pairs, room

from seqplanes.errors import InputError
from seqplanes.io import scene_json
from seqplanes.types import RunReport


def test_contract_fields_and_frame_count(tmp_path):
    scene, _ = room(n_frames=4)
    path = scene_json.write_scene_json(scene, tmp_path / "scene.json")
    data = json.loads(path.read_text())
    assert data["format"] == "seqplanes.scene/1"
    assert {"K", "width", "height", "frames", "pairs", "tracks"} <= set(data)
    assert len(data["frames"]) == 4 and [f["index"] for f in data["frames"]] == [0, 1, 2, 3]
    np.testing.assert_array_equal(np.array(data["frames"][2]["world_from_cam"]), scene.world_from_cam[2])
    assert data["pairs"][0]["a"] == 0 and data["pairs"][0]["b"] == 1
    assert np.array(data["pairs"][0]["matches"]).shape[1] == 2
    t = data["tracks"][0]
    assert {"track_id", "normal", "offset", "observations", "area_m2"} <= set(t)
    assert not list(tmp_path.glob(".*tmp*")), "temporary file left behind"


def test_round_trip_is_exact(tmp_path):
    scene, _ = room(n_frames=3)
    back = scene_json.read_scene_json(scene_json.write_scene_json(scene, tmp_path / "s.json"))
    assert back.names == scene.names and back.width == scene.width and back.height == scene.height
    np.testing.assert_array_equal(back.K, scene.K)
    np.testing.assert_array_equal(back.world_from_cam, scene.world_from_cam)
    np.testing.assert_array_equal(back.gt_world_from_cam, scene.gt_world_from_cam)
    assert_same_pairs(back, scene)
    for t, u in zip(back.tracks, scene.tracks):
        assert t.track_id == u.track_id and t.observations == u.observations and t.offset == u.offset
        np.testing.assert_array_equal(t.normal, u.normal)
        np.testing.assert_array_equal(t.vertices, u.vertices)
        np.testing.assert_array_equal(t.faces, u.faces)
        np.testing.assert_array_equal(t.color, u.color)
        assert (t.vertex_colors is None) == (u.vertex_colors is None)
    assert back.timings == scene.timings and back.info == scene.info and back.report == scene.report
    # and writing the read-back scene gives the same file
    again = scene_json.write_scene_json(back, tmp_path / "t.json")
    assert again.read_text() == (tmp_path / "s.json").read_text()


def test_voted_matches_round_trip_and_older_scores_above_one_read_as_votes(tmp_path):
    """Scores stay in [0, 1] (types.PairPrediction); which matches keypoints voted for is ``match_voted``. Files
    written before it (issue 27) scored a voted match 1 + its share: read back as the share, voted."""
    import dataclasses

    scene, _ = room(n_frames=3)
    first = scene.pairs[0]
    voted = np.arange(len(first.matches)) == 0
    scene = dataclasses.replace(scene, pairs=(dataclasses.replace(first, match_voted=voted), *scene.pairs[1:]))
    path = scene_json.write_scene_json(scene, tmp_path / "s.json")
    back = scene_json.read_scene_json(path)
    assert_same_pairs(back, scene)
    data = json.loads(path.read_text())
    assert "match_voted" not in data["pairs"][1]  # written only where a pair has votes
    old = data["pairs"][0]
    del old["match_voted"]
    old["match_scores"] = [1.0 + old["match_scores"][0], *old["match_scores"][1:]]
    path.write_text(json.dumps(data))
    back = scene_json.read_scene_json(path)
    assert back.pairs[0].match_voted.tolist() == voted.tolist()
    np.testing.assert_allclose(back.pairs[0].match_scores, first.match_scores, atol=1e-12)
    assert back.pairs[1].match_voted is None
    data["pairs"][0]["match_voted"] = [True]
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match="match_voted"):
        scene_json.read_scene_json(path)


def test_numpy_values_in_info_serialise(tmp_path):
    from dataclasses import replace

    scene, _ = room(n_frames=2)
    scene = replace(scene, report=RunReport(extra={"ate": np.float32(0.5), "ids": np.arange(3), "nan": float("nan")}))
    data = json.loads(scene_json.write_scene_json(scene, tmp_path / "s.json").read_text())
    assert data["info"] == {"ate": 0.5, "ids": [0, 1, 2], "nan": None}


@pytest.mark.parametrize("content, needle", [
    ("not json", "not valid JSON"),
    ('{"format": "other/1"}', "not a seqplanes scene"),
    ('{"format": "seqplanes.scene/1", "K": [[1,0,0],[0,1,0],[0,0,1]], "width": 4, "height": 3}', "lacks the field"),
])
def test_bad_files_raise_input_error(tmp_path, content, needle):
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(InputError, match=needle) as e:
        scene_json.read_scene_json(p)
    assert str(p) in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        scene_json.read_scene_json(tmp_path / "nope.json")


def test_run_report_reads_every_version_of_info():
    """scene.json's "info" keeps its keys (predictor = the class, predictor_name = what predicted); files of other
    writers keep their unknown entries; the typed report reads back equal."""
    old = {"predictor": "NetworkPredictor", "predictor_name": "seqplanes-cpu", "num_pairs": 4,
           "pose_sources": {"network": 1, "keypoints": 3}, "predictions": "p.npz", "from_the_future": [1, 2]}
    report = RunReport.from_dict(old)
    assert report.predictor_class == "NetworkPredictor" and report.predictor_name == "seqplanes-cpu"
    assert report.pose_sources["keypoints"] == 3 and report.predictions_file == "p.npz"
    assert report.extra == {"from_the_future": [1, 2]} and report.colmap is None
    assert report.as_dict() == old  # nothing renamed, nothing lost
