"""Which code produced a result, and where: the package version, a hash of a method's source
files, the git commit and the machine.

A method's source files are found from its module, not from a hand list:

- its *package*: every ``.py`` file under the package that holds the method's module
  (``gdgen.method`` -> all of ``gdgen/``; ``baselines.mpm.physgaussian`` -> ``baselines/mpm/``;
  a top-level module -> that file), so a file added to the package is covered;
- the project-internal modules those files import, transitively (``import a.b`` and
  ``from a import b`` anywhere in a file, function-local imports included, relative imports
  resolved), each with the ``__init__.py`` of its parent packages;
- the scoring modules every row goes through (:data:`SCORING_MODULES`) and their imports.

A module is project-internal when the first ``sys.path`` entry that holds it is not the
standard library or an installed-packages directory. Imports built at run time
(``importlib.import_module(name)``) are not seen.
"""
from __future__ import annotations

import ast
import hashlib
import os
import platform
import shlex
import subprocess
import sys
import sysconfig
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from gdcore.methods import method_spec

#: the project root (the directory holding the ``gdcore`` package)
PROJECT_ROOT = Path(__file__).resolve().parent.parent

#: modules every result is scored through (``gdcore.comparison``'s worker calls them)
SCORING_MODULES = ("gdcore.metrics", "gdcore.methods")


# --------------------------------------------------------------------------- version
def package_version() -> str:
    """The project's version: ``pyproject.toml`` of a source checkout, else the installed
    distribution's metadata, else ``"unknown"``."""
    pp = PROJECT_ROOT / "pyproject.toml"
    if pp.is_file():
        import tomllib

        try:
            v = tomllib.loads(pp.read_text()).get("project", {}).get("version")
            if v:
                return str(v)
        except (OSError, tomllib.TOMLDecodeError):
            pass
    from importlib import metadata

    try:
        return metadata.version("gdgen")
    except metadata.PackageNotFoundError:
        return "unknown"


# --------------------------------------------------------------------------- source files
def _external_dirs() -> list[Path]:
    dirs = {sys.prefix, sys.base_prefix, sys.exec_prefix}
    for k in ("stdlib", "platstdlib", "purelib", "platlib"):
        p = sysconfig.get_paths().get(k)
        if p:
            dirs.add(p)
    return [Path(d).resolve() for d in dirs]


def _is_external(path: Path, external: list[Path]) -> bool:
    if "site-packages" in path.parts or "dist-packages" in path.parts:
        return True
    if path.is_relative_to(PROJECT_ROOT):
        return False
    return any(path.is_relative_to(d) for d in external)


class _Resolver:
    """Module name -> source file, found the way ``import`` finds it (``PathFinder`` along
    ``sys.path``, then the parent package's ``__path__``) without importing anything."""

    def __init__(self, search_path: list[str] | None = None):
        self.external = _external_dirs()
        self.search_path = search_path
        self._cache: dict[tuple[str, bool], tuple[Path | None, bool]] = {}

    def find(self, name: str, external_ok: bool = False) -> tuple[Path | None, bool]:
        """(file, or directory of a namespace package; is_package) of a project-internal module,
        (None, False) if the module is external (unless ``external_ok``), built in or not found."""
        key = (name, external_ok)
        if key not in self._cache:
            self._cache[key] = self._find(name, external_ok)
        return self._cache[key]

    def _find(self, name: str, external_ok: bool) -> tuple[Path | None, bool]:
        parts = name.split(".")
        if not all(parts) or parts[0] in sys.builtin_module_names:
            return None, False
        path = list(self.search_path if self.search_path is not None else sys.path)
        hit = None
        for i, part in enumerate(parts):
            r = _find_in(part, path)
            if r is None and i == 0 and self.search_path is None:
                r = _find_by_meta_path(part)  # e.g. an editable install's finder (no sys.path entry)
            if r is None:
                return None, False
            hit, path = (r[0], r[1]), r[2]
            if i < len(parts) - 1 and not r[1]:
                return None, False  # a module has no submodules
        p = hit[0].resolve()
        if p.is_file() and p.suffix != ".py":
            return None, False  # an extension module or bytecode: not source
        if not external_ok and _is_external(p, self.external):
            return None, False
        return p, hit[1]


