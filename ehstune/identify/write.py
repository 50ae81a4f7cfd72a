"""Writing an identification: every file of ``--out`` together, atomically.

identification.json, identified.toml (validated as a study before anything is written),
identification.html/.md and their PNG figures are staged and moved into the directory only
when all are written (:func:`ehstune.fileio.atomic_files`); nothing is written elsewhere.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..fileio import atomic_files, check_output_dir
from .identification import Identification
from .report import write_report
from .report_data import report_data
from .study_out import JSON_FILE, TOML_FILE, identification_record, identified_toml


def check_out_dir(path: str | Path) -> Path:
    """``path`` if identify may write into it (the output-path policy of ehstune.fileio)."""
    return check_output_dir(path, what="identify")


def write_identification(d: Identification, out: str | Path) -> list[Path]:
    """Write the files of ``d`` into the directory ``out``; returns their paths."""
    target = check_out_dir(out)
    text, _ = identified_toml(d)  # raises before any write when the study is not valid
    record = json.dumps(identification_record(d), indent=2, allow_nan=False, ensure_ascii=False)
    rep = report_data(d)
    with atomic_files(target) as stage:
        stage.write_text(JSON_FILE, record + "\n")
        stage.write_text(TOML_FILE, text)
        staged = write_report(rep, stage)
        names = [JSON_FILE, TOML_FILE, *(p.name for p in staged)]
    return [target / n for n in names]
