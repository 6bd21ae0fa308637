"""benchmarks/bench_pair_matches.py: per adjacent pair, the SIFT matches that the ground-truth pose explains and the
essential-matrix pose error, on a sequence with exact ground truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_pair_matches_on_the_example_room(tmp_path):
    out = tmp_path / "pairs.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_pair_matches.py"),
                          str(ROOT / "examples" / "room"), "--stride", "3", "--json", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    rows = json.loads(out.read_text())["pairs"]
    assert [r["pair"] for r in rows] == [[0, 1], [1, 2], [2, 3]]
    for r in rows:
        # a textured video room: most matches are true, the essential matrix within half a degree of the truth
        assert r["keypoints"] >= r["matches"] >= r["true_matches"] > 50
        assert r["true_matches"] > 0.6 * r["matches"]
        assert r["rot_err_deg"] < 0.5 and r["gt_rot_deg"] > 0.5
    assert "pairs with fewer than 10 true matches: 0 of 3" in res.stdout
    # without ground-truth poses the script says so and fails
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("000000.png", "000001.png"):
        (bare / name).write_bytes((ROOT / "examples" / "room" / "rgb" / name).read_bytes())
    (tmp_path / "K.txt").write_text("500 0 320\n0 500 240\n0 0 1\n")
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_pair_matches.py"), str(bare),
                          "--intrinsics", str(tmp_path / "K.txt")], capture_output=True, text=True, timeout=600)
    assert res.returncode != 0 and "no ground-truth poses" in res.stderr
