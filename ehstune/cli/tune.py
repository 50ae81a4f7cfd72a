"""``ehstune tune``: run or resume a tuning study (both controllers) on optuna."""

from __future__ import annotations

import argparse
from functools import partial

import optuna

from ..fileio import Owned, check_output, check_output_dir
from ..study import load_study
from ..tune.results import SCENARIOS_FILE, STUDY_FILE, TRIALS_CSV, TRIALS_FILE, study_dir
from ..tune.runner import TuneOptions, tune
from ..tune.storage import storage_file
from ._args import Output, checked, seed_arg

#: The files tune writes into ``<results>/<name>/`` (the storage's are checked where it opens).
TUNE_FILES = (STUDY_FILE, TRIALS_FILE, TRIALS_CSV, SCENARIOS_FILE)

#: Library parameters whose flag has another name.
FLAG_NAMES = {"results_root": "--results"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", help="study TOML file")
    p.add_argument("--trials", type=int, help="total COMPLETE trials per controller")
    p.add_argument(
        "--storage",
        type=Output("storage"),
        help="optuna storage: RDB URL (default sqlite:///results/<name>/study.db), "
        "journal:///FILE or redis://HOST:PORT/DB",
    )
    p.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    p.add_argument("--seed", type=seed_arg, help="override [study].seed (samplers and scenarios)")
    p.add_argument(
        "--results",
        type=Output("root"),
        default="results",
        help="results root directory (the results go to <root>/<name>/)",
    )
    p.add_argument(
        "--replicates",
        type=int,
        help="override [study].replicates (independent sampler seeds, same scenarios)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    optuna.logging.set_verbosity(optuna.logging.WARNING)  # the bar shows progress
    study = load_study(args.study)
    out = study_dir(study.name, args.results)
    checked("results", lambda: check_output_dir(out, own="results", what="tune"))
    owned = (Owned(out, TUNE_FILES),)
    for target in [out / n for n in TUNE_FILES]:
        checked("results", partial(check_output, target, owned, what="tune"))
    if args.storage:  # a storage file of the user's: the same policy as every output
        db = storage_file(args.storage)
        if db is not None:
            mine = (Owned(out, (*TUNE_FILES, db.name)),)
            checked("storage", partial(check_output, db, mine, (args.study,), what="tune"))
    opts = TuneOptions(
        trials=args.trials,
        storage=args.storage,
        seed=args.seed,
        results_root=args.results,
        replicates=args.replicates,
    )
    summary = tune(study, opts, workers=args.workers, quiet=args.quiet)
    print(summary.to_text())
    return 0
