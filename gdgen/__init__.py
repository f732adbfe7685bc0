"""GDGen: scannable physical world models (fitting in :mod:`gdgen.fit`, simulation in
:mod:`gdgen.sim`, the method for the comparison runner in :mod:`gdgen.method`, the
``gdgen`` command line in :mod:`gdgen.cli`)."""
import os as _os

_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # kernel modules import taichi silently
