"""One test per assumption `models/nnadapter.py` makes about nnodely's private state (nnodely 1.5.4).

If nnodely changes, these fail first and name the assumption; the rest of phvehicle only uses the adapter.
Tests may read nnodely's private attributes to check the adapter against them; the package may not.
"""

from __future__ import annotations

import logging
import pprint
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import REPO
from phvehicle.models import nnadapter
from phvehicle.models.nnadapter import nn


def _graph(seed: int = 1, w_values=((1.0,), (2.0,), (3.0,), (4.0,))):
    """z (dim 4, one sample), x (a 3-sample window through a Fir), target y; two losses."""
    nn.clearNames()
    z, x, y = nn.Input("z", dimensions=4), nn.Input("x"), nn.Input("y")
    lin = nn.Linear(W=nn.Parameter("W", dimensions=(4, 1), values=[list(r) for r in w_values]), b=False)(z.last())
    fir = nn.Fir(W=nn.Parameter("k", sw=3, values=[[0.5], [0.25], [0.125]]))(x.sw(3))
    out = lin + fir
    m = nn.Modely(visualizer=None, seed=seed)
    m.addModel("m", [nn.Output("o", out), nn.Output("f", fir)])
    m.addMinimize("l", out, y.last(), "mse")
    m.neuralizeModel(0.05)
    return m


def _data(n: int = 64, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"z": rng.normal(size=(n, 4)), "x": rng.normal(size=n), "y": rng.normal(size=n)}


def test_pinned_version_is_installed_and_others_are_refused():
    assert nn.__version__ == nnadapter.PINNED == "1.5.4"
    nnadapter.check_version("1.5.4")
    with pytest.raises(nnadapter.NnodelyVersionError, match=r"needs nnodely 1\.5\.4 .*found 1\.6\.0: pip install nnodely==1\.5\.4"):
        nnadapter.check_version("1.6.0")


def test_import_is_quiet_and_leaves_the_root_logger_alone():
    code = ("import logging; logging.getLogger().setLevel(25); import phvehicle.models.nnadapter as a; "
            "import nnodely; print('level', logging.getLogger().level, 'nnlog', "
            "all(lg.level == logging.ERROR for lg in nnodely.support.logger.nnLogger.loggers))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "level 25 nnlog True"  # no banner on stdout, root level kept


def test_input_windows_and_dims_are_read_from_the_model_definition():
    m = _graph()
    assert nnadapter.input_windows(m) == {"z": 1, "x": 3, "y": 1}
    assert nnadapter.input_dims(m) == {"z": 4, "x": 1, "y": 1}
    assert set(m._model_def["Inputs"]) == {"z", "x", "y"}  # the private source of both


def test_live_parameters_are_the_tensors_the_module_computes_with():
    m = _graph()
    live = nnadapter.live_tensors(m)
    assert isinstance(live["W"], torch.nn.Parameter) and live["W"] is m._model.all_parameters["W"]
    x = {"z": torch.ones(2, 1, 4), "x": torch.ones(2, 3, 1), "y": torch.zeros(2, 1, 1)}
    before = nnadapter.forward(m, x)["o"].clone()
    with torch.no_grad():
        live["W"].add_(1.0)
    after = nnadapter.forward(m, x)["o"]
    np.testing.assert_allclose((after - before).detach().numpy(), 4.0, rtol=1e-6)  # in-place changes are live
    np.testing.assert_array_equal(nnadapter.live_parameters(m)["W"].ravel(), [2.0, 3.0, 4.0, 5.0])
    assert np.ravel(m.parameters["W"]).tolist() == [1.0, 2.0, 3.0, 4.0]  # the JSON copy does not follow


def test_forward_equals_the_public_call_on_prewindowed_inputs():
    m = _graph()
    d = _data(10)
    windows = {"z": d["z"][:, None, :], "x": np.stack([d["x"][i:i + 3] for i in range(8)])[:, :, None],
               "y": d["y"][:8, None, None]}
    windows["z"] = windows["z"][2:]
    public = m({k: v.astype(np.float32) for k, v in windows.items()}, sampled=True)
    private = nnadapter.forward(m, {k: torch.tensor(v, dtype=torch.float32) for k, v in windows.items()})
    for name in ("o", "f"):
        np.testing.assert_allclose(private[name].reshape(-1).detach().numpy(), np.ravel(public[name]), rtol=1e-6)


def test_float64_runs_the_module_in_double_and_restores_it():
    import nnodely.layers.fir as fir

    m = _graph()
    x = np.array([[0.1], [0.2], [0.3]], dtype=np.float64)[None]
    inputs = {"z": torch.zeros(1, 1, 4, dtype=torch.float64), "x": torch.tensor(x), "y": torch.zeros(1, 1, 1, dtype=torch.float64)}
    with nnadapter.float64(m):
        assert fir.TORCH_DTYPE == torch.float64
        out = nnadapter.forward(m, inputs)["f"]
    assert out.dtype == torch.float64
    assert abs(float(out.reshape(-1)[0]) - (0.5 * 0.1 + 0.25 * 0.2 + 0.125 * 0.3)) < 1e-15  # oldest tap first
    assert fir.TORCH_DTYPE == torch.float32
    assert all(p.dtype == torch.float32 for p in nnadapter.torch_module(m).parameters())


def test_load_windows_fast_leaves_nnodely_with_the_arrays_of_loaddata():
    """The `_data` / `_num_of_samples` bypass (per-window tables)."""
    def model():
        nn.clearNames()
        z, y = nn.Input("z", dimensions=4), nn.Input("y")
        out = nn.Linear(W=nn.Parameter("W", dimensions=(4, 1), values=[[1.0], [2.0], [3.0], [4.0]]), b=False)(z.last())
        m = nn.Modely(visualizer=None, seed=1)
        m.addModel("m", [nn.Output("o", out)])
        m.addMinimize("l", out, y.last(), "mse")
        m.neuralizeModel(0.05)
        return m

    rng = np.random.default_rng(0)
    cols = {"z": rng.normal(size=(37, 4)).astype(np.float32), "y": rng.normal(size=37)}
    ref, fast = model(), model()
    ref.loadData("d", {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()})
    nnadapter.load_windows_fast(fast, "d", cols)
    assert fast._num_of_samples["d"] == ref._num_of_samples["d"] == 37
    for k in cols:
        a, b = fast._data["d"][k], ref._data["d"][k]
        assert a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b), k


