"""``ehstune verify``: check an export directory against the simulator (exit 0 pass, 1 fail)."""

from __future__ import annotations

import argparse
import os

from ..deploy.gainsfile import SIGNING_KEY_ENV, signing_key
from ..deploy.verify import DEFAULT_SAMPLES, verify_export
from ..fileio import check_output_dir
from ._args import Output, checked

#: Library parameters whose flag has another name.
FLAG_NAMES = {"n_samples": "--samples"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", metavar="DIR", help="export directory (from `ehstune export`)")
    p.add_argument(
        "--samples",
        type=int,
        default=DEFAULT_SAMPLES,
        help=f"length of the closed-loop trace compared (default {DEFAULT_SAMPLES})",
    )
    p.add_argument(
        "--build-dir",
        type=Output("dir"),
        metavar="DIR",
        help="keep the compiled objects here (not a results or export directory)",
    )
    p.add_argument(
        "--key-file",
        metavar="FILE",
        help=f"check the HMAC-SHA256 signature with this key (default: ${SIGNING_KEY_ENV})",
    )


def run(args: argparse.Namespace) -> int:
    if args.build_dir is not None:
        checked("build_dir", lambda: check_output_dir(args.build_dir, what="verify --build-dir"))
    key = signing_key(args.key_file, os.environ)
    report = verify_export(args.dir, args.samples, args.build_dir, key)
    print(report.to_text())
    return 0 if report.ok else 1
