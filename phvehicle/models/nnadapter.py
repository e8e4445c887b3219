"""The one place that touches nnodely's private state: `from phvehicle.models.nnadapter import nn`.

Everything else in phvehicle uses nnodely's public API (Input, Parameter, Fir, Modely.addModel,
trainModel, ...) through `nn`, and the typed functions below for what the public API does not give.
Each private assumption has a test in tests/test_nnodely_contract.py; tests/test_layout.py checks
that no other module reads or writes an underscore attribute of nnodely. nnodely is pinned: any other
version is refused at import with `NnodelyVersionError`.

Side effects, and their scope:
- `import nnodely` prints a banner (captured here) and sets the root logger to level 60 (restored).
- nnodely's own loggers are set to ERROR and write to stderr, for the whole process: they are
  nnodely's, and its warnings would otherwise go to stdout, which `--json` keeps clean. (Process-wide;
  nnodely has no per-call logging option.)
- nnodely pretty-prints whole graph JSONs for debug logs and check messages even when they are not
  shown (~40 s per graph with a 64x64 residual). `quiet()` replaces those formatters with short
  descriptions for the duration of phvehicle's own graph building, loading and training calls only.
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys
from typing import Any, Iterator, Mapping

import numpy as np
import torch

PINNED = "1.5.4"


class NnodelyVersionError(RuntimeError):
    """The installed nnodely is not the version phvehicle's private-state assumptions were checked on."""


def check_version(version: str) -> None:
    """Refuse any nnodely but the pinned one."""
    if version != PINNED:
        raise NnodelyVersionError(f"phvehicle needs nnodely {PINNED} (its internals are relied on, see "
                                  f"models/nnadapter.py); found {version}: pip install nnodely=={PINNED}")


def _import_quietly() -> Any:
    root = logging.getLogger()
    level = root.level
    with contextlib.redirect_stdout(io.StringIO()):
        import nnodely
    root.setLevel(level)
    check_version(getattr(nnodely, "__version__", "unknown"))
    for lg in getattr(nnodely.support.logger.nnLogger, "loggers", []):
        console = getattr(lg, "console", None)
        if console is not None:
            console.setStream(sys.stderr)
        lg.setLevel(logging.ERROR)
    return nnodely


nn = _import_quietly()


# --------------------------------------------------------------------------------------------------
# formatting: scoped to phvehicle's calls


def _short_repr(obj: Any, *args: Any, **kwargs: Any) -> str:
    name = getattr(obj, "name", None)
    return f"{type(obj).__name__} {name} {getattr(obj, 'dim', '')}" if name is not None else type(obj).__name__


def _formatter_slots() -> list[tuple[Any, str]]:
    import nnodely.basic.relation as relation
    import nnodely.layers.output as output
    import nnodely.support.jsonutils as jsonutils

    return [(jsonutils, "pformat"), (output, "pformat"), (relation, "stream_to_str"), (jsonutils, "stream_to_str")]


_depth = 0


@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """nnodely's eager debug formatters replaced by short descriptions for the block (re-entrant);
    graph semantics are untouched."""
    global _depth
    slots = _formatter_slots()
    saved = [getattr(mod, attr) for mod, attr in slots] if _depth == 0 else []
    if _depth == 0:
        for mod, attr in slots:
            setattr(mod, attr, _short_repr)
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if _depth == 0:
            for (mod, attr), old in zip(slots, saved):
                setattr(mod, attr, old)


def quietly(fn: Any) -> Any:
    """Decorator: run `fn` under `quiet()`."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with quiet():
            return fn(*args, **kwargs)

    return wrapper


# --------------------------------------------------------------------------------------------------
# reading a neuralized Modely


def torch_module(modely: Any) -> torch.nn.Module:
    """The torch module nnodely neuralized (`Modely._model`)."""
    return modely._model


def input_windows(modely: Any) -> dict[str, int]:
    """Samples per window of every graph input, as nnodely resolved them at neuralization."""
    return {name: int(d["ntot"]) for name, d in modely._model_def["Inputs"].items()}


def input_dims(modely: Any) -> dict[str, int]:
    """Dimension of every graph input."""
    return {name: int(d["dim"]) for name, d in modely._model_def["Inputs"].items()}


def live_tensors(modely: Any) -> Mapping[str, torch.Tensor]:
    """The live torch parameters (what the module computes with; `Modely.parameters` is the JSON copy)."""
    return modely._model.all_parameters


def live_parameters(modely: Any) -> dict[str, np.ndarray]:
    """float64 copies of the live parameters, in their torch shapes."""
    live = live_tensors(modely)
    return {n: live[n].detach().cpu().double().numpy().copy() for n in live.keys()}


def forward(modely: Any, inputs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Every output of the neuralized module for batched windows {name: [B, samples, dim]}."""
    return modely._model(dict(inputs))[0]


@contextlib.contextmanager
def float64(modely: Any) -> Iterator[None]:
    """Run the neuralized module in float64 for the block (nnodely's Fir casts its output to the
    module-level `TORCH_DTYPE`, and some layers keep constant tensors as plain attributes)."""
    import nnodely.layers.fir as fir

    module, old = modely._model, fir.TORCH_DTYPE
    plain = [(m, k, v) for m in module.modules() for k, v in vars(m).items()
             if isinstance(v, torch.Tensor) and not isinstance(v, torch.nn.Parameter) and v.dtype == torch.float32]
    fir.TORCH_DTYPE = torch.float64
    module.double()
    for m, k, v in plain:
        setattr(m, k, v.double())
    try:
        yield
    finally:
        module.float()
        for m, k, v in plain:
            setattr(m, k, v)
        fir.TORCH_DTYPE = old


# --------------------------------------------------------------------------------------------------
# datasets and training


def load_windows_fast(modely: Any, name: str, columns: Mapping[str, np.ndarray]) -> None:
    """Load per-window rows (every input a one-sample window) as dataset `name`, without nnodely's
    `np.array(x.tolist())` conversion of multi-dim inputs (~30 bytes per number).

    nnodely loads the first two rows itself (its checks and bookkeeping); the arrays it would have
    built, [N, 1, dim] float64, then replace that stub in `_data`, and `_num_of_samples` is set."""
    rows = len(next(iter(columns.values())))
    modely.loadData(name, {k: np.asarray(v[:2], dtype=np.float64) for k, v in columns.items()})
    for k, v in columns.items():
        stub = modely._data[name][k]
        full = np.asarray(v, dtype=np.float64).reshape(rows, 1, -1)
        if full.shape[1:] != stub.shape[1:]:
            raise ValueError(f"dataset {name}: input '{k}' has shape {full.shape[1:]}, nnodely expects {stub.shape[1:]}")
        modely._data[name][k] = full
    modely._num_of_samples[name] = rows


def loss_history(modely: Any) -> dict[str, dict[str, list[float]]]:
    """Per-epoch losses of the last `trainModel`: minimizer -> {'train': [...], 'val': [...]} ('val'
    only with a validation dataset)."""
    return {key: {part: [float(x) for x in values] for part, values in d.items()} for key, d in modely._training.items()}
