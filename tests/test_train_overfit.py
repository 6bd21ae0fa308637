"""End-to-end learning check: the tiny preset overfits one synthetic pair through the real training loop within a
minute (``max_minutes=1``): total loss falls >= 5x, kept planes' masks match ground truth, the pose is learnt."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from seqplanes.geometry import rotation_error_deg
from seqplanes.model.config import ModelConfig
from seqplanes.model.network import Network
from seqplanes.model.postprocess import frame_planes
from seqplanes.samples import collate_pairs
from seqplanes.synth.dataset import SynthPairDataset
from seqplanes.train.loop import TrainConfig, train
from seqplanes.train.losses import Criterion, LossConfig, pose_from_prediction


def _best_ious(seg: np.ndarray, num_planes: int, target: dict) -> list[float]:
    """For each ground-truth plane, the best IoU of a kept plane's segment with its mask, inside the labelled
    region (pixels of planes the dataset dropped for ``max_planes`` belong to no instance: no ground truth)."""
    labelled = target["masks"].numpy().any(0)
    out = []
    for k in np.flatnonzero(target["labels"].numpy() == 1):
        gt = target["masks"][k].numpy()
        ious = [((seg == j) & gt).sum() / (((seg == j) & labelled) | gt).sum() for j in range(num_planes)]
        out.append(float(max(ious, default=0.0)))
    return out


@pytest.mark.slow
def test_tiny_preset_overfits_one_synthetic_pair_within_a_minute(tmp_path, one_thread):
    torch.manual_seed(0)
    # one pair, rendered once: the loop's dataset is a one-element list of it. At most 8 planes (+ non-plane)
    # per view, so the tiny preset's 10 queries can hold every target; planes of at least 300 pixels (20 cells
    # of the stride-4 masks at 128x96), so mask resolution does not cap the IoU
    data = [SynthPairDataset(seed=3, length=1, size=(128, 96), mode="sparse", max_planes=8, min_area=300)[0]]
    batch = collate_pairs(data)
    for view in ("a", "b"):
        assert int((batch[view]["targets"][0]["labels"] == 1).sum()) >= 4, "the pair should show several planes"
    network = Network(ModelConfig.tiny())
    loss = LossConfig(mono_weight_in_pairs=1.0)  # full-weight plane losses: a one-pair fit, not phase 2's balance
    criterion = Criterion(loss)

    def total() -> float:
        with torch.no_grad():
            out = network(batch["a"]["image"], batch["a"]["K"], batch["b"]["image"], batch["b"]["K"])
            return criterion.pairs(out, batch, torch.Generator().manual_seed(0))["total"].item()

    before = total()
    config = TrainConfig(
        phase="pair", steps=450, batch=1, lr=2.5e-3, backbone_lr_mult=1.0, warmup_steps=0, decay_at=(0.75,),
        decay_gamma=0.2, clip_norm=0.0,
        photometric_aug=False, geometric_aug=False, log_every=10, checkpoint_every=1000, loss=loss,
    )
    summary = train(network, data, config, tmp_path / "run", collate=collate_pairs, max_minutes=1.0)
    assert summary["wall_s"] < 75.0  # one minute of steps plus the final checkpoint
    after = total()
    assert before / after >= 5.0, (before, after, summary["step"])
    print(f"overfit: {summary['step']} steps in {summary['wall_s']:.1f} s, loss {before:.2f} -> {after:.2f}")

    network.eval()
    with torch.no_grad():
        out = network(batch["a"]["image"], batch["a"]["K"], batch["b"]["image"], batch["b"]["K"])
    for view in ("a", "b"):
        planes = frame_planes(out[view], 0, (128, 96))
        ious = _best_ious(planes.segmentation, planes.num_planes, batch[view]["targets"][0])
        assert min(ious) > 0.8, (view, ious, summary["step"])
        areas = batch[view]["targets"][0]["masks"].flatten(1).sum(1).tolist()
        print(f"view {view}: {planes.num_planes} kept planes, best IoU per ground-truth plane {np.round(ious, 3)} "
              f"(areas {areas})")
    R = pose_from_prediction(out["pair"]["translation"], out["pair"]["quaternion"])[0, :3, :3]
    err = float(rotation_error_deg(R.double().numpy(), batch["cam_a_from_cam_b"][0, :3, :3].double().numpy()))
    assert err < 2.0, (err, summary["step"])
    print(f"rotation error {err:.2f} deg")