def _find_by_meta_path(top: str):
    """A top-level module found by ``sys.meta_path`` finders other than the path search (the
    finder of a ``pip install -e`` checkout, when the script's directory, not the checkout, is
    on ``sys.path``): (file, is_package, search locations) or None. Does not import it."""
    import importlib.util

    try:
        spec = importlib.util.find_spec(top)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or not spec.has_location:
        return None
    locations = list(spec.submodule_search_locations or [])
    return Path(spec.origin), bool(locations), locations


def _find_in(part: str, path: list[str]):
    """How ``import`` finds ``part`` along ``path``: the first regular package
    (``part/__init__.py``) or module file wins; else the directories named ``part`` form a
    namespace package. Returns (file or first directory, is_package, namespace portions) or None."""
    from importlib.machinery import all_suffixes

    portions = []
    for d in path:
        base = Path(d or os.getcwd()) / part
        init = base / "__init__.py"
        if init.is_file():
            return init, True, [str(base)]
        for suf in all_suffixes():
            f = base.with_name(part + suf)
            if f.is_file():
                return f, False, []
        if base.is_dir():
            portions.append(str(base))
    return (Path(portions[0]), True, portions) if portions else None


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, module: str, is_package: bool) -> set[str]:
    """Absolute names of every module ``path`` imports (candidates: a ``from a import b``
    yields both ``a`` and ``a.b``)."""
    try:
        tree = ast.parse(path.read_text(), filename=str(path))
    except (OSError, SyntaxError, ValueError):
        return set()
    pkg = module if is_package else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = pkg.split(".") if pkg else []
                base_parts = base_parts[:len(base_parts) - (node.level - 1)] if node.level > 1 else base_parts
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if base:
                out.add(base)
            out.update(f"{base}.{a.name}" if base else a.name for a in node.names if a.name != "*")
    return out


def _with_parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def source_files(module: str, *, search_path: list[str] | None = None,
                 extra_roots: tuple[str, ...] = SCORING_MODULES) -> list[Path]:
    """The source files a method module's results depend on (see the module docstring),
    sorted. An installed (not project-internal) method module is covered with its own
    package; only its project-internal imports are followed. Raises ``ModuleNotFoundError``
    if ``module`` is not a source file on ``sys.path``."""
    res = _Resolver(search_path)
    path, is_pkg = res.find(module, external_ok=True)
    if path is None:
        raise ModuleNotFoundError(f"method module '{module}' is not a source file on the Python path")
    files: set[Path] = set()
    todo: list[tuple[Path, str, bool]] = []

    def add_file(p: Path, name: str, pkg: bool):
        if p.is_file() and p.suffix == ".py" and p not in files:
            files.add(p)
            todo.append((p, name, pkg))

    def add_module(name: str):
        for n in _with_parents(name):
            p, pkg = res.find(n)
            if p is not None:
                add_file(p, n, pkg)

    # the method's package: every .py under it
    pkg_name = module if is_pkg else module.rpartition(".")[0]
    if pkg_name:
        pkg_path, _ = res.find(pkg_name, external_ok=True)
        pkg_dir = pkg_path.parent if pkg_path.is_file() else pkg_path
        root = pkg_dir
        for _ in pkg_name.split("."):
            root = root.parent
        for p in sorted(pkg_dir.rglob("*.py")):
            if "__pycache__" in p.parts or any(s.startswith(".") for s in p.relative_to(pkg_dir).parts):
                continue
            add_file(p.resolve(), _module_name(p, root), p.name == "__init__.py")
    add_file(path, module, is_pkg)
    for m in _with_parents(module)[:-1]:
        p, pkg = res.find(m, external_ok=True)
        if p is not None:
            add_file(p, m, pkg)
    for m in extra_roots:
        add_module(m)
    while todo:
        p, name, pkg = todo.pop()
        for imp in _imports(p, name, pkg):
            add_module(imp)
    return sorted(files)


