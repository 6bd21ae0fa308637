"""Fit and validate the pose choice rule of ``seqplanes.features.verify`` on synthetic pairs (never on real frames).

    python benchmarks/fit_pose_rule.py collect --out runs/rule/fit.jsonl --seed 7000 [--sequences 6]
    python benchmarks/fit_pose_rule.py collect --out runs/rule/val.jsonl --seed 7200
    python benchmarks/fit_pose_rule.py collect --out runs/rule/fit_sparse.jsonl --seed 7400 --sequences 24 \
        --modes sparse
    python benchmarks/fit_pose_rule.py collect --out runs/rule/val_sparse.jsonl --seed 7600 --sequences 24 \
        --modes sparse
    python benchmarks/fit_pose_rule.py fit runs/rule/fit.jsonl runs/rule/fit_sparse.jsonl \
        --validate runs/rule/val.jsonl runs/rule/val_sparse.jsonl [--json F]

``collect`` renders synthetic sequences (video trajectories, pairs at frame offsets 1-5; sparse trajectories,
adjacent pairs), each also in a texture-less version (every ground-truth plane flattened to its mean colour), runs
the shipped network on every frame and pair, and records for each pair and each SIFT octave of the pipeline
(the default one and the retry one) the keypoint evidence (matches, Sampson inliers of the keypoint pose and of
the network's pose on the same matches, parallax) and the rotation errors of both hypotheses against ground truth.
``fit`` scores a grid of rules (minimum inliers, minimum inlier ratio, largest rotation disagreement with the
network) by the rotation error of the pose each rule picks on the fit pairs, then the inlier count below which a
pair is verified again with the second octave (``VerifyOptions.retry_below_inliers``), then a veto of weak keypoint
poses (fewer inliers than ``weak_below_inliers``, further than ``max_weak_disagreement_deg`` from the network's
rotation); a network veto is kept only when it also wins on the validation pairs. It reports the chosen rule on
the validation pairs beside network-only and keypoints-only, overall and per condition (video / sparse, textured /
texture-less).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

THRESHOLDS_DEG = (1.0, 2.0, 5.0, 10.0, 15.0, 30.0)
NETWORK_SHARE = 0.9  # VerifyOptions().network_share: _pick mirrors features.verify.choose_pose's rule


def _flatten(image: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Every plane of the id map painted in its mean colour: a texture-less version of the frame."""
    out = image.copy()
    flat_ids = ids.ravel()
    for pid in np.unique(flat_ids):
        if pid == 0:
            continue
        m = ids == pid
        out[m] = image[m].reshape(-1, 3).mean(0).round().astype(np.uint8)
    return out


