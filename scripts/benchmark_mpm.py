"""MLS-MPM substeps per second: ours (baselines.mpm) vs Taichi's shipped ``mpm3d`` example.

Both run headless on the same arch, particle count, grid and dt, each in its own process
(``ti.init`` resets the runtime). Taichi's example is read from the installed wheel
(``taichi/examples/simulation/mpm3d.py``), its ``ti.init(arch=ti.gpu)`` line replaced by
the requested arch/precision, and its ``substep`` kernel timed; nothing of it is copied
into this repository. Note the example is a much simpler model (a J-based weakly
compressible fluid with one scalar per particle), while ours tracks the full deformation
gradient with fixed-corotated (polar decomposition) or Neo-Hookean stress, floor/box/fixed
boundary conditions and out-of-grid clamping; ours runs float64 (the project default),
so the example is timed in float64 too (and, for reference, float32 as shipped).

Usage: python scripts/benchmark_mpm.py [--grid 32] [--steps 200] [--arch cpu]
Prints one line per run and the ratio ours / mpm3d (target >= 1: no slower).
"""
import argparse
import json
import os
import subprocess
import sys

MPM3D_RUNNER = r"""
import json, os, sys, time
import taichi as ti
path = os.path.join(os.path.dirname(ti.__file__), "examples", "simulation", "mpm3d.py")
src = open(path).read()
n_grid = int(sys.argv[1]); steps = int(sys.argv[2]); arch = sys.argv[3]; fp = sys.argv[4]
src = src.replace("ti.init(arch=ti.gpu)", f"ti.init(arch=ti.{arch}, default_fp=ti.{fp}, log_level=ti.WARN)")
src = src.replace("dim, n_grid, steps, dt = 3, 32, 25, 4e-4", f"dim, n_grid, steps, dt = 3, {n_grid}, 25, 4e-4")
g = {"__name__": "mpm3d_bench"}
exec(compile(src, path, "exec"), g)
g["init"](); g["substep"](); ti.sync()
t = time.perf_counter()
for _ in range(steps):
    g["substep"]()
ti.sync()
el = time.perf_counter() - t
print(json.dumps({"name": f"taichi mpm3d ({fp})", "particles": g["n_particles"], "grid": n_grid, "steps_per_s": steps / el}))
"""

OURS_RUNNER = r"""
import json, sys, time
import numpy as np
n_grid = int(sys.argv[1]); steps = int(sys.argv[2]); arch = sys.argv[3]; model = sys.argv[4]
from gdcore.runtime import ensure_init
ti = ensure_init(arch)
from baselines.mpm.mls_mpm import MPMModel, MPMSolver, MPMControl
N = n_grid**3 // 4  # mpm3d's particle count
dx = 1.0 / n_grid
rng = np.random.default_rng(0)
x = rng.random((N, 3)) * 0.4 + 0.15  # mpm3d's initial block
vol = np.full(N, (dx * 0.5) ** 2)  # mpm3d's p_vol (sic), rho = 1
m = MPMModel(origin=np.zeros(3), dx=dx, shape=(n_grid,) * 3, x_rest=x, mass=vol.copy(), vol=vol,
             fixed=np.zeros(N, bool), floor_z=None, model=model, bound=3, grid_fixed=np.zeros((n_grid,) * 3, bool))
s = MPMSolver(m)
s.set_material(400.0, 0.2)
s.set_control(MPMControl(np.array([0.0, -9.8, 0.0])))
s.set_state(0, x)
dt = 4e-4
s.step(0, 1, None, dt); ti.sync()
slot = 1
t = time.perf_counter()
for _ in range(steps):
    s.step(slot, 1 - slot, None, dt)
    slot = 1 - slot
ti.sync()
el = time.perf_counter() - t
print(json.dumps({"name": f"ours ({model}, f64)", "particles": N, "grid": n_grid, "steps_per_s": steps / el}))
"""


def run(code, *args):
    env = dict(os.environ, ENABLE_TAICHI_HEADER_PRINT="0")
    out = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=32)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--arch", default="cpu")
    a = ap.parse_args(argv)
    res = [run(MPM3D_RUNNER, a.grid, a.steps, a.arch, "f64"), run(MPM3D_RUNNER, a.grid, a.steps, a.arch, "f32")]
    for model in ("fixed_corotated", "neo_hookean"):
        res.append(run(OURS_RUNNER, a.grid, a.steps, a.arch, model))
    ref = res[0]["steps_per_s"]
    for r in res:
        print(f"{r['name']:32s} N={r['particles']:7d} grid={r['grid']}^3  {r['steps_per_s']:9.1f} substeps/s"
              f"  ratio vs mpm3d(f64) {r['steps_per_s'] / ref:5.2f}")
    return res


if __name__ == "__main__":
    main()
