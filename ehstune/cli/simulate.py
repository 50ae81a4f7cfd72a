"""``ehstune simulate``: one gain set over a study's scenario set, or a stored trial again."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..controllers import names
from ..errors import ConfigError
from ._args import Output, checked

#: Library parameters whose flag has another name.
FLAG_NAMES = {"out": "--plot", "sets": "--set"}


def trial_arg(text: str) -> int | str:
    """argparse type of ``--trial``: an integer or ``recommended``."""
    if text == "recommended":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a trial number or 'recommended', got {text!r}"
        ) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "study",
        metavar="STUDY.toml|RESULTS_DIR",
        help="a study file, or a results directory to re-simulate one of its trials",
    )
    p.add_argument(
        "--controller",
        choices=names(),
        help="required with a study file; with RESULTS_DIR when the study has several",
    )
    p.add_argument(
        "--gains",
        default=None,
        help="with a study file: 'paper' (default) or a JSON file {name: value}",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="with a study file: override one gain (repeatable)",
    )
    p.add_argument(
        "--trial",
        type=trial_arg,
        default=None,
        metavar="N|recommended",
        help="with RESULTS_DIR: the stored trial to re-simulate (default: recommended)",
    )
    p.add_argument(
        "--on",
        metavar="STUDY.toml",
        help="with RESULTS_DIR: simulate the trial with this study's plant, reference, sensors "
        "and scenarios instead of its own",
    )
    p.add_argument(
        "--no-governor",
        action="store_true",
        help="switch the reference governor off (the law tracks θd): what the governor gives",
    )
    p.add_argument("--json", action="store_true", help="print the SPEC §8 JSON object")
    p.add_argument(
        "--trace",
        type=Output("file"),
        metavar="OUT.parquet|OUT.csv",
        help="write every sample of scenario --scenario (t, θ, θd, ω, P1, P2, u_cmd, u, x_v …)",
    )
    p.add_argument(
        "--scenario",
        type=int,
        default=None,
        metavar="N",
        help="scenario index for --trace and --plot (default 0, the first of the set)",
    )
    p.add_argument(
        "--plot",
        type=Output("file"),
        metavar="OUT.png",
        help="draw Figs. 3-5 of scenario --scenario (every sample, or a min/max envelope)",
    )


def run(args: argparse.Namespace) -> int:
    from ..fileio import check_output
    from ..sim.governor import OFF
    from ..sim.trace import check_scenario_index, check_trace_path, study_trace, write_trace

    # every output path and option is checked before anything is simulated

    inputs = [p for p in (args.study, args.gains, args.on) if p and p != "paper"]
    if args.plot:
        from ..report.plotting import check_figure_path

        check_figure_path(args.plot)
        checked("plot", lambda: check_output(args.plot, inputs=inputs, what="simulate --plot"))
    if args.trace:
        check_trace_path(args.trace)
        checked("trace", lambda: check_output(args.trace, inputs=inputs, what="simulate --trace"))
    if args.scenario is not None and not (args.trace or args.plot):
        raise ConfigError("scenario", "applies to --trace and --plot only")
    index = 0 if args.scenario is None else args.scenario
    if Path(args.study).is_dir():
        from ..study import load_study
        from ..tune.resimulate import RECOMMENDED, resimulate, stored_trial
        from ..tune.results import load_results

        if args.gains is not None or args.set:
            raise ConfigError(
                "gains", "--gains and --set apply to a study file; RESULTS_DIR uses --trial"
            )
        res = load_results(args.study)
        picked = stored_trial(
            res, args.controller, RECOMMENDED if args.trial is None else args.trial
        )
        on = load_study(args.on) if args.on else None
        study = res.study if on is None else on
        scen = res.scenarios if on is None else on.scenario_set()
        controller, gains = picked.controller, picked.gains
        # the trial's governor (or none), also for --trace and --plot
        governor = OFF if args.no_governor else picked.governor
        check_scenario_index(index, scen)
        result = resimulate(picked, on, governor=not args.no_governor)
        header = None if args.json else picked.describe(on, governor=not args.no_governor)
    else:
        from ..gainsio import resolve_gains
        from ..sim.simulation import simulate_study
        from ..study import load_study

        study = load_study(args.study)
        if args.trial is not None:
            raise ConfigError("trial", "applies to a results directory only")
        if args.on is not None:
            raise ConfigError("on", "applies to a results directory only")
        if args.controller is None:
            raise ConfigError("controller", "required with a study file")
        controller = args.controller
        gains = resolve_gains(
            controller, args.gains or "paper", args.set, study.options(controller)
        )
        scen = study.scenario_set()
        check_scenario_index(index, scen)
        governor = OFF if args.no_governor else study.governor
        result = simulate_study(study, controller, gains, scenarios=scen, governor=governor)
        header = None
    if header:
        print(header)
    print(result.to_json() if args.json else result.to_table())
    if args.trace or args.plot:
        trace = study_trace(study, gains, scen, index, governor)
        note = "" if not trace.diverged else f", diverged after {len(trace.frame)} samples"
        if args.trace:
            write_trace(trace.frame, args.trace)
            if not args.json:
                print(f"trace of scenario {index} written to {args.trace}")
                print(f"  {len(trace.frame)} samples x {trace.frame.shape[1]} columns{note}")
        if args.plot:
            from ..report.plotting import plot_response

            title = f"{study.name} — {controller}, scenario {index}"
            plot_response(trace.frame, args.plot, title=title, area=study.plant.A)
            if not args.json:
                print(f"figure written to {args.plot}")
    return 0
