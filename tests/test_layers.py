"""One direction of imports: a module of `dfsfm` imports only from its own layer and the layers below
(docs/design.md, "Layout"). Read from the source with `ast`, imports inside functions included."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dfsfm"
# bottom to top: each layer may import the ones before it
LAYERS = ["geometry", "data", "models", "sfm", "eval"]


def imported_layers(source: str, module: str) -> list[tuple[int, str]]:
    """(line, dfsfm subpackage) of every dfsfm import in `source`, the code of `module` (dotted)."""
    package = module.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
                # `from .. import colmap`: the names are modules of that package
                targets = [target] if node.module else [f"{target}.{a.name}" for a in node.names]
            else:
                targets = [node.module or ""]
        else:
            continue
        for target in targets:
            parts = target.split(".")
            if parts[0] == "dfsfm" and len(parts) > 1:
                out.append((node.lineno, parts[1]))
    return out


def violations(source: str, module: str) -> list[str]:
    layer = module.split(".")[1]
    if layer not in LAYERS:
        return [f"{module}: not in a layer ({', '.join(LAYERS)})"]
    allowed = set(LAYERS[:LAYERS.index(layer) + 1])
    return [f"{module}:{line} imports dfsfm.{target} (layer {layer} may import {', '.join(sorted(allowed))})"
            for line, target in imported_layers(source, module) if target not in allowed]


def modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1] + ["__init__"]
        if len(parts) > 2:  # dfsfm/__init__.py is the package itself
            yield ".".join(parts), path


def test_every_import_goes_down_or_sideways():
    found = [v for module, path in modules() for v in violations(path.read_text(), module)]
    assert not found, "\n".join(found)


def test_every_subpackage_is_in_a_layer():
    subpackages = sorted(p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").is_file())
    assert subpackages == sorted(LAYERS)


@pytest.mark.parametrize("source, module, bad", [
    ("from ..sfm.colmap import read_model", "dfsfm.data.megadepth", ["sfm"]),
    ("def f():\n    from ..eval.poses import pose_auc", "dfsfm.sfm.console", ["eval"]),
    ("from .. import sfm", "dfsfm.models.module", ["sfm"]),
    ("import dfsfm.eval.benchmark", "dfsfm.geometry.pose", ["eval"]),
    ("from . import colmap", "dfsfm.sfm.matchers.base", []),  # dfsfm.sfm.matchers.colmap: same layer
    ("from .. import colmap", "dfsfm.sfm.matchers.base", []),  # dfsfm.sfm.colmap
    ("from ... import eval", "dfsfm.sfm.matchers.base", ["eval"]),
    ("from ...data.images import load_image", "dfsfm.sfm.matchers.base", []),
    ("from ...eval import report", "dfsfm.sfm.matchers.base", ["eval"]),
    ("from ..geometry import Pose\nimport numpy", "dfsfm.data.scene", []),
])
def test_the_check_sees_upward_imports(source, module, bad):
    assert [t for _, t in imported_layers(source, module) if t not in LAYERS[:LAYERS.index(module.split('.')[1]) + 1]] \
        == bad
    assert bool(violations(source, module)) == bool(bad)
