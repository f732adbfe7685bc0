"""The package layering: the project's import graph is acyclic and every import goes in an
allowed direction.

Every module of gdcore, scenes, gdgen and baselines is parsed with ``ast``; module-level and
function-local imports both count (a function-local import is still a dependency). Layers,
bottom up (``LAYERS``; a module belongs to the first group whose prefix matches it):

- ``gdcore-base``: gdcore's shared helpers (methods, runtime, metrics, io, geometry,
  materials, stability, ...: every gdcore module not named below); they import nothing of the
  project.
- ``scenes``: the data layer; imports gdcore-base only.
- ``gdgen``: the GDGen method; imports scenes and gdcore-base, never baselines; the one
  runner-layer module it may use is gdcore.snapshots (``gdgen simulate`` renders its output
  with the same Open3D snapshots as the comparison; snapshots knows no method).
- ``baselines``: imports scenes, gdcore-base, and gdgen.sim / gdgen.fit (Simplicits reuses
  them) plus the modules those need.
- ``gdcore-runner``: gdcore.comparison, gdcore.snapshots, gdcore.report, gdcore.suite,
  gdcore.jobs, gdcore.scheduler and gdcore.ray_executor; import scenes, gdcore-base and each other only
  (methods are found by string in the registry).
- ``viewer``: gdgen.viewer, the browser viewer (``gdgen view``): it reads run directories
  (gdcore-runner), simulate outputs and fitted models (gdgen); no layer imports it (the
  ``gdgen`` command finds its subcommand by name).
- ``gdcore-tools``: gdcore.stability, the stability sweep over every solver: it may import
  any layer, and no layer imports it (only scripts/stress.py and the tests do).

Importing a module and starting Taichi are different things: the last test imports every
package in a fresh interpreter and checks Taichi is not initialised and nothing was printed.
"""
from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("gdcore", "scenes", "gdgen", "baselines")

#: (layer, module prefixes); first match wins, so the specific gdcore modules come first
LAYERS = [
    ("gdcore-runner", ("gdcore.comparison", "gdcore.snapshots", "gdcore.report", "gdcore.suite",
                       "gdcore.jobs", "gdcore.scheduler", "gdcore.ray_executor")),
    ("gdcore-tools", ("gdcore.stability",)),
    ("viewer", ("gdgen.viewer",)),
    ("gdcore-base", ("gdcore",)),
    ("scenes", ("scenes",)),
    ("gdgen", ("gdgen",)),
    ("baselines", ("baselines",)),
]

#: layer -> (layers it may import, extra module prefixes it may import)
ALLOWED = {
    "gdcore-base": ((), ()),
    "scenes": (("gdcore-base",), ()),
    "gdgen": (("scenes", "gdcore-base"), ("gdcore.snapshots",)),
    "baselines": (("scenes", "gdcore-base"), ("gdgen.sim", "gdgen.fit", "gdgen.method", "gdgen.reduced_model")),
    "gdcore-runner": (("scenes", "gdcore-base"), ()),
    "gdcore-tools": (("scenes", "gdcore-base", "gdgen", "baselines"), ()),
    "viewer": (("scenes", "gdcore-base", "gdcore-runner", "gdgen"), ()),
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            mods[_module_name(p)] = p
    return mods


def _resolve(name: str, mods: dict[str, Path]) -> str | None:
    """The project module ``name`` refers to (itself or its nearest enclosing module)."""
    while name:
        if name in mods:
            return name
        name = name.rpartition(".")[0]
    return None


def imports_of(module: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """Project modules imported anywhere in ``path`` (module level, functions, classes)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base if is_pkg else base[:-1]
                base = base[:len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            # "from pkg import submodule" depends on pkg.submodule, "from mod import name" on mod
            names = [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in mods else prefix for a in node.names]
        else:
            continue
        for n in names:
            r = _resolve(n, mods)
            if r is not None and r != module:
                out.add(r)
    return out


def import_graph() -> dict[str, set[str]]:
    mods = project_modules()
    graph = {m: imports_of(m, p, mods) for m, p in mods.items()}
    # a submodule's import runs its packages' __init__ first: those are not edges of the module
    # itself (a package importing its own submodule is the usual shape, not a cycle)
    for m, deps in graph.items():
        graph[m] = {d for d in deps if not m.startswith(d + ".")}
    return graph


def layer_of(module: str) -> str:
    for layer, prefixes in LAYERS:
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return layer
    raise AssertionError(f"{module}: no layer in LAYERS")


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, on, stack, sccs = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sccs


def forbidden_edges(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for m, deps in sorted(graph.items()):
        lm = layer_of(m)
        layers, extra = ALLOWED[lm]
        for d in sorted(deps):
            ld = layer_of(d)
            if ld == lm or ld in layers or any(d == e or d.startswith(e + ".") for e in extra):
                continue
            bad.append(f"{m} ({lm}) imports {d} ({ld})")
    return bad


def test_graph_is_parsed():
    """The graph sees the project's real edges (a parser that finds nothing passes trivially)."""
    g = import_graph()
    assert "scenes.resolve" in g and "scenes.registry" in g["scenes.resolve"]
    assert "gdcore.methods" in g["gdcore.comparison"]
    assert "gdgen.fit.train" in g["baselines.simplicits"] or "gdgen.method" in g["baselines.simplicits"]


def test_no_import_cycles():
    cycles = find_cycles(import_graph())
    assert not cycles, "import cycles among project modules:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_import_directions():
    bad = forbidden_edges(import_graph())
    assert not bad, "forbidden import directions:\n" + "\n".join(bad)


def test_checker_catches_a_cycle_and_a_wrong_direction():
    """The two checks on a synthetic graph: they fail where they must."""
    g = {"scenes.a": {"scenes.b"}, "scenes.b": {"scenes.a"}, "gdcore.io": {"scenes.a"},
         "gdgen.x": {"baselines.y"}, "baselines.y": {"gdgen.sim.k"}, "gdgen.sim.k": set()}
    assert find_cycles(g) == [["scenes.a", "scenes.b"]]
    assert forbidden_edges(g) == ["gdcore.io (gdcore-base) imports scenes.a (scenes)",
                                  "gdgen.x (gdgen) imports baselines.y (baselines)"]


def test_importing_the_packages_does_not_start_taichi():
    """Taichi starts when a solver is built (gdcore.runtime.ensure_init), never on import."""
    mods = ["gdgen", "gdgen.cli", "gdgen.sim", "gdgen.sim.reduced_solver", "gdgen.sim.calibrate", "gdgen.method",
            "gdcore.comparison", "baselines.mpm.diffmpm", "baselines.mpm.physgaussian", "baselines.spring_mass",
            "baselines.simplicits", "scenes.resolve"]
    code = ("import importlib, sys\n"
            f"for m in {mods!r}: importlib.import_module(m)\n"
            "import taichi.lang.impl as impl\n"
            "print('initialised' if impl.get_runtime().prog is not None else 'not initialised')\n")
    env = {k: v for k, v in os.environ.items() if k != "ENABLE_TAICHI_HEADER_PRINT"}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "not initialised", r.stdout
    assert "[Taichi]" not in r.stdout + r.stderr
