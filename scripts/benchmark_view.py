#!/usr/bin/env python
"""What-if latency of ``gdgen view MODEL``: seconds per 60-frame poke of a fitted model.

Model: a 0.3 x 0.1 x 0.1 m box mesh sampled with ``--points`` points (default 2000), clamped at
its -x end, geometry-only GDGen eigenmodes (``gdgen fit --no-trajectory``, ``--fit-preset``),
simulated with the ``--preset`` solver at stiffness scale 1 (no observation to calibrate on).
Each what-if is :meth:`gdgen.viewer.poke.Poke.simulate`, the call behind the page's simulate
button: 60 frames from rest under gravity plus 0.5 N on the points within 3 cm of the free end,
mesh vertices included; the first rollout of the process (Taichi compilation) is timed apart.

    python scripts/benchmark_view.py                  # 2000 points
    python scripts/benchmark_view.py --points 500 --repeat 5
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=2000)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--preset", default="default", choices=["default", "quick"], help="solver preset")
    p.add_argument("--fit-preset", default="quick", choices=["default", "quick"])
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)

    import trimesh

    from gdgen.fit import fit_eigenmodes_geometry_only, save_model
    from gdgen.sim.prepare import prepare_simulation
    from gdgen.viewer.poke import Poke
    from scenes.loaders import load_geometry
    from scenes.observation import write_observation

    d = tempfile.mkdtemp(prefix="benchmark_view_")
    box = trimesh.creation.box(extents=(0.3, 0.1, 0.1))
    box = box.subdivide().subdivide()
    obj = os.path.join(d, "box.obj")
    box.export(obj)
    sc = load_geometry(obj, n_samples=a.points, seed=a.seed)
    x = sc.rest_points
    sc = dataclasses.replace(sc, fixed=x[:, 0] < x[:, 0].min() + 0.02)
    h5 = os.path.join(d, "box.h5")
    write_observation(h5, sc)
    t = time.perf_counter()
    res = fit_eigenmodes_geometry_only(sc, {"preset": a.fit_preset}, seed=a.seed, progress=False)
    fit_s = time.perf_counter() - t
    model = os.path.join(d, "box.pt")
    save_model(model, res, sc)
    sim = prepare_simulation(model, h5, preset=a.preset, stiffness_scale=1.0, log=lambda *_: None)
    poke = Poke(sim)
    tip = int(np.argmax(poke.rest[:, 0]))
    mask = poke.region(tip, 0.03)
    g = np.array([0.0, 0.0, -9.81])
    t = time.perf_counter()
    poke.simulate(mask, (0.0, 0.0, 0.5), g, 2)
    first = time.perf_counter() - t
    times, iters, div = [], [], []
    for _ in range(a.repeat):
        r = poke.simulate(mask, (0.0, 0.0, 0.5), g, a.frames)
        times.append(r.seconds)
        iters.append(r.newton.get("newton_iter_mean", float("nan")))
        div.append(r.diverged)
    print(f"N = {sc.n_points} points, J = {res.n_handles - 1} handles, mesh V = {len(sc.mesh.vertices)}, "
          f"{int(mask.sum())} pushed; fit {fit_s:.1f} s; first rollout (compile) {first:.1f} s")
    print(f"what-if {a.frames} frames ({a.preset} solver): median {np.median(times):.2f} s "
          f"(min {min(times):.2f}, max {max(times):.2f}) over {a.repeat}; Newton iterations/step "
          f"{np.mean(iters):.2f}; diverged: {[x for x in div if x] or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
