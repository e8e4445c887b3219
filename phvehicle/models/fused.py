"""The fused evaluator: the inference graph of eq. (18) folded algebraically (a derived implementation).

nnodely's standalone module evaluates the graph op by op (window selection as einsum with 0/1
matrices, one FIR per gear, one-hot built by slicing): ~200 small ops, ~3-7 ms per call whatever the
batch. Every window selection, normalisation and first-layer FIR/Linear of every channel is linear in
the raw input windows, so they collapse into one matrix `A`; what stays is the gear membership
(nnodely's Rectangular Fuzzify, replicated exactly), the residual's later layers and the quadratic
speed term of the road load. Each backbone channel kind folds itself (`registry.ChannelKind.fold`);
the residual's MLP is folded here. Built from the live parameters of the inference graph and tested
against it (tests/test_parity.py): float64 agrees to ~1e-15 m/s^2, float32 within 1e-6.
"""

from __future__ import annotations

import gc
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
import torch

from phvehicle.models.export import BATCH, ExportError, _inference, _one_line, _publish, _staging, onnx_input_order, output_names
from phvehicle.models.inputmaps import motion_gate, pedal_hyperbola, pedal_ramps

if TYPE_CHECKING:
    from phvehicle.models.vehicle import VehicleModel

FUSED_LAYOUT = "layout.json"  # the extra file of a fused export that holds `FusedVehicle.layout()`


def _f32(x: float) -> float:
    """A constant as the graph holds it (nnodely keeps Constants in float32)."""
    return float(np.float32(x))


class FusedPlan:
    """The folded inference graph as float64 arrays (see `fused_plan`).

    u = concatenation of the raw input windows (every input except the gear), flattened per input
    as window[sample, dim]. Then, with g = index of the Rectangular membership of the newest gear:

        y = u @ A                       # [h0 residual pre-activation | the backbone kinds' columns]
        a_c = y[base_c + (g if gated_c)] + const_c + v2_c v_k^2      for every backbone kind c
        z = tanh(y[:h0] + G1[g] + b1); z = tanh(z @ W + b) ...;  a_res = B tanh(z @ W_last + b_last)

    `kinds` lists every registered kind in eq. (18) order as (name, base, gated, const, v2, sign,
    backbone); a kind absent from the spec points at a zero column.
    """

    def __init__(self) -> None:
        self.inputs: list[tuple[str, int, int]] = []  # (name, samples, dim) in u order
        self.offsets: dict[str, int] = {}
        self.n_u = 0
        self.gear_input: str | None = None
        # the brake's motion gate (eq. 31 amended), applied to the raw brake window when u is packed, so
        # everything after stays linear in u: {"brake", "speed", "taps", "speed_mps"} or None
        self.brake_gate: dict[str, Any] | None = None
        # the drive's pedal map (eq. 29 extended): the ramp windows max(T - kappa_j, 0), derived from the command
        # window when u is packed and placed in u as inputs of their own: {"command", "knots", "taps", "names"}
        self.pedal_map: dict[str, Any] | None = None
        self.centers = np.zeros(0)
        self.h0 = 0
        self.A = np.zeros((0, 0))
        self.G1 = np.zeros((0, 0))  # membership -> first layer
        self.b1 = np.zeros(0)
        self.layers: list[tuple[np.ndarray, np.ndarray]] = []  # later residual layers (W, b); last has no tanh
        self.bound = 0.0
        self.inverse_mass = np.ones(0)  # 1 / gamma_m per gear center (eq. 18 amended; ones: the paper's static mass)
        self.kinds: list[tuple[str, int, bool, float, float, int, bool]] = []
        self.folds: dict[str, Any] = {}  # present backbone kind -> its `registry.Fold`
        self.v_index: int | None = None  # index in u of the newest speed sample (quadratic terms)
        self.columns: tuple[str, ...] = ()  # the outputs of `FusedVehicle.forward`, in order
        self.outputs: tuple[str, ...] = ()  # those the inference graph has


