"""Package layout rules that can be checked: nnodely's private state only through the adapter."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np

from conftest import REPO
from phvehicle.models.nnadapter import nn

PACKAGE = REPO / "phvehicle"
ADAPTER = PACKAGE / "models" / "nnadapter.py"


def _nnodely_private_names() -> set[str]:
    """Every underscore attribute a live, trained Modely, its torch module and an nnodely Optimizer have."""
    nn.clearNames()
    x, y = nn.Input("x"), nn.Input("y")
    out = nn.Fir(W=nn.Parameter("k", sw=2, values=[[0.5], [0.5]]))(x.sw(2))
    m = nn.Modely(visualizer=None, seed=0)
    m.addModel("m", [nn.Output("o", out)])
    m.addMinimize("l", out, y.last(), "mse")
    m.neuralizeModel(0.05)
    m.loadData("d", {"x": np.arange(20.0), "y": np.arange(20.0)})
    m.trainModel(models="m", train_dataset="d", num_of_epochs=1, train_batch_size=4, lr=0.01)
    objects = [m, m._model, nn.Optimizer("o", {}, [])]
    names = {a for o in objects for a in dir(o) if a.startswith("_") and not a.startswith("__")}
    nn.clearNames()
    return names


def _violations(path: Path, private: set[str]) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    out = []
    for node in ast.walk(tree):
        where = f"{path.relative_to(REPO)}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Import) and any(a.name.split(".")[0] == "nnodely" for a in node.names):
            out.append(f"{where}: imports nnodely")
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "nnodely":
            out.append(f"{where}: imports from nnodely")
        elif isinstance(node, ast.Attribute) and node.attr in private:
            out.append(f"{where}: .{node.attr}")
        elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and isinstance(node.value, ast.Name) \
                and node.value.id == "nn":
            out.append(f"{where}: nn.{node.attr}")
    return out


def test_no_module_but_the_adapter_touches_nnodely_private_state():
    private = _nnodely_private_names()
    assert {"_model", "_model_def", "_data", "_num_of_samples", "_training"} <= private  # the check sees them
    assert _violations(ADAPTER, private)  # and finds them where they are used
    found = [v for p in sorted(PACKAGE.rglob("*.py")) if p != ADAPTER for v in _violations(p, private)]
    assert found == [], "\n".join(found)
