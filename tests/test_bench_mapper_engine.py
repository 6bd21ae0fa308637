"""The engine comparison of ``benchmarks/bench_mapper_engine.py`` rests on its COLMAP database of our matches being
right: on exact matches of a synthetic scene, COLMAP's mapper must pose every frame as the ground truth has it."""

import importlib.util
from pathlib import Path

import numpy as np

from seqplanes import geometry
from seqplanes.eval.trajectory import compare_trajectories
from seqplanes.types import MatchedPixels, PairPrediction, PoseEvidence, SequencePredictions

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_mapper_engine.py"


def _bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH.parent))
    spec = importlib.util.spec_from_file_location("_bench_mapper_engine", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pair(a, b, xy_a, xy_b, source="keypoints"):
    evidence = PoseEvidence(source=source, reason="test", num_matches=len(xy_a), inliers_keypoints=len(xy_a),
                            inliers_network=0, parallax_px=float("nan"), scale_m=1.0, scale_source="none",
                            scale_points=0, inliers=MatchedPixels(xy_a, xy_b))
    return PairPrediction(a=a, b=b, cam_a_from_cam_b=np.eye(4), matches=np.zeros((0, 2), np.int64),
                          match_scores=np.zeros(0), evidence=evidence)


def _scene(n=6, points=1500, seed=0):
    """Exact projections ``xy [n][points, 2]`` (NaN outside the image) of random points seen by ``n`` cameras
    moving sideways and turning."""
    rng = np.random.default_rng(seed)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    X = rng.uniform([-3, -2, 4], [5, 2, 8], (points, 3))
    W = np.stack([geometry.make_pose(geometry.so3_exp(np.array([0, 0.05 * i, 0])), np.array([0.3 * i, 0.03 * i, 0]))
                  for i in range(n)])
    xy = []
    for w in W:
        Xc = geometry.transform_points(np.linalg.inv(w), X)
        p = Xc[:, :2] / Xc[:, 2:] @ K[:2, :2].T + K[:2, 2]
        p[(Xc[:, 2] <= 0) | (p[:, 0] < 0) | (p[:, 0] > 320) | (p[:, 1] < 0) | (p[:, 1] > 240)] = np.nan
        xy.append(p)
    return K, W, xy


def _matched(xy, a, b, source="keypoints"):
    both = np.isfinite(xy[a]).all(1) & np.isfinite(xy[b]).all(1)
    return _pair(a, b, xy[a][both], xy[b][both], source)


def test_mapper_on_exact_matches_poses_every_frame(monkeypatch, tmp_path):
    bench = _bench(monkeypatch)
    K, W, xy = _scene()
    n = len(W)
    adjacent = tuple(_matched(xy, i, i + 1) for i in range(n - 1))
    track_pairs = tuple(_matched(xy, i, i + 2) for i in range(n - 2))
    network_posed = _matched(xy, 0, 3, source="network")
    predictions = SequencePredictions(K=K, width=320, height=240, names=tuple(f"{i:03d}.png" for i in range(n)),
                                      summaries=(), pairs=(*adjacent, network_posed), track_pairs=track_pairs)
    # the network-posed pairs give no matches to the tracks, the track pairs only on request
    assert len(bench.matched_pairs(predictions, track_pairs=False)) == n - 1
    assert len(bench.matched_pairs(predictions, track_pairs=True)) == 2 * n - 3
    result = bench.run_mapper(predictions, True, tmp_path)
    posed = np.isfinite(result["world_from_cam"]).all(axis=(1, 2))
    assert posed.all()
    errors = compare_trajectories(result["world_from_cam"], W)
    assert errors["rel_rot_deg_median"] < 0.05
    assert errors["ate"] < 0.005  # metres of the ground truth, after the Sim(3) alignment
    assert result["points"] > 0.5 * np.isfinite(xy[0]).all(1).sum()
