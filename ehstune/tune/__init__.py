"""Tuning stage: the study runner, trial evaluation, storage, workers, progress and the
results directory."""
