"""Each layer imports only the layers below it (the package docstring's list).

Reference: the import statements of every module, read with Python's ``ast``
(top-level and function-local imports alike), so a lazy ``from
lccnet_jax.train import ...`` inside a function also fails. The data layer
may import geometry, ops, itself, ``lccnet_jax.errors`` (the error types,
which import nothing) and ``lccnet_jax.interruption`` (file locks and
removal of unfinished folders; imports only the error types).
"""

from __future__ import annotations

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "lccnet_jax"
DATA = PACKAGE / "data"
ALLOWED = ("lccnet_jax.data", "lccnet_jax.geometry", "lccnet_jax.ops", "lccnet_jax.errors", "lccnet_jax.interruption")
# Bottom to top, as the package docstring lists them; evaluation.metrics (the error rule) sits below train.
LAYERS = ("errors", "interruption", "geometry", "ops", "models", "losses", "refine", "align", "checkpoints", "data", "visualize",
          "evaluation.metrics", "train", "evaluation", "cli", "calibrate", "convert")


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


def _layer(name: str) -> str | None:
    parts = name.split(".")
    if parts[0] != "lccnet_jax" or len(parts) < 2:
        return None
    return "evaluation.metrics" if parts[1:3] == ["evaluation", "metrics"] else parts[1]


def test_every_layer_imports_only_layers_below_it():
    """``from lccnet_jax.evaluation import metrics`` counts as evaluation.metrics (the package's __init__ imports only it)."""
    assert set(LAYERS) >= {p.stem for p in PACKAGE.glob("*.py")} - {"__init__"}, "a module missing from LAYERS"
    assert set(LAYERS) >= {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()}, "a package missing"
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        own = _layer(".".join(("lccnet_jax",) + path.relative_to(PACKAGE).with_suffix("").parts))
        if own is None or own == "__init__":
            continue
        names = _lccnet_imports(path)
        for node in ast.walk(ast.parse(path.read_text())):  # from lccnet_jax.evaluation import metrics
            if isinstance(node, ast.ImportFrom) and node.module == "lccnet_jax.evaluation":
                names.discard("lccnet_jax.evaluation")
                names.update(f"lccnet_jax.evaluation.{alias.name}" for alias in node.names)
        for name in names:
            other = _layer(name)
            if other and other != own and LAYERS.index(other) > LAYERS.index(own):
                upward.append(f"{path.relative_to(PACKAGE)} ({own}) imports {name} ({other})")
    assert upward == []
