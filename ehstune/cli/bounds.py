"""``ehstune bounds``: a study's perturbation bounds and, with gains, every stability check."""

from __future__ import annotations

import argparse
import json

from ..analysis.stability import assess, estimate_study_bounds
from ..controllers import Gains, get, names
from ..errors import ConfigError
from ..gainsio import guess_controller, read_flat_gains, resolve_gains
from ..study import Study, load_study


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", help="study TOML file")
    p.add_argument(
        "--gains",
        metavar="paper|FILE.json",
        help="also run every check: 'paper' or a JSON gains file {name: value}",
    )
    p.add_argument(
        "--controller",
        choices=names(),
        help="check this controller only (default: the study's controllers for 'paper'; "
        "for a file, the controller its gain names belong to)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _gains(study: Study, source: str, controller: str | None) -> dict[str, Gains]:
    """Controller → gains for ``--gains``; a file holds one controller's gains."""
    if source == "paper":
        wanted = [controller] if controller else list(study.study.controllers)
        return {
            c: resolve_gains(c, "paper", (), study.options(c))
            for c in wanted
            if controller or get(c).paper is not None  # the PIDF has no paper gains
        }
    if controller is None:
        given = set(read_flat_gains(source))
        order = [*study.study.controllers, *names()]
        controller = guess_controller(given, order)
        if controller is None:
            raise ConfigError("--controller", f"no controller has exactly the gains of {source}")
    return {controller: resolve_gains(controller, source, (), study.options(controller))}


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
