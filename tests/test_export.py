"""Tests of the export layer (phvehicle.models.export): nnodely JSON round trip, standalone torch and
ONNX parity with the nnodely graph, isolation of the written files, and the examples of docs/export.md."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from phvehicle.models.evaluate import graph_windows, run_graph
from phvehicle.models.export import (
    ExportError,
    call_standalone,
    export_onnx,
    export_torch,
    inference_model,
    load_model_json,
    load_standalone,
    onnx_input_order,
    output_names,
    run_onnx,
    save_model_json,
)
from phvehicle.models.fused import export_fused, load_fused, pack_windows
from phvehicle.models.spec import load_spec
from phvehicle.models.vehicle import TARGET, build_vehicle

SCALES = dict(v_scale=15.0, trq_scale=50.0, brk_scale=5.0, grade_scale=0.03, alt_scale=1.0, s_a=0.5)
DOCS = Path(__file__).resolve().parents[1] / "docs" / "export.md"
TOL = 1e-6  # m/s^2, float32 graph vs float32 exports
N_SAMPLES = 400

# A meta-path finder that makes `import nnodely` fail: the exported files must not need it.
BLOCK_NNODELY = textwrap.dedent("""
    import sys
    class _BlockNnodely:
        def find_spec(self, name, path=None, target=None):
            if name == "nnodely" or name.startswith("nnodely."):
                raise ImportError("nnodely is blocked in this process")
            return None
    sys.meta_path.insert(0, _BlockNnodely())
    try:
        import nnodely
    except ImportError:
        pass
    else:
        raise SystemExit("nnodely was importable")
