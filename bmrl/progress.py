"""How a phase reports: bars it starts, updates and advances, and lines of note. No Typer and no
Rich here: ``cli.py`` draws them as Rich bars, and a script or a notebook can drive the phases with
plain printed lines::

    run = Run.prepare("point", None, "smoke", 0, "cpu", Path("runs/try"))
    for phase in PHASES:
        phase(run, PrintProgress())
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol


class Progress(Protocol):
    """How a phase reports: bars it starts, updates and advances, and lines of note."""

    def bar(self, description: str, total: float) -> Any: ...

    def update(self, bar: Any, completed: float | None = None, status: str | None = None) -> None: ...

    def advance(self, bar: Any) -> None: ...

    def note(self, text: str) -> None: ...


@dataclass
class _Bar:
    description: str
    total: float
    completed: float = 0
    status: str = ""
    tenth: int = 0
    start: float = field(default_factory=time.perf_counter)


class PrintProgress:
    """Progress as plain lines (scripts, notebooks, log files): a bar's line at every tenth of it,
    written on ``update``, and every note."""

    def __init__(self, write: Callable[[str], None] = print):
        self.write, self.bars = write, []

    def bar(self, description: str, total: float) -> int:
        self.bars.append(_Bar(description, total))
        return len(self.bars) - 1

    def update(self, bar: int, completed: float | None = None, status: str | None = None) -> None:
        b = self.bars[bar]
        b.completed = b.completed if completed is None else completed
        b.status = b.status if status is None else status
        tenth = int(10 * b.completed / b.total) if b.total else 0
        if tenth > b.tenth:
            b.tenth = tenth
            self.write(f"{b.description}: {b.completed:.0f}/{b.total:.0f} {b.status} "
                       f"({time.perf_counter() - b.start:.0f} s)")

    def advance(self, bar: int) -> None:
        self.bars[bar].completed += 1

    def note(self, text: str) -> None:
        self.write(text)
