"""``ehstune decide``: what to deploy from a results directory, on validated numbers."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from ._args import Output, checked

if TYPE_CHECKING:
    from ..decide.choose import Decision


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "results",
        type=Output("results"),
        metavar="RESULTS_DIR",
        help="results directory of `ehstune tune` (decision.json and validation.parquet are "
        "written into it)",
    )
    p.add_argument(
        "--no-worst",
        action="store_true",
        help="no worst-case computation: skip the validation's worst-case searches (the "
        "numbers are over the validation set alone) and the margins",
    )
    p.add_argument(
        "--no-margins",
        action="store_true",
        help="keep the worst-case searches, skip only the margins of the chosen point "
        "(bisections on its worst scenario)",
    )


def summary_lines(dec: Decision) -> list[str]:
    """A few lines of a decision (:class:`ehstune.decide.choose.Decision`)."""
    m = dec.minimise
    out = []
    if dec.controller is None:
        out.append("deploy: nothing (verdict none)")
    else:
        rep = f", replicate {dec.replicate}" if dec.replicates.count > 1 else ""
        v = ", ".join(f"{k} {dec.validated.get(k, float('nan')):.4g}"
                      for k in dict.fromkeys([m, *dec.requirements.get("limits", {})])
                      if k in dec.validated)  # fmt: skip
        out.append(f"deploy: {dec.controller} trial {dec.trial}{rep} (verdict {dec.verdict_text})")
        out.append(f"validated ({dec.statistic} over the validation set): {v}")
        if dec.replicates.count > 1 and dec.replicates.spread is not None:
            lo, hi = dec.replicates.spread
            every = "wins every replicate" if dec.replicates.wins_every else "does not win every"
            out.append(f"replicates: {dec.replicates.count}, {dec.controller} {every}; "
                       f"best {m} {lo:.4g}..{hi:.4g}")  # fmt: skip
    out.append(f"why: {dec.reason}")
    return out


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..decide.decisionfile import DECISION_FILE
    from ..decide.run import decide
    from ..fileio import check_output_dir

    checked("RESULTS_DIR", lambda: check_output_dir(args.results, own="results", what="decide"))
    dec = decide(args.results, worst=not args.no_worst, margins=not args.no_margins)
    for line in summary_lines(dec):
        print(line)
    print(f"decision: {Path(args.results) / DECISION_FILE}")
    return 0 if dec.controller is not None else 1
