"""The names and defaults the evaluation options take, importable without torch: the CLI's ``choices`` and the
scene-depth protocol (``eval.scene_depth``) read the same tuples, the CLI and ``jobs`` the same thresholds.
"""

from __future__ import annotations

from typing import Literal, get_args

# eval.scene_depth.align_trajectory: centres and orientations together (the default), orientations only, centres only
Alignment = Literal["views", "orientations", "centres"]
ALIGNMENTS: tuple[str, ...] = get_args(Alignment)
DEFAULT_ALIGNMENT: Alignment = "views"

# The correspondence threshold theta of the pair inference (``predictors.network.NetworkPredictor.theta``) each public
# split is evaluated at, the paper's: Matterport3D 0.08, ScanNetv2 0.17; every other input (synthetic pairs, sequence
# folders, ScanNetv1's single views, the scene protocol) the ScanNetv2 value, NetworkPredictor's default.
THETA_BY_DATASET: dict[str, float] = {"scannetv2": 0.17, "mp3d": 0.08}
DEFAULT_THETA = 0.17


def theta_for(dataset: str | None) -> float:
    """The evaluation's default theta for the public split ``dataset`` (None: not a public split)."""
    return THETA_BY_DATASET.get(dataset, DEFAULT_THETA) if dataset is not None else DEFAULT_THETA
