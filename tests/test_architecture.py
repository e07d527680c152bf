"""The shape of the code: no import cycles, no module over 800 lines, a model side that needs only its base install."""

from __future__ import annotations

import ast
import importlib.metadata as md
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "navigation", "pipeline", "ranking", "annotation_ui")
MAX_LINES = 800


def _modules() -> dict[str, Path]:
    """Every module of the project's packages, by dotted name (``pkg.__init__`` as ``pkg``)."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules ``name`` imports anywhere in its body (functions included).

    ``from pkg import sub`` counts as importing the module ``pkg.sub`` when there
    is one, else (a name defined in ``pkg/__init__.py``) as importing ``pkg``;
    ``import a.b`` counts as importing ``a.b``. A package's ``__init__`` runs
    before any of its modules, but that is Python's order, not a dependency, so
    it does not count by itself. Imports under ``if TYPE_CHECKING:`` never run
    and do not count.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for b in node.body for n in ast.walk(b))
    is_pkg = path.name == "__init__.py"
    here = name.split(".") if is_pkg else name.split(".")[:-1]
    found = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = here[: len(here) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        found.update(t for t in targets if t in modules and t != name)
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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
                out.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles_among_modules_counting_imports_inside_functions():
    modules = _modules()
    assert len(modules) > 60
    graph = {m: _imports(m, p, modules) for m, p in modules.items()}
    # the analysis sees what it must: a function-local import, a relative one, a package __init__
    assert "navigation._navkernels" in graph["navigation.evaluate"] | {
        d for d in graph["navigation.evaluate"] for d in graph.get(d, ())}
    assert {"core.io", "navigation.release", "pipeline.config"} <= graph["pipeline.artifacts"]
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle_through_a_package_init(tmp_path):
    # pkg/__init__.py imports pkg.a; pkg.a imports a name from pkg (the __init__): a cycle
    modules = {"pkg": tmp_path / "pkg" / "__init__.py", "pkg.a": tmp_path / "pkg" / "a.py",
               "pkg.b": tmp_path / "pkg" / "b.py"}
    modules["pkg"].parent.mkdir()
    modules["pkg"].write_text("from . import a\n")
    modules["pkg.a"].write_text("def f():\n    from . import helper\n")  # inside a function: still counts
    modules["pkg.b"].write_text("from . import a\n")
    graph = {m: _imports(m, p, modules) for m, p in modules.items()}
    assert graph == {"pkg": {"pkg.a"}, "pkg.a": {"pkg"}, "pkg.b": {"pkg.a"}}
    assert _cycles(graph) == [["pkg", "pkg.a"]]


def test_no_module_is_over_800_lines():
    sizes = {m: len(p.read_text(encoding="utf-8").splitlines()) for m, p in _modules().items()}
    assert max(sizes.values()) > 200  # the count is real
    assert {m: n for m, n in sizes.items() if n > MAX_LINES} == {}


# ------------------------------------------------------- the base install


def _base_distributions() -> set[str]:
    """The distributions ``pip install talk2nav-toolkit`` (no extras) installs: the base requirements, recursively."""
    def canon(name):
        return re.sub(r"[-_.]+", "-", name).lower()

    todo = [re.split(r"[ ;<>=!~\[]", r, maxsplit=1)[0] for r in md.requires("talk2nav-toolkit") or []
            if "extra ==" not in r]
    seen = set()
    while todo:
        name = canon(todo.pop())
        if name in seen:
            continue
        seen.add(name)
        try:
            reqs = md.requires(name) or []
        except md.PackageNotFoundError:
            continue
        todo += [re.split(r"[ ;<>=!~\[]", r, maxsplit=1)[0] for r in reqs if "extra ==" not in r]
    return seen


def test_the_base_install_is_numpy_pandas_pyarrow_numba():
    base = {re.split(r"[ ;<>=!~\[]", r, maxsplit=1)[0] for r in md.requires("talk2nav-toolkit") or []
            if "extra ==" not in r}
    assert base == {"numpy", "pandas", "pyarrow", "numba"}


def _base_site(dest: Path) -> Path:
    """A folder holding (as links) only the base install's distributions, as ``pip install .`` would leave."""
    dest.mkdir()
    for name in _base_distributions():
        try:
            dist = md.distribution(name)
        except md.PackageNotFoundError:
            continue
        for top in {Path(str(f)).parts[0] for f in dist.files or []}:
            src = Path(dist.locate_file(top))
            if src.exists() and not (dest / top).exists() and top != "..":
                (dest / top).symlink_to(src)
    return dest


@pytest.mark.slow
def test_navigation_loads_scores_and_steps_a_release_with_the_base_install_alone(synthetic_release, tmp_path):
    # python -S: no site-packages, only the standard library, the base install and this checkout
    code = r'''
import sys
sys.path[:0] = sys.argv[1:3]
sys.argv = sys.argv[3:]
import json
from navigation.__main__ import main
from navigation.env import Graph, GraphEnv
from navigation.release import load_release
rel = load_release(sys.argv[0])
g = Graph.read(rel.root / "graph")
env = GraphEnv(g)
assert rel.records("test") or rel.records("train")
rc = main(["evaluate", "--release", sys.argv[0], "--baseline", "random", "--out", sys.argv[1]])
bad = [m for m in ("flask", "sqlalchemy", "boto3", "torch", "matplotlib", "PIL", "scipy", "geopandas", "pipeline")
       if m in sys.modules]
print(json.dumps({"rc": rc, "bad": bad, "nodes": g.n}))
'''
    out = tmp_path / "eval.json"
    site = _base_site(tmp_path / "site")
    assert {"numpy", "pandas", "pyarrow", "numba"} <= {p.name for p in site.iterdir()}
    proc = subprocess.run([sys.executable, "-S", "-c", code, str(site), str(ROOT), str(synthetic_release), str(out)],
                          cwd=tmp_path,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["rc"] == 0 and res["bad"] == [] and res["nodes"] > 10
    report = json.loads(out.read_text())
    assert report["levels"]["all"]["episodes"] > 0  # it scored episodes
    assert not out.with_suffix(".png").exists()  # no figure without matplotlib (the [viz] extra), and no crash
