"""Network output shapes and dtypes per preset, input checks, configs, and the pair head's building blocks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from seqplanes.model.config import ModelConfig
from seqplanes.model.network import PREDICTION_KEYS, Network
from seqplanes.model.pair_head import PairHead, bilinear_pool, dual_softmax
from seqplanes.model.pixel_decoder import MSDeformAttn, ms_deform_attn_sample


def _inputs(B: int, W: int, H: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, 3, H, W, generator=g)
    K = torch.tensor([[0.8 * W, 0.0, W / 2], [0.0, 0.8 * W, H / 2], [0.0, 0.0, 1.0]]).expand(B, 3, 3).clone()
    return images, K


def _check_outputs(net: Network, out: dict, B: int, W: int, H: int) -> None:
    N, C = net.config.decoder.num_queries, net.config.hidden
    expected = {
        "logits": (B, N, 3), "params": (B, N, 3), "mask_logits": (B, N, H // 4, W // 4),
        "depth_maps": (B, N, H // 4, W // 4),
    }
    for enc in (out["a"], out["b"]):
        for key, shape in expected.items():
            assert tuple(enc[key].shape) == shape, key
            assert enc[key].dtype == torch.float32 and torch.isfinite(enc[key]).all(), key
        assert tuple(enc["plane_embed"].shape) == (B, N, C)
        assert len(enc["aux"]) == net.config.decoder.num_layers
        for aux in enc["aux"]:
            assert set(aux) == set(PREDICTION_KEYS)
            assert all(tuple(aux[k].shape) == expected[k] for k in PREDICTION_KEYS)
        assert (enc["depth_maps"] > 0).all()
    pair = out["pair"]
    assert tuple(pair["cam_a_from_cam_b"].shape) == (B, 4, 4)
    assert tuple(pair["translation"].shape) == (B, 3)
    assert tuple(pair["quaternion"].shape) == (B, 4)
    assert tuple(pair["corr"].shape) == (B, N, N)
    _check_rigid(pair)


def _check_rigid(pair: dict) -> None:
    T = pair["cam_a_from_cam_b"].detach().double()
    R = T[:, :3, :3]
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    assert torch.allclose(R.transpose(1, 2) @ R, eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(len(R), dtype=torch.float64), atol=1e-5)
    assert torch.allclose(T[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64).expand(len(T), 4))
    assert torch.allclose(T[:, :3, 3], pair["translation"].detach().double())
    q = pair["quaternion"].detach()
    assert torch.allclose(q.norm(dim=-1), torch.ones(len(q)), atol=1e-5) and (q[:, 3] >= 0).all()


@pytest.mark.parametrize("preset", ["tiny", "small", "cpu"])
@pytest.mark.parametrize("size", [(256, 192), (640, 480)])
def test_output_shapes(preset, size):
    torch.manual_seed(0)
    net = Network(ModelConfig.preset(preset)).eval()
    W, H = size
    images, K = _inputs(1, W, H)
    with torch.no_grad():
        out = net(images, K, images.flip(-1), K)
    _check_outputs(net, out, 1, W, H)
    assert out["a"]["K"] is not None and torch.equal(out["a"]["K"], K)


@pytest.mark.slow
def test_paper_preset_shapes():
    torch.manual_seed(0)
    net = Network(ModelConfig.paper()).eval()
    assert net.config.backbone.depth == 50 and net.config.pixel_decoder.num_layers == 6
    images, K = _inputs(1, 256, 192)
    with torch.no_grad():
        out = net(images, K, images, K)
    _check_outputs(net, out, 1, 256, 192)


def test_batched_forward_equals_separate_encodes():
    torch.manual_seed(0)
    net = Network(ModelConfig.tiny()).eval()
    a, K = _inputs(2, 128, 96, seed=1)
    b, _ = _inputs(2, 128, 96, seed=2)
    with torch.no_grad():
        out = net(a, K, b, K)
        enc_b = net.encode(b, K)
        pair = net.pair(net.encode(a, K), enc_b)
    assert torch.allclose(out["b"]["mask_logits"], enc_b["mask_logits"], atol=1e-5)
    assert torch.allclose(out["pair"]["cam_a_from_cam_b"], pair["cam_a_from_cam_b"], atol=1e-5)
    assert set(net(a, K)) == {"a"}


def test_initial_pose_is_near_identity_and_params_in_indoor_range():
    torch.manual_seed(0)
    net = Network(ModelConfig.tiny()).eval()
    images, K = _inputs(2, 128, 96)
    with torch.no_grad():
        out = net(images, K, images.flip(-1), K)
    T = out["pair"]["cam_a_from_cam_b"]
    assert torch.allclose(T, torch.eye(4).expand_as(T), atol=0.05)
    norms = out["a"]["params"].norm(dim=-1)
    assert 0.1 < float(norms.median()) < 3.0  # |p| ~ 1/m: typical indoor planes are reachable from the start
    assert torch.allclose(out["a"]["depth_maps"].median(), torch.tensor(2.0), atol=1.5)


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    net = Network(ModelConfig.tiny()).train()
    images, K = _inputs(2, 64, 64)
    out = net(images, K, images.flip(-1), K)
    loss = out["pair"]["translation"].sum() + out["pair"]["quaternion"][:, :3].sum()
    for enc in (out["a"], out["b"]):
        for pred in [enc, *enc["aux"]]:
            loss = loss + sum(pred[k].mean() for k in PREDICTION_KEYS)
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None]
    assert missing == []


@pytest.mark.parametrize(
    ("images", "K", "match"),
    [
        (torch.rand(1, 3, 100, 128), torch.eye(3)[None], "multiples of 32"),
        (torch.rand(3, 64, 64), torch.eye(3)[None], r"\[B, 3, H, W\]"),
        (torch.rand(2, 3, 64, 64), torch.eye(3)[None], r"K must be \[B, 3, 3\]"),
    ],
)
def test_bad_inputs_raise_value_error_with_shapes(images, K, match):
    net = Network(ModelConfig.tiny())
    with pytest.raises(ValueError, match=match):
        net.encode(images, K)


def test_pair_rejects_mismatched_encodings():
    net = Network(ModelConfig.tiny())
    with pytest.raises(ValueError, match="plane_embed"):
        net.pair({"plane_embed": torch.zeros(1, 10, 32)}, {"plane_embed": torch.zeros(1, 9, 32)})


def test_channels_last_matches_contiguous():
    torch.manual_seed(0)
    net = Network(ModelConfig.tiny()).eval()
    images, K = _inputs(1, 128, 96)
    with torch.no_grad():
        ref = net.encode(images, K)["mask_logits"]
        net = net.to(memory_format=torch.channels_last)
        out = net.encode(images.to(memory_format=torch.channels_last), K)["mask_logits"]
    assert torch.allclose(ref, out, atol=1e-4)


# -- config --------------------------------------------------------------------------------------------


def test_config_round_trip_and_unknown_keys():
    for cfg in (ModelConfig.paper(), ModelConfig.cpu(), ModelConfig.small(), ModelConfig.tiny()):
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
        assert ModelConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({"hiden": 3})
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({"decoder": {"num_querys": 3}})
    with pytest.raises(ValueError, match="depth"):
        ModelConfig.from_dict({"backbone": {"depth": 101}})


def test_presets_keep_what_the_caller_passed():
    cfg = ModelConfig.cpu(hidden=64, decoder={"num_queries": 7}, pair={"v_heads": 2})
    assert cfg.hidden == 64 and cfg.decoder.num_queries == 7 and cfg.pair.v_heads == 2
    assert cfg.decoder.num_layers == ModelConfig.cpu().decoder.num_layers  # the rest stays the preset's
    paper = ModelConfig.paper(decoder={"num_queries": 20})
    assert paper.decoder.num_queries == 20 and paper.decoder.num_layers == 9 and paper.hidden == 256
    assert paper.backbone.depth == 50 and paper.pixel_decoder.kind == "deformable"
    assert paper.pair.v_heads == 4 and paper.pair.qk_heads == 1 and paper.pair.mlp_hidden == (512, 512)


def test_preset_by_name_is_the_one_lookup_of_the_presets():
    from seqplanes.errors import InputError
    from seqplanes.model.config import PRESETS

    assert PRESETS == ("tiny", "small", "cpu", "paper")
    for name in PRESETS:
        assert ModelConfig.preset(name) == getattr(ModelConfig, name)()
    assert ModelConfig.preset("cpu", hidden=64) == ModelConfig.cpu(hidden=64)
    with pytest.raises(InputError, match=r"unknown model preset 'large'; the presets are tiny, small, cpu, paper"):
        ModelConfig.preset("large")
    with pytest.raises(InputError, match="unknown model preset"):
        ModelConfig.preset("preset")  # a name of the class that is no preset


# -- pair head blocks ----------------------------------------------------------------------------------


def test_dual_softmax_equals_naive_loop():
    g = torch.Generator().manual_seed(0)
    S = torch.randn(5, 7, generator=g, dtype=torch.float64) * 3
    naive = torch.zeros_like(S)
    for m in range(5):
        for n in range(7):
            row = sum(math.exp(S[m, j]) for j in range(7))
            col = sum(math.exp(S[i, n]) for i in range(5))
            naive[m, n] = math.exp(S[m, n]) / row * math.exp(S[m, n]) / col
    assert torch.allclose(dual_softmax(S), naive, atol=1e-12)


def test_bilinear_pool_equals_loop_reference():
    g = torch.Generator().manual_seed(0)
    B, h, Na, Nb, d = 2, 3, 4, 5, 6
    v_a = torch.randn(B, h, Na, d, generator=g, dtype=torch.float64)
    v_b = torch.randn(B, h, Nb, d, generator=g, dtype=torch.float64)
    C = torch.rand(B, 1, Na, Nb, generator=g, dtype=torch.float64)
    ref = torch.zeros(B, h, d, d, dtype=torch.float64)
    for b in range(B):
        for k in range(h):
            for i in range(d):
                for j in range(d):
                    ref[b, k, i, j] = sum(
                        v_a[b, k, m, i] * C[b, 0, m, n] * v_b[b, k, n, j] for m in range(Na) for n in range(Nb)
                    )
    assert torch.allclose(bilinear_pool(v_a, C, v_b), ref, atol=1e-10)


@pytest.mark.parametrize("qk_heads", [1, 4])
@pytest.mark.parametrize("cross_embed", [True, False])
def test_pair_head_variants_give_rigid_poses(qk_heads, cross_embed):
    cfg = ModelConfig.tiny(pair={"qk_heads": qk_heads, "cross_embed": cross_embed, "v_heads": 4})
    torch.manual_seed(0)
    head = PairHead(cfg.hidden, 10, cfg.pair)
    for lin in head.mlp.layers:  # move away from the near-identity init so the rotation is non-trivial
        torch.nn.init.normal_(lin.weight, std=0.3)
    e_a, e_b = torch.randn(3, 10, cfg.hidden), torch.randn(3, 10, cfg.hidden)
    out = head(e_a, e_b)
    _check_rigid(out)
    assert float(out["quaternion"].detach()[:, :3].norm(dim=-1).min()) > 0.01
    # C comes from a -> b dual softmax: every row and column sums to at most 1
    assert (out["corr"].sum(-1) <= 1 + 1e-5).all() and (out["corr"].sum(-2) <= 1 + 1e-5).all()
    assert ("query_pos" in dict(head.named_parameters())) == cross_embed


def test_pair_corr_uses_unsplit_qk_of_e_plane():
    cfg = ModelConfig.tiny(pair={"cross_embed": False})
    torch.manual_seed(0)
    head = PairHead(cfg.hidden, 10, cfg.pair)
    e_a, e_b = torch.randn(1, 10, cfg.hidden), torch.randn(1, 10, cfg.hidden)
    q, k = head.attn_ab.q(e_a), head.attn_ab.k(e_b)
    expected = dual_softmax(q @ k.transpose(1, 2) / math.sqrt(cfg.hidden))
    assert torch.allclose(head(e_a, e_b)["corr"], expected, atol=1e-6)


# -- deformable attention ------------------------------------------------------------------------------


def test_deform_sampling_at_pixel_centres_reads_values():
    """Sampling exactly at pixel centres with one point, weight 1, returns the value map itself."""
    g = torch.Generator().manual_seed(0)
    shapes = [(3, 4), (2, 2)]
    value = torch.randn(1, 16, 2, 5, generator=g, dtype=torch.float64)
    # query k samples level 0 at pixel (u, v) = (k % 4, k // 4), centres at (u + 0.5) / 4, (v + 0.5) / 3
    uv = torch.tensor([[(u + 0.5) / 4, (v + 0.5) / 3] for v in range(3) for u in range(4)], dtype=torch.float64)
    locations = torch.zeros(1, 12, 2, 2, 1, 2, dtype=torch.float64)
    locations[0, :, :, 0, 0] = uv[:, None]
    weights = torch.zeros(1, 12, 2, 2, 1, dtype=torch.float64)
    weights[..., 0, 0] = 1.0
    out = ms_deform_attn_sample(value, shapes, locations, weights)
    assert torch.allclose(out.view(12, 2, 5), value[0, :12], atol=1e-12)


def test_deform_attn_is_translation_equivariant_in_the_interior():
    torch.manual_seed(0)
    attn = MSDeformAttn(16, 1, 2, 2).double()
    value = torch.randn(1, 64, 16, dtype=torch.float64)  # one 8x8 level
    query = torch.randn(1, 1, 16, dtype=torch.float64)
    shifted = value.view(1, 8, 8, 16).roll(1, dims=2).reshape(1, 64, 16)
    ref = torch.tensor([[[3.5 / 8, 4.5 / 8]]], dtype=torch.float64)
    a = attn(query, ref, value, [(8, 8)])
    b = attn(query, ref + torch.tensor([1 / 8, 0.0], dtype=torch.float64), shifted, [(8, 8)])
    assert np.allclose(a.detach().numpy(), b.detach().numpy(), atol=1e-10)
