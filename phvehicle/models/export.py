"""Export of a fitted vehicle: nnodely JSON, a standalone torch module and ONNX, plus their runners.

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
import math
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
_OUTPUT_ORDER = ("a_hat", "a_fir", "a_drive", "a_road", "a_brake", "a_grade", "a_res")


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

    live = vm.modely._model.all_parameters
    params = {name: live[name].detach().cpu().double().numpy() for name in live.keys()}
    with _rng_preserved():
        out = build_vehicle(vm.spec, vm.scales, params, with_losses=False,
                            workspace=None if workspace is None else str(workspace))
    rebuilt = out.modely._model.all_parameters
    for name, value in params.items():
        if name not in rebuilt or not np.array_equal(rebuilt[name].detach().cpu().double().numpy(), value):
            raise ExportError(f"inference model: parameter '{name}' was not carried over by build_vehicle")
    return out


def _inference(vm: VehicleModel) -> VehicleModel:
    return inference_model(vm) if vm.with_losses else vm


def onnx_input_order(vm: VehicleModel) -> list[str]:
    """Inputs of the inference graph in ONNX order: vel, trq, gear, brk, grade, alt (those present)."""
    names = vm.input_names
    return [n for n in _INPUT_ORDER if n in names] + [n for n in names if n not in _INPUT_ORDER]


def output_names(vm: VehicleModel) -> list[str]:
    """Outputs of the inference graph: a_hat first, then a_fir and the channel accelerations."""
    present = set(_nn_call("reading the model outputs", lambda: vm.modely.json["Outputs"].keys()))
    return [n for n in _OUTPUT_ORDER if n in present] + sorted(present - set(_OUTPUT_ORDER))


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
    from phvehicle.models.nn import nn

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
    """Call nnodely; any exception becomes a one-line ExportError naming the step."""
    try:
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


# --------------------------------------------------------------------------------------------------
# fast inference (single-sample MPC calls and large batches)
#
# nnodely's standalone module evaluates the graph op by op (window selection as einsum with 0/1
# matrices, one FIR per gear, one-hot built by slicing): ~200 small ops, ~3-7 ms per call whatever
# the batch. Two faster evaluators of the same graph:
#
# - `trace_standalone`: the standalone module traced with positional inputs, frozen and optimised
#   for inference (same ops, less Python): ~1.4 ms per single-sample call.
# - `FusedVehicle`: the inference graph folded algebraically. Every window selection, normalisation
#   and first-layer FIR/Linear of every channel is linear in the raw input windows, so they collapse
#   into one matrix `A`; what stays is the gear membership (nnodely's Rectangular Fuzzify, replicated
#   exactly), the residual's later layers and the road load polynomial. Built from the live
#   parameters of the inference graph. Tested against nnodely's graph (tests/test_benchmarks.py):
#   float64 agrees to ~1e-15 m/s^2, float32 within 1e-6 (the residual's float32 rounding).

FUSED_OUTPUTS = ("a_hat", "a_fir", "a_drive", "a_road", "a_brake", "a_grade", "a_res")


def _f32(x: float) -> float:
    """A constant as the graph holds it (nnodely keeps Constants in float32)."""
    return float(np.float32(x))


class FusedPlan:
    """The folded inference graph as float64 arrays (see `fused_plan`).

    u = concatenation of the raw input windows (every input except the gear), flattened per input
    as window[sample, dim]. Then, with m = Rectangular membership (one-hot) of the newest gear sample:

        y = u @ A                                   # [h0 residual pre-activation | drive per gear | brake | grade]
        z = tanh(y[:h0] + m @ G1 + b1); z = tanh(z @ W + b) ...;  f = z @ W_last + b_last
        a_res = B tanh(f);  a_drive = sum_g m_g y_drive,g;  a_road = c0 + c1 v~ + c2 v~^2 (v = newest vel)
    """

    def __init__(self) -> None:
        self.inputs: list[tuple[str, int, int]] = []  # (name, samples, dim) in u order
        self.offsets: dict[str, int] = {}
        self.n_u = 0
        self.gear_input: str | None = None
        self.centers = np.zeros(0)
        self.h0 = 0
        self.A = np.zeros((0, 0))
        self.G1 = np.zeros((0, 0))  # membership -> first layer
        self.b1 = np.zeros(0)
        self.layers: list[tuple[np.ndarray, np.ndarray]] = []  # later residual layers (W, b); last has no tanh
        self.bound = 0.0
        self.col_drive: slice | None = None
        self.col_brake: int | None = None
        self.col_grade: int | None = None
        self.grade_bias = 0.0
        self.road: dict[int, float] = {}  # power -> coefficient
        self.v_index: int | None = None  # index in u of the newest speed sample
        self.v_scale = 1.0
        self.outputs: tuple[str, ...] = ()


def fused_plan(vm: VehicleModel) -> FusedPlan:
    """Fold the inference graph of `vm` (its live parameters) into a `FusedPlan`.

    Mirrors `phvehicle.models.channels` and `vehicle.momentum_balance`; unsupported residual
    features raise ExportError (use `trace_standalone` then).
    """
    from phvehicle.models.channels import G, gear_centers
    from phvehicle.models.vehicle import TARGET

    spec, scales = vm.spec, vm.scales
    live = vm.modely._model.all_parameters
    P = {n: live[n].detach().cpu().double().numpy() for n in live.keys()}
    sizes = {n: int(d["ntot"]) for n, d in vm.modely._model_def["Inputs"].items() if n != TARGET}
    dims = {n: int(d["dim"]) for n, d in vm.modely._model_def["Inputs"].items() if n != TARGET}
    plan = FusedPlan()
    plan.gear_input = "gear" if "gear" in sizes else None
    for name in onnx_input_order(vm):
        if name == plan.gear_input:
            continue
        plan.inputs.append((name, sizes[name], dims[name]))
        plan.offsets[name] = plan.n_u
        plan.n_u += sizes[name] * dims[name]
    plan.centers = np.asarray(gear_centers(spec), dtype=np.float64)
    n_c = plan.centers.size
    sc = {k: _f32(v) for k, v in scales.items()}
    n_h = spec.n_h

    def rows(name: str, first: int, count: int) -> np.ndarray:
        """u indices of samples [ntot-first, ntot-first+count) of a 1-dim input window."""
        if dims[name] != 1:
            raise ExportError(f"fused evaluator: input '{name}' has dim {dims[name]}, expected 1")
        start = plan.offsets[name] + sizes[name] - first
        return np.arange(start, start + count)

    residual = "residual" in vm.channels
    h0 = spec.residual.hidden[0] if residual else 0
    plan.h0 = h0
    cols = h0
    if "drive" in vm.channels:
        plan.col_drive = slice(cols, cols + n_c)
        cols += n_c
    if "brake" in vm.channels:
        plan.col_brake = cols
        cols += 1
    if "grade" in vm.channels:
        plan.col_grade = cols
        cols += 1
    A = np.zeros((plan.n_u, cols))
    plan.G1 = np.zeros((n_c, h0))
    if residual:
        vh = spec.residual.velocity_history
        trq, brk = spec.drive.input, spec.brake.input
        for f in spec.residual.features:
            W = P.get(f"res_W1_{f}")
            if f == "drive_history" and trq in sizes:
                A[rows(trq, n_h, n_h), :h0] += W / sc["trq_scale"]
            elif f == "drive_increments" and trq in sizes:
                A[rows(trq, n_h, n_h), :h0] += W / sc["trq_scale"]
                A[rows(trq, n_h + 1, n_h), :h0] -= W / sc["trq_scale"]
            elif f == "brake_history" and brk in sizes:
                A[rows(brk, n_h, n_h), :h0] += W / sc["brk_scale"]
            elif f == "altitude" and "grade" in sizes:
                A[rows("grade", vh, vh), :h0] += W / sc["grade_scale"]
            elif f == "altitude" and "alt" in sizes:
                start = plan.offsets["alt"] + (sizes["alt"] - 1) * dims["alt"]
                A[start:start + dims["alt"], :h0] += W / sc["alt_scale"]
            elif f == "velocity_history":
                A[rows("vel", vh, vh), :h0] += W / sc["v_scale"]
            elif f == "velocity":
                A[rows("vel", 1, 1), :h0] += W / sc["v_scale"]
            elif f == "gear_onehot" and plan.gear_input is not None:
                plan.G1 += W
            elif W is not None:
                raise ExportError(f"fused evaluator: residual feature '{f}' is not supported")
        plan.b1 = P["res_b1"].reshape(h0)
        sizes_mlp = [*spec.residual.hidden, 1]
        for i in range(1, len(sizes_mlp)):
            plan.layers.append((P[f"res_W{i + 1}"].reshape(sizes_mlp[i - 1], sizes_mlp[i]),
                                P[f"res_b{i + 1}"].reshape(sizes_mlp[i])))
        plan.bound = _f32(spec.residual.bound_mps2)
    if plan.col_drive is not None:
        r = rows(spec.drive.input, n_h, n_h)
        for j, g in enumerate(gear_centers(spec)):
            A[r, plan.col_drive.start + j] = P[f"wd_g{g}"].reshape(n_h) / sc["trq_scale"]
    if plan.col_brake is not None:
        A[rows(spec.brake.input, n_h, n_h), plan.col_brake] = P["wb"].reshape(n_h) / sc["brk_scale"]
    if plan.col_grade is not None:
        if spec.grade.mode == "profile":
            A[rows("grade", 1, 1), plan.col_grade] = _f32(-G)
        else:
            start = plan.offsets["alt"] + (sizes["alt"] - 1) * dims["alt"]
            A[start:start + dims["alt"], plan.col_grade] = P["wg"].reshape(-1) / sc["alt_scale"]
            plan.grade_bias = float(P["bg"].reshape(-1)[0])
    if "road" in vm.channels:
        plan.road = {{"c0": 0, "c1": 1, "c2": 2}[t]: float(P[t].reshape(-1)[0]) for t in spec.road.terms}
        plan.v_index = int(rows("vel", 1, 1)[0])
        plan.v_scale = sc["v_scale"]
    plan.A = A
    plan.outputs = tuple(n for n in FUSED_OUTPUTS if n in set(output_names(vm)))
    return plan


class FusedVehicle(torch.nn.Module):
    """The fused evaluator of a `FusedPlan` as a small torch module (TorchScript-able).

    `forward(u, gear)`: u [B, n_u] (see `pack`), gear [B] -> float64 [B, 7] with the columns of
    `FUSED_OUTPUTS` (a_hat, a_fir, a_drive, a_road, a_brake, a_grade, a_res); an absent channel is 0.
    Helpers: `predict(windows)` (dict of [N, samples, dim] arrays, like `call_standalone`) and
    `step(windows)` (a_hat of one sample in float64 numpy, no torch dispatch: the MPC path).

    The gear membership is an exact one-hot (nnodely's Rectangular borders partition the real line),
    so the first layer's gear term is a row gather. The backbone (linear in u) is always evaluated in
    float64: it is cheap and keeps the float32 model within float32 rounding of the residual alone.
    `dtype` is that of the residual MLP. In float32 the hidden tanh layers run as
    tanh(x) = 2 sigmoid(2x) - 1 with the factors folded into the weights (torch's float32 sigmoid is
    ~2.5x faster than its tanh on this CPU); float64 keeps tanh.
    """

    def __init__(self, plan: FusedPlan, dtype: torch.dtype = torch.float32) -> None:
        from phvehicle.models.vehicle import balance_signs, momentum_balance

        super().__init__()
        self.plan = plan
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype)  # noqa: E731
        t64 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=torch.float64)  # noqa: E731
        h0 = plan.h0
        self.h0 = h0
        self.n_c = int(plan.centers.size)
        self.sig = dtype == torch.float32 and h0 > 0
        k = 2.0 if self.sig else 1.0
        c = plan.centers
        mids = [c[i] + abs(c[i + 1] - c[i]) / 2 for i in range(c.size - 1)]
        self.register_buffer("mids", torch.as_tensor(np.asarray(mids, dtype=np.float64), dtype=dtype))
        self.register_buffer("A_res", t(k * plan.A[:, :h0]))
        self.register_buffer("A_bb", t64(plan.A[:, h0:]))  # `forward` keeps the backbone in float64 (exact, cheap)
        self.register_buffer("G1b", t(k * (plan.G1 + plan.b1[None, :])) if h0 else t(np.zeros((self.n_c, 1))))
        ws, bs = [], []
        prev = 2.0 if self.sig else 1.0  # the previous layer's output is 2 s - 1
        for i, (w, b) in enumerate(plan.layers):
            last = i == len(plan.layers) - 1
            scale = 1.0 if last or not self.sig else 2.0
            if self.sig:  # (2 s - 1) @ w + b = s @ 2w + (b - colsum w), then x2 unless last
                ws.append(t(scale * prev * w))
                bs.append(t(scale * (b - w.sum(axis=0))))
            else:
                ws.append(t(w))
                bs.append(t(b))
        self.n_layers = len(ws)
        ws = ws or [torch.zeros(1, 1, dtype=dtype)]
        bs = bs or [torch.zeros(1, dtype=dtype)]
        self.Ws = torch.nn.ParameterList([torch.nn.Parameter(w, requires_grad=False) for w in ws])
        self.bs = torch.nn.ParameterList([torch.nn.Parameter(b, requires_grad=False) for b in bs])
        self.bound = float(plan.bound)
        self.has_res = h0 > 0
        d = 0
        self.d0 = d if plan.col_drive is not None else -1
        d += self.n_c if plan.col_drive is not None else 0
        self.cb = d if plan.col_brake is not None else -1
        d += 1 if plan.col_brake is not None else 0
        self.cg = d if plan.col_grade is not None else -1
        self.grade_bias = float(plan.grade_bias)
        self.vi = plan.v_index if plan.v_index is not None else -1
        self.v_scale = float(plan.v_scale)
        self.c = [float(plan.road.get(p, 0.0)) for p in (0, 1, 2)]
        self.has_road = bool(plan.road)
        self.dtype_ = dtype
        # the channels enter eq. (18) with the signs `momentum_balance` gives them (read off it, not restated)
        sign = balance_signs()
        self.s_grade, self.s_drive, self.s_road, self.s_brake, self.s_res = (
            sign["grade"], sign["drive"], sign["road"], sign["brake"], sign["residual"])
        # the a_hat-only path: eq. (18) is linear in u for a given gear except for c2 v~^2, so the
        # backbone folds into one column per gear, A_lin (drive of that gear, brake, grade, c1 v~),
        # a constant (c0, grade bias) and c2 v~^2; momentum_balance itself combines the columns
        n_c, n_u = self.n_c, plan.n_u
        e_v = np.zeros((n_u, 1))
        if plan.road and plan.v_index is not None:
            e_v[plan.v_index, 0] = plan.road.get(1, 0.0) / plan.v_scale
        lin = momentum_balance(
            grade=plan.A[:, [plan.col_grade]] if plan.col_grade is not None else None,
            drive=plan.A[:, plan.col_drive] if plan.col_drive is not None else None,
            road=e_v if plan.road else None,
            brake=plan.A[:, [plan.col_brake]] if plan.col_brake is not None else None,
        )
        lin = np.zeros((n_u, n_c)) + (0.0 if lin is None else lin)
        const = momentum_balance(grade=plan.grade_bias if plan.col_grade is not None else None,
                                 road=plan.road.get(0, 0.0) if plan.road else None)
        const = 0.0 if const is None else float(const)
        c2 = momentum_balance(road=plan.road.get(2, 0.0) / plan.v_scale ** 2) if plan.road else 0.0
        self.c2s = float(c2)  # a_hat gets + c2s v^2
        # float32: one matrix [A_res | A_lin] for residual and backbone; float64 keeps them apart
        self.one_matmul = dtype == torch.float32 and h0 > 0
        self.register_buffer("A_lin", t64(lin))
        self.register_buffer("A_all", t(np.concatenate([k * plan.A[:, :h0], lin], axis=1)))
        self.register_buffer("lin_bias", t64(np.full(n_c, const)))
        self.register_buffer("lin_bias32", t(np.full(n_c, const)))
        # numpy copies for `step`
        self._np = dict(mids=np.asarray(mids, dtype=np.float64), A=np.concatenate([plan.A[:, :h0], lin], axis=1),
                        G1b=plan.G1 + plan.b1[None, :] if h0 else None, layers=plan.layers, const=const,
                        c2s=self.c2s)

    def _mlp(self, z: torch.Tensor) -> torch.Tensor:
        """Delta a_res = B tanh(f) from the first layer's pre-activation z [B, h0]."""
        z = torch.sigmoid(z) if self.sig else torch.tanh(z)
        for i, (w, b) in enumerate(zip(self.Ws, self.bs)):
            z = torch.addmm(b, z, w)
            if i < self.n_layers - 1:
                z = torch.sigmoid(z) if self.sig else torch.tanh(z)
        return self.bound * torch.tanh(z[:, 0])

    def forward(self, u: torch.Tensor, gear: torch.Tensor) -> torch.Tensor:
        B = u.shape[0]
        idx = torch.bucketize(gear.reshape(B), self.mids, right=True)
        u64 = u.to(torch.float64)
        y = u64 @ self.A_bb
        zero = torch.zeros(B, dtype=torch.float64, device=u.device)
        if self.has_res:
            a_res = self._mlp(torch.addmm(self.G1b[idx], u, self.A_res)).to(torch.float64)
        else:
            a_res = zero
        if self.d0 >= 0:
            a_drive = y[:, self.d0:self.d0 + self.n_c].gather(1, idx.reshape(B, 1))[:, 0]
        else:
            a_drive = zero
        a_brake = y[:, self.cb] if self.cb >= 0 else zero
        a_grade = y[:, self.cg] + self.grade_bias if self.cg >= 0 else zero
        if self.has_road:
            v = u64[:, self.vi] / self.v_scale
            a_road = self.c[0] + self.c[1] * v + self.c[2] * (v * v)
        else:
            a_road = zero
        a_fir = self.s_grade * a_grade + self.s_drive * a_drive + self.s_road * a_road + self.s_brake * a_brake
        return torch.stack([a_fir + self.s_res * a_res, a_fir, a_drive, a_road, a_brake, a_grade, a_res], dim=1)

    @torch.jit.export
    def a_hat(self, u: torch.Tensor, gear: torch.Tensor) -> torch.Tensor:
        """a_hat only [B] (the MPC / simulation path: fewer ops than `forward`); float64 output.

        In float32 one matrix product gives the residual's first layer and every gear's backbone."""
        B = u.shape[0]
        idx = torch.bucketize(gear.reshape(B), self.mids, right=True)
        if self.one_matmul:
            y = u @ self.A_all
            a = (y[:, self.h0:] + self.lin_bias32).gather(1, idx.reshape(B, 1))[:, 0]
            if self.vi >= 0:
                v = u[:, self.vi]
                a = a + self.c2s * (v * v)
            return (a + self.s_res * self._mlp(y[:, :self.h0] + self.G1b[idx])).to(torch.float64)
        u64 = u.to(torch.float64)
        a = torch.addmm(self.lin_bias, u64, self.A_lin).gather(1, idx.reshape(B, 1))[:, 0]
        if self.vi >= 0:
            v = u64[:, self.vi]
            a = a + self.c2s * (v * v)
        if self.has_res:
            a = a + self.s_res * self._mlp(torch.addmm(self.G1b[idx], u, self.A_res)).to(torch.float64)
        return a

    # ---- array helpers ---------------------------------------------------------------------------

    def pack(self, windows: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """u [N, n_u] and the newest gear [N] from windows {name: [N, samples, dim]} (extra names ignored)."""
        return pack_windows(self.layout(), windows)

    def layout(self) -> dict[str, Any]:
        """How `forward` / `a_hat` read their inputs and name their outputs (stored with `export_fused`)."""
        p = self.plan
        return {"inputs": [{"name": n, "samples": k, "dim": d, "offset": p.offsets[n]} for n, k, d in p.inputs],
                "n_u": p.n_u, "gear_input": p.gear_input, "outputs": list(FUSED_OUTPUTS), "present": list(p.outputs),
                "dtype": str(self.dtype_).replace("torch.", "")}

    def run(self, u: torch.Tensor, gear: torch.Tensor) -> torch.Tensor:
        """`forward` through the TorchScript-compiled copy when there is one."""
        scripted = getattr(self, "_scripted", None)
        return scripted(u, gear) if scripted is not None else self(u, gear)

    def run_a_hat(self, u: torch.Tensor, gear: torch.Tensor) -> torch.Tensor:
        """`a_hat` through the TorchScript-compiled copy when there is one."""
        scripted = getattr(self, "_scripted", None)
        return scripted.a_hat(u, gear) if scripted is not None else self.a_hat(u, gear)

    def predict(self, windows: Mapping[str, np.ndarray], batch: int = BATCH) -> dict[str, np.ndarray]:
        """Every output per window, float64 arrays (N,), like `call_standalone` (only present outputs)."""
        u, gear = self.pack(windows)
        chunks = []
        with torch.inference_mode():
            for lo in range(0, max(len(u), 1), batch):
                out = self.run(torch.as_tensor(u[lo:lo + batch], dtype=self.dtype_),
                               torch.as_tensor(gear[lo:lo + batch], dtype=self.dtype_))
                chunks.append(out.double().numpy())
        out = np.concatenate(chunks)
        return {k: out[:, FUSED_OUTPUTS.index(k)].copy() for k in self.plan.outputs}

    def predict_a_hat(self, windows: Mapping[str, np.ndarray], batch: int = BATCH) -> np.ndarray:
        """a_hat per window (float64 array), by the `a_hat` path."""
        u, gear = self.pack(windows)
        out = []
        with torch.inference_mode():
            for lo in range(0, max(len(u), 1), batch):
                out.append(self.run_a_hat(torch.as_tensor(u[lo:lo + batch], dtype=self.dtype_),
                                          torch.as_tensor(gear[lo:lo + batch], dtype=self.dtype_)).double().numpy())
        return np.concatenate(out)

    def step(self, windows: Mapping[str, np.ndarray]) -> float:
        """a_hat of one sample in float64 numpy (each window [1, samples, dim] or [samples, dim])."""
        p, q = self.plan, self._np
        u = np.concatenate([np.ravel(windows[name]) for name, _, _ in p.inputs]).astype(np.float64, copy=False)
        idx = int(np.searchsorted(q["mids"], np.ravel(windows[p.gear_input])[-1], side="right")) \
            if p.gear_input is not None else 0
        y = u @ q["A"]
        h0 = p.h0
        a = float(y[h0 + idx]) + q["const"]
        if self.vi >= 0:
            a += q["c2s"] * u[self.vi] * u[self.vi]
        if h0:
            z = np.tanh(y[:h0] + q["G1b"][idx])
            layers = q["layers"]
            for w, b in layers[:-1]:
                z = np.tanh(z @ w + b)
            w, b = layers[-1]
            a += self.s_res * p.bound * math.tanh(float(z @ w[:, 0]) + float(b[0]))
        return a


def pack_windows(layout: Mapping[str, Any], windows: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The fused evaluator's inputs: u [N, n_u] (every window but the gear's, flattened as
    window[sample, dim], in `layout` order) and the newest gear sample [N]. Needs only numpy."""
    parts = []
    for entry in layout["inputs"]:
        name, samples, dim = entry["name"], int(entry["samples"]), int(entry["dim"])
        if name not in windows:
            raise ExportError(f"fused evaluator: missing input '{name}'")
        x = np.asarray(windows[name])
        if x.ndim != 3 or x.shape[1:] != (samples, dim):
            raise ExportError(f"fused evaluator: input '{name}' expected [batch, {samples}, {dim}] "
                              f"but got {list(x.shape)}")
        parts.append(x.reshape(x.shape[0], samples * dim))
    u = np.concatenate(parts, axis=1)
    gear_input = layout.get("gear_input")
    if gear_input is None:
        return u, np.zeros(u.shape[0])
    if gear_input not in windows:
        raise ExportError(f"fused evaluator: missing input '{gear_input}'")
    g = np.asarray(windows[gear_input])
    return u, g.reshape(g.shape[0], -1)[:, -1]


FUSED_LAYOUT = "layout.json"  # the extra file of a fused export that holds `FusedVehicle.layout()`


def export_fused(vm: VehicleModel, folder: Path, name: str = "vehicle") -> Path:
    """The fused evaluator (float32 residual, TorchScript) -> folder/name_fused.pt, which needs only torch.

    `m = torch.jit.load(path)`; `m.a_hat(u, gear)` -> a_hat [B] (float64) and `m(u, gear)` -> [B, 7]
    (`FUSED_OUTPUTS`), with u and gear float32 as `pack_windows` builds them from the layout stored
    in the file (`load_fused` returns both).
    """
    import json

    fused = fused_model(vm, torch.float32)
    if fused._scripted is None:  # type: ignore[attr-defined]
        raise ExportError("fused evaluator: TorchScript compilation failed")
    with _staging(folder, f"{name}_fused") as (stage, uid):
        path = stage / f"{uid}.pt"
        torch.jit.save(fused._scripted, str(path), _extra_files={FUSED_LAYOUT: json.dumps(fused.layout())})  # type: ignore[attr-defined]
        return _publish(path, Path(folder) / f"{name}_fused.pt")


def load_fused(path: Path) -> tuple[torch.jit.ScriptModule, dict[str, Any]]:
    """A fused export and its input layout (for `pack_windows`)."""
    import json

    extra = {FUSED_LAYOUT: ""}
    try:
        module = torch.jit.load(str(path), _extra_files=extra)
    except (OSError, RuntimeError) as exc:
        raise ExportError(f"{path}: cannot load the fused evaluator ({_one_line(exc)})") from None
    return module.eval(), json.loads(extra[FUSED_LAYOUT])


def fused_model(vm: VehicleModel, dtype: torch.dtype = torch.float32, script: bool = True) -> FusedVehicle:
    """The fused evaluator of `vm`'s inference graph, in eval mode (TorchScript-compiled forward with
    `script`; the `pack` / `predict` / `step` helpers stay on the returned Python object)."""
    fused = FusedVehicle(fused_plan(_inference(vm)), dtype).eval()
    if script:
        try:
            fused._scripted = torch.jit.script(fused)  # type: ignore[attr-defined]
        except Exception:  # noqa: BLE001 (scripting is an optimisation; eager works the same)
            fused._scripted = None  # type: ignore[attr-defined]
    return fused


class _Positional(torch.nn.Module):
    """Wraps a standalone module's dict forward as forward(*inputs) -> a_hat [B, 1, 1]."""

    def __init__(self, module: torch.nn.Module, names: list[str], output: str) -> None:
        super().__init__()
        self.module, self.names, self.output = module, names, output

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.module(dict(zip(self.names, inputs)))[0][self.output]


def trace_standalone(module: torch.nn.Module, example: Mapping[str, np.ndarray], output: str = "a_hat",
                     order: list[str] | None = None) -> tuple[torch.jit.ScriptModule, list[str]]:
    """The standalone module traced with positional inputs, frozen and optimised for inference.

    `example` gives one window per input ([1, samples, dim]); returns the traced module and its input
    order (call it as traced(*tensors)). Tracing fixes no batch size: the graph has none baked in.
    """
    names = list(order or example.keys())
    args = tuple(torch.as_tensor(np.asarray(example[n]), dtype=torch.float32) for n in names)
    with torch.no_grad():
        traced = torch.jit.trace(_Positional(module.eval(), names, output).eval(), args, check_trace=False)
        frozen = torch.jit.optimize_for_inference(torch.jit.freeze(traced))
    return frozen, names
