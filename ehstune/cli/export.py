"""``ehstune export``: a verified gains file and C99 controller code in one directory."""

from __future__ import annotations

import argparse
import os

from ..controllers import names
from ..deploy.exportdir import export_from_gains, export_from_results
from ..deploy.gainsfile import SIGNING_KEY_ENV, signing_key
from ..errors import ConfigError
from ..fileio import check_output_dir
from ..gainsio import parse_options
from ..study import load_study
from ._args import Output, checked

#: Library parameters whose flag has another name.
FLAG_NAMES = {"source": "--gains", "results_dir": "RESULTS_DIR"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", nargs="?", metavar="RESULTS_DIR", help="a tuning results directory")
    p.add_argument(
        "--controller",
        choices=names(),
        help="the controller to export (default with RESULTS_DIR: decision.json's)",
    )
    p.add_argument(
        "--pick",
        default=None,
        help="decided (default: decision.json's point, else recommended), recommended, "
        "trial:N or best:<metric> (with RESULTS_DIR); with replicates add @rR to name one "
        "(trial:7@r1; a trial:N in several replicates is refused)",
    )
    p.add_argument(
        "--gains",
        metavar="FILE|paper",
        help="export these gains instead of a trial: flat JSON, 'paper' or an exported gains.json",
    )
    p.add_argument(
        "--study", metavar="STUDY.toml", help="with --gains: evaluate on this study's scenarios"
    )
    p.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="with --gains: a controller option, e.g. cross_term=none (repeatable)",
    )
    p.add_argument(
        "--out",
        type=Output("dir"),
        required=True,
        metavar="DIR",
        help="export directory to create (or, with --force, an earlier export to replace)",
    )
    p.add_argument(
        "--force", action="store_true", help="replace DIR if it is an earlier ehstune export"
    )
    p.add_argument(
        "--key-file",
        metavar="FILE",
        help=f"also seal gains.json with HMAC-SHA256 under this key (default: ${SIGNING_KEY_ENV})",
    )


def run(args: argparse.Namespace) -> int:
    checked("out", lambda: check_output_dir(args.out, own="export", what="export"))
    key = signing_key(args.key_file, os.environ)
    if (args.results is None) == (args.gains is None):
        raise ConfigError("export", "give either RESULTS_DIR or --gains FILE")
    if args.results is not None:
        if args.study or args.option:
            raise ConfigError("--study", "--study and --option apply to --gains only")
        summary = export_from_results(
            args.results, args.controller, args.out, args.pick or "decided", args.force, key
        )
    else:
        if args.pick:
            raise ConfigError("--pick", "--pick applies to RESULTS_DIR only")
        if args.controller is None:
            raise ConfigError("--controller", "required with --gains")
        study = load_study(args.study) if args.study else None
        summary = export_from_gains(
            args.gains,
            args.controller,
            args.out,
            study,
            parse_options(args.option) or None,
            args.force,
            key,
        )
    print(summary.to_text())
    return 0
