"""The import graph runs one way, simulator -> dataset -> models -> cli, and pyproject lists every package.

Every `import` and `from ... import` in the four code folders is read with `ast`, at module level and
inside functions alike (a lazy import that reaches a higher layer is the hidden cycle this guards
against). Inside simulator/ the shared basics come first, then radar/, scene/, trace/, camera.
"""
import ast
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("simulator", "dataset", "models", "cli")
#: order inside simulator/: a module may import its own rank or lower
SIMULATOR_RANKS = {"errors": 0, "constants": 0, "geometry": 0, "files": 0, "presets": 0, "provenance": 0,
                   "radar": 1, "scene": 2, "trace": 3, "camera": 4}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(("rimr",) + parts)


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module) of every rimr import in the file, relative ones resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("rimr.")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("rimr."):
                out.append((node.lineno, target))
                # `from package import module` names modules too
                out += [(node.lineno, f"{target}.{a.name}") for a in node.names
                        if (ROOT / Path(*target.split(".")[1:]) / f"{a.name}.py").is_file()
                        or (ROOT / Path(*target.split(".")[1:]) / a.name / "__init__.py").is_file()]
    return out


def rank(module: str) -> tuple[int, int]:
    parts = module.split(".")
    layer = LAYERS.index(parts[1])
    if parts[1] != "simulator" or len(parts) == 2:
        return layer, 0
    if parts[2] not in SIMULATOR_RANKS:
        raise AssertionError(f"{module}: not placed in SIMULATOR_RANKS of tests/test_layers.py")
    return layer, SIMULATOR_RANKS[parts[2]]


def code_files() -> list[Path]:
    return sorted(p for layer in LAYERS for p in (ROOT / layer).rglob("*.py"))


def back_edges(files: list[Path]) -> list[str]:
    bad = []
    for path in files:
        here = rank(module_name(path))
        for line, target in imports_of(path):
            if rank(target) > here:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    return bad


def test_imports_run_one_way():
    assert back_edges(code_files()) == []


def test_imported_rimr_modules_exist():
    missing = []
    for path in code_files():
        for line, target in imports_of(path):
            rel = Path(*target.split(".")[1:])
            if not ((ROOT / rel).with_suffix(".py").is_file() or (ROOT / rel / "__init__.py").is_file()):
                parent = rel.parent
                if not ((ROOT / parent).with_suffix(".py").is_file() or (ROOT / parent / "__init__.py").is_file()):
                    missing.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    assert missing == []


def test_a_back_edge_is_caught(tmp_path, monkeypatch):
    """The checker itself: a lazy import from simulator up to dataset is reported with its line."""
    fake = tmp_path / "simulator" / "radar"
    fake.mkdir(parents=True)
    (fake / "leaky.py").write_text("import numpy\n\n\ndef f():\n    from rimr.dataset import shards\n"
                                   "    from ..trace import tracer\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert back_edges([fake / "leaky.py"]) == ["simulator/radar/leaky.py:5 imports rimr.dataset",
                                               "simulator/radar/leaky.py:6 imports rimr.simulator.trace"]


def test_pyproject_lists_every_package_and_its_presets():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = {module_name(p) for layer in LAYERS for p in (ROOT / layer).rglob("__init__.py")}
    assert set(project["packages"]) == found
    data = project.get("package-data", {})
    for preset in sorted(p for layer in LAYERS for p in (ROOT / layer).rglob("*.toml")):
        package = module_name(preset.parent / "__init__.py")
        while package not in data:
            package = package.rpartition(".")[0]
            if package == "rimr":
                pytest.fail(f"{preset.relative_to(ROOT)} is not package data in pyproject.toml")
        folder = Path(*package.split(".")[1:])
        rel = preset.relative_to(ROOT / folder).as_posix()
        assert any(Path(rel).match(glob) for glob in data[package]), f"{rel} not matched by {data[package]}"
