"""Matcher and losses on hand-made frames with exact ground truth (planes of known p, their exact depth)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from seqplanes.geometry import (
    intrinsics_from_fov,
    planar_depth,
    planar_depth_at_pixels_torch,
    planar_depth_torch,
    se3_exp,
    se3_log,
)
from seqplanes.train.losses import (
    MONO_TERMS,
    Criterion,
    LossConfig,
    correspondence_loss,
    frame_losses,
    pose_from_prediction,
    pose_loss_terms,
)
from seqplanes.train.matcher import (
    NO_OBJECT,
    HungarianMatcher,
    MatchCosts,
    cost_terms,
    lattice_points,
    point_sample,
    prepare_targets,
)

H, W, N = 48, 64, 8
# rectangles on the 4-pixel lattice of the stride-4 mask head: (row0, row1, col0, col1) in full-resolution pixels
RECTS = [(0, 24, 0, 32), (0, 24, 32, 64), (24, 48, 0, 20), (24, 48, 20, 64)]


def make_frame(seed: int = 0, non_plane: bool = True):
    """One frame: 4 planes (one carved by a non-plane block), exact planar depth, targets as collate_frames has them."""
    rng = np.random.default_rng(seed)
    K = intrinsics_from_fov(70.0, W, H)
    masks, params = [], []
    depth = np.zeros((H, W))
    for r0, r1, c0, c1 in RECTS:
        n = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 1.0])
        n /= np.linalg.norm(n)
        p = n / rng.uniform(1.0, 4.0)
        m = np.zeros((H, W), bool)
        m[r0:r1, c0:c1] = True
        depth[m] = planar_depth(p, K, H, W)[m]
        masks.append(m)
        params.append(p)
    labels = [1] * len(masks)
    if non_plane:
        np_mask = np.zeros((H, W), bool)
        np_mask[28:44, 36:60] = True
        for m in masks:
            m &= ~np_mask
        depth[np_mask] = 2.5
        masks.append(np_mask)
        params.append(np.zeros(3))
        labels.append(0)
    depth[0, :8] = 0.0  # a few invalid pixels
    target = {
        "masks": torch.as_tensor(np.stack(masks)),
        "labels": torch.as_tensor(labels, dtype=torch.long),
        "params": torch.as_tensor(np.stack(params), dtype=torch.float32),
        "plane_ids": torch.arange(len(masks)),
    }
    return target, torch.as_tensor(depth, dtype=torch.float32), torch.as_tensor(K, dtype=torch.float32)


def perfect_prediction(target: dict, depth: torch.Tensor, perm: torch.Tensor, full_res_depth: bool = False) -> dict:
    """Network-style outputs for one frame whose query ``perm[k]`` predicts target ``k`` exactly."""
    M = target["labels"].shape[0]
    g = torch.Generator().manual_seed(1)
    logits = torch.full((N, 3), -20.0)
    logits[:, NO_OBJECT] = 20.0
    params = torch.randn(N, 3, generator=g) * 0.3
    low = target["masks"].float().reshape(M, H // 4, 4, W // 4, 4).mean((2, 4))
    mask_logits = torch.full((N, H // 4, W // 4), -20.0)
    dh, dw = (H, W) if full_res_depth else (H // 4, W // 4)
    depth_maps = torch.zeros(N, dh, dw)
    dlow = depth if full_res_depth else depth[2::4, 2::4]
    for k in range(M):
        q = perm[k]
        logits[q] = -20.0
        logits[q, target["labels"][k]] = 20.0
        params[q] = target["params"][k]
        mask_logits[q] = low[k] * 40.0 - 20.0
        depth_maps[q] = dlow
    return {"logits": logits, "params": params, "mask_logits": mask_logits, "depth_maps": depth_maps}


def batch_of(frames_and_preds):
    targets = [t for t, _, _, _ in frames_and_preds]
    depth = torch.stack([d for _, d, _, _ in frames_and_preds])
    K = torch.stack([k for _, _, k, _ in frames_and_preds])
    pred = {key: torch.stack([p[key] for *_, p in frames_and_preds]) for key in frames_and_preds[0][3]}
    return {"targets": targets, "depth": depth, "K": K}, pred


# --------------------------------------------------------------------------------------------------
# geometry helper used by both
# --------------------------------------------------------------------------------------------------


def test_planar_depth_at_pixels_equals_the_dense_map():
    g = torch.Generator().manual_seed(0)
    K = torch.as_tensor(intrinsics_from_fov(60.0, W, H), dtype=torch.float32)[None].repeat(2, 1, 1)
    K[1, 0, 2] += 3.0
    p = torch.randn(2, 5, 3, generator=g) * 0.2 + torch.tensor([0.0, 0.0, 0.5])
    dense = planar_depth_torch(p, K, H, W)
    u = torch.randint(0, W, (2, 30), generator=g)
    v = torch.randint(0, H, (2, 30), generator=g)
    at = planar_depth_at_pixels_torch(p, K, u, v)
    ref = torch.stack([dense[b][:, v[b], u[b]] for b in range(2)])
    torch.testing.assert_close(at, ref)


def test_point_sample_reads_full_and_low_resolution_maps_at_the_same_image_location():
    # a map constant on 4x4 blocks: at block centres, its stride-4 version and itself agree exactly
    low = torch.arange(12.0).reshape(1, 1, 3, 4)
    full = low.repeat_interleave(4, -2).repeat_interleave(4, -1)
    pts = lattice_points(3, 4, 100, "cpu")[None]
    torch.testing.assert_close(point_sample(low, pts), point_sample(full, pts))
    torch.testing.assert_close(point_sample(low, pts)[0, 0], torch.arange(12.0))


# --------------------------------------------------------------------------------------------------
# matcher
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hungarian_recovers_a_known_permutation_with_zero_cost(seed):
    target, depth, K = make_frame(seed)
    M = target["labels"].shape[0]
    perm = torch.randperm(N, generator=torch.Generator().manual_seed(seed))[:M]
    pred = perfect_prediction(target, depth, perm)
    batch, predb = batch_of([(target, depth, K, pred)])
    frames = prepare_targets(batch["targets"], batch["depth"], batch["K"], 256, torch.Generator().manual_seed(0))
    (q, k), = HungarianMatcher()(predb, frames)
    assert torch.equal(q[torch.argsort(k)], perm), "the matcher must undo the shuffle"
    terms = cost_terms(pred["logits"], pred["params"], pred["mask_logits"], frames[0], MatchCosts())
    for name in ("param", "depth", "bce", "dice"):
        assert terms[name][perm, torch.arange(M)].abs().max() < 1e-5, name
    torch.testing.assert_close(terms["class"][perm, torch.arange(M)], -torch.ones(M))
    # every other query costs more on every target: the optimum is unique
    C = HungarianMatcher().cost_matrix(pred["logits"], pred["params"], pred["mask_logits"], frames[0])
    matched = C[perm, torch.arange(M)]
    others = torch.ones(N, dtype=torch.bool)
    others[perm] = False
    assert (C[others] > matched[None] + 0.5).all()


def test_matcher_prefers_the_right_plane_parameters_and_depth_when_masks_are_identical():
    # two queries with the same mask and class: only p (and its planar depth) tells which plane is meant
    target, depth, K = make_frame(3, non_plane=False)
    perm = torch.arange(4)
    pred = perfect_prediction(target, depth, perm)
    pred["mask_logits"][1] = pred["mask_logits"][0]
    pred["mask_logits"][0] = pred["mask_logits"][1]
    target["masks"][1] = target["masks"][0]
    depth_t = depth.clone()
    batch, predb = batch_of([(target, depth_t, K, pred)])
    frames = prepare_targets(batch["targets"], batch["depth"], batch["K"], 128, torch.Generator().manual_seed(0))
    # swap the parameters of queries 0 and 1: the matching must follow the parameters
    predb["params"][0, [0, 1]] = predb["params"][0, [1, 0]]
    (q, k), = HungarianMatcher()(predb, frames)
    assert q[torch.argsort(k)][:2].tolist() == [1, 0]


def test_prepare_targets_samples_valid_depth_inside_plane_masks_only():
    target, depth, K = make_frame(0)
    frames = prepare_targets([target], depth[None], K[None], 64, torch.Generator().manual_seed(0))
    f = frames[0]
    assert f.depth_ok.tolist() == [True, True, True, True, False]
    for k in range(4):
        assert target["masks"][k][f.depth_v[k], f.depth_u[k]].all()
        assert (f.depth_gt[k] > 0).all()
        torch.testing.assert_close(f.depth_gt[k], depth[f.depth_v[k], f.depth_u[k]])
    with pytest.raises(ValueError, match="masks must be"):
        bad = dict(target, masks=target["masks"][:, :10])
        prepare_targets([bad], depth[None], K[None])


# --------------------------------------------------------------------------------------------------
# monocular losses
# --------------------------------------------------------------------------------------------------


def _two_frame_batch(full_res_depth=True, perturb=0.0):
    items = []
    for seed in (0, 1):
        target, depth, K = make_frame(seed)
        M = target["labels"].shape[0]
        perm = torch.randperm(N, generator=torch.Generator().manual_seed(10 + seed))[:M]
        pred = perfect_prediction(target, depth, perm, full_res_depth=full_res_depth)
        if perturb:
            g = torch.Generator().manual_seed(5 + seed)
            for key in ("params", "mask_logits", "depth_maps", "logits"):
                scale = {"params": 0.1, "mask_logits": 5.0, "depth_maps": 0.5, "logits": 30.0}[key]
                pred[key] = pred[key] + perturb * scale * torch.randn(pred[key].shape, generator=g)
        items.append((target, depth, K, pred))
    return batch_of(items)


def test_losses_vanish_on_exact_parameters_and_depths():
    batch, pred = _two_frame_batch()
    crit = Criterion(LossConfig(num_points=2000))
    terms = crit.frames({"a": pred}, batch, torch.Generator().manual_seed(0))
    assert set(terms) == set(MONO_TERMS) | {"total"}
    for name in ("param_l1", "param_cos", "depth_planar", "depth_plane"):
        assert terms[name].item() < 1e-4, (name, terms[name].item())
    assert terms["cls"].item() < 1e-6
    # masks: only points within half a pixel of a boundary are uncertain for a perfect stride-4 mask
    assert terms["mask_bce"].item() < 1.0 and terms["mask_dice"].item() < 0.5
    torch.testing.assert_close(terms["total"], sum(v for k, v in terms.items() if k != "total"))


def test_losses_grow_with_the_error_and_have_finite_gradients():
    batch, pred0 = _two_frame_batch()
    _, pred1 = _two_frame_batch(perturb=1.0)
    crit = Criterion(LossConfig(num_points=2000))
    t0 = crit.frames({"a": pred0}, batch, torch.Generator().manual_seed(0))
    leaves = {k: v.clone().requires_grad_(True) for k, v in pred1.items()}
    t1 = crit.frames({"a": leaves}, batch, torch.Generator().manual_seed(0))
    for name in MONO_TERMS:
        assert t1[name].item() > t0[name].item(), name
    t1["total"].backward()
    for k, v in leaves.items():
        assert v.grad is not None and torch.isfinite(v.grad).all(), k
        assert v.grad.abs().sum() > 0, k


def test_deep_supervision_sums_every_layer():
    batch, pred = _two_frame_batch(perturb=1.0)
    config = LossConfig(num_points=500)
    one, _ = frame_losses(pred, prepare_targets(batch["targets"], batch["depth"], batch["K"], 64), config)
    pred_aux = dict(pred, aux=[pred, pred])
    three, _ = frame_losses(pred_aux, prepare_targets(batch["targets"], batch["depth"], batch["K"], 64), config)
    # identical layers: same matching, so deterministic terms triple (mask terms use fresh random points)
    for name in ("cls", "param_l1", "param_cos"):
        torch.testing.assert_close(three[name], 3 * one[name])
    off = LossConfig(num_points=500, deep_supervision=False)
    again, _ = frame_losses(pred_aux, prepare_targets(batch["targets"], batch["depth"], batch["K"], 64), off)
    torch.testing.assert_close(again["cls"], one["cls"])


def test_no_object_weight_and_empty_frames():
    # a frame with no targets: every query should say no-object; its loss is 0 when it does
    pred = {
        "logits": torch.tensor([[[-9.0, -9.0, 9.0]] * N]),
        "params": torch.zeros(1, N, 3),
        "mask_logits": torch.zeros(1, N, H // 4, W // 4),
        "depth_maps": torch.zeros(1, N, H // 4, W // 4),
    }
    batch = {
        "targets": [{"masks": torch.zeros(0, H, W, dtype=torch.bool), "labels": torch.zeros(0, dtype=torch.long),
                     "params": torch.zeros(0, 3)}],
        "depth": torch.ones(1, H, W),
        "K": torch.as_tensor(intrinsics_from_fov(60.0, W, H), dtype=torch.float32)[None],
    }
    terms = Criterion().frames({"a": pred}, batch)
    assert terms["total"].item() < 1e-6
    wrong = dict(pred, logits=torch.tensor([[[9.0, -9.0, -9.0]] * N]))
    assert Criterion().frames({"a": wrong}, batch)["cls"].item() == pytest.approx(2.0 * 18.0, rel=1e-3)


# --------------------------------------------------------------------------------------------------
# pose and correspondence
# --------------------------------------------------------------------------------------------------


def _quat(axis, angle):
    axis = torch.as_tensor(axis, dtype=torch.float32)
    axis = axis / axis.norm()
    return torch.cat([axis * math.sin(angle / 2), torch.tensor([math.cos(angle / 2)])])


def test_pose_loss_is_zero_at_ground_truth_and_matches_numpy_log():
    rng = np.random.default_rng(0)
    xi = rng.normal(size=(6, 6)) * np.array([1, 1, 1, 0.8, 0.8, 0.8])
    T = torch.as_tensor(se3_exp(xi), dtype=torch.float32)
    from seqplanes.geometry import matrix_to_quat_torch

    q = matrix_to_quat_torch(T[:, :3, :3])
    t_err, r_err = pose_loss_terms(pose_from_prediction(T[:, :3, 3], q), T)
    assert t_err.item() < 1e-5 and r_err.item() < 1e-3
    # against a known error: T_pred = T_gt exp(-delta) gives G = log(exp(delta)) = delta
    delta = rng.normal(size=(6, 6)) * 0.3
    pred = torch.as_tensor(se3_exp(xi) @ np.linalg.inv(se3_exp(delta)), dtype=torch.float32)
    t_err, r_err = pose_loss_terms(pred, T)
    G = se3_log(np.linalg.inv(pred.double().numpy()) @ T.double().numpy())
    np.testing.assert_allclose(G, delta, atol=1e-4)
    assert t_err.item() == pytest.approx(np.linalg.norm(delta[:, :3], axis=1).mean(), rel=1e-4)
    assert r_err.item() == pytest.approx(np.linalg.norm(delta[:, 3:], axis=1).mean(), rel=1e-4)


@pytest.mark.parametrize("angle", [0.0, 1e-6, 1e-3, math.pi - 1e-4, math.pi - 1e-6, math.pi])
@pytest.mark.parametrize("axis", [(0.0, 0.0, 1.0), (1.0, 2.0, 3.0), (1.0, 0.0, 0.0)])
def test_pose_loss_gradient_is_finite_at_identity_and_180_degrees(angle, axis):
    gt = torch.eye(4)[None].repeat(2, 1, 1)
    gt[1, :3, 3] = torch.tensor([0.3, -0.2, 1.0])
    q = torch.stack([_quat(axis, angle), _quat(axis, angle)]).requires_grad_(True)
    t = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.1, 0.7]], requires_grad=True)
    t_err, r_err = pose_loss_terms(pose_from_prediction(t, q), gt)
    loss = 5 * t_err + 15 * r_err
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(q.grad).all() and torch.isfinite(t.grad).all()
    assert r_err.item() == pytest.approx(angle, abs=2e-3)
    if 1e-4 < angle < math.pi - 1e-3:
        assert q.grad.abs().sum() > 0


def test_pose_loss_descends_to_the_ground_truth_from_a_large_error():
    # gradient descent on (t, q) from 170 degrees away converges: the loss is usable for training
    gt = torch.as_tensor(se3_exp(np.array([[0.4, -0.3, 0.8, 0.2, 1.0, -0.4]])), dtype=torch.float32)
    from seqplanes.geometry import matrix_to_quat_torch

    q0 = matrix_to_quat_torch(gt[:, :3, :3] @ torch.as_tensor(se3_exp(np.array([0, 0, 0, 0, 0, 2.97]))[:3, :3],
                                                              dtype=torch.float32))
    q = q0.clone().requires_grad_(True)
    t = torch.zeros(1, 3, requires_grad=True)
    opt = torch.optim.Adam([q, t], lr=0.05)
    for _ in range(300):
        opt.zero_grad()
        t_err, r_err = pose_loss_terms(pose_from_prediction(t, q), gt)
        (5 * t_err + 15 * r_err).backward()
        opt.step()
    assert r_err.item() < math.radians(1.0) and t_err.item() < 0.02


def test_correspondence_loss_maps_targets_to_queries():
    C = torch.full((1, 4, 4), 0.01)
    C[0, 2, 3] = 0.5
    C[0, 0, 1] = 0.25
    ia = [(torch.tensor([0, 2]), torch.tensor([1, 0]))]  # target 0 of a -> query 2, target 1 -> query 0
    ib = [(torch.tensor([1, 3]), torch.tensor([0, 1]))]  # target 0 of b -> query 1, target 1 -> query 3
    gt = [torch.tensor([[0, 1], [1, 0]])]  # a0<->b1 (queries 2, 3), a1<->b0 (queries 0, 1)
    loss = correspondence_loss(C, ia, ib, gt)
    assert loss.item() == pytest.approx(-(math.log(0.5 + 1e-6) + math.log(0.25 + 1e-6)) / 2, rel=1e-5)
    assert correspondence_loss(C, ia, ib, [torch.zeros(0, 2, dtype=torch.long)]).item() == 0.0


def test_pair_criterion_scales_monocular_terms_and_adds_pose():
    batch_a, pred_a = _two_frame_batch(perturb=1.0)
    gt = torch.eye(4)[None].repeat(2, 1, 1)
    gt[:, 0, 3] = 0.5
    pair = {
        "translation": torch.zeros(2, 3), "quaternion": torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 2),
        "corr": torch.full((2, N, N), 1.0 / N),
    }
    batch = {"a": batch_a, "b": batch_a, "cam_a_from_cam_b": gt,
             "corr": [torch.tensor([[0, 0], [1, 1]]), torch.tensor([[2, 2]])]}
    config = LossConfig(num_points=500, w_corr=1.0)
    g = torch.Generator().manual_seed(0)
    terms = Criterion(config).pairs({"a": pred_a, "b": pred_a, "pair": pair}, batch, g)
    mono = Criterion(config).frames({"a": pred_a}, batch_a, torch.Generator().manual_seed(0))
    for name in ("cls", "param_l1", "param_cos"):
        torch.testing.assert_close(terms[name], 0.1 * mono[name])
    assert terms["pose_t"].item() == pytest.approx(5 * 0.5, rel=1e-5)
    assert terms["pose_r"].item() < 1e-6
    assert terms["corr"].item() == pytest.approx(math.log(N), rel=1e-4)
    torch.testing.assert_close(terms["total"], sum(v for k, v in terms.items() if k != "total"))
    assert "corr" not in Criterion(LossConfig(num_points=500)).pairs({"a": pred_a, "b": pred_a, "pair": pair}, batch)
