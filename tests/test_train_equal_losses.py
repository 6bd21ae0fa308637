"""The batched matcher and losses (every decoder layer and frame in one pass) give the same losses, matches and
gradients as the per-layer, per-frame implementation they replaced (tests/_reference_losses.py), on real
synthetic pair batches through a network; and the pieces they are built from equal their unbatched forms."""

from __future__ import annotations

import dataclasses

import _reference_losses as ref
import pytest
import torch

from seqplanes.model.config import ModelConfig
from seqplanes.model.network import Network
from seqplanes.samples import collate_pairs
from seqplanes.synth.dataset import SynthPairDataset
from seqplanes.train.losses import Criterion, LossConfig, stack_layers
from seqplanes.train.matcher import (
    FrameTarget,
    HungarianMatcher,
    MatchCosts,
    TargetBatch,
    prepare_targets,
    uncertain_points,
)

SIZE = (128, 96)  # the cpu recipe's size: stride-4 masks of 32 x 24 cells (all cells are the cost's lattice)


@pytest.fixture(scope="module")
def pair_batch():
    # max_planes above the tiny preset's 10 queries, so some frames have more targets than queries (M > N)
    ds = SynthPairDataset(seed=3, length=8, size=SIZE, mode="sparse", max_planes=14)
    batch = collate_pairs([ds[i] for i in range(3)])
    counts = [len(t["labels"]) for view in ("a", "b") for t in batch[view]["targets"]]
    assert max(counts) > 10, counts  # the M > N branch is exercised
    return batch


def _outputs(batch, seed: int):
    torch.manual_seed(seed)
    net = Network(ModelConfig.tiny()).train()
    a, b = batch["a"], batch["b"]
    return net, net(a["image"], a["K"], b["image"], b["K"])


@pytest.mark.parametrize("seed", [0, 1])
def test_batched_pair_losses_equal_the_per_layer_reference(pair_batch, seed, one_thread):
    config = LossConfig(w_corr=1.0, mono_weight_in_pairs=1.0, num_depth_points=256,
                        match=MatchCosts(depth_points=None))
    net, out = _outputs(pair_batch, seed)
    new = Criterion(config).pairs(out, pair_batch, torch.Generator().manual_seed(7))
    grads_new = torch.autograd.grad(new["total"], list(net.parameters()), allow_unused=True, retain_graph=True)
    old, _, _ = ref.pair_losses(out, pair_batch, config, torch.Generator().manual_seed(7))
    grads_old = torch.autograd.grad(old["total"], list(net.parameters()), allow_unused=True)
    assert set(new) == set(old)
    for name in old:
        torch.testing.assert_close(new[name], old[name], rtol=1e-5, atol=1e-6, msg=name)
    assert old["total"].item() > 1.0  # a real, untrained loss: the comparison is not between zeros
    # gradients agree to float32 summation order (relative to each parameter's gradient norm)
    checked = 0
    for gn, go in zip(grads_new, grads_old):
        assert (gn is None) == (go is None)
        if go is not None and go.norm() > 0:
            assert (gn - go).norm() <= 1e-4 * go.norm(), ((gn - go).norm(), go.norm())
            checked += 1
    assert checked > 50


def test_batched_matcher_equals_the_per_frame_reference_on_every_layer(pair_batch, one_thread):
    _, out = _outputs(pair_batch, 2)
    view = pair_batch["a"]
    frames = prepare_targets(view["targets"], view["depth"], view["K"], 128, torch.Generator().manual_seed(0))
    costs = MatchCosts()
    matcher = HungarianMatcher(costs)
    layers = [out["a"]] + out["a"]["aux"]
    batched = matcher.match_layers(stack_layers(layers), TargetBatch.of(frames))
    assert len(batched) == len(layers) == 4
    for layer, got in zip(layers, batched):
        want = ref.match(layer, frames, costs)
        for (q, k), (q0, k0) in zip(got, want):
            assert torch.equal(q, q0) and torch.equal(k, k0)


def _truncated(f: FrameTarget, n: int) -> FrameTarget:
    return dataclasses.replace(f, depth_u=f.depth_u[:, :n], depth_v=f.depth_v[:, :n], depth_gt=f.depth_gt[:, :n],
                               depth_rays=f.depth_rays[:, :n])


def test_point_sampled_depth_cost_uses_the_first_sampled_pixels(pair_batch, one_thread):
    # depth_points = n: the cost the reference computes on targets cut to their first n depth pixels
    _, out = _outputs(pair_batch, 3)
    view = pair_batch["b"]
    frames = prepare_targets(view["targets"], view["depth"], view["K"], 256, torch.Generator().manual_seed(1))
    pred = {k: v.detach() for k, v in out["b"].items() if k in ("logits", "params", "mask_logits")}
    for n in (16, 64):
        got = HungarianMatcher(MatchCosts(depth_points=n))(pred, frames)
        want = ref.match(pred, [_truncated(f, n) for f in frames], MatchCosts())
        for (q, k), (q0, k0) in zip(got, want):
            assert torch.equal(q, q0) and torch.equal(k, k0)
        C = HungarianMatcher(MatchCosts(depth_points=n)).cost_matrix(
            pred["logits"][0], pred["params"][0], pred["mask_logits"][0], frames[0])
        t = ref.cost_terms(pred["logits"][0], pred["params"][0], pred["mask_logits"][0], _truncated(frames[0], n),
                           MatchCosts())
        torch.testing.assert_close(C, 2 * t["class"] + t["param"] + 2 * t["depth"] + 5 * t["bce"] + 5 * t["dice"])


def test_grouped_uncertain_points_draw_like_separate_calls():
    logits = torch.randn(3 * 5, 6, 8, generator=torch.Generator().manual_seed(0))
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    together = uncertain_points(logits, 20, generator=g1, groups=3)
    apart = torch.cat([uncertain_points(logits[5 * i:5 * i + 5], 20, generator=g2) for i in range(3)])
    torch.testing.assert_close(together, apart, rtol=0, atol=0)
    assert torch.equal(g1.get_state(), g2.get_state())
    with pytest.raises(ValueError, match="equal groups"):
        uncertain_points(logits, 20, groups=4)
