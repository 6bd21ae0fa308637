"""io.sequence_folder, the one owner of the sequence folder: what synth writes reads back exactly, and every reader
(the torch dataset of folders included, which once parsed cameras.json itself without checks) refuses a bad file
with an InputError naming it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from seqplanes.errors import InputError
from seqplanes.io.sequence_folder import (
    find_sequence_folders,
    read_pairs_json,
    read_planes_json,
    read_sequence_folder,
)
from seqplanes.synth.dataset import SequenceFolderDataset
from seqplanes.synth.writer import render_sequence, write_sequence


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    seq = render_sequence(2, 0, 3, "video", (64, 48), style="procedural")
    folder = tmp_path_factory.mktemp("seqfolder") / "seq"
    folder.mkdir()
    write_sequence(seq, folder)
    return seq, folder


def _copy(folder, tmp_path):
    import shutil

    return shutil.copytree(folder, tmp_path / "seq")


def _edit(folder, name, edit):
    data = json.loads((folder / name).read_text())
    edit(data)
    (folder / name).write_text(json.dumps(data))


def test_what_synth_writes_reads_back(written):
    seq, root = written
    folder = read_sequence_folder(root)
    assert folder.frame_names == ("000000.png", "000001.png", "000002.png")
    assert (folder.width, folder.height) == (64, 48)
    np.testing.assert_allclose(folder.K, seq.K)
    assert folder.has_depth and folder.has_plane_ids and folder.has_planes_json and folder.has_pairs_json
    assert folder.has_all_poses
    for f, name in zip(seq.frames, folder.frame_names):
        np.testing.assert_allclose(folder.world_from_cam(name), f.world_from_cam)
        assert folder.depth_path(name).is_file() and folder.plane_id_path(name).is_file()
    planes = read_planes_json(root)
    assert sorted(planes) == [p["id"] for p in seq.room.plane_table()]
    pairs = read_pairs_json(folder)
    assert list(pairs) == [(0, 1), (1, 2)]
    np.testing.assert_allclose(list(pairs.values()), seq.overlaps)
    assert find_sequence_folders(root) == [root] == find_sequence_folders(root.parent)


def test_dataset_of_folders_refuses_a_non_rigid_pose(written, tmp_path):
    root = _copy(written[1], tmp_path)
    _edit(root, "cameras.json", lambda c: c["frames"][1]["world_from_cam"][0].__setitem__(0, 3.0))
    with pytest.raises(InputError, match=r"cameras.json frame 000001.png"):
        SequenceFolderDataset(root)


def _drift_rotations(root, factor):
    """Every frame's rotation scaled by ``factor``: R^T R = factor^2 I, off the identity by about 2 (factor - 1)."""
    def edit(cameras):
        for f in cameras["frames"]:
            T = np.array(f["world_from_cam"])
            T[:3, :3] *= factor
            f["world_from_cam"] = T.tolist()
    _edit(root, "cameras.json", edit)


def test_poses_slightly_off_orthonormal_are_reorthonormalised_with_one_warning(written, tmp_path, caplog):
    """Regression (issue 27): a public RGB-D dataset's SLAM poses, R^T R off the identity by 4e-4, were refused as
    not rigid (tolerance 1e-4). Up to 1e-2 they are projected onto SO(3), with one warning naming the file and the
    largest deviation; further off they are still refused, saying by how much."""
    from seqplanes.io.frames import read_frames

    seq, src = written
    root = _copy(src, tmp_path)
    _drift_rotations(root, 1.0002)
    with caplog.at_level("WARNING", logger="seqplanes"):
        frames = read_frames(root)
    warnings = [r.getMessage() for r in caplog.records if "orthonormal" in r.getMessage()]
    assert len(warnings) == 1 and str(root / "cameras.json") in warnings[0], warnings
    assert "3 of 3" in warnings[0] and "4.0e-04" in warnings[0]
    for T, f in zip(frames.gt_world_from_cam, seq.frames):
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
        np.testing.assert_allclose(T, f.world_from_cam, atol=1e-9)  # the nearest rotation is the one drifted from
    caplog.clear()
    read_frames(src)  # poses within 1e-4: no warning
    assert not [r for r in caplog.records if "orthonormal" in r.getMessage()]
    _drift_rotations(root, 1.01 / 1.0002)
    with pytest.raises(InputError, match=r"frame 000000.png: world_from_cam is not a rigid transform .* off the "
                                         r"identity by 2.0e-02, more than the 0.01 accepted"):
        read_frames(root)


def test_dataset_of_folders_refuses_a_frame_missing_from_rgb(written, tmp_path):
    root = _copy(written[1], tmp_path)
    (root / "rgb" / "000002.png").unlink()
    with pytest.raises(InputError, match=r"frames\[2\] '000002.png' names no image in rgb/"):
        SequenceFolderDataset(root, pairs=False)


def test_dataset_of_folders_refuses_a_pair_outside_the_frames(written, tmp_path):
    root = _copy(written[1], tmp_path)
    _edit(root, "pairs.json", lambda p: p["pairs"].append({"a": 2, "b": 3, "overlap": 0.4}))
    with pytest.raises(InputError, match=r"pairs.json: pair \(2, 3\) is outside its 3 frames"):
        SequenceFolderDataset(root)


@pytest.mark.parametrize(("edit", "words"), [
    (lambda p: p["planes"][0].pop("normal"), "planes[0] needs 'id', 'normal' and 'offset'"),
    (lambda p: p["planes"][1].__setitem__("normal", [0.0, 0.0, 2.0]), "planes[1]: 'normal' is not unit length"),
    (lambda p: p["planes"].append(dict(p["planes"][0])), "is given twice"),
    (lambda p: p["planes"][0].__setitem__("id", True), "'id' must be a positive integer"),
])
def test_dataset_of_folders_refuses_a_bad_planes_json(written, tmp_path, edit, words):
    root = _copy(written[1], tmp_path)
    _edit(root, "planes.json", edit)
    with pytest.raises(InputError, match="planes.json") as e:
        SequenceFolderDataset(root)
    assert words in str(e.value)


def test_no_rgb_folder_and_no_sequence_folder(written, tmp_path):
    root = _copy(written[1], tmp_path)
    for p in (root / "rgb").iterdir():
        p.unlink()
    (root / "rgb").rmdir()
    with pytest.raises(InputError, match="no rgb/ folder"):
        read_sequence_folder(root)
    with pytest.raises(FileNotFoundError, match="no sequence folders"):
        find_sequence_folders(tmp_path / "seq" / "depth")
