"""Can the adjacent pairs of a sequence be posed from their pixels at all? Ground-truth overlap beside what SIFT finds.

    python benchmarks/bench_pair_overlap.py ../shared/data/real/hololens_office_a:10 [--json F]
        [--sift first_octave=-1 max_features=8192 max_ratio=0.9 ...]

For each adjacent pair of ``PATH[:STRIDE[:MAX_FRAMES]]`` (a sequence folder with depth and ground-truth poses):
the true turn and baseline, the share of the two views that see the same surface (``geometry.pair_overlap``:
sensor depth reprojected with the true poses, 5 cm depth test, the mean of both directions), and what the
pipeline's keypoints give (``features.sift.SiftMatcher``: descriptor matches, essential-matrix inliers and the
rotation error of that pose against the truth). Extraction starts as the pipeline's does, without its retry from
octave -1 for a pair it cannot pose, so the pipeline may find a few more; ``--sift FIELD=VALUE`` changes the
``SiftOptions``. A pair whose views share only a few percent of their surface has no correct matches to find; its
pose can only come from a prior.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_multiview import read_spec  # noqa: E402

from seqplanes import geometry  # noqa: E402
from seqplanes.features.sift import SiftMatcher, SiftOptions  # noqa: E402


def pair_rows(spec: str, sift: SiftOptions | None = None) -> list[dict]:
    seq, _ = read_spec(spec)
    used = seq.used
    T = np.asarray(used.gt_world_from_cam, np.float64)
    K = np.asarray(used.K, np.float64)
    size = (int(used.width), int(used.height))
    sift = SiftMatcher(sift)
    keypoints = [sift.extract(np.asarray(used.images[i])) for i in range(len(used))]
    rows = []
    for a in range(len(used) - 1):
        b = a + 1
        gt = geometry.relative_pose(T[a], T[b])
        overlap = geometry.pair_overlap(used.gt_depth[a], used.gt_depth[b], K, gt)
        m = sift.match(keypoints[a], keypoints[b])
        est = sift.relative_pose(keypoints[a].xy[m[:, 0]], keypoints[b].xy[m[:, 1]], K, K, size, size) \
            if len(m) >= 5 else None
        rows.append({"a": a, "b": b, "turn_deg": geometry.rotation_error_deg(np.eye(3), gt[:3, :3]),
                     "baseline_m": float(np.linalg.norm(gt[:3, 3])), "overlap": overlap, "matches": int(len(m)),
                     "inliers": 0 if est is None else int(est.inliers.sum()),
                     "rotation_error_deg": None if est is None else
                     geometry.rotation_error_deg(est.cam_a_from_cam_b[:3, :3], gt[:3, :3])})
    return rows


def _field(item: str) -> tuple[str, object]:
    """``FIELD=VALUE`` as ``(field, value)``: true / false, an integer, or a number."""
    key, _, text = item.partition("=")
    if text.lower() in ("true", "false"):
        return key, text.lower() == "true"
    try:
        return key, int(text)
    except ValueError:
        return key, float(text)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", nargs="+", help="PATH[:STRIDE[:MAX_FRAMES]] sequence folders with depth and poses")
    ap.add_argument("--json", default=None)
    ap.add_argument("--sift", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="SiftOptions fields (numbers or true / false), e.g. first_octave=-1 domain_size_pooling=true")
    args = ap.parse_args(argv)
    options = SiftOptions(**dict(_field(item) for item in args.sift))
    out = {}
    for spec in args.data:
        rows = out[spec] = pair_rows(spec, options)
        print(f"{spec}\n| pair | turn deg | baseline m | overlap | matches | inliers | keypoint rotation error deg |\n"
              "|---|---|---|---|---|---|---|")
        for r in rows:
            err = "-" if r["rotation_error_deg"] is None else f"{r['rotation_error_deg']:.1f}"
            print(f"| {r['a']}-{r['b']} | {r['turn_deg']:.1f} | {r['baseline_m']:.2f} | {r['overlap']:.2f} | "
                  f"{r['matches']} | {r['inliers']} | {err} |")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
