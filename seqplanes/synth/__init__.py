"""The synthetic planar sequence engine: procedural rooms (scenes, materials), camera paths (trajectories),
ray-cast rendering with exact ground truth (render), sequence folders (writer) and torch datasets (dataset).
"""
