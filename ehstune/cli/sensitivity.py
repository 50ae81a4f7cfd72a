"""``ehstune sensitivity``: Sobol indices of each objective to each uncertainty factor."""

from __future__ import annotations

import argparse
from functools import partial

from ..analysis.sensitivity import sensitivity_file, sobol_sensitivity, write_sensitivity
from ..controllers import names
from ..fileio import Owned, check_output
from ..tune.recommended import trial_gains, trial_row_governor
from ..tune.results import load_results
from ._args import Output, checked, seed_arg


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "results_dir",
        type=Output("results"),
        metavar="RESULTS_DIR",
        help="results directory of a study (sensitivity_<controller>.csv is written into it)",
    )
    p.add_argument("--controller", choices=names(), help="default: every controller")
    p.add_argument("--trial", type=int, help="use this trial's gains instead of the recommended")
    p.add_argument(
        "-n", type=int, default=1024, help="Saltelli base sample N, a power of 2 (default 1024)"
    )
    p.add_argument(
        "--seed", type=seed_arg, default=0, help="sampling and bootstrap seed (default 0)"
    )


def run(args: argparse.Namespace) -> int:
    res = load_results(args.results_dir)
    controllers = [args.controller] if args.controller else list(res.study.study.controllers)
    owned = (Owned(res.path, ("sensitivity_*.csv",)),)
    for target in [res.path / sensitivity_file(c) for c in controllers]:
        checked("RESULTS_DIR", partial(check_output, target, owned, what="sensitivity"))
    for c in controllers:
        trial, gains = trial_gains(res, c, args.trial)
        gov = trial_row_governor(res, c, trial)
        out = sobol_sensitivity(res.study, c, gains, n=args.n, seed=args.seed, governor=gov)
        path = write_sensitivity(res.path, out)
        print(f"trial {trial} ({'given' if args.trial is not None else 'recommended'})")
        print(out.to_text())
        print(f"written to {path}")
    return 0
