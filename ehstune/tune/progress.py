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


def best_values(s: optuna.Study, names: list[str]) -> tuple[list[tuple[float, int]], bool]:
    """(best value, trial number) of each objective over the feasible COMPLETE trials (else
    over all of them, flagged False); (NaN, -1) before the first."""
    done = s.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    feas = [t for t in done if (t.user_attrs.get("ehstune") or {}).get("feasible")]
    pool = feas or done
    best = []
    for j in range(len(names)):
        t_best = min(pool, key=lambda t: t.values[j], default=None)
        best.append((math.nan, -1) if t_best is None else (t_best.values[j], t_best.number))
    return best, bool(feas)


def best_text(names: list[str], best: list[tuple[float, int]]) -> str:
    """``best rms_error_deg=0.0921 (#131) chattering=...``: each value with the trial it is of."""
    parts = [
        f"{n}={v:.3g}" + (f" (#{k})" if k >= 0 else "")
        for n, (v, k) in zip(names, best, strict=True)
    ]
    return "best " + " ".join(parts)


class TuneProgress:
    """One bar per controller, named ``tag`` + controller. ``quiet`` turns it off (``update``
    then does nothing)."""

    def __init__(self, study: Study, target: int, quiet: bool, tag: str = "") -> None:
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
            c: self._progress.add_task(tag + c, total=target, feasible=0, best="")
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
        text = best_text(self.names, best)
        if not feas and done:
            text += " (none feasible)"
        self._progress.update(
            self._tasks[controller], completed=min(done, target), feasible=feasible, best=text
        )
