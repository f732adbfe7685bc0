"""``gdgen view PATH``: a local web viewer (viser) of what the project computes.

PATH is one of

- a ``compare.py`` run directory (``results.json``): the ground truth and every method's
  predicted trajectories, read from the run's cache entries (checksums verified), side by side
  or overlaid, coloured by per-point error if asked, with each method's table row;
- a ``gdgen simulate`` output directory (``points.npy``): the simulated sequence;
- a fitted model (``gdgen fit`` output, ``.pt``): pick a region, set a force and gravity and
  simulate a what-if with the reduced solver, then play it or export it.

Stages, one module each: :mod:`gdgen.viewer.sources` (PATH -> :class:`~gdgen.viewer.sources.ViewData`,
NumPy only), :mod:`gdgen.viewer.poke` (the what-if simulation of a fitted model),
:mod:`gdgen.viewer.app` (the viser scene and controls), :mod:`gdgen.viewer.cli` (the subcommand).
viser is imported by :mod:`gdgen.viewer.app` only, so ``gdgen --help`` does not load it.
"""
