import os

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")
os.environ.setdefault("MPLBACKEND", "Agg")
