"""``ehstune bench``: kernel throughput in closed-loop scenario-steps per second, or with
``--study`` where a study's tuning time goes (simulation, checks, sampler, storage, results)."""

from __future__ import annotations

import argparse
import json

from ..controllers import names
from ..sim.bench import benchmark


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenarios", type=int, default=256, help="number of scenarios (default 256)")
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds (default 10)")
    p.add_argument("--controller", choices=names(), default=names()[0], help="default: %(default)s")
    p.add_argument(
        "--effects", action="store_true",
        help="also time the same run with every deployment effect on (SPEC §10)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--study", metavar="STUDY.toml",
        help="tune this study afresh (temporary storage) and print where its time goes",
    )  # fmt: skip
    p.add_argument("--trials", type=int, help="with --study: trials per controller")
    p.add_argument("--storage", help="with --study: an RDB URL (a fresh study name, deleted after)")
    p.add_argument("--workers", type=int, default=1, help="with --study: worker processes")


def run(args: argparse.Namespace) -> int:
    if args.study:
        return _run_study(args)
    r = benchmark(args.scenarios, args.duration, args.controller, effects=args.effects)
    if args.json:
        print(json.dumps(r.to_dict()))
    else:
        print(
            f"scenario_steps_per_s {r.scenario_steps_per_s:.4g}\nscenarios {r.scenarios}\n"
            f"steps {r.steps}\nthreads {r.threads}\ncompile_s {r.compile_s:.3f}\n"
            f"best_s {r.best_s:.4f}\ncontroller {r.controller}"
        )
        if r.effects_steps_per_s is not None:
            print(
                f"effects_steps_per_s {r.effects_steps_per_s:.4g}\n"
                f"effects_best_s {r.effects_best_s:.4f}\n"
                f"effects_ratio {r.effects_steps_per_s / r.scenario_steps_per_s:.3f}"
            )
    return 0


def _run_study(args: argparse.Namespace) -> int:
    from ..errors import ConfigError
    from ..study import load_study
    from ..tune.profile import profile_study

    if args.trials is not None and args.trials < 1:
        raise ConfigError("--trials", "must be >= 1")
    if args.workers < 1:
        raise ConfigError("--workers", "must be >= 1")
    prof = profile_study(load_study(args.study), args.trials, args.storage, args.workers)
    print(json.dumps(prof.to_dict()) if args.json else prof.to_text())
    return 0
