"""``navigation`` is the model side: it imports nothing from the producer install or the other packages."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "navigation"
#: Packages a model author must not need: the producer's web and cloud stack, torch (lazy), the other packages.
FORBIDDEN_AT_IMPORT = ("flask", "boto3", "sqlalchemy", "torch", "pipeline", "ranking", "annotation_ui")
#: What no navigation module may import, even inside a function (torch is allowed: the Dataset needs it).
FORBIDDEN_ANYWHERE = ("flask", "boto3", "sqlalchemy", "gunicorn", "pyrosm", "mlcroissant", "pipeline", "ranking",
                      "annotation_ui")


def test_importing_navigation_loads_neither_torch_nor_the_pipeline():
    code = ("import sys\n"
            "import navigation, navigation.env, navigation.evaluate, navigation.release, core.io\n"
            f"print(' '.join(m for m in {FORBIDDEN_AT_IMPORT!r} if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         check=True)
    assert out.stdout.split() == []


def _imported_names(path: Path) -> list[tuple[int, str]]:
    """Every module an ``import`` or ``from ... import`` names, at any depth (functions included)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
    return out


def test_no_navigation_module_imports_the_pipeline_or_its_stack():
    files = sorted(PACKAGE.rglob("*.py"))
    assert {p.name for p in files} >= {"__init__.py", "env.py", "evaluate.py", "release.py", "_navkernels.py"}
    bad = [f"{p.relative_to(ROOT)}:{line}: {name}" for p in files for line, name in _imported_names(p)
           if name.split(".")[0] in FORBIDDEN_ANYWHERE]
    assert bad == []


def test_torch_names_are_served_lazily_and_the_errors_are_the_shared_ones():
    from core.errors import ConfigError, InputFileError, Talk2NavError
    from navigation import errors

    assert InputFileError is errors.InputFileError and ConfigError is errors.ConfigError
    assert errors.NavigationError is Talk2NavError and issubclass(InputFileError, Talk2NavError)
    from navigation.dataset import NavigationDataset, collate_routes
    from navigation.release import NavigationDataset as lazy
    from navigation.release import collate_routes as lazy_collate

    assert lazy is NavigationDataset and lazy_collate is collate_routes


def test_core_imports_no_other_package_of_the_project():
    files = sorted((ROOT / "core").rglob("*.py"))
    assert {p.name for p in files} >= {"io.py", "errors.py", "geo.py", "retry.py"}
    bad = [f"{p.relative_to(ROOT)}:{line}: {name}" for p in files for line, name in _imported_names(p)
           if name.split(".")[0] in FORBIDDEN_ANYWHERE + ("navigation", "torch")]
    assert bad == []


def test_navigation_cli_evaluate_is_the_pipeline_stage():
    from navigation.__main__ import build_parser

    args = build_parser().parse_args(["evaluate", "--release", "x", "--baseline", "random"])
    assert args._run.__module__ == "navigation.cli.evaluate"
    from pipeline.__main__ import STAGES

    assert ("evaluate", "navigation.cli.evaluate") in [(s, m) for s, m, _ in STAGES]


def test_the_evaluate_options_load_without_numba_or_the_evaluator():
    code = ("import sys, argparse\n"
            "from navigation.cli import evaluate\n"
            "evaluate.add_arguments(argparse.ArgumentParser())\n"
            "print(' '.join(m for m in ('numba', 'numpy', 'navigation.evaluate') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         check=True)
    assert out.stdout.split() == []


def test_navigation_cli_turns_a_bad_release_into_one_line_and_status_2(tmp_path, capsys):
    from navigation.__main__ import main

    assert main(["evaluate", "--release", str(tmp_path), "--baseline", "random"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "is not a release folder" in err and err.count("\n") == 1
