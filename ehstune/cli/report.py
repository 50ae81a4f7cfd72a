"""``ehstune report``: the Pareto report of a results directory (HTML, Markdown, PNG, CSV)."""

from __future__ import annotations

import argparse

from ..errors import ConfigError
from ._args import Output, checked

FORMATS = ("html", "md")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "results",
        type=Output("results"),
        metavar="RESULTS_DIR",
        help="results directory of `ehstune tune` (the report is written into it by default)",
    )
    p.add_argument(
        "--out",
        type=Output("dir"),
        metavar="DIR",
        help="output directory (default: RESULTS_DIR); not another results or export directory",
    )
    p.add_argument(
        "--format", default="html,md", help="comma-separated subset of html,md (default both)"
    )
    p.add_argument(
        "--no-worst",
        action="store_true",
        help="no worst-case search: none of the box when worst_<controller>.json is missing "
        "or stale (the report then says so), and, when decision.json is missing or stale, a "
        "decision without the validation's searches and margins (`ehstune decide --no-worst`)",
    )


def run(args: argparse.Namespace) -> int:
    formats = [f.strip() for f in args.format.split(",") if f.strip()]
    bad = sorted(set(formats) - set(FORMATS))
    if bad or not formats:
        raise ConfigError(
            "--format", f"expected a comma-separated subset of html,md, got {args.format!r}"
        )
    from ..report.render import check_report_dest, write_report

    dest = "out" if args.out is not None else "RESULTS_DIR"
    checked(dest, lambda: check_report_dest(args.results, args.out))
    written = write_report(args.results, args.out, formats, worst=not args.no_worst)
    for name in ("fronts.csv", "dominance.csv", "report.md"):
        if name in written:
            print(f"{name}: {written[name]}")
    main = written.get("report.html") or written["report.md"]
    print(f"report: {main}")
    return 0
