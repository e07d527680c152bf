"""The project files each ``make`` stage runs, from the static import graph.

``python pipeline/_deps.py NAME=module [NAME=module ...]`` prints one Make
assignment per stage, ``DEPS_NAME := file file ...``: the ``.py`` files of the
project's own packages (the top-level folders holding an ``__init__.py``:
``pipeline``, ``ranking``, ``annotation_ui``, ``navigation``, ...) that
``module`` imports, directly or through other project modules, at top level or
inside functions (a stage's CLI module, ``pipeline/cli/<stage>.py``, imports its
implementation inside ``run``, and that import counts), plus every package
``__init__.py`` on the way, plus the non-Python files beside a module that its
source names in a string literal (``annotation_ui/db.py`` names the
``"migrations"`` folder). Third-party and standard-library imports are left
out. It is a script on purpose: stdlib only and run by path, so it imports no
package (no numpy, no torch) and works before the virtualenv exists.

The Makefile caches the output in ``data/.make/deps.mk`` and regenerates it
when any project ``.py`` file changes, so an edit reruns exactly the stages
whose code it touches.
"""

from __future__ import annotations

import ast
import functools
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@functools.cache
def local_packages(root: Path = ROOT) -> frozenset[str]:
    return frozenset(p.name for p in root.iterdir() if p.is_dir() and (p / "__init__.py").is_file())


@functools.cache
def module_file(name: str, root: Path = ROOT) -> Path | None:
    base = root.joinpath(*name.split("."))
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def _with_parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


@functools.cache
def imported_modules(name: str, path: Path, packages: frozenset[str], root: Path = ROOT) -> frozenset[str]:
    """Project modules (and their parent packages) that the module ``name`` at ``path`` imports."""
    try:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    except SyntaxError as e:  # the stage will fail on it anyway; Make must still work (make help, make test)
        print(f"pipeline/_deps.py: {path.relative_to(root)}:{e.lineno}: {e.msg}; its imports are not followed",
              file=sys.stderr)
        return frozenset()
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()

    def add(mod: str) -> None:
        if mod.split(".")[0] in packages:
            out.update(m for m in _with_parents(mod) if module_file(m, root))

    for node in _statements(tree.body):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = name if is_pkg else name.rpartition(".")[0]
                for _ in range(node.level - 1):
                    pkg = pkg.rpartition(".")[0]
                base = f"{pkg}.{node.module}" if node.module else pkg
            else:
                base = node.module or ""
            add(base)
            for alias in node.names:  # ``from pkg import module``
                if module_file(f"{base}.{alias.name}", root):
                    add(f"{base}.{alias.name}")
    return frozenset(out)


def _statements(body: list[ast.stmt]):
    """Every statement, nested ones included (imports are statements; expressions are skipped, which is fast)."""
    for node in body:
        yield node
        for field in ("body", "orelse", "finalbody", "handlers", "cases"):
            yield from _statements(getattr(node, field, None) or [])


@functools.cache
def data_files(path: Path) -> frozenset[Path]:
    """Non-Python files beside ``path`` (files in a named folder, recursively) whose quoted name its source holds."""
    src = path.read_text(encoding="utf-8")
    out: set[Path] = set()
    for sib in path.parent.iterdir():
        if sib.suffix == ".py" or sib.name == "__pycache__" or (
            f'"{sib.name}"' not in src and f"'{sib.name}'" not in src
        ):
            continue
        if sib.is_file():
            out.add(sib)
        elif sib.is_dir():
            out.update(f for f in sib.rglob("*") if f.is_file() and "__pycache__" not in f.parts)
    return frozenset(out)


def closure(module: str, root: Path = ROOT) -> list[str]:
    """Sorted root-relative paths of the files ``module`` runs (see the module docstring)."""
    packages = local_packages(root)
    todo = [m for m in _with_parents(module) if module_file(m, root)]
    if not todo or todo[-1] != module:
        msg = f"no module {module!r} under {root}"
        raise SystemExit(msg)
    seen: set[str] = set()
    files: set[Path] = set()
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        path = module_file(mod, root)
        files.add(path)
        files |= data_files(path)
        todo.extend(imported_modules(mod, path, packages, root) - seen)
    return sorted(str(f.relative_to(root)) for f in files)


def main(argv: list[str]) -> int:
    if not argv or any("=" not in a for a in argv):
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    print("# Generated by pipeline/_deps.py (see the Makefile); do not edit.")
    for arg in argv:
        name, _, module = arg.partition("=")
        print(f"DEPS_{name} := {' '.join(closure(module))}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
