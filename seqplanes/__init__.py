"""seqplanes: planar 3D scenes from unposed RGB image sequences (PlaneRecTR++ pair model + sequence fusion)."""

__version__ = "0.1.0"