""")


def random_params(vm, seed: int) -> dict[str, np.ndarray]:
    """Plausible fitted values: signed drive kernels (neutral kernel zero), nonneg brake kernel and road
    coefficients, and a nonzero last residual layer so the residual is active."""
    rng = np.random.default_rng(seed)
    params = {name: np.asarray(vm.modely.parameters[name], dtype=np.float64) for name in vm.params}
    for name, info in vm.params.items():
        shape = params[name].shape
        if name.startswith("wd_g") and info.constraint != "zero":
            params[name] = rng.normal(0.0, 0.05, shape)
    params["wb"] = rng.uniform(0.0, 0.05, params["wb"].shape)
    params["c0"] = np.array([rng.uniform(0.05, 0.2)])
    params["c2"] = np.array([rng.uniform(0.02, 0.1)])
    params["res_W3"] = rng.normal(0.0, 0.3, params["res_W3"].shape)
    return params


def _smooth(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """A smooth random signal spanning [lo, hi]."""
    x = np.convolve(np.cumsum(rng.normal(size=n + 40)), np.ones(20) / 20, mode="valid")[:n]
    return lo + (hi - lo) * (x - x.min()) / (x.max() - x.min())


def plausible_series(seed: int, n: int = N_SAMPLES) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    gears = np.concatenate([rng.permutation(7) for _ in range(n // 140 + 1)])
    return {
        "vel": _smooth(rng, n, 5.0, 30.0),
        "trq": _smooth(rng, n, -100.0, 100.0),
        "brk": np.clip(_smooth(rng, n, -20.0, 20.0), 0.0, 20.0),
        "gear": np.repeat(gears, 20)[:n].astype(float),
        "grade": _smooth(rng, n, -0.05, 0.05),
    }


def windows_of(vm, seed: int) -> dict[str, np.ndarray]:
    ends = np.arange(max(vm.windows.values()) - 1, N_SAMPLES)
    return graph_windows(vm, plausible_series(seed), ends)


def max_diff(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float:
    assert set(a) == set(b)
    return max(float(np.abs(a[k] - b[k]).max()) for k in a)


def listing(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.fixture(scope="module")
def vehicle():
    """A fitted-looking model, built with the training losses (the export must drop them)."""
    spec = load_spec()
    base = build_vehicle(spec, SCALES)
    return build_vehicle(spec, SCALES, random_params(base, seed=1))


@pytest.fixture(scope="module")
def windows(vehicle):
    w = windows_of(vehicle, seed=2)
    assert set(np.unique(w["gear"])) == set(range(7))
    return w


@pytest.fixture(scope="module")
def reference(vehicle, windows):
    ref = run_graph(vehicle, windows)
    assert float(np.std(ref["a_res"])) > 0.01  # the residual is active
    return ref


@pytest.fixture(scope="module")
def exported(vehicle, tmp_path_factory):
    """All three exports into root/out with the working directory at root/cwd; records what changed."""
    root = tmp_path_factory.mktemp("export")
    cwd, out = root / "cwd", root / "out"
    cwd.mkdir()
    parent_before = set(os.listdir(root.parent))
    path_before, modules_before = list(sys.path), set(sys.modules)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        files = {
            "json": save_model_json(vehicle, out),
            "torch": export_torch(vehicle, out),
            "onnx": export_onnx(vehicle, out),
            "fused": export_fused(vehicle, out),
        }
    return dict(
        files=files, root=root, out=out, cwd=cwd,
        parent_before=parent_before, parent_after=set(os.listdir(root.parent)),
        root_after=listing(root), path_changes=(path_before, list(sys.path)),
        new_modules=set(sys.modules) - modules_before,
    )


def test_inference_model_drops_the_target_and_keeps_the_outputs(vehicle, windows, reference) -> None:
    rng_before = np.random.get_state()[1].copy(), torch.get_rng_state().clone()
    inf = inference_model(vehicle)
    assert np.array_equal(np.random.get_state()[1], rng_before[0]) and torch.equal(torch.get_rng_state(), rng_before[1])
    assert TARGET in vehicle.windows and TARGET not in inf.windows
    assert not inf.with_losses and sorted(inf.input_names) == sorted(vehicle.input_names)
    got = run_graph(inf, {k: v for k, v in windows.items() if k != TARGET})
    assert max_diff(got, reference) == 0.0


def test_json_roundtrip_reproduces_outputs_exactly(exported, vehicle, windows, reference) -> None:
    path = exported["files"]["json"]
    assert path == exported["out"] / "vehicle.json"
    assert TARGET not in json.loads(path.read_text())["Inputs"]
    loaded = load_model_json(path)
    assert loaded.neuralized
    assert max_diff(run_graph(replace(vehicle, modely=loaded), windows), reference) == 0.0


def test_standalone_forward_signature(exported, vehicle, windows) -> None:
    module = load_standalone(exported["files"]["torch"])
    x = {k: torch.as_tensor(windows[k][:3], dtype=torch.float32) for k in vehicle.input_names}
    with torch.no_grad():
        result = module(x)
    assert isinstance(result, tuple) and len(result) == 4
    outputs, minimize, closed_loop, connect = result
    assert minimize == {} and closed_loop == {} and connect == {}
    assert set(outputs) == set(output_names(vehicle))
    assert all(tuple(v.shape) == (3, 1, 1) for v in outputs.values())


def test_onnx_inputs_in_documented_order_with_dynamic_batch(exported, vehicle) -> None:
    import onnxruntime as ort

    session = ort.InferenceSession(str(exported["files"]["onnx"]), providers=["CPUExecutionProvider"])
    inputs = [(i.name, i.shape) for i in session.get_inputs()]
    assert [name for name, _ in inputs] == onnx_input_order(vehicle) == ["vel", "trq", "gear", "brk", "grade"]
    assert all(shape[0] == "batch_size" and shape[1:] == [vehicle.windows[name], 1] for name, shape in inputs)
    assert [o.name for o in session.get_outputs()] == output_names(vehicle)
    assert output_names(vehicle) == ["a_hat", "a_fir", "a_grade", "a_drive", "a_road", "a_brake", "a_res"]  # eq. (18) order


@pytest.mark.parametrize("batch", [64, 1])
def test_onnx_agrees_with_nnodely_at_any_batch_size(batch, exported, windows, reference) -> None:
    """A partial last batch and single-window batches (the dynamic batch axis); the full parity matrix
    of every implementation is tests/test_parity.py."""
    few = windows if batch == 64 else {k: v[:20] for k, v in windows.items()}
    ref = reference if batch == 64 else {k: v[:20] for k, v in reference.items()}
    assert batch == 1 or len(ref["a_hat"]) % 64 != 0
    assert max_diff(run_onnx(exported["files"]["onnx"], few, batch=batch), ref) < TOL


def test_standalone_runs_where_nnodely_cannot_be_imported(exported, vehicle, windows, reference, tmp_path) -> None:
    np.savez(tmp_path / "windows.npz", **{k: windows[k] for k in vehicle.input_names})
    script = BLOCK_NNODELY + textwrap.dedent(f"""
        import importlib.util
        import numpy as np, torch
        spec = importlib.util.spec_from_file_location("vehicle_standalone", {str(exported["files"]["torch"])!r})
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        model = module.TracerModel().eval()
        data = np.load({str(tmp_path / "windows.npz")!r})
        with torch.no_grad():
            outputs = model({{k: torch.as_tensor(data[k], dtype=torch.float32) for k in data.files}})[0]
        names = sorted(outputs)
        np.save({str(tmp_path / "out.npy")!r}, np.stack([outputs[k][:, 0, 0].numpy() for k in names]))
        print(",".join(names))
        assert "nnodely" not in sys.modules
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    names = proc.stdout.strip().splitlines()[-1].split(",")
    got = dict(zip(names, np.load(tmp_path / "out.npy").astype(np.float64)))
    assert max_diff(got, reference) < TOL


