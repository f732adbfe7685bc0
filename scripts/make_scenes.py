#!/usr/bin/env python
"""Generate (or list) the built-in scenes into the cache ($GDGEN_CACHE, default
~/.cache/gdgen/scenes/).

    python scripts/make_scenes.py                # all scenes (cached ones are skipped)
    python scripts/make_scenes.py rope cabinet   # some scenes
    python scripts/make_scenes.py all --force    # regenerate everything
    python scripts/make_scenes.py --list
    python scripts/make_scenes.py --zoo          # the procedural scene zoo (scenes.zoo), into <cache>/zoo/
    python scripts/make_scenes.py --zoo --list   # zoo scene names, one a line
"""
from __future__ import annotations

import argparse
import sys
import time


def main(argv=None) -> int:
    from tqdm import tqdm

    from scenes.registry import SCENES, build_scene, cache_path
    from scenes.resolve import load_scene

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="scene names, or 'all' (default)")
    ap.add_argument("--force", action="store_true", help="regenerate even if cached")
    ap.add_argument("--list", action="store_true", help="list the registry and exit")
    ap.add_argument("--zoo", action="store_true", help="the procedural scene zoo instead of the registry "
                    "(names: zoo scene names, default all)")
    a = ap.parse_args(argv)
    if a.zoo:
        return _zoo(ap, a)
    if a.list:
        for name, spec in SCENES.items():
            state = "cached" if cache_path(name).exists() else "not generated"
            print(f"{name:24s} {spec.representation:9s} {spec.kind:12s} N={spec.n_points:5d} {state}: {spec.description}")
        return 0
    names = list(SCENES) if not a.names or a.names == ["all"] else a.names
    unknown = [n for n in names if n not in SCENES]
    if unknown:
        ap.error(f"unknown scene(s) {unknown}; known: {', '.join(SCENES)}")
    for name in tqdm(names, desc="scenes", unit="scene", disable=not sys.stderr.isatty()):
        t0 = time.time()
        if a.force or not cache_path(name).exists():
            build_scene(name, progress=sys.stderr.isatty())
        s = load_scene(name)
        T = {k: seg.n_frames for k, seg in s.segments().items()}
        tqdm.write(f"{name}: {cache_path(name)}  N={s.n_points}  T={T}  ({time.time() - t0:.1f} s)")
    return 0


def _zoo(ap, a) -> int:
    from tqdm import tqdm

    from scenes.zoo import build_zoo_scene, is_cached, load_zoo_scene, zoo_cache_path, zoo_scenes

    specs = zoo_scenes()
    if a.list:
        for z in specs:
            print(z.name)
        return 0
    known = {z.name: z for z in specs}
    unknown = [n for n in a.names if n not in known and n != "all"]
    if unknown:
        ap.error(f"unknown zoo scene(s) {unknown}; see --zoo --list")
    todo = specs if not a.names or a.names == ["all"] else [known[n] for n in a.names]
    for z in tqdm(todo, desc="zoo", unit="scene"):
        t0 = time.time()
        if a.force or not is_cached(z):
            build_zoo_scene(z)
        s = load_zoo_scene(z.name)
        T = {k: seg.n_frames for k, seg in s.segments().items()}
        tqdm.write(f"{z.name}: {z.family} {z.representation} N={s.n_points} T={T} {zoo_cache_path(z).name} "
                   f"({time.time() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
