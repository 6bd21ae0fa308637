"""The names the synthetic-data options take (trajectory modes, room styles), importable without the engine:
the CLI's ``choices`` and the engine's checks read the same tuples.
"""

from __future__ import annotations

from typing import Literal, get_args

# trajectories.make_trajectory: adjacent overlap >= 70%, 10-50%, or a slow hand-held pan (about 1 cm per frame)
Mode = Literal["video", "sparse", "pan"]
MODES: tuple[str, ...] = get_args(Mode)

Style = Literal["auto", "procedural", "catalogue"]  # furnish.resolve_style: auto = catalogue when installed
STYLES: tuple[str, ...] = get_args(Style)
