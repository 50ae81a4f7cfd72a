"""``ehstune bounds``: a study's perturbation bounds and, with gains, every stability check."""

from __future__ import annotations

import argparse
import json

from ..analysis.stability import assess, estimate_study_bounds
from ..controllers import CONTROLLERS, Controller, Gains
from ..gainsio import read_flat_gains, resolve_gains
from ..study import Study, load_study

HELP = "perturbation bounds of a study (SPEC §6) and the stability checks of gains"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", help="study TOML file")
    p.add_argument(
        "--gains",
        metavar="paper|FILE.json",
        help="also run every check: 'paper' or a JSON gains file {name: value}",
    )
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        help="check this controller only (default: the study's controllers for 'paper'; "
        "for a file, the controller its gain names belong to)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _gains(study: Study, source: str, controller: Controller | None) -> dict[Controller, Gains]:
    """Controller → gains for ``--gains``; a file holds one controller's gains."""
    if source == "paper":
        wanted = [controller] if controller else list(study.study.controllers)
        return {c: resolve_gains(c, "paper", (), study.cross_term()) for c in wanted}
    if controller is None:
        names = set(read_flat_gains(source))
        controller = "stabc" if names & {"eta3", "lambda"} else "bsmc"
    return {controller: resolve_gains(controller, source, (), study.cross_term())}


def run(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    gains = _gains(study, args.gains, args.controller) if args.gains else {}
    bounds = estimate_study_bounds(study)
    mode = study.stability.constraint
    results = [assess(c, g, bounds, mode) for c, g in gains.items()]
    if args.json:
        out = {
            "study": study.name,
            "bounds": bounds.to_dict(),
            "assessments": [r.to_dict() for r in results],
        }
        print(json.dumps(out, indent=2, allow_nan=False))
        return 0
    print(f"study {study.name}: " + bounds.to_table(u_max=study.plant.u_max))
    for r in results:
        print()
        print(r.to_table())
    return 0
