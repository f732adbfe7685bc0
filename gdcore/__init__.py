"""The framework every method of the project is run through: the method interface
(:mod:`gdcore.methods`), the Taichi runtime (:mod:`gdcore.runtime`), the metric
(:mod:`gdcore.metrics`), atomic file output (:mod:`gdcore.io`), the comparison runner
(:mod:`gdcore.comparison`) and the Open3D snapshots (:mod:`gdcore.snapshots`).

``gdgen`` (the GDGen method) and ``baselines`` (the other methods) both depend on it; it names
them only as strings in the method registry."""

import os as _os

# Taichi prints a version banner on import unless told otherwise; the project's modules import
# taichi to define kernels, which must stay silent (the runtime starts in gdcore.runtime)
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
