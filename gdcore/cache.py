"""The comparison runner's cache entries: ``DIR/methods/<tag>/`` holds one method's result.

An entry is its files (``methods/<tag>/predictions.npz``, ``predictions/<tag>.h5``) and
``methods/<tag>/result.json``, the commit marker, written last. ``result.json`` records

- ``cache_key``: a hash of :func:`cache_inputs` (method, scene content, seed, preset, arch,
  config overrides and the code version of :mod:`gdcore.provenance`) and those inputs
  themselves (``cache_inputs``), so a miss can say what changed;
- ``files``: ``{path relative to DIR: {"sha256", "bytes"}}`` of every file of the entry,
  hashed from disk after it was written;
- ``record_sha256``: the hash of the record itself (everything but this field).

:func:`read_entry` trusts an entry only when ``result.json`` parses, its own hash matches,
every listed file reads back with its recorded size and hash, and the key is the one asked
for; otherwise it says, in one line, which file is wrong and why. Every file is written
through :func:`gdcore.io.atomic_path`, so an interrupted write leaves the previous file or
none, never half of one, and a file damaged later fails its checksum.

:meth:`Entry.lock` (``fcntl.flock`` on ``methods/<tag>/.lock``) serialises the runs that use
one entry: a second run waits, then finds the finished entry.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
from contextlib import contextmanager
from dataclasses import fields, is_dataclass
from pathlib import Path

import numpy as np

from gdcore.io import atomic_path, write_text_atomic
from gdcore.provenance import describe_code_change

try:
    import fcntl
except ImportError:  # not POSIX: entries are not locked
    fcntl = None

#: bump when the entry layout or the worker's scoring changes incompatibly
CACHE_VERSION = 2
RESULT = "result.json"
LOCK = ".lock"


# --------------------------------------------------------------------------- hashing
def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> tuple[str, int]:
    """(sha256 hex, size in bytes) of a file, read to the end."""
    h, n = hashlib.sha256(), 0
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
            n += len(b)
    return h.hexdigest(), n


def _json_default(o):
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def canonical_json(data) -> str:
    return json.dumps(data, sort_keys=True, default=_json_default)


def _hash_value(h, v) -> None:
    """Feed any scene value (arrays, dataclasses, containers, scalars) into ``h``."""
    if isinstance(v, np.ndarray):
        a = np.ascontiguousarray(v)
        h.update(f"nd{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    elif is_dataclass(v) and not isinstance(v, type):
        h.update(f"dc{type(v).__name__}".encode())
        for f in fields(v):
            if f.name == "source":  # where the scene was read from, not what it is
                continue
            h.update(f.name.encode())
            _hash_value(h, getattr(v, f.name))
    elif isinstance(v, dict):
        h.update(b"{")
        for k in sorted(v, key=str):
            h.update(str(k).encode())
            _hash_value(h, v[k])
        h.update(b"}")
    elif isinstance(v, (list, tuple)):
        h.update(f"[{len(v)}".encode())
        for x in v:
            _hash_value(h, x)
    else:
        h.update(f"{type(v).__name__}:{v!r}".encode())


def scene_digest(scene, scene_spec: str | None = None) -> dict:
    """What identifies a scene's content: its ``name``, ``fingerprint()`` (rest geometry, mass,
    fixed mask), ``content_sha256`` over every field (segments, forces, splats, mesh; not the
    path it came from) and, for a scene given as a file, ``file_sha256`` of that file."""
    h = hashlib.sha256()
    _hash_value(h, scene)
    file_sha = None
    if scene_spec is not None and os.path.isfile(scene_spec):
        file_sha = sha256_file(scene_spec)[0]
    return {"name": scene.name, "fingerprint": scene.fingerprint(), "content_sha256": h.hexdigest(),
            "file_sha256": file_sha}


def cache_inputs(method: str, scene: dict, *, seed: int, preset: str, arch: str, overrides: dict | None,
                 code: dict) -> dict:
    """Everything a cached result depends on. ``scene``: :func:`scene_digest`; ``code``:
    :meth:`gdcore.provenance.CodeVersion.as_dict`."""
    return {"cache_version": CACHE_VERSION, "method": method, "scene": scene, "seed": int(seed), "preset": preset,
            "arch": arch, "overrides": overrides or {}, "code": code}


def cache_key(inputs: dict) -> str:
    return hashlib.sha256(canonical_json(inputs).encode()).hexdigest()[:24]


def describe_mismatch(old: dict | None, new: dict) -> str:
    """Why an entry's recorded inputs are not the ones asked for, in one phrase."""
    if not isinstance(old, dict):
        return "it records no cache inputs"
    diffs = []
    if old.get("cache_version") != new.get("cache_version"):
        diffs.append(f"entry format {old.get('cache_version')} -> {new.get('cache_version')}")
    if old.get("code") != new.get("code"):
        diffs.append("computed by other code (" + describe_code_change(old.get("code") or {}, new["code"]) + ")")
    os_, ns = old.get("scene") or {}, new["scene"]
    if os_ != ns:
        what = [k for k in ("fingerprint", "content_sha256", "file_sha256", "name") if os_.get(k) != ns.get(k)]
        diffs.append("for another scene content (" + ", ".join(
            f"{k} {str(os_.get(k))[:12]} -> {str(ns.get(k))[:12]}" for k in what) + ")")
    for k in ("method", "seed", "preset", "arch", "overrides"):
        if old.get(k) != new.get(k):
            diffs.append(f"{k} {old.get(k)!r} -> {new.get(k)!r}")
    return "; ".join(diffs) or "its cache key differs"


