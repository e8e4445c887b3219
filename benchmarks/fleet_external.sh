#!/bin/sh
# The fleet command against an external Dask cluster on this machine (loopback only), as a user with a
# cluster runs it: `dask scheduler` + `dask worker` processes, then `phvehicle fleet --scheduler`.
#   PYTHONPATH=. sh benchmarks/fleet_external.sh DATA_FOLDER OUT [WORKERS]
set -eu
DATA=$1; OUT=$2; N=${3:-2}
BIN=$(dirname "$(command -v python)")
PORT=8790
export PHVEHICLE_THREADS=1 OMP_NUM_THREADS=1
"$BIN/dask" scheduler --host 127.0.0.1 --port $PORT --no-dashboard >"$OUT.scheduler.log" 2>&1 &
SCHED=$!
"$BIN/dask" worker tcp://127.0.0.1:$PORT --host 127.0.0.1 --nworkers "$N" --nthreads 1 --no-dashboard \
    >"$OUT.worker.log" 2>&1 &
WORKER=$!
trap 'kill -INT $WORKER $SCHED 2>/dev/null; wait $WORKER $SCHED 2>/dev/null || true' EXIT
python -c "from distributed import Client; c = Client('tcp://127.0.0.1:$PORT', timeout='60s'); c.wait_for_workers($N, timeout=300)"
/usr/bin/time -f "wall %e s, max RSS of the client %M kB" python -m phvehicle.cli fleet "$DATA" --out "$OUT" \
    --scheduler tcp://127.0.0.1:$PORT --force
