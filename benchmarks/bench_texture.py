"""Texturing time and GLB size of a reconstructed scene: scene.json (from `seqplanes reconstruct`) or the predictions
it saved (``--save-predictions``: fused again with the frames, so the frame segments decide visibility) plus the
frames it was made from, textured again (``pipeline.texture``) with each atlas size, visibility and image format.

    python benchmarks/bench_texture.py /tmp/x/scene.json ../shared/data/real/hololens_office_a --stride 2 \\
        --sizes 4096 2048 --formats jpeg png -o /tmp/x/textured

writes ``OUT/scene_<size>_<visibility>_<format>.glb`` (and ``--rrd`` a recording per size) and prints one JSON line
per run: texturing seconds, GLB bytes, atlas size, texel density, share of texels seen, and the mean absolute error
of the textured meshes rendered into every frame against the frame (and of the same meshes in flat colours)
(``eval.texture_metrics``; on the ground-truth plane pixels of a synthetic sequence). No network: the planes and
poses are those of the scene or predictions.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from seqplanes.eval.texture_metrics import flat_colours, rendered_error
from seqplanes.fusion.texture import VISIBILITY, TextureOptions
from seqplanes.io import glb, rerun_log, scene_json
from seqplanes.io.frames import read_frames
from seqplanes.io.predictions import read_predictions
from seqplanes.pipeline import ReconstructOptions, fuse, texture


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", help="scene.json of a reconstruction, or its saved predictions (.npz)")
    ap.add_argument("frames", help="the input folder it was reconstructed from")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--max-frames", type=int)
    ap.add_argument("--sizes", type=int, nargs="+", default=[4096])
    ap.add_argument("--formats", nargs="+", default=["jpeg"], choices=("jpeg", "png"))
    ap.add_argument("--visibility", nargs="+", default=["labels"], choices=VISIBILITY)
    ap.add_argument("--views", type=int, default=TextureOptions.views)
    ap.add_argument("--render-scale", type=float, default=0.5, help="resolution of the re-rendered views that judge "
                    "the textures (render_mae: mean absolute error, 0-255, against the frames)")
    ap.add_argument("--holdout", type=int, default=0, metavar="K", help="also texture without every K-th frame "
                    "and judge the textures in those frames only (novel views: holdout_render_mae)")
    ap.add_argument("--rrd", action="store_true", help="also write a rerun recording per size (with the frames)")
    ap.add_argument("-o", "--out", required=True, help="output folder")
    args = ap.parse_args()

    frames = read_frames(args.frames, stride=args.stride, max_frames=args.max_frames)
    if args.scene.endswith(".npz"):  # saved predictions: fused again with the frames, as reconstruct fuses them
        saved = read_predictions(args.scene)
        if saved.names != frames.names:
            raise SystemExit(f"{args.frames} (stride {args.stride}) does not hold the frames of {args.scene}")
        t = time.perf_counter()
        base = fuse(saved, ReconstructOptions(), frames=frames)
        print(json.dumps({"fuse_s": round(time.perf_counter() - t, 1), "tracks": len(base.tracks)}), flush=True)
    else:  # scene.json: no frame summaries, so the z-test decides visibility
        base = scene_json.read_scene_json(args.scene)
        if frames.names != base.names:
            raise SystemExit(f"{args.frames} (stride {args.stride}) does not hold the frames of {args.scene}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for size, visibility in ((s, v) for s in args.sizes for v in args.visibility):
        options = TextureOptions(max_size=size, visibility=visibility, views=args.views)
        t, cpu = time.perf_counter(), time.process_time()
        scene = texture(base, frames, options)
        seconds, cpu = time.perf_counter() - t, time.process_time() - cpu
        held = None
        if args.holdout:  # textured without every holdout-th frame, judged in those frames only (novel views)
            held = [i for i in range(base.num_frames) if i % args.holdout == 0]
            kept = dataclasses.replace(base, tracks=tuple(dataclasses.replace(tr, observations=tuple(
                o for o in tr.observations if o[0] % args.holdout)) for tr in base.tracks))
            novel = texture(kept, frames, options)
            novel = dataclasses.replace(novel, tracks=tuple(
                dataclasses.replace(tr, uv=nv.uv) for tr, nv in zip(scene.tracks, novel.tracks)))
        mask = None
        if frames.gt_plane_ids is not None:  # synthetic: judge the ground-truth plane pixels only
            mask = lambda i: np.asarray(frames.gt_plane_ids[i]) > 0  # noqa: E731
        error = rendered_error(scene, frames.images, mask=mask, scale=args.render_scale)
        flat = rendered_error(flat_colours(scene), frames.images, mask=mask, scale=args.render_scale)
        if held:
            novel_error = rendered_error(novel, frames.images, held, mask=mask, scale=args.render_scale)["mae"]
            novel_flat = rendered_error(flat_colours(novel), frames.images, held, mask=mask,
                                        scale=args.render_scale)["mae"]
        for fmt in args.formats:
            path = out / f"scene_{size}_{visibility}_{fmt}.glb"
            t = time.perf_counter()
            glb.write_glb(scene, path, extras=scene_json.scene_to_dict(scene, geometry=False), image_format=fmt)
            row = {"scene": args.scene, "size": size, "format": fmt, "texture_s": round(seconds, 2),
                   "texture_cpu_s": round(cpu, 2),
                   "glb_write_s": round(time.perf_counter() - t, 2), "glb_bytes": path.stat().st_size,
                   "planes": len(scene.tracks), "views": options.views, "render_mae": round(error["mae"], 2),
                   "flat_render_mae": round(flat["mae"], 2),
                   "render_coverage": round(error["coverage"], 3)}
            row.update({k: scene.report.texture[k] for k in ("planes", "atlas", "texels", "seen", "visibility",
                                                             "px_per_m_median", "fill", "scale", "frames")})
            row["textured_planes"] = row.pop("planes")
            if held:
                row |= {"holdout_render_mae": round(novel_error, 2), "holdout_flat_render_mae": round(novel_flat, 2),
                        "holdout_frames": len(held)}
            print(json.dumps(row), flush=True)
        if args.rrd:
            path = rerun_log.log_scene(scene, frames, out / f"scene_{size}_{visibility}.rrd")
            print(json.dumps({"rrd": str(path), "bytes": path.stat().st_size}), flush=True)


if __name__ == "__main__":
    main()
