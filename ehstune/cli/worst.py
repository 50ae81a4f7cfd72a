"""``ehstune worst``: the scenario of the uncertainty box that hurts the recommended gains most."""

from __future__ import annotations

import argparse
import json
from functools import partial

from ..analysis.worst import (
    WorstOptions,
    append_fixed,
    check_append_target,
    find_worst,
    worst_file,
    write_worst,
)
from ..controllers import names
from ..fileio import Owned, check_output
from ..tune.recommended import trial_gains, trial_row_governor
from ..tune.results import load_results
from ._args import Output, checked, seed_arg

#: Library parameters whose flag has another name.
FLAG_NAMES = {"path": "--append"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "results_dir",
        type=Output("results"),
        metavar="RESULTS_DIR",
        help="results directory of a study (worst_<controller>.json is written into it)",
    )
    p.add_argument("--controller", choices=names(), help="default: every controller")
    p.add_argument("--objective", help="metric to maximise (default: the study's first objective)")
    p.add_argument("--trial", type=int, help="use this trial's gains instead of the recommended")
    p.add_argument(
        "--append",
        type=Output("edit"),
        metavar="STUDY_COPY.toml",
        help="append the worst scenario as [[uncertainty.fixed]] to this copy of the study file",
    )
    p.add_argument("--seed", type=seed_arg, default=0, help="search seed (default 0)")
    p.add_argument("--popsize", type=int, default=10, help="DE population per factor (10)")
    p.add_argument("--maxiter", type=int, default=30, help="DE generations (default 30)")
    p.add_argument("--json", action="store_true", help="print JSON objects")


def run(args: argparse.Namespace) -> int:
    # the search settings are refused before anything is loaded or simulated
    opts = WorstOptions.of(
        objective=args.objective, seed=args.seed, popsize=args.popsize, maxiter=args.maxiter
    )
    if args.append:  # a copy that cannot be rewritten is refused before any search
        checked("append", lambda: check_append_target(args.append))
    res = load_results(args.results_dir)
    controllers = [args.controller] if args.controller else list(res.study.study.controllers)
    owned = (Owned(res.path, ("worst_*.json",)),)
    for target in [res.path / worst_file(c) for c in controllers]:
        checked("RESULTS_DIR", partial(check_output, target, owned, what="worst"))
    found = []
    for c in controllers:
        trial, gains = trial_gains(res, c, args.trial)
        w = find_worst(
            res.study,
            c,
            gains,
            opts.objective,
            seed=opts.seed,
            popsize=opts.popsize,
            maxiter=opts.maxiter,
            scenarios=res.scenarios,
            governor=trial_row_governor(res, c, trial),
        )
        write_worst(res.path, w, trial)
        record = json.dumps(w.to_record(trial), indent=2, allow_nan=False)
        print(record if args.json else w.to_text())
        found.append(w)
    if args.append:
        new = [w for w in found if w.source == "search"]
        if new:
            entries = [w.fixed_entry() for w in new]
            note = "worst case found by `ehstune worst` for " + ", ".join(
                f"{w.controller} ({w.objective} {w.value:.4g})" for w in new
            )
            study = append_fixed(args.append, entries, note)
            print(f"appended {len(entries)} fixed scenario(s) to {args.append}")
            if study.name == res.study.name:
                print(f"note: {args.append} still has [study].name = {study.name!r}; rename it")
        else:
            print("nothing appended: the worst scenarios are already in the study's set")
    return 0