def _display(p: Path) -> str:
    return str(p.relative_to(PROJECT_ROOT)) if p.is_relative_to(PROJECT_ROOT) else str(p)


@dataclass(frozen=True)
class CodeVersion:
    """The code behind one method's results: ``version`` (package), ``source_sha256`` (over
    every source file's path and content) and ``files`` {path: sha256[:16]}."""

    version: str
    source_sha256: str
    files: dict

    @property
    def label(self) -> str:
        """e.g. ``0.1.0+3f2a9c1d7e4b`` (version + the first 12 hex of the source hash)."""
        return f"{self.version}+{self.source_sha256[:12]}"

    def as_dict(self) -> dict:
        return {"version": self.version, "source_sha256": self.source_sha256, "files": dict(self.files)}


def method_module(method: str) -> str:
    """The module a method is defined in: a registry name or ``package.module:Factory``."""
    return method_spec(method)[0]


def code_version(method: str, *, search_path: list[str] | None = None) -> CodeVersion:
    """Package version plus the hash of ``method``'s source files (:func:`source_files`)."""
    files = source_files(method_module(method), search_path=search_path)
    h = hashlib.sha256()
    per_file = {}
    for p in files:
        data = p.read_bytes()
        name = _display(p)
        d = hashlib.sha256(data).hexdigest()
        per_file[name] = d[:16]
        h.update(name.encode() + b"\0" + d.encode() + b"\n")
    return CodeVersion(package_version(), h.hexdigest(), per_file)


def describe_code_change(old: dict, new: dict) -> str:
    """One phrase saying how two :meth:`CodeVersion.as_dict` differ."""
    parts = []
    if old.get("version") != new.get("version"):
        parts.append(f"version {old.get('version')} -> {new.get('version')}")
    of, nf = old.get("files") or {}, new.get("files") or {}
    changed = sorted(k for k in of.keys() & nf.keys() if of[k] != nf[k])
    added, removed = sorted(nf.keys() - of.keys()), sorted(of.keys() - nf.keys())
    for label, names in (("changed", changed), ("added", added), ("removed", removed)):
        if names:
            shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
            parts.append(f"{label}: {shown}")
    if not parts and old.get("source_sha256") != new.get("source_sha256"):
        parts.append(f"source hash {str(old.get('source_sha256'))[:12]} -> {str(new.get('source_sha256'))[:12]}")
    return "; ".join(parts) or "no difference"


# --------------------------------------------------------------------------- run provenance
def _git(*args: str) -> str | None:
    try:
        r = subprocess.run(["git", *args], capture_output=True, text=True, cwd=PROJECT_ROOT, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout if r.returncode == 0 else None


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return " ".join(line.split(":", 1)[1].split())
    except OSError:
        pass
    return platform.processor() or "unknown cpu"


def machine_line() -> str:
    """``"<arch>, <n> cores, <cpu model>"``, e.g. ``x86_64, 2 cores, AMD EPYC 7B13``."""
    return f"{platform.machine() or 'unknown'}, {os.cpu_count() or '?'} cores, {cpu_model()}"


def run_provenance(command: list[str] | str | None = None) -> dict:
    """``{"command", "commit", "dirty", "version", "date", "machine"}`` of this run: the command
    line, the short git commit (None outside a git checkout), whether tracked files differ
    from it (None when unknown), the package version, the UTC start time (ISO 8601) and
    :func:`machine_line`."""
    if command is None:
        command = sys.argv
    if not isinstance(command, str):
        command = shlex.join(str(c) for c in command)
    commit = _git("rev-parse", "--short", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"command": command, "commit": (commit.strip() or None) if commit else None,
            "dirty": (bool(status.strip()) if status is not None else None),
            "version": package_version(),
            "date": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "machine": machine_line()}
