"""The import-layer contract: CLI (torchsub.cli) -> deploy -> policies -> envs -> perception, never upwards,
and no import cycle between any two modules.

Every ``import`` and ``from ... import`` in every module of the five layers is read with :mod:`ast`
(imports inside functions and relative imports included), so a lazy import that reaches up a layer, or
closes a loop, fails here as surely as one at the top of a file.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: layer -> (its folder in the checkout, its rank); a module may import layers of its own rank or lower
LAYERS = {"torchsub.cli": ("src/torchsub", 4), "torchsub.deploy": ("deploy", 3), "torchsub.policies": ("policies", 2),
          "torchsub.envs": ("envs", 1), "torchsub.perception": ("perception", 0)}


def modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the five layers by its installed name (``torchsub.envs.tasks.base``) -> its file."""
    out = {}
    for package, (folder, _) in LAYERS.items():
        base = package if package != "torchsub.cli" else "torchsub"
        for path in sorted((root / folder).rglob("*.py")):
            parts = path.relative_to(root / folder).with_suffix("").parts
            name = ".".join((base, *parts))
            out[name.removesuffix(".__init__")] = path
    return out


def imports(root: Path = ROOT) -> dict[str, list[tuple[int, str]]]:
    """module -> ``[(line, imported module)]`` for its imports of other modules of ours, relative ones resolved."""
    mods = modules(root)
    graph = {}
    for name, path in mods.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found = []
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([node.module] if node.module else []))
                # `from pkg import module` imports the module; `from module import name`, the module
                targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in mods else base for alias in node.names]
            else:
                continue
            for target in dict.fromkeys(targets):
                while target and target not in mods:  # a name inside a module: the module
                    target = target.rpartition(".")[0]
                if target and target != name and target != "torchsub":
                    found.append((node.lineno, target))
        graph[name] = found
    return graph


def layer_of(module: str) -> str:
    return next((p for p in LAYERS if module == p or module.startswith(p + ".")), "torchsub.cli")


def upward_imports(root: Path = ROOT) -> list[str]:
    """``"file:line: layer imports higher-layer module"`` for every violation under ``root``."""
    mods = modules(root)
    bad = []
    for name, found in imports(root).items():
        rank = LAYERS[layer_of(name)][1]
        for line, target in found:
            if LAYERS[layer_of(target)][1] > rank:
                bad.append(f"{mods[name].relative_to(root)}:{line}: {layer_of(name)} imports {target}")
    return bad


def import_cycles(root: Path = ROOT) -> list[list[str]]:
    """The strongly connected components of more than one module of the import graph (Tarjan), each sorted."""
    graph = {m: sorted({t for _, t in found}) for m, found in imports(root).items()}
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return sorted(cycles)


def test_no_upward_imports():
    assert upward_imports() == []


def test_no_import_cycles():
    assert import_cycles() == []


def _plant(tmp_path, files: dict[str, str]) -> Path:
    for folder, _ in LAYERS.values():
        (tmp_path / folder).mkdir(parents=True)
        (tmp_path / folder / "__init__.py").write_text("")
    for rel, text in files.items():
        (tmp_path / rel).write_text(text)
    return tmp_path


def test_the_check_catches_a_planted_upward_import(tmp_path):
    root = _plant(tmp_path, {"perception/planted.py": "def f():\n    from torchsub.envs import ok\n",
                             "envs/ok.py": "import torchsub.perception.planted\nfrom . import ok\n"})
    assert upward_imports(root) == ["perception/planted.py:2: torchsub.perception imports torchsub.envs.ok"]


def test_the_check_catches_a_planted_cycle_through_relative_and_lazy_imports(tmp_path):
    root = _plant(tmp_path, {"policies/a.py": "from .b import x\n",
                             "policies/b.py": "def x():\n    from . import c\n",
                             "policies/c.py": "from torchsub.policies.a import x\n",
                             "policies/d.py": "from .a import x\n"})  # d imports the loop; it is not in it
    assert import_cycles(root) == [["torchsub.policies.a", "torchsub.policies.b", "torchsub.policies.c"]]


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_every_layer_imports_alone(package):
    # each layer imports without having the layers above it imported first, and nothing of ours
    # lands at the top of sys.modules under a generic name (envs, policies, ... are PyPI projects)
    import importlib
    import subprocess
    import sys

    above = sorted(p for p, (_, r) in LAYERS.items() if r > LAYERS[package][1])
    generic = ["envs", "policies", "deploy", "perception"]
    code = (f"import sys, {package}; bad = [m for m in sys.modules if any(m == p or m.startswith(p + '.') for p in {above!r})"
            f" or m.split('.')[0] in {generic!r}]; print(bad); sys.exit(bool(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    importlib.import_module(package)


def test_the_repository_stands_alone():
    # no doc or docstring points at files outside the checkout (the project's sources are restated in docs/)
    paths = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")), *sorted((ROOT / "docs").glob("*.py"))]
    for folder in (*(f for f, _ in LAYERS.values()), "benchmarks", "tests"):
        paths += sorted((ROOT / folder).rglob("*.py"))
    needles = ("../" + "shared", "shared/" + "seeds")  # spelled in parts so this file does not match itself
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in paths for i, line in enumerate(p.read_text().splitlines(), 1)
            if any(n in line for n in needles)]
    assert hits == []
    for doc in ("spec.md", "ardusub.md", "perception.md"):
        assert (ROOT / "docs" / doc).is_file(), doc


@pytest.mark.slow
def test_the_wheel_installs_one_top_level_package(tmp_path):
    # the layers install as torchsub.envs, ...: nothing named envs, policies, deploy or perception (PyPI projects)
    # lands at the top of site-packages, and the whole tree of each layer is in the wheel; the sdist and the wheel
    # pass twine's checks (the long description renders), with the licence file inside
    import subprocess
    import sys
    import zipfile

    import shutil

    src = tmp_path / "src_tree"  # a copy: setuptools builds in the source tree (build/, *.egg-info)
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    for folder, _ in LAYERS.values():
        shutil.copytree(ROOT / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    dist = tmp_path / "dist"
    out = subprocess.run([sys.executable, "-m", "build", "--sdist", "--wheel", "--outdir", str(dist), str(src)],
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    files = sorted(str(p) for p in dist.iterdir())
    assert len(files) == 2, files
    out = subprocess.run([sys.executable, "-m", "twine", "check", "--strict", *files], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and out.stdout.count("PASSED") == 2, out.stdout + out.stderr
    (wheel,) = dist.glob("torchsub-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names), [n for n in names if "dist-info" in n]
    names = [n for n in names if not n.endswith(".dist-info/licenses/LICENSE")]
    assert {n.split("/")[0] for n in names} == {"torchsub", wheel.name.split("-py")[0] + ".dist-info"}
    expected = {f"{package.replace('.', '/')}/{path.relative_to(ROOT / folder).as_posix()}"
                for package, (folder, _) in LAYERS.items() if package != "torchsub.cli"
                for path in (ROOT / folder).rglob("*.py")}
    expected |= {f"torchsub/{p.name}" for p in (ROOT / "src/torchsub").glob("*.py")}
    assert expected <= set(names), sorted(expected - set(names))
