"""The framework every method of the project is run through: the method interface
(:mod:`gdcore.methods`), the Taichi runtime (:mod:`gdcore.runtime`), the metric
(:mod:`gdcore.metrics`), atomic file output (:mod:`gdcore.io`), the comparison runner
(:mod:`gdcore.comparison`) and the Open3D snapshots (:mod:`gdcore.snapshots`).

``gdgen`` (the GDGen method) and ``baselines`` (the other methods) both depend on it; it names
them only as strings in the method registry."""
