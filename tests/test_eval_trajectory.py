"""Trajectory errors (eval/trajectory.py): the ATE is the centre RMSE after the best similarity, and the errors are
invariant to a similarity of the estimate."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from seqplanes import geometry as g
from seqplanes.eval.trajectory import compare_trajectories


def _random_pose(rng, scale=1.0):
    return g.make_pose(g.so3_exp(rng.normal(size=3)), rng.normal(size=3) * scale)


def test_the_ate_is_the_centre_rmse_after_the_best_similarity():
    """The ATE (``compare_trajectories``'s ``ate``, the one users, tests and benchmarks see):
    0 for a trajectory that is a similarity image of the ground truth, also a near-collinear one, whose centres leave
    the roll about the line free (issue 11); with noise on a spread path, the RMSE of the centres at the least-squares
    optimum over (s, R, t) found independently (scipy); on the near-collinear path no smaller than that optimum."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(5)
    s, R, t = 0.5, g.so3_exp(np.array([0.3, -1.2, 0.7])), np.array([2.0, -1.0, 0.5])
    for collinear in (False, True):
        n = 8
        centres = np.column_stack([np.linspace(0, 2, n), rng.normal(0, 0.002, n) if collinear
                                   else rng.uniform(-1, 1, n), rng.normal(0, 0.002, n)])
        gt = np.stack([g.make_pose(g.so3_exp(rng.normal(0, 0.2, 3)), c) for c in centres])
        exact = g.apply_sim3_to_poses(s, R, t, gt)
        assert compare_trajectories(exact, gt)["ate"] < 1e-9
        noisy = exact.copy()
        noisy[:, :3, 3] += rng.normal(0, 0.02, (n, 3))
        ate = compare_trajectories(noisy, gt)["ate"]

        def residuals(x, est=noisy[:, :3, 3], ref=centres):
            return (np.exp(x[0]) * est @ g.so3_exp(x[1:4]).T + x[4:] - ref).ravel()

        x0 = np.concatenate([[-np.log(s)], Rotation.from_matrix(R.T).as_rotvec(), -R.T @ t / s])
        fit = least_squares(residuals, x0, xtol=1e-14, ftol=1e-14, gtol=1e-14)
        optimum = float(np.sqrt((fit.fun.reshape(n, 3) ** 2).sum(1).mean()))
        assert 0.02 < optimum < 0.1  # noise of 0.02 in units half the ground truth's
        if collinear:
            assert optimum * (1 - 1e-5) <= ate < 2 * optimum
        else:
            assert ate == pytest.approx(optimum, rel=1e-6)


def test_compare_trajectories_is_invariant_to_a_similarity():
    rng = np.random.default_rng(3)
    ref = np.stack([_random_pose(rng) for _ in range(6)])
    S = (2.5, g.so3_exp(rng.normal(size=3)), rng.normal(size=3))
    est = g.apply_sim3_to_poses(*S, ref)
    r = compare_trajectories(est, ref, metric=False)
    assert r["frames"] == 6 and r["pairs"] == 5
    assert r["ate"] < 1e-9 and r["rel_rot_deg_median"] < 1e-6 and r["rel_tdir_deg_median"] < 1e-5
    assert r["rel_t_median"] < 1e-9 and abs(r["sim3_scale"] - 1 / 2.5) < 1e-9
    # metric=True keeps est's own (wrong) scale in the translation errors
    assert compare_trajectories(est, ref, metric=True)["rel_t_median"] > 0.1
    # a frame missing from est is skipped, with its pairs
    est[2] = np.nan
    r = compare_trajectories(est, ref)
    assert r["frames"] == 5 and r["pairs"] == 3
    assert compare_trajectories(est[:1], ref[:1]) is None
