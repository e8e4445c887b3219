"""Projected, gradient-clipped Adam for nnodely's training loop (post-processing layer).

nnodely has no per-step hook, so constraints and clipping live in the optimizer: every step clips the
gradient norm of the trained parameters, takes the Adam step, then projects each constrained
parameter onto its bounds (projected gradient; clamping only after training is not equivalent).
"""

from __future__ import annotations

from typing import Mapping

import torch

from phvehicle.models.channels import ParamInfo
from phvehicle.models.nnadapter import nn


def _tensors(params: torch.Tensor | list) -> list[torch.Tensor]:
    return [params] if isinstance(params, torch.Tensor) else list(params)  # nnodely gives one tensor per group


class _ProjectedAdamStep:
    """Adam exactly as `torch.optim.Adam` computes it on CPU (its single-tensor path: coupled L2
    weight decay, bias-corrected moments, no amsgrad), then the projection onto the bounds.

    nnodely's loop only calls `zero_grad()` and `step()`. Not deriving from `torch.optim.Optimizer`
    saves ~3 s per process: its `add_param_group` and `step` import `torch._dynamo` on first use,
    and the fit runs three training processes. tests/test_training.py checks it against
    `torch.optim.Adam` bit for bit.
    """

    def __init__(self, groups: list[dict], *, bounded: list, clip_norm: float | None, lr: float = 1e-3,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8, weight_decay: float = 0.0,
                 **unsupported) -> None:
        if any(unsupported.get(k) for k in ("amsgrad", "maximize", "capturable", "differentiable", "fused")):
            raise ValueError(f"ProjectedAdam: unsupported Adam options {sorted(unsupported)}")
        defaults = {"lr": lr, "betas": tuple(betas), "eps": eps, "weight_decay": weight_decay}
        self.param_groups = [{**defaults, **g, "params": _tensors(g["params"])} for g in groups]
        self.state: dict[torch.Tensor, dict[str, object]] = {}
        self._bounded = bounded
        self._clip_norm = clip_norm

    def zero_grad(self) -> None:
        for g in self.param_groups:
            for p in g["params"]:
                p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        if self._clip_norm is not None:
            trained = [p for g in self.param_groups if g["lr"] > 0 for p in g["params"] if p.grad is not None]
            if trained:
                torch.nn.utils.clip_grad_norm_(trained, self._clip_norm)
        for g in self.param_groups:
            beta1, beta2 = g["betas"]
            lr, eps, wd = g["lr"], g["eps"], g["weight_decay"]
            for p in g["params"]:
                if p.grad is None:
                    continue
                st = self.state.setdefault(p, {"step": 0.0, "exp_avg": torch.zeros_like(p),
                                               "exp_avg_sq": torch.zeros_like(p)})
                grad = p.grad if wd == 0 else p.grad.add(p, alpha=wd)
                st["step"] = step = float(st["step"]) + 1.0
                exp_avg, exp_avg_sq = st["exp_avg"], st["exp_avg_sq"]
                exp_avg.lerp_(grad, 1 - beta1)
                exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                step_size = lr / (1 - beta1 ** step)
                denom = (exp_avg_sq.sqrt() / (1 - beta2 ** step) ** 0.5).add_(eps)
                p.addcdiv_(exp_avg, denom, value=-step_size)
        for p, lo, hi in self._bounded:
            p.clamp_(min=lo, max=hi)


class ProjectedAdam(nn.Optimizer):
    """An `nnodely.Optimizer` whose torch optimizer clips then projects after every step."""

    def __init__(self, infos: Mapping[str, ParamInfo], clip_norm: float | None = 5.0) -> None:
        super().__init__("ProjectedAdam", {}, [])
        self.bounds = {n: i.bounds() for n, i in infos.items() if i.constraint != "signed"}
        self.clip_norm = clip_norm

    def get_torch_optimizer(self) -> _ProjectedAdamStep:
        bounded = []
        for name, (lo, hi) in self.bounds.items():
            if name in self.all_params:
                bounded.append((self.all_params[name], None if lo == float("-inf") else lo,
                                None if hi == float("inf") else hi))
        return _ProjectedAdamStep(self.replace_key_with_params(), bounded=bounded, clip_norm=self.clip_norm,
                                  **self.optimizer_defaults)
