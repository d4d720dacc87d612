"""Imports flow one way through the package: data -> model -> diffusion -> planner -> sim -> rl -> eval -> training
(intent beside rl; the top-level helpers below everything). A module that imports from a later layer fails here,
with the file and the import named."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mdiff_jax"
# The layer of each top-level module or folder of the package; a module may import from its own layer or lower.
LAYERS = {
    "constants": 0, "config": 0, "timing": 0, "xla_options": 0, "host_memory": 0, "flops": 0,
    "data": 1, "model": 2, "convert": 3, "diffusion": 3, "planner": 4, "sim": 5, "rl": 6, "intent": 6,
    "eval": 7, "training": 8,
}


def _imported_modules(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == "mdiff_jax" and node.level == 0:
            # "from mdiff_jax import planner" imports the layer named after "import".
            yield from ((node.lineno, f"mdiff_jax.{alias.name}") for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module
        elif isinstance(node, ast.Import):
            yield from ((node.lineno, alias.name) for alias in node.names)


def _layer_of(parts: tuple[str, ...]) -> str:
    return parts[0].removesuffix(".py")


def test_every_package_module_has_a_layer():
    names = {_layer_of(path.relative_to(PACKAGE).parts) for path in PACKAGE.glob("*") if path.name != "__init__.py"
             and (path.suffix == ".py" or (path.is_dir() and (path / "__init__.py").exists()))}
    assert names <= set(LAYERS), sorted(names - set(LAYERS))


def test_no_module_imports_from_a_later_layer():
    backwards = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).parts
        if parts == ("__init__.py",):
            continue
        own = LAYERS[_layer_of(parts)]
        for line, module in _imported_modules(ast.parse(path.read_text(), str(path))):
            target = module.split(".")
            if target[0] == "mdiff_jax" and len(target) > 1 and LAYERS.get(target[1], -1) > own:
                backwards.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {module}")
    assert not backwards, "\n".join(backwards)


def test_the_check_sees_a_backward_import(tmp_path):
    """The walker finds imports inside functions too (lazy imports are where backward arrows hide)."""
    tree = ast.parse("def f():\n    from mdiff_jax.training.run_dir import load_model\n")
    assert list(_imported_modules(tree)) == [(2, "mdiff_jax.training.run_dir")]
    tree = ast.parse("from mdiff_jax import planner, data\n")
    assert list(_imported_modules(tree)) == [(1, "mdiff_jax.planner"), (1, "mdiff_jax.data")]
