"""``ehstune excite``: write an excitation experiment (reference + command dither) as CSV."""

from __future__ import annotations

import argparse
import json

from ..errors import ConfigError
from ..fileio import check_output
from ..gainsio import resolve_gains
from ..identify.excite import KINDS, excite, write_experiment
from ..study import load_study
from ._args import Output, checked, seed_arg


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", help="study TOML file (the model the experiment is checked on)")
    p.add_argument("--kind", choices=KINDS, default="multisine", help="default multisine")
    p.add_argument("--duration", type=float, default=5.0, help="[s], default 5")
    p.add_argument("--seed", type=seed_arg, default=0, help="phases / PRBS seed (default 0)")
    p.add_argument(
        "--gains",
        metavar="FILE|paper",
        help="check the experiment under these gains (flat JSON or an exported gains.json), "
        "the loop the rig runs (default: the study's controllers with their paper gains)",
    )
    p.add_argument(
        "--controller",
        help="with --gains: the controller they are for (default: the study's first)",
    )
    p.add_argument("--out", type=Output("file"), required=True, metavar="FILE", help="CSV file")


def run(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    out = checked("out", lambda: check_output(args.out, (), [args.study], "excite --out"))
    gains = None
    if args.gains is not None:
        c = args.controller or study.study.controllers[0]
        gains = (c, resolve_gains(c, args.gains, (), study.options(c)))
    elif args.controller is not None:
        raise ConfigError("--controller", "--controller applies with --gains only")
    exp = excite(study, args.kind, args.duration, args.seed, gains=gains)
    write_experiment(exp, out)
    which = f"gains of {args.gains}" if exp.given_gains else "paper gains"
    print(f"reference  {exp.reference.label()}")
    print(f"check on the study's model ({exp.controller}, {which}) " + json.dumps(exp.check))
    print(f"written to {out}")
    return 0
