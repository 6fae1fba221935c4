"""The live view of long work: runs or games done, rates, ETA.

On a terminal, one rich live table; otherwise plain lines every few seconds.
"""

from __future__ import annotations

import sys
import time
from typing import Any


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


class Progress:
    """Progress of a sweep: runs done/running/failed, env steps/s, ETA."""

    def __init__(self, quiet: bool = False, live: bool | None = None, every: float = 5.0) -> None:
        self.quiet = quiet
        self.live = sys.stderr.isatty() if live is None else live
        self.every = every
        self._live: Any = None

    def begin(self, total: int, done: int, steps_per_run: int, keys: list[str]) -> None:
        self.total, self.done, self.failed = total, done, 0
        self.steps_per_run = steps_per_run
        self.steps = dict.fromkeys(keys, 0)
        self.first = dict.fromkeys(keys, -1)
        self.active: set[str] = set()
        self.start = time.monotonic()
        self.first_report: float | None = None  # rates count from here, not Ray's start-up
        self.last_line = 0.0
        if self.quiet:
            return
        if self.live:
            from rich.console import Console
            from rich.live import Live

            self._live = Live(self._render(), console=Console(stderr=True), refresh_per_second=2)
            self._live.start()
        else:
            self._line(force=True)

    def step(self, key: str, step: int) -> None:
        if self.first_report is None:
            self.first_report = time.monotonic()
        if self.first.get(key, 0) < 0:
            self.first[key] = step
        self.steps[key] = step
        self.active.add(key)
        self._update()

    def finish(self, key: str, ok: bool) -> None:
        self.active.discard(key)
        if ok:
            self.done += 1
            self.steps[key] = self.steps_per_run
        else:
            self.failed += 1
        self._update(force=True)

    def end(self) -> None:
        if self.quiet:
            return
        if self._live is not None:
            self._live.update(self._render())
            self._live.stop()
        else:
            self._line(force=True)

    # ---------------------------------------------------------------------------------
    def summary(self) -> str:
        now = time.monotonic()
        elapsed = now - self.start
        new_steps = sum(
            s - max(self.first[k], 0) for k, s in self.steps.items() if self.first[k] >= 0
        )
        training = now - self.first_report if self.first_report is not None else 0.0
        rate = new_steps / training if training > 0 else 0.0
        left = sum(self.steps_per_run - s for s in self.steps.values())
        eta = _duration(left / rate) if rate > 0 and left > 0 else "-"
        # Runs report their step every `log_every` steps: none yet, no rate to show.
        shown = f"{rate:,.0f}" if new_steps > 0 else "-"
        return (
            f"runs {self.done}/{self.total} done, {len(self.active)} running, "
            f"{self.failed} failed | {shown} env steps/s | elapsed "
            f"{_duration(elapsed)} | ETA {eta}"
        )

    def _render(self) -> Any:
        from rich.table import Table

        table = Table(title=self.summary(), show_edge=False)
        table.add_column("run")
        table.add_column("steps", justify="right")
        for key in sorted(self.active):
            table.add_row(key[:12], f"{self.steps[key]:,}/{self.steps_per_run:,}")
        return table

    def _line(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self.last_line >= self.every:
            self.last_line = now
            print(self.summary(), file=sys.stderr, flush=True)

    def _update(self, force: bool = False) -> None:
        if self.quiet:
            return
        if self._live is not None:
            self._live.update(self._render())
        else:
            self._line(force)


class CountProgress:
    """Progress of counted work (games): done/total, rate, ETA."""

    def __init__(self, what: str = "games", quiet: bool = False, every: float = 5.0) -> None:
        self.what, self.quiet, self.every = what, quiet, every
        self.live = sys.stderr.isatty()

    def begin(self, total: int, done: int) -> None:
        self.total, self.done, self.start_done = total, done, done
        self.start = time.monotonic()
        self.last_line = 0.0
        self._line(force=True)

    def advance(self, n: int) -> None:
        self.done += n
        self._line()

    def end(self) -> None:
        self._line(force=True, final=True)

    def summary(self) -> str:
        elapsed = time.monotonic() - self.start
        rate = (self.done - self.start_done) / elapsed if elapsed > 0 else 0.0
        left = self.total - self.done
        eta = _duration(left / rate) if rate > 0 and left > 0 else "-"
        return (
            f"{self.what} {self.done}/{self.total} stored | {rate:,.1f} {self.what}/s | "
            f"elapsed {_duration(elapsed)} | ETA {eta}"
        )

    def _line(self, force: bool = False, final: bool = False) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if self.live:
            end = "\n" if final else ""
            print(f"\r{self.summary()}", end=end, file=sys.stderr, flush=True)
        elif force or now - self.last_line >= self.every:
            self.last_line = now
            print(self.summary(), file=sys.stderr, flush=True)