# --------------------------------------------------------------------------- entries
class Entry:
    """One cache entry: ``root/methods/<name>/`` plus its prediction files under ``root``."""

    def __init__(self, root: str | os.PathLike, name: str):
        self.root = Path(root)
        self.name = name
        self.dir = self.root / "methods" / name
        self.result = self.dir / RESULT

    # relative paths of the files the worker writes
    @property
    def npz(self) -> str:
        return f"methods/{self.name}/predictions.npz"

    @property
    def h5(self) -> str:
        return f"predictions/{self.name}.h5"

    def rel(self, p: Path) -> str:
        return p.relative_to(self.root).as_posix()

    def path(self, rel: str) -> Path:
        p = (self.root / rel).resolve()
        if not p.is_relative_to(self.root.resolve()):
            raise ValueError(f"{self.rel(self.result)}: file {rel!r} lies outside {self.root}")
        return p

    # ---------------------------------------------------------------- write
    def file_records(self, rels: list[str]) -> dict:
        """{rel: {"sha256", "bytes"}} hashed from disk (what was actually written)."""
        out = {}
        for rel in rels:
            d, n = sha256_file(self.path(rel))
            out[rel] = {"sha256": d, "bytes": n}
        return out

    def commit(self, rec: dict) -> dict:
        """Write ``rec`` as the entry's ``result.json`` (atomically, with ``record_sha256``)."""
        rec = {k: v for k, v in rec.items() if k not in ("record_sha256", "cached", "cache_miss")}
        rec = json.loads(canonical_json(rec))  # exactly what reads back
        rec["record_sha256"] = hashlib.sha256(canonical_json(rec).encode()).hexdigest()
        write_text_atomic(self.result, json.dumps(rec, indent=2, sort_keys=True))
        return rec

    def clear(self) -> None:
        """Remove the entry (result.json first: without its marker no file is trusted) and
        temporary files an interrupted writer left in the entry folder. Call under the lock."""
        old_files: list[str] = []
        try:
            old = json.loads(self.result.read_text())
            old_files = list((old.get("files") or {}).keys()) if isinstance(old, dict) else []
        except (OSError, ValueError):
            pass
        for rel in [self.rel(self.result), *old_files, self.npz, self.h5]:
            try:
                self.path(rel).unlink()
            except (OSError, ValueError):
                pass
        if self.dir.is_dir():
            for p in self.dir.iterdir():
                if p.name.startswith(".tmp-"):
                    try:
                        p.unlink()
                    except OSError:
                        pass

    # ---------------------------------------------------------------- read
    def read(self, key: str | None = None, inputs: dict | None = None) -> tuple[dict | None, str | None]:
        """(record, None) if the entry is intact (and made for ``key``), else (None, why) with
        ``why`` one line naming the file; (None, None) if there is no entry at all."""
        where = self.rel(self.result)
        if not self.result.exists():
            return None, None
        try:
            rec = json.loads(self.result.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as e:
            return None, f"{where}: unreadable ({type(e).__name__}: {' '.join(str(e).split())})"
        if not isinstance(rec, dict) or "record_sha256" not in rec:
            return None, f"{where}: carries no checksum (not written by this runner's entry format)"
        body = {k: v for k, v in rec.items() if k != "record_sha256"}
        if hashlib.sha256(canonical_json(body).encode()).hexdigest() != rec["record_sha256"]:
            return None, f"{where}: content does not match its recorded sha256 (edited or corrupted)"
        if key is not None and rec.get("cache_key") != key:
            return None, f"{where}: " + (describe_mismatch(rec.get("cache_inputs"), inputs) if inputs
                                         else "its cache key differs")
        files = rec.get("files")
        if not isinstance(files, dict):
            return None, f"{where}: records no file list"
        for rel, want in files.items():
            try:
                p = self.path(rel)
                d, n = sha256_file(p)
            except FileNotFoundError:
                return None, f"{rel}: missing"
            except (OSError, ValueError) as e:
                return None, f"{rel}: unreadable ({type(e).__name__}: {e})"
            if n != want.get("bytes") or d != want.get("sha256"):
                size = f"{n} bytes, recorded {want.get('bytes')}" if n != want.get("bytes") else "same size"
                return None, f"{rel}: sha256 does not match the one recorded at write time ({size}: truncated or corrupted)"
        return rec, None

    def read_file(self, rel: str, rec: dict) -> bytes:
        """The bytes of one of ``rec``'s files, checked against its recorded sha256."""
        want = (rec.get("files") or {}).get(rel)
        if want is None:
            raise FileNotFoundError(f"{rel}: not a file of this entry")
        data = self.path(rel).read_bytes()
        if hashlib.sha256(data).hexdigest() != want.get("sha256"):
            raise ValueError(f"{rel}: changed since it was written (sha256 mismatch)")
        return data

    def load_predictions(self, rec: dict) -> dict[str, np.ndarray]:
        """The entry's ``predictions.npz`` as {segment: (T,N,3)}, verified."""
        with np.load(io.BytesIO(self.read_file(self.npz, rec))) as z:
            return {k: z[k] for k in z.files}

    # ---------------------------------------------------------------- lock
    @contextmanager
    def lock(self, on_wait=None):
        """Hold this entry's lock; yields the lock file descriptor (pass it to a worker
        process so the lock lasts as long as the worker, even if this process dies).
        ``on_wait()`` is called once if another process holds the lock."""
        self.dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.dir / LOCK, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    if on_wait is not None:
                        on_wait()
                    fcntl.flock(fd, fcntl.LOCK_EX)
            yield fd
        finally:
            os.close(fd)  # releases the lock (once every inheriting worker has exited too)


def write_npz_atomic(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` through :func:`gdcore.io.atomic_path`."""
    tmp, commit = atomic_path(path)
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        commit()
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
