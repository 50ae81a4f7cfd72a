"""``ehstune simulate``: one gain set over a study's scenario set."""

from __future__ import annotations

import argparse

from ..controllers import names
from ..gainsio import resolve_gains
from ..sim.simulation import simulate_study
from ..study import load_study

#: Library parameters whose flag has another name.
FLAG_NAMES = {"out": "--plot", "sets": "--set"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", help="study TOML file")
    p.add_argument("--controller", choices=names(), required=True)
    p.add_argument(
        "--gains", default="paper", help="'paper' (default) or a JSON file {name: value}"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override one gain (repeatable)",
    )
    p.add_argument("--json", action="store_true", help="print the SPEC §8 JSON object")
    p.add_argument("--plot", metavar="OUT.png", help="draw Figs. 3-5 for the first scenario")


def run(args: argparse.Namespace) -> int:
    if args.plot:
        from ..report.plotting import check_figure_path

        check_figure_path(args.plot)  # before the simulation, not after it
    study = load_study(args.study)
    gains = resolve_gains(args.controller, args.gains, args.set, study.options(args.controller))
    result = simulate_study(study, args.controller, gains, trace_first=bool(args.plot))
    print(result.to_json() if args.json else result.to_table())
    if args.plot:
        from ..report.plotting import plot_response

        plot_response(result.trace_frame(), args.plot, title=f"{study.name} — {args.controller}")
        if not args.json:
            print(f"figure written to {args.plot}")
    return 0
