"""Tracing nnodely's standalone module for fast single-sample calls (benchmarks and their tests only).

The standalone module traced with positional inputs, frozen and optimised for inference: the same ops
as the exported file, less Python dispatch (~1.4 ms per single-sample call; see docs/performance.md).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch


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