def _train(m, epochs: int, **kwargs):
    d = _data(256)
    m.loadData("tr", {k: v[:192] for k, v in d.items()})
    m.loadData("va", {k: v[192:] for k, v in d.items()})
    m.trainModel(models="m", train_dataset="tr", validation_dataset="va", num_of_epochs=epochs, train_batch_size=16,
                 val_batch_size=64, lr=0.01, shuffle_data=True, **kwargs)


def test_loss_history_reads_the_per_epoch_losses():
    m = _graph()
    _train(m, 5)
    hist = nnadapter.loss_history(m)
    assert set(hist) == {"l"} and set(hist["l"]) == {"train", "val"}
    assert len(hist["l"]["train"]) == len(hist["l"]["val"]) == 5 and len(set(hist["l"]["train"])) == 5
    assert hist["l"] == {"train": list(m._training["l"]["train"]), "val": list(m._training["l"]["val"])}


def test_early_stopping_is_called_after_each_epochs_updates_and_losses():
    """The final residual's per-epoch snapshots (stage2.train_residual) rely on this order: early_stopping
    runs once per epoch, after that epoch's optimizer steps, its train and validation losses and
    select_model; returning True ends training with no further update."""
    calls: list[tuple[str, int]] = []
    snapshots: list[np.ndarray] = []

    def select(train_losses, val_losses, params):
        calls.append(("select", len(train_losses["l"])))
        return True  # keep the latest (nnodely then loads the selected model at the end)

    def stop(train_losses, val_losses, params):
        calls.append(("stop", len(train_losses["l"])))
        assert len(val_losses["l"]) == len(train_losses["l"])
        snapshots.append(nnadapter.live_parameters(m)["W"].copy())
        return len(train_losses["l"]) >= 3

    m = _graph(seed=5)
    _train(m, 10, select_model=select, early_stopping=stop)
    assert calls == [("select", 1), ("stop", 1), ("select", 2), ("stop", 2), ("select", 3), ("stop", 3)]
    assert len(nnadapter.loss_history(m)["l"]["train"]) == 3
    np.testing.assert_array_equal(snapshots[-1], nnadapter.live_parameters(m)["W"])  # no update after the stop
    for n in (1, 2):  # the snapshot after epoch n is the model a run of n epochs ends with
        ref = _graph(seed=5)
        _train(ref, n)
        np.testing.assert_array_equal(snapshots[n - 1], nnadapter.live_parameters(ref)["W"])


def test_the_training_loop_needs_only_zero_grad_and_step_from_the_torch_optimizer():
    """`projected._ProjectedAdamStep` is not a torch.optim.Optimizer: nnodely's loop may call nothing else."""
    from phvehicle.models.channels import NONNEG, ParamInfo
    from phvehicle.models.projected import ProjectedAdam

    used: set[str] = set()

    class Recording(ProjectedAdam):
        def get_torch_optimizer(self):
            inner = super().get_torch_optimizer()

            class Spy:
                def __getattr__(self, name):
                    used.add(name)
                    return getattr(inner, name)

            return Spy()

    m = _graph()
    infos = {"W": ParamInfo((4, 1), NONNEG, "m"), "k": ParamInfo((3, 1), NONNEG, "m")}
    _train(m, 2, optimizer=Recording(infos, clip_norm=1.0))
    assert used == {"zero_grad", "step"}
    assert (nnadapter.live_parameters(m)["W"] >= 0).all()  # the projection ran inside nnodely's loop


def test_quiet_swaps_the_eager_formatters_for_the_block_only():
    import nnodely.layers.output as output
    import nnodely.support.jsonutils as jsonutils

    assert jsonutils.pformat is pprint.pformat and output.pformat is pprint.pformat
    with nnadapter.quiet():
        with nnadapter.quiet():  # re-entrant
            assert jsonutils.pformat is not pprint.pformat
        assert output.pformat is not pprint.pformat
        inside = _graph()
    assert jsonutils.pformat is pprint.pformat and output.pformat is pprint.pformat
    logging.getLogger("nnodely").debug("formatters restored")
    outside = _graph()
    x = {"z": torch.ones(3, 1, 4), "x": torch.ones(3, 3, 1), "y": torch.zeros(3, 1, 1)}
    assert torch.equal(nnadapter.forward(inside, x)["o"], nnadapter.forward(outside, x)["o"])  # semantics untouched
