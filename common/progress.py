"""Progress of long steps, where users look: a tqdm bar in a terminal, and in logs that are no
terminal (compose, CI, redirected output) a line now and then, with the rate and the time left.

``progress(total, desc, unit)`` is what every long step of moddec reports to; it has the part of
tqdm's interface that the steps use (``update``, ``n``, ``total``, ``set_postfix_str``,
``refresh``, ``close``, a context manager), and ``eta_s`` and ``on_update`` for services that put
their progress into a status message.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable

INTERVAL_ENV = "MODDEC_PROGRESS_S"   # seconds between progress lines in logs
DEFAULT_INTERVAL_S = 10.0
PERCENT_STEP = 10                    # ... and a line at every 10 % (at most one a second)

log = logging.getLogger("moddec.progress")


def interactive() -> bool:
    return sys.stderr.isatty()


class LineProgress:
    """Progress as log lines: at the start, every ``interval_s``, at each ``PERCENT_STEP`` % and at the end."""

    def __init__(self, total: int | None = None, desc: str = "", unit: str = "it", initial: int = 0,
                 interval_s: float | None = None) -> None:
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.initial = initial
        self.postfix = ""
        self.interval_s = interval_s if interval_s is not None else float(os.environ.get(INTERVAL_ENV, DEFAULT_INTERVAL_S))
        self.started = time.monotonic()
        self._last_line, self._last_step = -1e9, -1
        self.on_update: Callable[[LineProgress], None] | None = None
        self.closed = False
        self._emit(force=True)

    # ---- what the steps call ------------------------------------------------------------------
    def update(self, n: int = 1) -> None:
        self.n += n
        self._emit()

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = s
        if refresh:
            self._emit()

    def set_description(self, desc: str, refresh: bool = True) -> None:
        self.desc = desc
        if refresh:
            self._emit()

    def refresh(self) -> None:
        self._emit()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._emit(force=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- what the services read ---------------------------------------------------------------
    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.started

    @property
    def rate(self) -> float | None:
        done = self.n - self.initial
        return done / self.elapsed_s if done > 0 and self.elapsed_s > 0 else None

    @property
    def eta_s(self) -> float | None:
        """Seconds left at the rate so far (None: no total, or nothing done yet)."""
        rate = self.rate
        if self.total is None or rate is None:
            return None
        return max(0.0, (self.total - self.n) / rate)

    def line(self) -> str:
        parts = [f"{self.desc}: {self.n}" + (f"/{self.total}" if self.total else "") + f" {self.unit}"]
        if self.total:
            parts[0] += f" ({100 * self.n / self.total:.0f} %)"
        rate, eta = self.rate, self.eta_s
        parts.append(f"{_duration(self.elapsed_s)} elapsed")
        if rate is not None:
            parts.append(f"{rate:.3g} {self.unit}/s")
        if eta is not None and not self.closed:
            parts.append(f"about {_duration(eta)} left")
        if self.postfix:
            parts.append(self.postfix)
        return ", ".join(parts) + (" — done" if self.closed else "")

    def _emit(self, force: bool = False) -> None:
        if self.on_update is not None:
            self.on_update(self)
        t = time.monotonic()
        step = int(100 * self.n / self.total) // PERCENT_STEP if self.total else -1
        due = t - self._last_line >= self.interval_s or (step > self._last_step and t - self._last_line >= 1.0)
        if force or due:
            self._last_line, self._last_step = t, step
            _write(self.line())


class BarProgress:
    """A tqdm bar with LineProgress's service side (``eta_s``, ``on_update``)."""

    def __init__(self, total=None, desc="", unit="it", initial=0, **kw) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, unit=unit, initial=initial, **kw)
        self.initial, self.started = initial, time.monotonic()
        self.on_update: Callable[[BarProgress], None] | None = None

    def __getattr__(self, name):          # n, total, desc, set_postfix_str, refresh, close ...
        return getattr(self.bar, name)

    def __setattr__(self, name, value) -> None:
        if name == "n":
            self.bar.n = value
        else:
            object.__setattr__(self, name, value)

    def update(self, n: int = 1) -> None:
        self.bar.update(n)
        if self.on_update is not None:
            self.on_update(self)

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.started

    @property
    def eta_s(self) -> float | None:
        done, t = self.bar.n - self.initial, self.elapsed_s
        if self.bar.total is None or done <= 0 or t <= 0:
            return None
        return max(0.0, (self.bar.total - self.bar.n) * t / done)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()


def progress(total: int | None = None, desc: str = "", unit: str = "it", initial: int = 0, leave: bool = True,
             lines: bool | None = None):
    """A bar in a terminal, log lines elsewhere (``lines`` forces one or the other)."""
    if lines if lines is not None else not interactive():
        return LineProgress(total, desc, unit, initial)
    return BarProgress(total=total, desc=desc, unit=unit, initial=initial, leave=leave)


def _duration(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def _write(text: str) -> None:
    """Through logging where a service set it up (its log file too), else to stderr."""
    if logging.getLogger().handlers:
        log.info(text)
    else:
        print(text, file=sys.stderr, flush=True)


class Stages:
    """A callback for a sequence of counted stages (anything with ``stage``, ``done``, ``total``
    and ``detail``, as the trainer's preparation reports them): one progress per stage, closed
    when the stage reaches its total. ``current`` is the stage under way (None between stages)."""

    def __init__(self, units: dict[str, str] | None = None, on_update: Callable[[Stages], None] | None = None) -> None:
        self.units, self.on_update = units or {}, on_update
        self.bars: dict[str, LineProgress | BarProgress] = {}
        self.current: str | None = None

    def __call__(self, p) -> None:
        bar = self.bars.get(p.stage)
        if bar is None:
            bar = self.bars[p.stage] = progress(total=p.total, desc=p.stage, unit=self.units.get(p.stage, "episode"))
        self.current = p.stage
        if p.detail:
            bar.set_postfix_str(p.detail, refresh=False)
        bar.update(p.done - bar.n)
        if p.done >= p.total:
            bar.close()
            self.current = None
        if self.on_update is not None:
            self.on_update(self)

    def phase(self) -> dict | None:
        """The stage under way as a status field: name, done, total, unit, elapsed_s, eta_s."""
        name = self.current
        bar = self.bars.get(name) if name else None
        if bar is None:
            return None
        return {"name": name, "done": int(bar.n), "total": int(bar.total or 0), "unit": self.units.get(name, "episode"),
                "elapsed_s": round(bar.elapsed_s, 1), "eta_s": None if bar.eta_s is None else round(bar.eta_s, 1)}
