"""The robust stage 1 with its regressors kept in memory (`robust.CACHE_BYTES`, an eighth of the machine's
memory) against the former fixed 256 MiB, above which every IRLS iteration rebuilds them: the first stage-1
solve of `phvehicle fit` on the fit windows, timed both ways in one process (docs/performance.md, section 8).

    PYTHONPATH=. python benchmarks/robust_cache.py FOLDER --mass 1440 --columns MAP
"""

from __future__ import annotations

import time


def main() -> None:
    from common import log_setup

    from phvehicle.training import pipeline, robust

    _, s, cfg = log_setup(__doc__)
    for cache in (robust.CACHE_BYTES, robust.CACHE_MIN_BYTES):
        robust.CACHE_BYTES = cache
        t0 = time.perf_counter()
        values, res = pipeline._stage1(s.spec, s.prep, s.ends.fit, cfg, s.template, None)
        print(f"cache {cache / 2 ** 20:.0f} MiB: stage 1 ({cfg.stage1}) on {len(s.ends.fit)} fit windows of "
              f"{sum(v.size for v in values.values())} parameters in {time.perf_counter() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()
