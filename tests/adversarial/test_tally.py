"""The adversarial tally sums over pytest-xdist workers: what each worker sends adds up."""

from __future__ import annotations

import json

from .harness import Result, Tally


def _result(outcome: str, problems: list[str]) -> Result:
    return Result(2, "", "error: x", outcome, problems, [], [])


def test_worker_tallies_sum_to_the_serial_tally() -> None:
    results = [
        (_result("clean error", []), None),
        (_result("ok", []), None),
        (_result("wrong exit", ["traceback", "data lost"]), None),
        (_result("clean error", []), "other-branch"),
        (_result("failed verification", []), None),
    ]
    serial, a, b = Tally(), Tally(), Tally()
    for i, (res, owner) in enumerate(results):
        serial.add(res, owner)
        (a if i % 2 else b).add(res, owner)
    merged = Tally()
    for worker in (a, b):
        merged.merge(json.loads(json.dumps(worker.as_dict())))  # as sent between processes
    assert merged == serial
    assert merged.attempts == 5
    assert merged.counts["traceback"] == 1 and merged.counts["clean error"] == 1
    assert merged.elsewhere == {"clean error": 1}
    assert merged.lines() == serial.lines()
    assert merged.lines()[0] == "attempts 5"
