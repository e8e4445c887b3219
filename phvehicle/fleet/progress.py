"""The fleet's progress bar (tqdm): vehicles done, failed and running, elapsed time and ETA."""

from __future__ import annotations

import sys

from tqdm import tqdm


class FleetProgress:
    def __init__(self, total: int, skipped: int, quiet: bool) -> None:
        self.done = self.failed = self.active = 0
        self._last_failed = 0
        desc = f"fleet ({skipped} done earlier)" if skipped else "fleet"
        self.bar = tqdm(total=total, desc=desc, unit="vehicle", disable=quiet or total == 0, file=sys.stderr,
                        dynamic_ncols=True, mininterval=0.5 if sys.stderr.isatty() else 30.0,
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} "
                                   "[{elapsed}<{remaining}{postfix}]")
        self._show()

    def result(self, ok: bool) -> None:
        self.done += ok
        self.failed += not ok

    def finished(self) -> None:
        self.active = max(0, self.active - 1)
        self._show(refresh=False)
        self.bar.update(1)

    def running(self, n: int) -> None:
        if n != self.active:
            self.active = n
            self._show()

    def _show(self, refresh: bool = True) -> None:
        self.bar.set_postfix_str(f"done {self.done}, failed {self.failed}, running {self.active}", refresh=refresh)

    def close(self) -> None:
        self.bar.close()