def test_fused_export_runs_without_phvehicle_and_agrees_with_nnodely(exported, vehicle, windows, reference, tmp_path) -> None:
    """The fused TorchScript file needs only torch; packed as its stored layout says, its outputs are
    nnodely's graph to float32 rounding, and `a_hat` (one matrix product) agrees with them."""
    module, layout = load_fused(exported["files"]["fused"])
    u, gear = pack_windows(layout, windows)
    assert u.shape == (len(gear), layout["n_u"])
    np.savez(tmp_path / "u.npz", u=u, gear=gear)
    script = BLOCK_NNODELY + textwrap.dedent(f"""
        import numpy as np, torch
        sys.modules["phvehicle"] = None  # nothing of this package either
        m = torch.jit.load({str(exported["files"]["fused"])!r}).eval()
        d = np.load({str(tmp_path / "u.npz")!r})
        u, g = torch.as_tensor(d["u"], dtype=torch.float32), torch.as_tensor(d["gear"], dtype=torch.float32)
        with torch.inference_mode():
            np.save({str(tmp_path / "all.npy")!r}, m(u, g).numpy())
            np.save({str(tmp_path / "a_hat.npy")!r}, m.a_hat(u, g).numpy())
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    full, a_hat = np.load(tmp_path / "all.npy"), np.load(tmp_path / "a_hat.npy")
    got = {k: full[:, layout["outputs"].index(k)] for k in layout["present"]}
    assert set(got) == set(reference)
    assert max_diff(got, reference) < TOL
    assert np.max(np.abs(a_hat - reference["a_hat"])) < TOL


def test_exports_write_only_into_their_folder(exported) -> None:
    out = exported["out"]
    assert exported["parent_after"] == exported["parent_before"]
    assert sorted(os.listdir(out)) == ["vehicle.json", "vehicle.onnx", "vehicle.py", "vehicle_fused.pt"]  # no staging leftovers
    assert exported["root_after"] == {"cwd", "out", "out/vehicle.json", "out/vehicle.onnx", "out/vehicle.py",
                                      "out/vehicle_fused.pt"}
    before, after = exported["path_changes"]
    assert after == before  # nnodely's sys.path insertions are undone
    assert not {m for m in exported["new_modules"] if "phvehicle_export" in m or m.startswith("vehicle")}
    assert {p.name for p in exported["files"].values()} == {"vehicle.json", "vehicle.py", "vehicle.onnx", "vehicle_fused.pt"}


def test_repeated_exports_in_one_process_are_independent(exported, vehicle, windows, reference, tmp_path,
                                                         monkeypatch) -> None:
    monkeypatch.setattr(sys, "dont_write_bytecode", False)  # as on a default Python: no __pycache__ may appear
    other = build_vehicle(load_spec(), SCALES, random_params(vehicle, seed=11))
    other_ref = run_graph(other, windows)
    assert max_diff(other_ref, reference) > 0.05

    first = load_standalone(export_torch(vehicle, tmp_path))  # same folder and name, one after the other
    second_path = export_torch(other, tmp_path)
    assert max_diff(call_standalone(first, windows), reference) < TOL
    assert max_diff(call_standalone(load_standalone(second_path), windows), other_ref) < TOL  # no stale module or bytecode

    onnx_path = export_onnx(other, tmp_path)  # same name as the module fixture's export
    assert max_diff(run_onnx(onnx_path, windows), other_ref) < TOL
    assert max_diff(run_onnx(exported["files"]["onnx"], windows), reference) < TOL
    assert sorted(os.listdir(tmp_path)) == ["vehicle.onnx", "vehicle.py"]


def test_errors_are_one_line_export_errors(exported, vehicle, windows, tmp_path) -> None:
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{}")
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    cases = [
        (lambda: load_model_json(tmp_path / "missing.json"), "model JSON not found"),
        (lambda: load_model_json(bad_json), "nnodely"),
        (lambda: export_torch(vehicle, not_a_folder), "cannot create the export folder"),
        (lambda: run_onnx(exported["files"]["onnx"], {k: v for k, v in windows.items() if k != "trq"}), "missing input 'trq'"),
        (lambda: run_onnx(exported["files"]["onnx"], {**windows, "trq": windows["trq"][:, 1:]}),
         re.escape("input 'trq' expected [batch, 26, 1] but got [") ),
        (lambda: call_standalone(load_standalone(exported["files"]["torch"]), {k: v for k, v in windows.items() if k != "brk"}),
         "missing input 'brk'"),
        (lambda: call_standalone(load_standalone(exported["files"]["torch"]), {**windows, "vel": windows["vel"][:, :, 0]}),
         re.escape("input 'vel': expected [batch, samples, dim]")),
        (lambda: load_standalone(tmp_path / "missing.py"), "cannot read exported module"),
    ]
    for call, message in cases:
        with pytest.raises(ExportError, match=message) as info:
            call()
        assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="plain file stem"):
        export_torch(vehicle, tmp_path, name="../escape")


def _doc_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", DOCS.read_text(encoding="utf-8"), flags=re.S)


def test_docs_examples_run_without_nnodely(exported, tmp_path) -> None:
    blocks = _doc_blocks()
    assert len(blocks) == 4
    (tmp_path / "export").mkdir()
    for key in ("torch", "onnx", "fused"):
        src = exported["files"][key]
        (tmp_path / "export" / src.name).write_bytes(src.read_bytes())
    script = BLOCK_NNODELY + "\n".join(blocks) + "\nassert 'nnodely' not in sys.modules\nprint('docs ok')\n"
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().endswith("docs ok")
