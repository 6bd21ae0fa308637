"""features.sift: COLMAP's log is kept to errors on the library path as on the CLI's (what reaches fd 2 of a fresh
process)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# SIFT on one textured frame and a match of it with itself, as the pipeline's keypoint verification does
_SIFT = """
import numpy as np
from seqplanes import colmap_runtime
from seqplanes.features import sift as keypoints
{before}
sift = keypoints.SiftMatcher()
image = (np.random.default_rng(0).random((96, 128)) * 255).astype(np.uint8)
kp = sift.extract(image)
print(len(sift.match(kp, kp)), flush=True)
"""


def _stderr_of(before: str = "") -> str:
    """What a fresh Python process running :data:`_SIFT` writes to its fd 2 (glog writes there directly)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", _SIFT.format(before=before)], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=120)
    assert proc.returncode == 0 and int(proc.stdout) > 0, proc.stderr
    return proc.stderr


@pytest.mark.parametrize("before", ["", "import pycolmap"], ids=["seqplanes-imports-pycolmap", "user-imported-it"])
def test_the_library_path_prints_no_colmap_info_lines(before):
    """Regression (issue 27): the library printed COLMAP's glog INFO lines ("Creating SIFT CPU feature extractor")
    on stderr, which only the CLI silenced."""
    assert "Creating SIFT" not in _stderr_of(before)


def test_all_colmap_lines_when_asked():
    """``set_colmap_log("all")`` (the CLI's ``--verbose``) shows them: the check above can see them."""
    assert "Creating SIFT CPU feature extractor" in _stderr_of("colmap_runtime.set_colmap_log('all')")


def test_unknown_level_is_refused():
    from seqplanes.colmap_runtime import set_colmap_log

    with pytest.raises(ValueError, match="not one of all, errors, none"):
        set_colmap_log("info")
