#!/usr/bin/env python
"""Write the inputs of docs/own_data.md's worked example from the shipped observation
tests/data/double_pendulum.h5 (two hinged bars swinging down under gravity, 800 points):

    python scripts/make_track_example.py OUT_DIR [--seed 0]

OUT_DIR/pendulum_points.npz      the geometry: a point cloud, points (800,3) m and mass (800,) kg
OUT_DIR/pendulum_tracks.npz      every point tracked: tracks (50,800,3) m, fixed (800,) bool, dt
OUT_DIR/pendulum_tracker.npz     what a 3D point tracker gives: 300 of the points (index), each
                                 hidden in the frames where a seeded random occluder covers it
                                 (visibility (50,300), NaN there), fixed (300,)
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "tests" / "data" / "double_pendulum.h5"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out_dir", help="folder for the three files")
    ap.add_argument("--seed", type=int, default=0, help="seed of the tracked subset and the occluder (default 0)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from scenes.observation import read_observation

    scene = read_observation(SOURCE)
    out = Path(args.out_dir)
    os.makedirs(out, exist_ok=True)
    obs = scene.observed.points.astype(np.float32)  # (T,N,3) m
    np.savez(out / "pendulum_points.npz", points=scene.rest_points.astype(np.float32), mass=scene.mass)
    np.savez(out / "pendulum_tracks.npz", tracks=obs, fixed=scene.fixed, dt=scene.dt)

    rng = np.random.default_rng(args.seed)
    index = np.sort(rng.choice(scene.n_points, 300, replace=False))
    tracks = obs[:, index].copy()
    # an occluder: a sphere of radius 5 cm moving along the bars hides the points inside it
    T = len(tracks)
    centre = np.array([0.1, 0.0, 0.5]) + np.outer(np.linspace(0.0, 1.0, T), [0.35, 0.0, -0.15])
    visible = np.linalg.norm(tracks - centre[:, None, :], axis=2) > 0.05
    visible[0] = True  # the first frame sees everything (the rest state)
    tracks[~visible] = np.nan
    np.savez(out / "pendulum_tracker.npz", tracks=tracks, visibility=visible, index=index,
             fixed=scene.fixed[index])
    print(f"wrote {out}/pendulum_points.npz ({scene.n_points} points), pendulum_tracks.npz ({T} frames), "
          f"pendulum_tracker.npz ({len(index)} tracked points, {int((~visible).sum())} hidden point-frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
