"""`train --precision bf16` (the default where the CPU computes in bfloat16): the forward runs under CPU bfloat16
autocast with attention, the prediction heads and the pair head kept in float32, the losses see float32 outputs close
to the float32 forward's, old runs resume in float32, and `auto` picks bf16 only on hardware with native bfloat16."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from seqplanes.cli import main
from seqplanes.errors import InputError
from seqplanes.model.config import ModelConfig
from seqplanes.model.network import Network
from seqplanes.model.precision import attend, native_bf16, resolve_precision
from seqplanes.samples import collate_pairs
from seqplanes.synth.dataset import SynthPairDataset
from seqplanes.train.loop import TrainConfig, as_float32, precision_autocast
from seqplanes.train.losses import Criterion, LossConfig


def test_attention_stays_float32_under_cpu_autocast():
    torch.manual_seed(0)
    attn = nn.MultiheadAttention(16, 4, batch_first=True)
    q, k = torch.randn(2, 5, 16), torch.randn(2, 7, 16)
    want = attn(q, k, k, need_weights=False)[0]
    with precision_autocast("cpu", "bf16"):
        got = attend(attn, q, k, k, need_weights=False)[0]
        plain = attn(q, k, k, need_weights=False)[0]  # what autocast alone does
    assert got.dtype == torch.float32 and torch.equal(got, want)
    assert plain.dtype == torch.bfloat16
    with precision_autocast("cpu", "fp32"):  # fp32: autocast off
        assert attn(q, k, k, need_weights=False)[0].dtype == torch.float32


def test_bf16_forward_gives_float32_outputs_and_losses_close_to_fp32(one_thread):
    ds = SynthPairDataset(seed=1, length=4, size=(64, 64), max_planes=9)
    batch = collate_pairs([ds[i] for i in range(2)])
    torch.manual_seed(0)
    net = Network(ModelConfig.tiny()).train()
    a, b = batch["a"], batch["b"]
    crit = Criterion(LossConfig(w_corr=1.0, mono_weight_in_pairs=1.0))
    seen = {}
    net.backbone.register_forward_hook(lambda m, i, o: seen.__setitem__("backbone", o[-1].dtype))
    net.pixel_decoder.register_forward_hook(lambda m, i, o: seen.__setitem__("pixel_embed", o[1].dtype))
    terms = {}
    for precision in ("fp32", "bf16"):
        with precision_autocast("cpu", precision):
            out = net(a["image"], a["K"], b["image"], b["K"])
        if precision == "bf16":
            # the backbone and pixel decoder ran in bf16; the heads and the pair head in float32
            assert seen == {"backbone": torch.bfloat16, "pixel_embed": torch.bfloat16}
            assert out["a"]["mask_logits"].dtype == out["a"]["params"].dtype == torch.float32
            assert out["pair"]["corr"].dtype == torch.float32
        out = as_float32(out)
        assert all(v.dtype == torch.float32 for v in out["a"].values() if torch.is_tensor(v))
        terms[precision] = crit.pairs(out, batch, torch.Generator().manual_seed(0))
        net.zero_grad()
        terms[precision]["total"].backward()
        assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
    f32, b16 = terms["fp32"]["total"].item(), terms["bf16"]["total"].item()
    assert b16 == pytest.approx(f32, rel=0.02)
    assert terms["bf16"]["pose_r"].item() == pytest.approx(terms["fp32"]["pose_r"].item(), rel=0.02)


def test_precision_option_is_checked_and_old_runs_resume_in_fp32(tmp_path, capsys):
    with pytest.raises(InputError, match="`precision` must be one of"):
        TrainConfig(precision="fp16")
    old = TrainConfig().to_dict()
    del old["precision"]
    assert TrainConfig.from_dict(old).precision == "fp32"
    assert TrainConfig().precision == "auto"  # resolved when training starts (TrainConfig's comment)
    here = resolve_precision("auto", "cpu")
    assert here == ("bf16" if native_bf16("cpu") else "fp32")
    for name, flags, want in (("auto", [], here), ("bf16", ["--precision", "bf16"], "bf16"),
                              ("fp32", ["--precision", "fp32"], "fp32")):
        run = tmp_path / name
        assert main(["train", "--out", str(run), "--phase", "pair", "--model-size", "tiny", "--size", "64x64",
                     "--batch", "1", "--steps", "2", "--threads", "1", "--warmup", "1", "-q", *flags]) == 0
        assert json.loads((run / "run.json").read_text())["train"]["precision"] == want
        assert "trained to step 2" in capsys.readouterr().out


@pytest.mark.parametrize("flags, native", [
    ("fpu vme sse2 avx2 fma", False),  # AVX2 only (an AMD EPYC of the Zen 3 kind): bfloat16 emulated
    ("avx2 avx512f avx512_bf16", True),  # AVX-512 BF16 (AMD Zen 4, Intel Cooper Lake)
    ("avx2 avx512f amx_bf16 amx_tile", True),  # AMX (Intel Sapphire Rapids)
])
def test_auto_precision_follows_the_cpu_flags(flags, native):
    cpuinfo = f"processor\t: 0\nmodel name\t: x\nflags\t\t: {flags}\n\nprocessor\t: 1\nflags\t\t: {flags}\n"
    assert native_bf16("cpu", cpuinfo) is native
    assert resolve_precision("auto", "cpu", cpuinfo) == ("bf16" if native else "fp32")
    for fixed in ("fp32", "bf16"):
        assert resolve_precision(fixed, "cpu", cpuinfo) == fixed
    assert not native_bf16("mps", cpuinfo)
