"""Sequence fusion: pair predictions -> camera poses, plane tracks and per-track world planes with extents.

``poses`` (chaining), ``tracks`` (union-find over matches), ``merge`` (robust track planes, re-association,
outlines and meshes), ``refine`` (per-pair plane-based pose refinement), ``adjust`` (global least squares).
"""
