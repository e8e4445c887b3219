"""The robust stage 1 with its regressors kept in memory (`robust.CACHE_BYTES`, an eighth of the machine's
memory) against the former fixed 256 MiB, above which every IRLS iteration rebuilds them: the first stage-1
solve of `phvehicle fit` on the fit windows, timed both ways in one process (docs/performance.md, section 8).

    PYTHONPATH=. python benchmarks/robust_cache.py FOLDER --mass 1440 --columns MAP
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data")
    ap.add_argument("--mass", type=float, required=True)
    ap.add_argument("--columns", default=None)
    args = ap.parse_args()

    from phvehicle.datasets.io import load_drive, parse_column_map
    from phvehicle.models.spec import DEFAULT_SPEC, load_spec
    from phvehicle.training import pipeline, robust
    from phvehicle.training.config import TrainConfig

    cfg = TrainConfig()
    s = pipeline._setup(load_drive(args.data, parse_column_map(args.columns)), load_spec(DEFAULT_SPEC).with_mass(args.mass), cfg)
    for cache in (robust.CACHE_BYTES, robust.CACHE_MIN_BYTES):
        robust.CACHE_BYTES = cache
        t0 = time.perf_counter()
        values, res = pipeline._stage1(s.spec, s.prep, s.ends.fit, cfg, s.template, None)
        print(f"cache {cache / 2 ** 20:.0f} MiB: stage 1 ({cfg.stage1}) on {len(s.ends.fit)} fit windows of "
              f"{sum(v.size for v in values.values())} parameters in {time.perf_counter() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()