def fused_plan(vm: VehicleModel) -> FusedPlan:
    """Fold the inference graph of `vm` (its live parameters) into a `FusedPlan`.

    Mirrors the channel builders through each kind's fold; unsupported residual features and kinds
    without a fold raise ExportError.
    """
    from phvehicle.models import nnadapter
    from phvehicle.models.channels import gear_centers, inverse_mass_factors
    from phvehicle.models.registry import FoldContext, kinds, present
    from phvehicle.models.vehicle import TARGET

    spec, scales = vm.spec, vm.scales
    if spec.vehicle.trip_mass:
        raise ExportError("fused evaluator: a declared trip mass ([vehicle] trip_mass) is not folded; "
                          "use the torch or ONNX export, which take the input 'mass'")
    P = nnadapter.live_parameters(vm.modely)
    dims_all = nnadapter.input_dims(vm.modely)
    sizes = {n: k for n, k in nnadapter.input_windows(vm.modely).items() if n != TARGET}
    dims = {n: d for n, d in dims_all.items() if n != TARGET}
    plan = FusedPlan()
    plan.gear_input = "gear" if "gear" in sizes else None
    if spec.brake.motion_gate and spec.brake.input in sizes:
        plan.brake_gate = {"brake": spec.brake.input, "speed": "vel", "taps": spec.n_h,
                           "speed_mps": float(spec.brake.gate_speed_mps)}
    for name in onnx_input_order(vm):
        if name == plan.gear_input:
            continue
        plan.inputs.append((name, sizes[name], dims[name]))
        plan.offsets[name] = plan.n_u
        plan.n_u += sizes[name] * dims[name]
    if spec.drive.enabled and spec.drive.pedal_map:
        trq = spec.drive.input
        plan.pedal_map = {"command": trq, "knots": [float(k) for k in spec.drive.pedal_knots], "taps": spec.n_h,
                          "names": [f"{trq}_pm{j}" for j in range(1, len(spec.drive.pedal_knots) + 1)],
                          "hyperbola": {"name": f"{trq}_pv", "speed": "vel", "knee_mps": float(spec.drive.pedal_knee_mps)}
                          if spec.drive.pedal_power else None}
        for name in plan.pedal_map["names"] + ([f"{trq}_pv"] if spec.drive.pedal_power else []):
            sizes[name], dims[name] = spec.n_h, 1
            plan.inputs.append((name, spec.n_h, 1))
            plan.offsets[name] = plan.n_u
            plan.n_u += spec.n_h
    plan.centers = np.asarray(gear_centers(spec), dtype=np.float64)
    n_c = plan.centers.size
    inv_m = inverse_mass_factors(spec)
    plan.inverse_mass = np.ones(n_c) if inv_m is None else np.array([_f32(x) for x in inv_m])  # as the graph's Constants
    sc = {k: _f32(v) for k, v in scales.items()}

    def rows(name: str, first: int, count: int) -> np.ndarray:
        if dims[name] != 1:
            raise ExportError(f"fused evaluator: input '{name}' has dim {dims[name]}, expected 1")
        start = plan.offsets[name] + sizes[name] - first
        return np.arange(start, start + count)

    def last_row(name: str) -> slice:
        start = plan.offsets[name] + (sizes[name] - 1) * dims[name]
        return slice(start, start + dims[name])

    fc = FoldContext(spec, P, sc, plan.n_u, n_c, rows, last_row, lambda n: n in sizes,
                     lambda t: _derived(plan.pedal_map, t))
    on = {k.name for k in present(spec)}
    h0 = spec.residual.hidden[0] if "residual" in on else 0
    plan.h0 = h0
    blocks = [np.zeros((plan.n_u, h0))]
    col = h0
    for k in kinds():
        if not k.backbone:
            if k.name in on and k.name != "residual":
                raise ExportError(f"fused evaluator: channel '{k.name}' is not supported")
            continue
        if k.name not in on:
            continue
        if k.fold is None:
            raise ExportError(f"fused evaluator: channel '{k.name}' has no fold")
        f = k.fold(fc)
        plan.folds[k.name] = f
        blocks.append(f.cols)
        plan.kinds.append((k.name, col - h0, f.cols.shape[1] > 1, float(f.const), float(f.v2 or 0.0), k.sign, True))
        col += f.cols.shape[1]
        if f.v2 is not None:
            plan.v_index = int(rows("vel", 1, 1)[0])
    zero_col = col - h0  # a zero column of A_bb for the absent kinds and the residual slot
    order = {name: i for i, (name, *_rest) in enumerate(plan.kinds)}
    plan.kinds = [plan.kinds[order[k.name]] if k.name in order else (k.name, zero_col, False, 0.0, 0.0, k.sign, k.backbone)
                  for k in kinds()]
    plan.A = np.concatenate(blocks, axis=1)
    plan.G1 = np.zeros((n_c, h0))
    if h0:
        _fold_residual(plan, spec, P, sc, rows, last_row, sizes)
    plan.columns = ("a_hat", "a_fir", *(k.output for k in kinds()))
    plan.outputs = tuple(n for n in plan.columns if n in set(output_names(vm)))
    return plan


