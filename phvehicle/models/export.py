"""Export of a fitted vehicle: nnodely JSON, a standalone torch module and ONNX, plus their runners
(the fused evaluator and its export are in `fused`).

Every artefact is the *inference* graph of eq. (18): the same channels and parameter values as the
fitted model, without the training losses (so without the target input `acc`). Inputs are windows
of raw physical signals, shape [batch, samples, dim], oldest sample first (samples k-w+1..k, as in
`phvehicle.datasets.windows`); the graph normalises internally. See docs/export.md.

nnodely's exporters write into a folder and import the module they wrote by name from `sys.path`.
Here every export runs in a private staging folder inside the target folder, under a unique module
name; afterwards `sys.path`, `sys.modules` and the import caches are restored, the finished file is
moved into place with `os.replace` (atomic on one filesystem) and the staging folder is removed.
Nothing is written outside the folder given.

nnodely is imported lazily: `load_standalone`, `call_standalone` and `run_onnx` work without it.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import os
import random
import shutil
import sys
import tempfile
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping

import numpy as np
import torch

if TYPE_CHECKING:
    from phvehicle.models.vehicle import VehicleModel

BATCH = 16384  # windows per call of the standalone module / the ONNX session
MODEL_CLASS = "TracerModel"  # the class nnodely's exportPythonModel writes
_INPUT_ORDER = ("vel", "trq", "gear", "brk", "grade", "alt")  # preferred ONNX input order


class ExportError(RuntimeError):
    """An export, load or run of an exported model failed; the message is one line."""


# --------------------------------------------------------------------------------------------------
# the inference graph


def inference_model(vm: VehicleModel, workspace: str | Path | None = None) -> VehicleModel:
    """The same vehicle rebuilt without losses (no target input) and the same parameter values.

    The values are read from the live torch parameters (what `run_graph` computes with), so a
    model whose tensors were changed in place is exported as it predicts. The process-wide random
    generators that `Modely(seed=...)` reseeds are restored afterwards.
    """
    from phvehicle.models.vehicle import build_vehicle

    from phvehicle.models import nnadapter

    params = nnadapter.live_parameters(vm.modely)
    with _rng_preserved():
        out = build_vehicle(vm.spec, vm.scales, params, with_losses=False,
                            workspace=None if workspace is None else str(workspace))
    rebuilt = nnadapter.live_parameters(out.modely)
    for name, value in params.items():
        if name not in rebuilt or not np.array_equal(rebuilt[name], value):
            raise ExportError(f"inference model: parameter '{name}' was not carried over by build_vehicle")
    return out


def _inference(vm: VehicleModel) -> VehicleModel:
    return inference_model(vm) if vm.with_losses else vm


def onnx_input_order(vm: VehicleModel) -> list[str]:
    """Inputs of the inference graph in ONNX order: vel, trq, gear, brk, grade, alt (those present)."""
    names = vm.input_names
    return [n for n in _INPUT_ORDER if n in names] + [n for n in names if n not in _INPUT_ORDER]


def output_names(vm: VehicleModel) -> list[str]:
    """Outputs of the inference graph: a_hat first, then a_fir and the channel accelerations in the
    order of eq. (18) (`registry.kinds`)."""
    from phvehicle.models.registry import kinds

    order = ["a_hat", "a_fir"] + [k.output for k in kinds()]
    present = set(_nn_call("reading the model outputs", lambda: vm.modely.json["Outputs"].keys()))
    return [n for n in order if n in present] + sorted(present - set(order))


# --------------------------------------------------------------------------------------------------
# writers


def save_model_json(vm: VehicleModel, folder: Path, name: str = "vehicle") -> Path:
    """nnodely `saveModel` of the inference graph -> folder/name.json (load with `load_model_json`)."""
    inf = inference_model(vm)
    with _staging(folder, name) as (stage, uid):
        _nn_call("nnodely saveModel", inf.modely.saveModel, uid, str(stage))
        return _publish(stage / f"{uid}.json", Path(folder) / f"{name}.json")


def export_torch(vm: VehicleModel, folder: Path, name: str = "vehicle") -> Path:
    """nnodely `exportPythonModel` of the inference graph -> folder/name.py, a standalone torch module.

    The file needs only torch. Its class `TracerModel` has `forward(inputs: dict[str, Tensor])`
    returning `(outputs, minimize, closed_loop, connect)`; `outputs` maps every output name to a
    tensor [batch, 1, 1], the other three are empty dicts.
    """
    inf = _inference(vm)
    with _staging(folder, name) as (stage, uid):
        _nn_call("nnodely exportPythonModel", inf.modely.exportPythonModel, uid, str(stage))
        return _publish(stage / f"{uid}.py", Path(folder) / f"{name}.py")


def export_onnx(vm: VehicleModel, folder: Path, name: str = "vehicle") -> Path:
    """nnodely `exportONNX` of the inference graph -> folder/name.onnx.

    Inputs in `onnx_input_order(vm)`, each float32 [batch_size, samples, dim] with a dynamic batch;
    outputs `output_names(vm)`, each [batch, 1, 1].
    """
    inf = _inference(vm)
    with _staging(folder, name) as (stage, uid):
        _nn_call("nnodely exportONNX", inf.modely.exportONNX, onnx_input_order(inf), output_names(inf), uid, str(stage))
        return _publish(stage / f"{uid}.onnx", Path(folder) / f"{name}.onnx")


# --------------------------------------------------------------------------------------------------
# readers and runners


def load_model_json(path: Path) -> Any:
    """A neuralized nnodely `Modely` from a JSON written by `save_model_json` (loadModel + neuralizeModel)."""
    from phvehicle.models.nnadapter import nn

    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: model JSON not found")
    m = _nn_call(f"{path}: nnodely Modely", nn.Modely, visualizer=None)
    _nn_call(f"{path}: nnodely loadModel", m.loadModel, path.stem, str(path.parent))
    _nn_call(f"{path}: nnodely neuralizeModel", m.neuralizeModel)
    return m


def load_standalone(path: Path) -> torch.nn.Module:
    """Import an exported .py by file path and return its model, in eval mode.

    The module gets a unique name and is neither put in `sys.modules` nor found through `sys.path`;
    it is compiled from source (no __pycache__ read or written), so a file re-exported at the same
    path is never shadowed by a stale bytecode cache.
    """
    path = Path(path)
    try:
        source = path.read_bytes()
    except OSError as exc:
        raise ExportError(f"{path}: cannot read exported module ({_one_line(exc)})") from None
    spec = importlib.util.spec_from_file_location(f"_phvehicle_standalone_{uuid.uuid4().hex}", path)
    if spec is None:
        raise ExportError(f"{path}: not an importable Python file")
    module = importlib.util.module_from_spec(spec)
    try:
        exec(compile(source, str(path), "exec"), module.__dict__)
        model = getattr(module, MODEL_CLASS)()
    except Exception as exc:
        raise ExportError(f"{path}: cannot load exported module: {type(exc).__name__}: {_one_line(exc)}") from exc
    return model.eval()


def call_standalone(module: torch.nn.Module, windows: Mapping[str, np.ndarray],
                    batch: int = BATCH) -> dict[str, np.ndarray]:
    """Every output of a standalone module per window, as float64 arrays of shape (N,).

    `windows` maps input names to arrays [N, samples, dim] (extra names, such as `acc`, are ignored).
    """
    arrays = _check_windows(windows)
    n = _batch_size(arrays)
    chunks: dict[str, list[np.ndarray]] = {}
    with torch.no_grad():
        for lo in range(0, max(n, 1), batch):
            x = {k: torch.as_tensor(v[lo:lo + batch], dtype=torch.float32) for k, v in arrays.items()}
            try:
                outputs = module(x)[0]
            except KeyError as exc:
                raise ExportError(f"standalone module: missing input {exc}") from None
            except Exception as exc:
                raise ExportError(f"standalone module: {type(exc).__name__}: {_one_line(exc)}") from exc
            for name, value in outputs.items():
                chunks.setdefault(name, []).append(_per_window(value.numpy()))
    return {k: np.concatenate(v) for k, v in chunks.items()}


def run_onnx(path: Path, windows: Mapping[str, np.ndarray], batch: int = BATCH) -> dict[str, np.ndarray]:
    """Every output of an exported ONNX model per window (onnxruntime), as float64 arrays of shape (N,)."""
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: ONNX file not found")
    options = ort.SessionOptions()
    options.log_severity_level = 3
    try:
        session = ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise ExportError(f"{path}: onnxruntime cannot load the model: {_one_line(exc)}") from None
    arrays = _check_windows(windows)
    feeds: dict[str, np.ndarray] = {}
    for item in session.get_inputs():
        if item.name not in arrays:
            raise ExportError(f"{path}: missing input '{item.name}' (expected [batch, {item.shape[1]}, {item.shape[2]}])")
        x = arrays[item.name]
        if tuple(x.shape[1:]) != tuple(item.shape[1:]):
            raise ExportError(f"{path}: input '{item.name}' expected [batch, {item.shape[1]}, {item.shape[2]}] "
                              f"but got {list(x.shape)}")
        feeds[item.name] = np.ascontiguousarray(x, dtype=np.float32)
    n = _batch_size(feeds)
    names = [o.name for o in session.get_outputs()]
    chunks: dict[str, list[np.ndarray]] = {k: [] for k in names}
    for lo in range(0, max(n, 1), batch):
        try:
            values = session.run(names, {k: v[lo:lo + batch] for k, v in feeds.items()})
        except Exception as exc:
            raise ExportError(f"{path}: onnxruntime: {_one_line(exc)}") from None
        for name, value in zip(names, values):
            chunks[name].append(_per_window(value))
    return {k: np.concatenate(v) for k, v in chunks.items()}


# --------------------------------------------------------------------------------------------------
# helpers


def _check_windows(windows: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, value in windows.items():
        x = np.asarray(value)
        if x.ndim != 3:
            raise ExportError(f"input '{name}': expected [batch, samples, dim] but got shape {list(x.shape)}")
        out[name] = x
    return out


def _batch_size(arrays: Mapping[str, np.ndarray]) -> int:
    sizes = {k: v.shape[0] for k, v in arrays.items()}
    if len(set(sizes.values())) > 1:
        raise ExportError(f"inputs have different batch sizes: {sizes}")
    return next(iter(sizes.values()), 0)


def _per_window(value: np.ndarray) -> np.ndarray:
    """[batch, 1, 1] -> (batch,) float64, as `run_graph` returns."""
    return np.asarray(value).reshape(value.shape[0], -1)[:, 0].astype(np.float64)


def _one_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[0] if lines else type(exc).__name__
    return text if len(text) <= 300 else text[:297] + "..."


def _nn_call(what: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Call nnodely (under `nnadapter.quiet`); any exception becomes a one-line ExportError naming the step."""
    from phvehicle.models import nnadapter

    try:
        with nnadapter.quiet():
            return fn(*args, **kwargs)
    except ExportError:
        raise
    except Exception as exc:
        raise ExportError(f"{what} failed: {type(exc).__name__}: {_one_line(exc)}") from exc


