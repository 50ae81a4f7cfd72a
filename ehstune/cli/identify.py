"""``ehstune identify``: estimate the plant from rig logs (SPEC §12) into a study to tune on."""

from __future__ import annotations

import argparse
import json

from ..identify.identification import IdentifyOptions, identify
from ..identify.logs import read_logs
from ..identify.study_out import identification_record
from ..identify.write import check_out_dir, write_identification
from ..study import load_study
from ._args import Output, checked


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", help="study TOML file (the known geometry, sensors, start values)")
    p.add_argument("logs", nargs="+", metavar="LOG", help="rig logs (.csv or .parquet)")
    p.add_argument("--validate", nargs="+", metavar="LOG", default=[], help="logs for the fit only")
    p.add_argument(
        "--estimate",
        metavar="NAMES",
        help="comma-separated subset of beta,kt,B,friction,leakage_scale,valve_bandwidth,"
        "valve_damping,spool_limit,valve_rate_limit (default: every parameter the study's "
        "model has; the valve's limits when its [plant] sets them)",
    )
    p.add_argument(
        "--resample",
        action="store_true",
        help="bring logs sampled faster than the study by a whole factor to its sample time "
        "(measurements at the study's instants, u averaged per interval) instead of "
        "refusing them",
    )
    p.add_argument("--segment", type=float, default=0.1, help="segment length [s] (default 0.1)")
    p.add_argument(
        "--out",
        type=Output("dir"),
        required=True,
        metavar="DIR",
        help="directory for identification.json, identified.toml, identification.html/.md",
    )


def run(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    checked("out", lambda: check_out_dir(args.out))
    names = [n.strip() for n in args.estimate.split(",") if n.strip()] if args.estimate else None
    opts = IdentifyOptions(estimate=names, segment_s=args.segment)
    kw = dict(
        sample_time=study.simulation.sample_time,
        theta_limit=study.plant.theta_limit,
        supply_pressure=study.plant.Ps,
        resample=args.resample,
    )
    logs = read_logs(args.logs, **kw)
    val = read_logs(args.validate, **kw) if args.validate else None
    res = identify(study, logs, val, opts)
    rec = identification_record(res)
    for n, e in rec["parameters"].items():
        ci = f"[{e['ci95'][0]:.5g}, {e['ci95'][1]:.5g}]" if e["ci95"] else "held"
        x = "none" if e["estimate"] is None else f"{e['estimate']:.5g}"
        print(f"{n:16s} {x} {ci} {e['unit']}")
    print("fit_percent " + json.dumps(rec["fit_percent"]))
    for w in res.warnings:
        print(f"warning: {w}")
    paths = write_identification(res, args.out)
    print(
        f"written to {paths[0].parent} ({', '.join(p.name for p in paths)}) "
        f"in {res.elapsed_s:.1f} s"
    )
    return 0
