"""CPU time to build furnished rooms in a new process, with the model cache cold and then warm.

Run: ``.venv/bin/python benchmarks/bench_room_build.py [--assets DIR] [--rooms 5,6,7]`` (``DIR``: a catalogue
folder, e.g. one unpacked with ``make assets ASSETS_PACKAGES="sweethome3d sweethome3d-furniture"``). Each
measurement is its own process (as every training producer or ``synth`` run is), pointed at a fresh model cache
(``SEQPLANES_MODEL_CACHE``, ``synth/assets.py``) that the first fills and the second reads; prints CPU seconds per
room and the cache's size.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _child(assets: str | None, rooms: list[int]) -> None:
    from seqplanes.synth.furnish import build_room, resolve_style

    style, catalog = resolve_style("catalogue", assets)
    t = time.process_time()
    for seed in rooms:
        build_room(seed, style, catalog)
    print(json.dumps({"cpu_s_per_room": (time.process_time() - t) / len(rooms)}))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--assets", metavar="DIR", help="catalogue folder (default: the installed one)")
    p.add_argument("--rooms", default="5,6,7", help="room seeds (default 5,6,7)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    rooms = [int(s) for s in args.rooms.split(",")]
    if args.child:
        return _child(args.assets, rooms)
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, SEQPLANES_MODEL_CACHE=cache, OMP_NUM_THREADS="1")
        cmd = [sys.executable, __file__, "--child", "--rooms", args.rooms] + (["--assets", args.assets]
                                                                              if args.assets else [])
        for label in ("cold cache", "warm cache"):
            out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            files = list(Path(cache).glob("*.json"))  # one index (+ its .npz) per model
            size = sum(f.stat().st_size for f in Path(cache).iterdir()) / 2**20
            print(f"{label}: {r['cpu_s_per_room']:.2f} CPU s per room ({len(rooms)} rooms; cache {len(files)} "
                  f"models, {size:.0f} MB)", flush=True)


if __name__ == "__main__":
    main()
