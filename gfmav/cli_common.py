"""What the command line's modules share (``gfmav.cli`` and the subcommands registered from
other packages: ``gfmav.runtime.cli``, ``gfmav.sitl``): a mission read and designed with
one-line errors, a run folder's default name, a progress bar. Imports nothing of theirs."""

from __future__ import annotations

import time
from pathlib import Path

from gfmav.errors import GfmavError

__all__ = ["default_out", "load_and_design", "progress"]


def load_and_design(mission_path):
    """The mission at ``mission_path`` (None: the default) and its design; a design error
    names the file."""
    from gfmav.core.design import design
    from gfmav.mission import load_mission

    m = load_mission(mission_path)
    try:
        d = design(m.problem())
    except GfmavError as e:
        raise type(e)(f"{m.path}: {e}") from None
    return m, d


def default_out(kind: str, mission: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{stamp}-{kind}-{mission}"
    out, k = base, 1
    while out.exists():
        k += 1
        out = Path(f"{base}-{k}")
    return out


def progress(total: float, description: str, enabled: bool):
    """A rich progress bar on stderr, or a no-op."""
    from contextlib import nullcontext

    if not enabled:
        return nullcontext(lambda t: None)
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    class _Bar:
        def __enter__(self):
            from rich.console import Console

            self.p = Progress(TextColumn("{task.description}"), BarColumn(),
                              TextColumn("{task.completed:5.1f}/{task.total:.0f} s"),
                              TimeElapsedColumn(), console=Console(stderr=True), transient=True)
            self.p.__enter__()
            self.task = self.p.add_task(description, total=total)
            last = [0.0]

            def update(t):
                if t - last[0] >= total / 200 or t >= total:
                    last[0] = t
                    self.p.update(self.task, completed=min(float(t), total))
            return update

        def __exit__(self, *exc):
            return self.p.__exit__(*exc)

    return _Bar()
