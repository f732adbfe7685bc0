"""The other methods of the comparison: MPM (PhysGaussian, DiffMPM), Spring-Gaus, Simplicits."""
import os as _os

_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # kernel modules import taichi silently
