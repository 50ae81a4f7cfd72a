"""``ehstune export``: a verified gains file and C99 controller code in one directory."""

from __future__ import annotations

import argparse

from ..deploy.exportdir import export_from_gains, export_from_results
from ..errors import ConfigError
from ..study import load_study

#: Library parameters whose flag has another name.
FLAG_NAMES = {"source": "--gains"}

HELP = "export tuned gains: gains.json (SHA-256 sealed) and C99 controller code"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", nargs="?", metavar="RESULTS_DIR", help="a tuning results directory")
    p.add_argument("--controller", choices=("bsmc", "stabc"), required=True)
    p.add_argument(
        "--pick",
        default=None,
        help="recommended (default), trial:N or best:<metric> (with RESULTS_DIR)",
    )
    p.add_argument(
        "--gains",
        metavar="FILE|paper",
        help="export these gains instead of a trial: flat JSON, 'paper' or an exported gains.json",
    )
    p.add_argument(
        "--study", metavar="STUDY.toml", help="with --gains: evaluate on this study's scenarios"
    )
    p.add_argument("--cross-term", choices=("paper", "none"), help="with --gains: STABC cross term")
    p.add_argument("--out", required=True, metavar="DIR", help="export directory to create")
    p.add_argument("--force", action="store_true", help="replace DIR if it exists")


def run(args: argparse.Namespace) -> int:
    if (args.results is None) == (args.gains is None):
        raise ConfigError("export", "give either RESULTS_DIR or --gains FILE")
    if args.results is not None:
        if args.study or args.cross_term:
            raise ConfigError("--study", "--study and --cross-term apply to --gains only")
        summary = export_from_results(
            args.results, args.controller, args.out, args.pick or "recommended", args.force
        )
    else:
        if args.pick:
            raise ConfigError("--pick", "--pick applies to RESULTS_DIR only")
        study = load_study(args.study) if args.study else None
        summary = export_from_gains(
            args.gains, args.controller, args.out, study, args.cross_term, args.force
        )
    print(summary.to_text())
    return 0
