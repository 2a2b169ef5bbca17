"""The import-layer contract: CLI (torchsub) -> deploy -> policies -> envs -> perception, never upwards.

Every ``import`` and ``from ... import`` in every module of the five packages
is read with :mod:`ast` (imports inside functions included), so a lazy import
that reaches up a layer fails here as surely as one at the top of a file.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: package -> rank; a module may import packages of its own rank or lower
LAYERS = {"torchsub": 4, "deploy": 3, "policies": 2, "envs": 1, "perception": 0}


def upward_imports(root: Path = ROOT) -> list[str]:
    """``"file:line: package imports higher-layer module"`` for every violation under ``root``."""
    bad = []
    for package, rank in LAYERS.items():
        for path in sorted((root / package).rglob("*.py")):
            tree = ast.parse(path.read_text(), filename=str(path))
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue  # relative imports stay inside their own package
                for name in names:
                    top = name.split(".")[0]
                    if LAYERS.get(top, -1) > rank:
                        bad.append(f"{path.relative_to(root)}:{node.lineno}: {package} imports {name}")
    return bad


def test_no_upward_imports():
    assert upward_imports() == []


def test_the_check_catches_a_planted_upward_import(tmp_path):
    for package in LAYERS:
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    (tmp_path / "perception" / "planted.py").write_text("def f():\n    from envs.tasks import waypoint\n")
    (tmp_path / "envs" / "ok.py").write_text("import perception.camera\nfrom . import ok\n")
    assert upward_imports(tmp_path) == ["perception/planted.py:2: perception imports envs.tasks"]


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_every_layer_imports_alone(package):
    # each package imports without having the layers above it imported first
    import importlib
    import subprocess
    import sys

    code = f"import sys, {package}; bad = [m for m in sys.modules if m.split('.')[0] in {sorted(k for k, r in LAYERS.items() if r > LAYERS[package])!r}]; print(bad); sys.exit(bool(bad))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    importlib.import_module(package)


def test_the_repository_stands_alone():
    # no doc or docstring points at files outside the checkout (the project's sources are restated in docs/)
    paths = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    for package in (*LAYERS, "benchmarks", "tests"):
        paths += sorted((ROOT / package).rglob("*.py"))
    needles = ("../" + "shared", "shared/" + "seeds")  # spelled in parts so this file does not match itself
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in paths for i, line in enumerate(p.read_text().splitlines(), 1)
            if any(n in line for n in needles)]
    assert hits == []
    for doc in ("spec.md", "ardusub.md", "perception.md"):
        assert (ROOT / "docs" / doc).is_file(), doc
