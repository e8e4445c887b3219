"""Dask distributed for the fleet: an embedded LocalCluster (process workers, one thread each) or an
existing cluster by address; one task per vehicle, retried when its worker dies."""

from __future__ import annotations

import contextlib
import logging
import os
import time
import uuid
import warnings
from typing import Any, Callable, Iterator

from phvehicle.fleet.progress import FleetProgress
from phvehicle.fleet.rows import error_row
from phvehicle.fleet.task import VehicleJob, run_vehicle

RETRIES = 2  # a task whose worker died (or that raised) is run again up to this often
WORKER_MEMORY_BYTES = 1.5e9  # peak RSS of one fleet worker fitting a vehicle (docs/fleet.md, measured)
POLL_S = 0.25


class FleetError(ValueError):
    """The cluster cannot be reached or started; one line."""


def default_workers(n_tasks: int) -> int:
    """What the machine holds: one worker per usable core, as many as the available memory allows."""
    import psutil

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    by_memory = int(psutil.virtual_memory().available // WORKER_MEMORY_BYTES)
    return max(1, min(cores, by_memory, n_tasks))


@contextlib.contextmanager
def fleet_client(workers: int, scheduler: str | None, children: bool) -> Iterator[Any]:
    """A `distributed.Client` on an existing scheduler, or on a LocalCluster started (and ended) here.

    `children`: the LocalCluster's workers are non-daemonic processes, so a task may start the in-fit
    child processes (`distributed.worker.daemon`, read by the nanny each time it (re)starts a worker).
    """
    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="10s", set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise FleetError(f"--scheduler {scheduler}: cannot connect ({' '.join(str(exc).split())})") from None
        try:
            check_workers(client, scheduler)
            yield client
        finally:
            client.close()
        return
    settings = {"distributed.worker.daemon": not children,
                "distributed.worker.profile.enabled": False,  # see task._stop_worker_profiler
                "distributed.scheduler.worker-saturation": 1.0}  # a worker holds only the task it runs
    with dask.config.set(settings), warnings.catch_warnings():
        # the scheduler's HTTP routes move to a free port when 8787 is taken; nothing to tell the user
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, silence_logs=logging.CRITICAL)
        try:
            client = Client(cluster, set_as_default=False)
            try:
                yield client
            finally:
                client.close()
        finally:
            cluster.close()


def _worker_version() -> str:
    """Runs on a worker: the phvehicle it imports (as its user installed it)."""
    import phvehicle

    return phvehicle.__version__


def check_workers(client: Any, scheduler: str, wait_s: float = 60.0) -> None:
    """An external cluster has workers, and each imports the client's phvehicle version."""
    import phvehicle

    try:
        client.wait_for_workers(1, timeout=wait_s)
    except TimeoutError:
        raise FleetError(f"--scheduler {scheduler}: no worker joined within {wait_s:.0f} s; start `dask worker "
                         f"{scheduler} --nthreads 1` on the worker machines") from None
    try:
        versions = client.run(_worker_version, on_error="return")
    except Exception as exc:  # noqa: BLE001
        raise FleetError(f"--scheduler {scheduler}: cannot ask the workers for their phvehicle ({exc})") from None
    for worker, v in sorted(versions.items()):
        if isinstance(v, BaseException):
            raise FleetError(f"worker {worker}: cannot import phvehicle ({type(v).__name__}: {v}); install it on every "
                             "worker as docs/fleet.md says")
        if v != phvehicle.__version__:
            raise FleetError(f"worker {worker}: phvehicle {v}, the client has {phvehicle.__version__}; install the "
                             "same version on every worker")


def run_tasks(client: Any, jobs: list[VehicleJob], progress: FleetProgress,
              on_result: Callable[[dict[str, Any]], None]) -> None:
    """Submit one task per job, hand each result to `on_result` as it arrives, show progress.

    On an interruption (SIGINT raises in this thread) every pending task is cancelled before the
    exception goes on; a task already running on a worker of an external cluster finishes there
    (Dask cannot stop a running task) and publishes a complete run folder or none.
    """
    tag = uuid.uuid4().hex[:8]
    futures = {client.submit(run_vehicle, job, key=f"phvehicle-fleet-{job.vehicle.name}-{tag}", retries=RETRIES,
                             pure=False): job for job in jobs}
    pending = set(futures)
    try:
        last = 0.0
        while pending:
            for f in [f for f in pending if f.done()]:
                pending.discard(f)
                on_result(_result(f, futures[f]))
                progress.finished()
            now = time.monotonic()
            if pending and now - last > 1.0:
                progress.running(_running(client, {f.key for f in pending}))
                last = now
            if pending:
                time.sleep(POLL_S)
    except BaseException:
        with contextlib.suppress(Exception):
            client.cancel(list(pending), force=True)
        raise


def _result(future: Any, job: VehicleJob) -> dict[str, Any]:
    try:
        return future.result()
    except Exception as exc:  # noqa: BLE001 (KilledWorker after the retries, a worker that cannot import phvehicle)
        reason = f"task failed after {RETRIES} retries: {type(exc).__name__}: {' '.join(str(exc).split())}"
        return {"row": error_row(job.vehicle.name, len(job.vehicle.trips), reason), "trips": []}


def _running(client: Any, keys: set[str]) -> int:
    """Tasks executing now: our keys a worker is processing, at most its thread count."""
    try:
        processing, nthreads = client.processing(), client.nthreads()
    except Exception:  # noqa: BLE001 (progress only)
        return 0
    return sum(min(sum(k in keys for k in ks), nthreads.get(w, 1)) for w, ks in processing.items())
