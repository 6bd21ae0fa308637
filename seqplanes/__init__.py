"""seqplanes: planar 3D scenes from unposed RGB image sequences (PlaneRecTR++ pair model + sequence fusion).

    import seqplanes
    scene = seqplanes.reconstruct_folder("examples/room", "out/scene.glb")

The job API (:mod:`seqplanes.jobs`) is imported on first use, so ``import seqplanes`` stays free of torch and of
side effects.
"""

__version__ = "0.1.0"

_JOBS = ("ScenePaths", "evaluate_frames", "evaluate_pairs", "evaluate_scene", "fuse_predictions", "load_predictor",
         "public_pairs", "reconstruct_folder", "report", "synthetic_pairs", "write_all")


def __getattr__(name: str):
    if name in _JOBS:
        from seqplanes import jobs

        return getattr(jobs, name)
    raise AttributeError(f"module 'seqplanes' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_JOBS])
