"""``gdgen view PATH [--port P] [--host H]``: open the viewer (:mod:`gdgen.viewer`) on a
``compare.py`` run directory, a ``gdgen simulate`` output directory or a fitted model, and
serve it until Ctrl-C. viser is imported when the command runs, not when ``gdgen`` starts."""
from __future__ import annotations


def run(args) -> int:
    import importlib.util

    if importlib.util.find_spec("viser") is None:
        raise ValueError("gdgen view: needs the 'viser' package: pip install -e '.[viewer]'")
    from gdgen.viewer.app import build

    v = build(args.path, host=args.host, port=args.port, scene=args.scene, preset=args.preset,
              stiffness_scale=args.stiffness_scale, export_dir=args.export_dir)
    print(f"gdgen view: {v.data.title} at {v.url} (Ctrl-C to stop)", flush=True)
    try:
        _wait_forever()
    finally:
        v.stop()
    return 0


def _wait_forever() -> None:
    import time

    while True:
        time.sleep(3600)


def register(subparsers) -> None:
    p = subparsers.add_parser("view", help="browser viewer: compare methods, play a simulation, poke a fitted model")
    p.add_argument("path", help="a compare.py run directory, a gdgen simulate output directory, or a model .pt")
    p.add_argument("--port", type=int, default=8080, help="HTTP port (default 8080)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--scene", help="model only: the scene it was fitted to (default: the model's scene name)")
    p.add_argument("--stiffness-scale", type=float,
                   help="model only: skip the calibration on the observed window, use this stiffness scale")
    p.add_argument("--preset", default="default", choices=["default", "quick"], help="model only: solver preset")
    p.add_argument("--export-dir", help="where 'export what you see' writes (default <PATH stem>_export)")
    p.set_defaults(func=run)
