"""The ``ehstune tune`` progress bar (rich): trials done of the target, feasible, best, ETA."""

from __future__ import annotations

import math
import sys
from types import TracebackType
from typing import TYPE_CHECKING

from optuna.trial import TrialState
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

if TYPE_CHECKING:
    import optuna

    from ..study import Study


def best_values(s: optuna.Study, names: list[str]) -> tuple[list[float], bool]:
    """Best value of each objective over feasible COMPLETE trials (else over all, flagged)."""
    done = s.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    feas = [t for t in done if (t.user_attrs.get("ehstune") or {}).get("feasible")]
    pool = feas or done
    best = [min((t.values[j] for t in pool), default=math.nan) for j in range(len(names))]
    return best, bool(feas)


class TuneProgress:
    """One bar per controller. ``quiet`` turns it off (``update`` then does nothing)."""

    def __init__(self, study: Study, target: int, quiet: bool) -> None:
        self.names = list(study.objectives.names)
        self.target = target
        self.quiet = quiet
        self._progress = Progress(
            TextColumn("[bold]{task.description:>6}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("feasible {task.fields[feasible]}"),
            TextColumn("{task.fields[best]}"),
            TimeRemainingColumn(),
            disable=quiet,
        )
        self._last_note = ""
        self._tasks = {
            c: self._progress.add_task(c, total=target, feasible=0, best="")
            for c in study.study.controllers
        }

    def __enter__(self) -> TuneProgress:
        self._progress.__enter__()
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._progress.__exit__(et, ev, tb)

    def note(self, text: str) -> None:
        """Print ``text`` once (above the bar; on stderr when quiet); repeats are dropped."""
        if text == self._last_note:
            return
        self._last_note = text
        if self.quiet:
            print(f"ehstune tune: {text}", file=sys.stderr, flush=True)
        else:
            self._progress.console.print(text)

    def update(
        self, controller: str, done: int, target: int, feasible: int, s: optuna.Study
    ) -> None:
        if self.quiet:
            return
        best, feas = best_values(s, self.names)
        text = "best " + " ".join(f"{n}={v:.3g}" for n, v in zip(self.names, best, strict=True))
        if not feas and done:
            text += " (none feasible)"
        self._progress.update(
            self._tasks[controller], completed=min(done, target), feasible=feasible, best=text
        )
