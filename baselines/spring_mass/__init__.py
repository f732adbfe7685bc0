"""Spring-mass baseline (Spring-Gaus) in Taichi: see :mod:`.spring_gaus` and :mod:`.solver`."""
from .spring_gaus import SpringGausConfig, SpringGausMethod

__all__ = ["SpringGausMethod", "SpringGausConfig"]
