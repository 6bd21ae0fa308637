"""Sequence fusion: pair predictions -> camera poses, plane tracks and per-track world planes with extents.

In the order ``pipeline.fuse`` runs them: ``summary`` (each frame's planes as outlines and colours, made while
predicting), ``refine`` (per-pair plane-based pose refinement), ``scale`` (one scale along the chain), ``poses``
(chaining), ``bundle`` with ``ceres`` (keypoint bundle adjustment, frame planes brought to its points), ``multiview``
(planes decided by the pixels; ``photometric``), ``point_planes`` (opt-in refits from points), ``tracks`` (union-find
over matches), ``merge`` (robust track planes, re-association), ``confirm`` and ``visibility``
(planes left out), ``extents`` (outlines and meshes), ``texture``.
"""
