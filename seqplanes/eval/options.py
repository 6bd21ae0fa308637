"""The names the evaluation options take, importable without torch: the CLI's ``choices`` and the scene-depth
protocol (``eval.scene_depth``) read the same tuples.
"""

from __future__ import annotations

from typing import Literal, get_args

# eval.scene_depth.align_trajectory: centres and orientations together (the default), orientations only, centres only
Alignment = Literal["views", "orientations", "centres"]
ALIGNMENTS: tuple[str, ...] = get_args(Alignment)
DEFAULT_ALIGNMENT: Alignment = "views"