def _fold_residual(plan: FusedPlan, spec: Any, P: Mapping[str, np.ndarray], sc: Mapping[str, float],
                   rows: Any, last_row: Any, sizes: Mapping[str, int]) -> None:
    """The residual's first layer into A[:, :h0] and G1, its later layers and bound (eq. 43)."""
    h0, n_h, vh = plan.h0, spec.n_h, spec.residual.velocity_history
    trq, brk = spec.drive.input, spec.brake.input
    A = plan.A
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
            A[last_row("alt"), :h0] += W / sc["alt_scale"]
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


class FusedVehicle(torch.nn.Module):
    """The fused evaluator of a `FusedPlan` as a small torch module (TorchScript-able).

    `forward(u, gear)`: u [B, n_u] (see `pack`), gear [B] -> float64 [B, len(plan.columns)]: a_hat,
    a_fir, then every registered channel kind's output in eq. (18) order; an absent channel is 0.
    Helpers: `predict(windows)` (dict of [N, samples, dim] arrays, like `call_standalone`) and
    `step(windows)` (a_hat of one sample in float64 numpy, no torch dispatch: the MPC path).

    The gear membership is an exact one-hot (nnodely's Rectangular borders partition the real line),
    so the gear-scheduled terms are row gathers. The backbone (linear in u) is always evaluated in
    float64: it is cheap and keeps the float32 model within float32 rounding of the residual alone.
    `dtype` is that of the residual MLP. In float32 the hidden tanh layers run as
    tanh(x) = 2 sigmoid(2x) - 1 with the factors folded into the weights (torch's float32 sigmoid is
    ~2.5x faster than its tanh on this CPU); float64 keeps tanh.
    """

    def __init__(self, plan: FusedPlan, dtype: torch.dtype = torch.float32) -> None:
        from phvehicle.models.vehicle import momentum_balance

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
        # `forward` keeps the backbone in float64 (exact, cheap); one trailing zero column for absent kinds
        self.register_buffer("A_bb", t64(np.concatenate([plan.A[:, h0:], np.zeros((plan.n_u, 1))], axis=1)))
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
        inv_m = np.asarray(plan.inverse_mass, dtype=np.float64)
        self.register_buffer("inv_m", t64(inv_m))
        self.register_buffer("inv_m32", t(inv_m))
        # every kind of the registry, in eq. (18) order: its column, gear gating, constant, v^2 term, sign
        bb = [x for x in plan.kinds if x[6]]
        self.register_buffer("k_base", torch.as_tensor([x[1] for x in bb], dtype=torch.long))
        self.register_buffer("k_gated", torch.as_tensor([1 if x[2] else 0 for x in bb], dtype=torch.long))
        self.register_buffer("k_const", t64([x[3] for x in bb]))
        self.register_buffer("k_v2", t64([x[4] for x in bb]))
        self.k_sign = [float(x[5]) for x in bb]
        res = [x for x in plan.kinds if not x[6]]
        self.s_res = float(res[0][5]) if res else 1.0
        # output columns: a_hat, a_fir, then the kinds (backbone ones first in `a`, the residual after)
        slot = {x[0]: i for i, x in enumerate(bb)} | {x[0]: len(bb) for x in res}
        self.register_buffer("out_order", torch.as_tensor([0, 1] + [2 + slot[x[0]] for x in plan.kinds], dtype=torch.long))
        self.vi = plan.v_index if plan.v_index is not None else -1
        self.dtype_ = dtype
        # the a_hat-only path: eq. (18) is linear in u for a given gear except for the v^2 terms, so the
        # backbone folds into one column per gear, A_lin, a constant and c2s v^2 per gear; momentum_balance
        # itself combines the folded columns (and divides each gear's by its gamma_m)
        n_c, n_u = self.n_c, plan.n_u
        folds = plan.folds
        lin = momentum_balance({n: np.zeros((n_u, n_c)) + f.cols for n, f in folds.items()}, inverse_mass_factor=inv_m[None, :])
        lin = np.zeros((n_u, n_c)) + (0.0 if lin is None else lin)
        const = momentum_balance({n: np.full(n_c, float(f.const)) for n, f in folds.items()}, inverse_mass_factor=inv_m)
        const = np.zeros(n_c) if const is None else const
        c2 = momentum_balance({n: np.full(n_c, float(f.v2)) for n, f in folds.items() if f.v2 is not None}, inverse_mass_factor=inv_m)
        c2s = np.zeros(n_c) if c2 is None else c2  # a_hat gets + c2s[g] v^2
        self.register_buffer("c2s", t64(c2s))
        self.register_buffer("c2s32", t(c2s))
        # float32: one matrix [A_res | A_lin] for residual and backbone; float64 keeps them apart
        self.one_matmul = dtype == torch.float32 and h0 > 0
        self.register_buffer("A_lin", t64(lin))
        self.register_buffer("A_all", t(np.concatenate([k * plan.A[:, :h0], lin], axis=1)))
        self.register_buffer("lin_bias", t64(const))
        self.register_buffer("lin_bias32", t(const))
        # numpy copies for `step`
        self._np = dict(mids=np.asarray(mids, dtype=np.float64), A=np.concatenate([plan.A[:, :h0], lin], axis=1),
                        G1b=plan.G1 + plan.b1[None, :] if h0 else None, layers=plan.layers, const=const,
                        c2s=c2s, inv_m=inv_m)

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
        cols = self.k_base.reshape(1, -1) + self.k_gated.reshape(1, -1) * idx.reshape(B, 1)
        a = y.gather(1, cols) + self.k_const.reshape(1, -1)
        if self.vi >= 0:
            v = u64[:, self.vi]
            a = a + self.k_v2.reshape(1, -1) * (v * v).reshape(B, 1)
        a_fir = torch.zeros(B, dtype=torch.float64, device=u.device)
        for i, s in enumerate(self.k_sign):
            a_fir = a_fir + s * a[:, i]
        inv_m = self.inv_m[idx]
        a_fir = a_fir * inv_m
        if self.has_res:
            a_res = self._mlp(torch.addmm(self.G1b[idx], u, self.A_res)).to(torch.float64)
        else:
            a_res = torch.zeros(B, dtype=torch.float64, device=u.device)
        every = torch.cat([(a_fir + self.s_res * a_res * inv_m).reshape(B, 1), a_fir.reshape(B, 1), a, a_res.reshape(B, 1)], dim=1)
        return every.index_select(1, self.out_order)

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
                a = a + self.c2s32[idx] * (v * v)
            return (a + self.s_res * self._mlp(y[:, :self.h0] + self.G1b[idx]) * self.inv_m32[idx]).to(torch.float64)
        u64 = u.to(torch.float64)
        a = torch.addmm(self.lin_bias, u64, self.A_lin).gather(1, idx.reshape(B, 1))[:, 0]
        if self.vi >= 0:
            v = u64[:, self.vi]
            a = a + self.c2s[idx] * (v * v)
        if self.has_res:
            a = a + self.s_res * self._mlp(torch.addmm(self.G1b[idx], u, self.A_res)).to(torch.float64) * self.inv_m[idx]
        return a

    # ---- array helpers ---------------------------------------------------------------------------

    def pack(self, windows: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """u [N, n_u] and the newest gear [N] from windows {name: [N, samples, dim]} (extra names ignored)."""
        return pack_windows(self.layout(), windows)

    def layout(self) -> dict[str, Any]:
        """How `forward` / `a_hat` read their inputs and name their outputs (stored with `export_fused`)."""
        p = self.plan
        return {"inputs": [{"name": n, "samples": k, "dim": d, "offset": p.offsets[n]} for n, k, d in p.inputs],
                "n_u": p.n_u, "gear_input": p.gear_input, "brake_gate": p.brake_gate, "pedal_map": p.pedal_map,
                "outputs": list(p.columns), "present": list(p.outputs),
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
        return {k: out[:, self.plan.columns.index(k)].copy() for k in self.plan.outputs}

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
        if p.brake_gate is not None or p.pedal_map is not None:
            windows = {k: np.asarray(v).reshape(1, *np.shape(v)[-2:]) for k, v in windows.items()}
        if p.brake_gate is not None:
            windows = gate_brake_window(p.brake_gate, windows)
        if p.pedal_map is not None:
            windows = pedal_map_windows(p.pedal_map, windows)
        u = np.concatenate([np.ravel(windows[name]) for name, _, _ in p.inputs]).astype(np.float64, copy=False)
        idx = int(np.searchsorted(q["mids"], np.ravel(windows[p.gear_input])[-1], side="right")) \
            if p.gear_input is not None else 0
        y = u @ q["A"]
        h0 = p.h0
        a = float(y[h0 + idx]) + q["const"][idx]
        if self.vi >= 0:
            a += q["c2s"][idx] * u[self.vi] * u[self.vi]
        if h0:
            z = np.tanh(y[:h0] + q["G1b"][idx])
            layers = q["layers"]
            for w, b in layers[:-1]:
                z = np.tanh(z @ w + b)
            w, b = layers[-1]
            a += self.s_res * p.bound * math.tanh(float(z @ w[:, 0]) + float(b[0])) * q["inv_m"][idx]
        return a


def gate_brake_window(gate: Mapping[str, Any], windows: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The windows with the brake window's taps multiplied by clip(v_j / v_g, 0, 1), v_j the speed at each
    tap (the graph's `channels.brake_input`). Needs only numpy."""
    out = dict(windows)
    name, taps = gate["brake"], int(gate["taps"])
    if name not in out or gate["speed"] not in out:
        raise ExportError(f"fused evaluator: missing input '{name if name not in out else gate['speed']}'")
    b, v = np.asarray(out[name], dtype=np.float64), np.asarray(out[gate["speed"]], dtype=np.float64)
    if v.ndim != 3 or v.shape[1] < taps or b.ndim != 3 or b.shape[1] != taps:
        raise ExportError(f"fused evaluator: the gated brake needs '{name}' [batch, {taps}, 1] and "
                          f"'{gate['speed']}' with at least {taps} samples")
    gated = b * motion_gate(v[:, -taps:, :], float(gate["speed_mps"]))
    out[name] = gated.astype(np.asarray(windows[name]).dtype, copy=False)  # the caller's precision
    return out


def _derived(pedal: Mapping[str, Any] | None, transform: str) -> list[str]:
    """The derived u inputs of the drive's pedal map: its ramps ("pedal_map") or its hyperbola ("pedal_power")."""
    if pedal is None:
        return []
    if transform == "pedal_map":
        return list(pedal["names"])
    return [pedal["hyperbola"]["name"]] if transform == "pedal_power" and pedal.get("hyperbola") else []


def pedal_map_windows(pedal: Mapping[str, Any], windows: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The windows plus the pedal map's ramp windows max(T - kappa_j, 0) over the newest `taps` command samples
    and, with its hyperbola, T v_k / max(v, v_k) (the graph's `channels.drive_channel`), in the caller's
    precision. Needs only numpy."""
    out = dict(windows)
    name, taps = pedal["command"], int(pedal["taps"])
    if name not in out:
        raise ExportError(f"fused evaluator: missing input '{name}'")
    t = np.asarray(out[name])
    if t.ndim != 3 or t.shape[1] < taps:
        raise ExportError(f"fused evaluator: the pedal map needs '{name}' with at least {taps} samples")
    x = t[:, -taps:, :]
    for ramp, window in zip(pedal["names"], pedal_ramps(x, tuple(pedal["knots"]))):
        out[ramp] = window.astype(t.dtype, copy=False)
    hyp = pedal.get("hyperbola")
    if hyp:  # T v_k / max(v, v_k) with the speed of each tap
        if hyp["speed"] not in out or np.shape(out[hyp["speed"]])[1] < taps:
            raise ExportError(f"fused evaluator: the pedal map needs '{hyp['speed']}' with at least {taps} samples")
        v = np.asarray(out[hyp["speed"]])[:, -taps:, :]
        out[hyp["name"]] = pedal_hyperbola(x, v, float(hyp["knee_mps"])).astype(t.dtype, copy=False)
    return out


def pack_windows(layout: Mapping[str, Any], windows: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The fused evaluator's inputs: u [N, n_u] (every window but the gear's, flattened as
    window[sample, dim], in `layout` order; the brake window motion-gated when the layout says so) and
    the newest gear sample [N]. Needs only numpy."""
    if layout.get("brake_gate"):
        windows = gate_brake_window(layout["brake_gate"], windows)
    if layout.get("pedal_map"):
        windows = pedal_map_windows(layout["pedal_map"], windows)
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


def fused_model(vm: VehicleModel, dtype: torch.dtype = torch.float32, script: bool = True) -> FusedVehicle:
    """The fused evaluator of `vm`'s inference graph, in eval mode (TorchScript-compiled forward with
    `script`; the `pack` / `predict` / `step` helpers stay on the returned Python object)."""
    fused = FusedVehicle(fused_plan(_inference(vm)), dtype).eval()
    if script:
        try:
            fused._scripted = _script(fused)  # type: ignore[attr-defined]
        except Exception:  # noqa: BLE001 (scripting is an optimisation; eager works the same)
            fused._scripted = None  # type: ignore[attr-defined]
    return fused


def _script(module: torch.nn.Module) -> torch.jit.ScriptModule:
    """`torch.jit.script` with the cyclic garbage collector paused.

    A Dask worker runs the fit in a task thread while its event loop runs in the main thread. A
    collection triggered there could free an earlier ScriptModule while this thread is inside the
    (re-entrant, not thread-safe) TorchScript compiler: a segfault in libtorch_cpu, measured on
    `dask worker` processes. Collecting first and pausing the collector closes that window; the other
    way such a free happened, Dask's profiler, is stopped by the fleet task (`fleet.task`).
    """
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        return torch.jit.script(module)
    finally:
        if was_enabled:
            gc.enable()


def export_fused(vm: VehicleModel, folder: Path, name: str = "vehicle") -> Path:
    """The fused evaluator (float32 residual, TorchScript) -> folder/name_fused.pt, which needs only torch.

    `m = torch.jit.load(path)`; `m.a_hat(u, gear)` -> a_hat [B] (float64) and `m(u, gear)` -> [B, n]
    (the layout's `outputs`), with u and gear float32 as `pack_windows` builds them from the layout
    stored in the file (`load_fused` returns both).
    """
    fused = fused_model(vm, torch.float32)
    if fused._scripted is None:  # type: ignore[attr-defined]
        raise ExportError("fused evaluator: TorchScript compilation failed")
    with _staging(folder, f"{name}_fused") as (stage, uid):
        path = stage / f"{uid}.pt"
        torch.jit.save(fused._scripted, str(path), _extra_files={FUSED_LAYOUT: json.dumps(fused.layout())})  # type: ignore[attr-defined]
        return _publish(path, Path(folder) / f"{name}_fused.pt")


def load_fused(path: Path) -> tuple[torch.jit.ScriptModule, dict[str, Any]]:
    """A fused export and its input layout (for `pack_windows`)."""
    extra = {FUSED_LAYOUT: ""}
    try:
        module = torch.jit.load(str(path), _extra_files=extra)
    except (OSError, RuntimeError) as exc:
        raise ExportError(f"{path}: cannot load the fused evaluator ({_one_line(exc)})") from None
    return module.eval(), json.loads(extra[FUSED_LAYOUT])