def _check_name(name: str) -> None:
    if not name or name != Path(name).name or name.startswith(".") or name.strip() != name:
        raise ValueError(f"export name must be a plain file stem, got {name!r}")


@contextlib.contextmanager
def _rng_preserved() -> Iterator[None]:
    state = torch.get_rng_state(), np.random.get_state(), random.getstate()
    try:
        yield
    finally:
        torch.set_rng_state(state[0])
        np.random.set_state(state[1])
        random.setstate(state[2])


def _inside(entry: object, root: Path) -> bool:
    if not isinstance(entry, str) or not entry:
        return False
    try:
        return Path(entry).resolve().is_relative_to(root)
    except (OSError, ValueError):
        return False


@contextlib.contextmanager
def _staging(folder: Path, name: str) -> Iterator[tuple[Path, str]]:
    """A private folder inside `folder` and a unique module name for one nnodely export.

    nnodely inserts the staging folder (and, for ONNX, the .onnx path) into `sys.path` and imports
    the written module by name; both are undone here, with the bytecode it leaves behind.
    """
    _check_name(name)
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{name}-export-", dir=folder)).resolve()
    except OSError as exc:
        raise ExportError(f"{folder}: cannot create the export folder ({_one_line(exc)})") from None
    uid = f"_phvehicle_export_{uuid.uuid4().hex}"
    path_before = list(sys.path)
    try:
        yield stage, uid
    finally:
        sys.path[:] = [p for p in sys.path if p in path_before or not _inside(p, stage)]
        for key in [k for k in sys.path_importer_cache if _inside(k, stage)]:
            del sys.path_importer_cache[key]
        for key in [k for k in sys.modules if k.startswith(uid)]:  # uid and nnodely's uid_onnx
            del sys.modules[key]
        importlib.invalidate_caches()
        shutil.rmtree(stage, ignore_errors=True)


def _publish(src: Path, dst: Path) -> Path:
    if not src.is_file():
        raise ExportError(f"{dst}: nnodely did not write {src.name}")
    try:
        os.replace(src, dst)
    except OSError as exc:
        raise ExportError(f"{dst}: cannot write ({_one_line(exc)})") from None
    return dst
