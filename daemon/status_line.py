"""The live status line of ``skynav run``: elapsed time, the mode line, the output rate.

On a terminal it is one line redrawn in place (carriage return, erase line); log records written
to the same stream erase it first and redraw it after, so a log line never carries a piece of it.
Anywhere else (``--status-line`` into a pipe or a file) each status is a whole line of its own.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import TextIO

ERASE = "\r\033[K"  # back to column 0, erase to the end of the line (ECMA-48 EL 0)

# What "sent" counts: the MAVLink output's messages to the autopilot when it runs (its counters
# as the status report carries them), else the estimates the fixed-rate publisher handed out.
_AUTOPILOT_KEYS = ("mavlink_sent_ODOMETRY", "mavlink_sent_VISION_POSITION_ESTIMATE")
_PUBLISHER_KEY = "publisher_ticks"


def format_elapsed(seconds: float) -> str:
    """``h:mm:ss`` of a non-negative duration in seconds."""
    s = max(0, int(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def sent_count(counters: Mapping[str, int]) -> tuple[str, int] | None:
    """(what, how many) the daemon has sent so far, from the status report's counters."""
    if any(k in counters for k in _AUTOPILOT_KEYS):
        return "to autopilot", sum(int(counters.get(k, 0)) for k in _AUTOPILOT_KEYS)
    if _PUBLISHER_KEY in counters:
        return "estimates", int(counters[_PUBLISHER_KEY])
    return None


class StatusLine:
    """Call it with the mode line (once a second); ``take_counters`` with the status report's
    counters before each call gives the output rate. ``attach`` makes the root logger's
    handlers on the same stream cooperate; ``done`` ends the line and detaches them."""

    def __init__(self, stream: TextIO, clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self._clock = clock
        self._t0 = clock()
        self._shown = ""  # what is on the terminal's last line now ("" when nothing)
        self._last: tuple[float, int] | None = None  # (monotonic s, sent count) of the last report
        self._rate = "out -"
        self._lock = threading.RLock()  # log records come from other threads too
        self._wrapped: list[tuple[logging.Logger, logging.Handler, logging.Handler]] = []

    def take_counters(self, now: float, counters: Mapping[str, int]) -> None:
        """The counters of the status report at ``now`` (monotonic s): the rate is the count sent
        since the previous report over the time between them."""
        sent = sent_count(counters)
        if sent is None:
            return
        what, n = sent
        if self._last is not None and now > self._last[0]:
            self._rate = f"out {(n - self._last[1]) / (now - self._last[0]):.1f}/s ({what})"
        self._last = (now, n)

    def line(self, text: str) -> str:
        return f"{format_elapsed(self._clock() - self._t0)} | {text} | {self._rate}"

    def __call__(self, text: str) -> None:
        with self._lock:
            line = self.line(text)
            if self.tty:
                self.stream.write(ERASE + line)
                self._shown = line
            else:
                self.stream.write(line + "\n")
            self.stream.flush()

    def clear(self) -> None:
        """Erase the line from the terminal (before a log record is written)."""
        if self.tty and self._shown:
            self.stream.write(ERASE)

    def redraw(self) -> None:
        """Put the line back after a log record."""
        if self.tty and self._shown:
            self.stream.write(self._shown)
            self.stream.flush()

    def attach(self, logger: logging.Logger | None = None) -> None:
        """Route the logger's handlers that write to this stream through the status line (the
        root logger by default). Only a terminal needs it: elsewhere lines are whole."""
        if not self.tty:
            return
        logger = logger or logging.getLogger()
        for i, h in enumerate(logger.handlers):
            if getattr(h, "stream", None) is self.stream:
                wrapper = _AroundStatus(h, self)
                logger.handlers[i] = wrapper
                self._wrapped.append((logger, h, wrapper))

    def done(self) -> None:
        """End the line (the next output starts on a fresh one) and detach from logging."""
        with self._lock:
            for logger, inner, wrapper in self._wrapped:
                if wrapper in logger.handlers:
                    logger.handlers[logger.handlers.index(wrapper)] = inner
            self._wrapped.clear()
            if self.tty and self._shown:
                self.stream.write("\n")
                self.stream.flush()
            self._shown = ""


class _AroundStatus(logging.Handler):
    """A handler that writes through ``inner`` with the status line erased, then redraws it."""

    def __init__(self, inner: logging.Handler, status: StatusLine) -> None:
        super().__init__(inner.level)
        self.inner = inner
        self.status = status

    def emit(self, record: logging.LogRecord) -> None:
        with self.status._lock:
            self.status.clear()
            self.inner.handle(record)
            self.status.redraw()

