"""The data layer imports only the layers below it (geometry, ops) and itself.

Reference: the import statements of every module under ``lccnet_jax/data``,
read with Python's ``ast`` (top-level and function-local imports alike), so
a lazy ``from lccnet_jax.train import ...`` inside a function also fails.
"""

from __future__ import annotations

import ast
import pathlib

DATA = pathlib.Path(__file__).resolve().parents[1] / "lccnet_jax" / "data"
ALLOWED = ("lccnet_jax.data", "lccnet_jax.geometry", "lccnet_jax.ops")


def _lccnet_imports(path: pathlib.Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            if node.module == "lccnet_jax":  # from lccnet_jax import visualize
                names.update(f"lccnet_jax.{alias.name}" for alias in node.names)
    return {n for n in names if n == "lccnet_jax" or n.startswith("lccnet_jax.")}


def test_data_imports_neither_visualize_nor_train_nor_anything_above():
    modules = sorted(DATA.rglob("*.py"))
    assert len(modules) > 10
    offending = {
        str(path.relative_to(DATA)): sorted(n for n in _lccnet_imports(path)
                                            if n != "lccnet_jax" and not n.startswith(ALLOWED))
        for path in modules
    }
    assert {k: v for k, v in offending.items() if v} == {}


def test_the_check_sees_a_lazy_upward_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from lccnet_jax.train.loop import x\n    from lccnet_jax import visualize\n")
    assert _lccnet_imports(bad) == {"lccnet_jax.train.loop", "lccnet_jax", "lccnet_jax.visualize"}
