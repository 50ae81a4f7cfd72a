"""``ehstune limit``: the physical limit of tracking for one scenario (optimal control)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pydantic import ValidationError

from ..analysis.limit import LIMIT_FILE, LimitGrid, compute_limit, valve_text
from ..errors import ConfigError
from ..fileio import Owned, check_output, check_output_dir
from ..study import load_study
from ..tune.results import study_dir
from ._args import Output, checked


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", help="study TOML file")
    p.add_argument(
        "--scenario",
        metavar="INDEX|paper",
        help="index in the study's scenario set, or 'paper' (default: largest flow demand)",
    )
    p.add_argument("--json", action="store_true", help="print the limit.json object")
    p.add_argument("--out", type=Output("file"), metavar="FILE", help="write limit.json here")
    p.add_argument(
        "--results",
        type=Output("root"),
        default="results",
        help="results root (default results): limit.json goes into <root>/<name>/ if it exists",
    )
    p.add_argument("--t-end", type=float, help="end of the horizon [s] (default: duration)")
    p.add_argument("--control-interval", type=float, default=1e-3, help="[s], default 1e-3")
    p.add_argument("--substeps", type=int, default=4, help="RK4 steps per interval (default 4)")
    p.add_argument("--check-grid", action="store_true", help="solve again with half the interval")
    p.add_argument(
        "--ideal-valve",
        action="store_true",
        help="x_v = u whatever the study's valve_order (to see what the valve costs)",
    )


def _model_text(d: dict[str, object], valve_order: int) -> str:
    """Which plant effects the limit includes, and the measurement effects it leaves out."""
    s = valve_text(d, valve_order)
    out = d.get("measurement_effects_excluded")
    if isinstance(out, list) and out:
        s += "; not in the limit (it bounds every command sequence): " + ", ".join(out)
    return s


def _text(d: dict[str, object], valve_order: int) -> str:
    sc = d["scenario"]
    fd = d["flow_demand"]
    assert isinstance(sc, dict) and isinstance(fd, dict)
    lines = [
        f"physical limit  rms_error_deg = {d['rms_error_deg']:.6g}  ({d['status']}, "
        f"{d['iterations']} iterations, {d['solve_s']:.1f} s)",
        f"scenario        #{d['scenario_index']}  " + json.dumps(sc),
        f"horizon         {d['horizon']} s, cost window {d['window']} s",
        f"grid            {json.dumps(d['grid'])}",
        f"flow at peak    demand {fd['demand_m3_s']:.4g} m³/s, valve capacity "
        f"{fd['capacity_m3_s']:.4g} m³/s, ratio {fd['ratio']:.3f}",
        f"plant model     {_model_text(d, valve_order)}",
        f"replay (exact plant, open loop) rms_error_deg = {d['replay_rms_error_deg']}",
    ]
    if "rms_error_deg_by_phase" in d:
        lines.append(f"by δf phase    {json.dumps(d['rms_error_deg_by_phase'])}")
    if "grid_check" in d:
        lines.append(f"grid check      {json.dumps(d['grid_check'])}")
    return "\n".join(lines)


def _target(args: argparse.Namespace, name: str) -> tuple[Path | None, tuple[Owned, ...]]:
    """Where limit.json goes (None: nowhere) and what the command owns; checked up front."""
    results = study_dir(name, args.results)
    owned = (Owned(results, (LIMIT_FILE,)),)
    if args.out:
        what = "limit --out"
        out = checked("out", lambda: check_output(args.out, owned, [args.study], what))
        return out, owned
    if results.exists() or results.is_symlink():  # written into: never through a link
        checked("results", lambda: check_output_dir(results, own="results", what="limit"))
    if not results.is_dir():
        return None, owned
    target = results / LIMIT_FILE
    checked("results", lambda: check_output(target, owned, [args.study], "limit"))
    return target, owned


def run(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    target, owned = _target(args, study.name)
    try:
        grid = LimitGrid(control_interval=args.control_interval, substeps=args.substeps)
    except ValidationError as err:
        e = err.errors()[0]
        opt = "--substeps" if e["loc"][0] == "substeps" else "--control-interval"
        raise ConfigError(opt, e["msg"]) from None
    res = compute_limit(
        study, args.scenario, grid, args.t_end, args.check_grid, ideal_valve=args.ideal_valve
    )
    d = res.to_record(study.name)
    print(
        json.dumps(d, indent=2, allow_nan=False) if args.json else _text(d, study.plant.valve_order)
    )
    if target is None:
        return 0
    written = res.save(target, study.name, owned)
    if not args.json:
        print(f"written to {written}")
    return 0