def _pairs_of(mode: str, n: int) -> list[tuple[int, int]]:
    if mode == "video":
        return [(i, i + k) for k in (1, 2, 3, 5) for i in range(0, n - k, max(1, k // 2))]
    return [(i, i + 1) for i in range(n - 1)]


def collect(args) -> None:
    import pycolmap
    import torch

    from seqplanes import geometry as g
    from seqplanes.features.sift import SiftMatcher, SiftOptions
    from seqplanes.features.verify import VerifyOptions, choose_pose
    from seqplanes.io.frames import read_frames
    from seqplanes.model import weights as W
    from seqplanes.predictors.network import NetworkPredictor
    from seqplanes.synth.writer import render_sequence, write_sequence

    pycolmap.logging.minloglevel = 2
    torch.set_num_threads(1)
    name = args.weights or W.DEFAULT_WEIGHTS
    predictor = NetworkPredictor(W.load(name), input_size=W.trained_input_size(name))
    sift = SiftMatcher(SiftOptions())
    octaves = (SiftOptions().first_octave, SiftOptions().retry_first_octave)
    keypoints_only = VerifyOptions(poses="keypoints")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    size = tuple(int(v) for v in args.size.split("x"))
    with open(out, "w") as fh, tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes:
            for s in range(args.sequences):
                folder = Path(tmp) / f"{mode}_{s}"
                folder.mkdir()
                n = args.frames if mode == "video" else max(4, args.frames // 2)
                write_sequence(render_sequence(args.seed + (0 if mode == "video" else 100), s, n, mode, size), folder)
                frames = read_frames(folder)
                K = frames.K
                for texture in ("textured", "textureless"):
                    images = [frames.images[i] for i in range(len(frames))]
                    if texture == "textureless":
                        images = [_flatten(im, np.asarray(frames.gt_plane_ids[i])) for i, im in enumerate(images)]
                    enc = [predictor.encode(i, im, K) for i, im in enumerate(images)]
                    kps = {o: [sift.extract(im, first_octave=o) for im in images] for o in octaves}
                    for a, b in _pairs_of(mode, len(images)):
                        pred = predictor.pair(a, enc[a][1], b, enc[b][1], enc[a][0], enc[b][0])
                        gt = g.relative_pose(frames.gt_world_from_cam[a], frames.gt_world_from_cam[b])
                        rec = {"mode": mode, "texture": texture, "seq": s, "a": a, "b": b,
                               "net_rot": float(g.rotation_error_deg(pred.cam_a_from_cam_b[:3, :3], gt[:3, :3])),
                               "gt_t": float(np.linalg.norm(gt[:3, 3])), "octaves": {}}
                        for o in octaves:
                            hyp = sift.hypotheses(kps[o][a], kps[o][b], K, K, 1.0, seed=a)
                            v = choose_pose(pred.cam_a_from_cam_b, hyp, K, K, enc[a][0],
                                            (frames.width, frames.height), keypoints_only)
                            e = v.evidence
                            rec["octaves"][str(o)] = {
                                "matches": e.num_matches, "kp_inliers": e.inliers_keypoints,
                                "net_inliers": e.inliers_network, "parallax_px": e.parallax_px,
                                "source": e.source,
                                "kp_rot": float(g.rotation_error_deg(v.cam_a_from_cam_b[:3, :3], gt[:3, :3]))
                                if e.source != "network" else None,
                                "kp_net_deg": float(g.rotation_error_deg(v.cam_a_from_cam_b[:3, :3],
                                                                         pred.cam_a_from_cam_b[:3, :3])),
                            }
                        fh.write(json.dumps(rec) + "\n")
                        fh.flush()
                print(f"{mode} sequence {s}: done", flush=True)


def _load(paths) -> list[dict]:
    """The records of the collected files, in order."""
    return [json.loads(line) for path in paths for line in Path(path).read_text().splitlines() if line.strip()]


def _pick(rec: dict, min_inliers: int | None, min_ratio: float, max_disagreement: float = 180.0,
          retry_below: int = 0, weak_below: int = 0, weak_max_deg: float = 180.0) -> float:
    """Rotation error of the pose the rule picks (``min_inliers=None``: network only; ``-1``: keypoints whenever
    RANSAC found a pose), with the pipeline's retry on the second octave (``features.verify.verify_pair``): a pair the
    first octave leaves to the network, or poses on fewer than ``retry_below`` inliers, is verified with the second
    octave too and keeps the keypoint pose with more inliers (``features.verify.stronger``). A keypoint pose on fewer
    than ``weak_below`` inliers is not taken more than ``weak_max_deg`` from the network's rotation (the weak-pose
    veto)."""
    if min_inliers is None:
        return rec["net_rot"]
    rule = (min_inliers, min_ratio, max_disagreement, weak_below, weak_max_deg)
    taken = None  # (inliers, rotation error) of the keypoint pose kept so far
    for o in rec["octaves"].values():
        if o["kp_rot"] is None:
            continue
        if min_inliers < 0:
            return o["kp_rot"]
        if _accepted(o, *rule):
            if taken is None or o["kp_inliers"] > taken[0]:
                taken = (o["kp_inliers"], o["kp_rot"])
        if taken is not None and taken[0] >= retry_below:
            break
    return rec["net_rot"] if taken is None else taken[1]


def _accepted(o: dict, min_inliers: int, min_ratio: float, max_disagreement: float, weak_below: int = 0,
              weak_max_deg: float = 180.0) -> bool:
    """Whether the rule takes one octave's keypoint pose (mirrors ``features.verify.choose_pose``)."""
    return (o["kp_rot"] is not None and o["kp_inliers"] >= min_inliers and o["kp_inliers"] >= min_ratio * o["matches"]
            and o["net_inliers"] < NETWORK_SHARE * o["kp_inliers"] and o["kp_net_deg"] <= max_disagreement
            and not (o["kp_inliers"] < weak_below and o["kp_net_deg"] > weak_max_deg))


def _score(errors: np.ndarray) -> dict:
    return {"median": float(np.median(errors)), "mean": float(np.mean(errors)),
            **{f"le_{t:g}": float(np.mean(errors <= t)) for t in THRESHOLDS_DEG}}


def _table(recs, rule) -> dict:
    out = {"all": _score(np.array([_pick(r, *rule) for r in recs]))}
    for cond in sorted({(r["mode"], r["texture"]) for r in recs}):
        sel = [r for r in recs if (r["mode"], r["texture"]) == cond]
        out[f"{cond[0]}/{cond[1]}"] = _score(np.array([_pick(r, *rule) for r in sel])) | {"pairs": len(sel)}
    return out


def _objective(recs, rule) -> float:
    """Mean rotation error clipped at 30 degrees (a wrong pose is wrong, however wrong), over the conditions equally
    weighted so the many video pairs do not drown the sparse ones."""
    conds = sorted({(r["mode"], r["texture"]) for r in recs})
    return float(np.mean([np.mean(np.minimum([_pick(r, *rule) for r in recs if (r["mode"], r["texture"]) == c],
                                             30.0)) for c in conds]))


def _retried(recs, rule) -> float:
    """Share of the pairs whose second octave the rule's retry computes."""
    firsts = [next(iter(r["octaves"].values())) for r in recs]
    return sum(not (_accepted(o, *rule[:3]) and o["kp_inliers"] >= rule[3]) for o in firsts) / max(1, len(recs))


def fit(args) -> None:
    recs = _load(args.fit)
    val = _load(args.validate) if args.validate else None
    grid = [(n, r, d, 0) for n in (8, 10, 15, 20, 30, 40, 60, 80) for r in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
            for d in (180.0, 60.0, 45.0, 30.0, 20.0)]
    scored = sorted(((_objective(recs, rule), rule) for rule in grid), key=lambda t: t[0])
    # rules within 1% of the best objective are a tie on this much data. Of them: the most inliers required, then
    # the highest inlier ratio (both judge the keypoints by their own evidence), then the loosest agreement with
    # the network: a veto by the network must earn its place by more than noise, because on real frames the
    # network is much further off than on the synthetic pairs it was fitted on
    ties = [t for t in scored if t[0] <= 1.01 * scored[0][0]]
    chosen = min(ties, key=lambda t: (-t[1][0], -t[1][1], -t[1][2]))
    print("best rules on the fit pairs (objective: mean over conditions of the mean rotation error clipped at 30):")
    for obj, rule in scored[:8]:
        print(f"  min_inliers {rule[0]:3d} min_ratio {rule[1]:.1f} max_disagreement {rule[2]:5.1f}: {obj:.3f}")
    rule = chosen[1][:3]
    print(f"chosen (within 1% of the best, see the comment above): min_inliers {rule[0]} min_ratio {rule[1]} "
          f"max_disagreement {rule[2]}: {chosen[0]:.3f}")
    # then the retry of weakly posed pairs with the second octave's keypoints: every retry costs a finer extraction
    # of both frames, so the smallest threshold within 1% of the best objective
    retry = [(t, _objective(recs, rule + (t,)), _retried(recs, rule + (t,))) for t in (0, 15, 20, 30, 50, 10**6)]
    best_retry = min(o for _, o, _ in retry)
    retry_below = min(t for t, o, _ in retry if o <= 1.01 * best_retry)
    print("retry below N keypoint inliers (0: only network-posed pairs; 1000000: every pair), fit pairs:")
    for t, o, share in retry:
        print(f"  N {t:7d}: objective {o:.3f}, second octave on {100 * share:4.1f}% of the pairs")
    print(f"chosen: retry_below_inliers {retry_below} (the smallest within 1% of the best)")
    best = rule + (retry_below,)
    # the network's veto, the rule's one appeal to the network, must also hold on the validation pairs: without a
    # gain there it stays off (on real frames the network is further off than on any synthetic pair)
    veto_check = None
    if val is not None and best[2] < 180.0:
        with_veto, without = _objective(val, best), _objective(val, best[:2] + (180.0,) + best[3:])
        veto_check = {"max_disagreement_deg": best[2], "validation_objective": with_veto,
                      "validation_objective_without": without}
        print(f"the veto at {best[2]:g} deg on the validation pairs: objective {with_veto:.3f}, without it "
              f"{without:.3f}: {'kept' if with_veto < without else 'off (no gain on the validation pairs)'}")
        if with_veto >= without:
            best = best[:2] + (180.0,) + best[3:]
            rule = best[:3]
    # then the weak-pose veto: a keypoint pose on few inliers that far from the network's rotation is not taken. Of
    # the vetoes within 1% of the best on the fit pairs, the loosest (fewest inliers, then the widest angle), kept
    # only when it also wins on the validation pairs (as the unconditional veto above)
    weak_grid = [(n, d) for n in (0, 12, 15, 20, 30) for d in (20.0, 30.0, 45.0, 60.0, 90.0)]
    weak = sorted(((_objective(recs, best + w), w) for w in weak_grid), key=lambda t: t[0])
    weak_ties = [t for t in weak if t[0] <= 1.01 * weak[0][0]]
    weak_best = min(weak_ties, key=lambda t: (t[1][0], -t[1][1]))[1]
    print("weak-pose veto (keypoint poses on fewer than N inliers, more than D deg from the network's), fit pairs:")
    for o, (n, d) in weak[:6]:
        print(f"  N {n:3d} D {d:5.1f}: objective {o:.3f}")
    weak_check = None
    if weak_best[0] > 0:
        fit_with, fit_without = _objective(recs, best + weak_best), _objective(recs, best)
        weak_check = {"weak_below_inliers": weak_best[0], "max_weak_disagreement_deg": weak_best[1],
                      "fit_objective": fit_with, "fit_objective_without": fit_without}
        if val is not None:
            with_weak, without = _objective(val, best + weak_best), _objective(val, best)
            weak_check |= {"validation_objective": with_weak, "validation_objective_without": without}
            print(f"chosen N {weak_best[0]} D {weak_best[1]:g}: fit {fit_without:.3f} -> {fit_with:.3f}, validation "
                  f"{without:.3f} -> {with_weak:.3f}: {'kept' if with_weak < without else 'off (no gain there)'}")
            if with_weak >= without:
                weak_best = (0, 180.0)
    best = best + weak_best
    rule = best[:3]
    report = {"fit_pairs": len(recs),
              "rule": {"min_inliers": best[0], "min_inlier_ratio": best[1], "max_disagreement_deg": best[2],
                       "retry_below_inliers": best[3], "weak_below_inliers": best[4],
                       "max_weak_disagreement_deg": best[5]},
              "grid": [{"min_inliers": r[0], "min_inlier_ratio": r[1], "max_disagreement_deg": r[2], "objective": o}
                       for o, r in scored],
              "retry": [{"retry_below_inliers": t, "objective": o, "second_octave_share": share}
                        for t, o, share in retry],
              "veto_check": veto_check,
              "weak_grid": [{"weak_below_inliers": w[0], "max_weak_disagreement_deg": w[1], "objective": o}
                            for o, w in weak],
              "weak_veto_check": weak_check}
    for label, rs in (("fit", recs), ("validation", val)):
        if rs is None:
            continue
        rows = {"network": _table(rs, (None, 0.0)), "keypoints": _table(rs, (-1, 0.0)),
                "auto, retry network-posed only": _table(rs, rule + (0,)),
                "auto without the weak-pose veto": _table(rs, best[:4]), "auto": _table(rs, best)}
        report[label] = rows | {"pairs": len(rs)}
        print(f"\n{label} ({len(rs)} pairs), rotation error:")
        for cond in rows["auto"]:
            print(f"  {cond}")
            for name, tab in rows.items():
                sc = tab[cond]
                print(f"    {name:30s} med {sc['median']:6.2f} mean {sc['mean']:6.2f}  " +
                      "  ".join(f"<={t:g}: {100 * sc[f'le_{t:g}']:5.1f}%" for t in THRESHOLDS_DEG))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--out", required=True)
    c.add_argument("--seed", type=int, default=7000)
    c.add_argument("--sequences", type=int, default=6)
    c.add_argument("--frames", type=int, default=12)
    c.add_argument("--modes", nargs="+", default=["video", "sparse"], choices=["video", "sparse"],
                   help="which trajectories to render (default both)")
    c.add_argument("--size", default="640x480")
    c.add_argument("--weights", default=None)
    f = sub.add_parser("fit")
    f.add_argument("fit", nargs="+", help="collected files the rule is fitted on")
    f.add_argument("--validate", nargs="+", help="collected files of other seeds it is validated on")
    f.add_argument("--json")
    args = p.parse_args(argv)
    {"collect": collect, "fit": fit}[args.cmd](args)


if __name__ == "__main__":
    main()
