"""The report compares any number of controllers: statistics on known fronts, and the CLI.

The four-controller directory holds hand-set objective values (no simulation), so that every
dominance share and every hypervolume is known in closed form. Two of its controllers are names
this installation has no control law for: the report compares them on their stored trials.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from synthetic_results import make_results_dir

from ehstune.controllers import get, names
from ehstune.report.build import build_report
from ehstune.report.statistics import best_controller, comparison_pairs, paired_tests
from ehstune.report.style import controller_style, report_order
from ehstune.sim.metrics import METRIC_NAMES
from ehstune.study import parse_study
from ehstune.tune.results import gain_columns, load_results, write_results

#: Feasible points (rms_error_deg, chattering) of four fronts on the grid [0, 10]².
KNOWN_FRONTS: dict[str, list[tuple[float, float]]] = {
    "stabc": [(1, 6), (3, 3), (6, 1)],
    "bsmc": [(2, 7), (4, 5), (8, 3)],
    "ctl_c": [(0, 8), (5, 0)],
    "ctl_d": [(10, 10)],
}
#: Points of the same controllers that must not count: dominated, infeasible or diverged.
NOT_ON_FRONT: dict[str, list[tuple[float, float, bool, bool]]] = {
    "stabc": [(7, 7, True, False), (0, 0, False, False)],  # dominated; infeasible
    "bsmc": [(0, 0, False, True)],  # diverged (finite values on purpose)
    "ctl_d": [(11, 10, True, False)],
}


def _row(
    c: str, trial: int, f: tuple[float, float], feasible: bool, diverged: bool
) -> dict[str, object]:
    row: dict[str, object] = {
        "controller": c,
        "trial": trial,
        "state": "COMPLETE",
        "feasible": feasible,
        "diverged": diverged,
        "reason": "" if feasible else "outer constraint violated (+0.1)",
        "is_paper": False,
        "duration_s": 0.01,
    }
    gains = dict((get(c).paper or {}) if c in names() else {})
    row.update({g: float(gains.get(g, math.nan)) for g in gain_columns()})
    row.update({m: 0.5 for m in METRIC_NAMES})
    row["rms_error_deg"], row["chattering"] = float(f[0]), float(f[1])
    return row


@pytest.fixture(scope="module")
def known(tmp_path_factory: pytest.TempPathFactory) -> Path:
    study = parse_study(
        {
            "study": {"name": "known", "controllers": ["bsmc", "stabc"], "trials": 4},
            "simulation": {"duration": 0.2},
            "uncertainty": {"scenarios": 2},
            "objectives": {"names": ["rms_error_deg", "chattering"]},
        }
    )
    rows = []
    for c, pts in KNOWN_FRONTS.items():
        rows += [_row(c, i, f, True, False) for i, f in enumerate(pts)]
        extra = NOT_ON_FRONT.get(c, [])
        rows += [_row(c, len(pts) + i, (x, y), ok, dv) for i, (x, y, ok, dv) in enumerate(extra)]
    scen = study.scenario_set()
    meta = {"name": "known", "config": study.model_dump(mode="json", by_alias=True), "seed": 0}
    path = tmp_path_factory.mktemp("known") / "known"
    write_results(path, study, pd.DataFrame(rows), scen, meta)
    return path


def test_dominance_and_hypervolume_of_known_fronts(known: Path) -> None:
    rep = build_report(known, resimulate=False)
    s = rep.stats
    assert s.controllers == ("stabc", "bsmc", "ctl_c", "ctl_d")
    for c, pts in KNOWN_FRONTS.items():
        got = rep.data.controllers[c].front[["rms_error_deg", "chattering"]].to_numpy()
        assert sorted(map(tuple, got)) == sorted(pts), c
    # share of the column's front dominated by the row's front
    third = 1.0 / 3.0
    expected = pd.DataFrame(
        [
            [math.nan, 1.0, 0.0, 1.0],
            [0.0, math.nan, 0.0, 1.0],
            [third, third, math.nan, 1.0],
            [0.0, 0.0, 0.0, math.nan],
        ],
        index=list(s.controllers),
        columns=list(s.controllers),
    )
    pd.testing.assert_frame_equal(s.dominance, expected, check_names=False, rtol=0, atol=0)
    # union ideal (0, 0), nadir (10, 10): normalised f/10, reference (1.1, 1.1) = (11, 11);
    # the 2-D areas below 11 are 84, 56, 81 and 1 (staircase sums), divided by 10².
    assert s.normalisation is not None
    np.testing.assert_array_equal(s.normalisation.ideal, [0.0, 0.0])
    np.testing.assert_array_equal(s.normalisation.nadir, [10.0, 10.0])
    want = {"stabc": 0.84, "bsmc": 0.56, "ctl_c": 0.81, "ctl_d": 0.01}
    for c, v in want.items():
        assert s.hypervolume[c] == pytest.approx(v, rel=1e-12, abs=1e-15), c
    # knees: (3, 3), (4, 5), (0, 8) (tie of two points, the lower index), (10, 10)
    rec = {c: tuple(r.recommended[["rms_error_deg", "chattering"]]) for c, r in
           rep.data.controllers.items() if r.recommended is not None}  # fmt: skip
    assert rec == {"stabc": (3, 3), "bsmc": (4, 5), "ctl_c": (0, 8), "ctl_d": (10, 10)}
    assert s.best == "ctl_c"  # lowest rms_error_deg at the recommended point
    assert s.pairs == (("stabc", "ctl_c"), ("bsmc", "ctl_c"), ("ctl_c", "ctl_d"))
    assert not s.paired  # not re-simulated
    assert s.better_on_both("stabc", "bsmc") and not s.better_on_both("ctl_c", "stabc")
    assert rep.verdict[0].startswith(
        "No front is better on both indicators than every other front; the largest "
        "hypervolume is STABC's (STABC 0.84; BSMC 0.56; CTL_C 0.81; CTL_D 0.01;"
    )


def test_best_and_pairs_rules() -> None:
    order = ["a", "b", "c"]
    assert comparison_pairs(order, "b") == (("a", "b"), ("b", "c"))
    assert comparison_pairs(order, None) == ()
    # lexicographic on the objectives, then the order; NaN counts as +inf
    assert best_controller({"a": np.array([1.0, 5.0]), "b": np.array([1.0, 2.0])}) == "b"
    assert best_controller({"a": np.array([2.0, 0.0]), "b": np.array([2.0, 0.0])}) == "a"
    assert best_controller({"a": np.array([math.nan]), "b": np.array([9.0])}) == "b"
    assert best_controller({}) is None


def test_paired_tests_count_against_the_best() -> None:
    rng = np.random.default_rng(5)
    base = rng.uniform(1.0, 2.0, size=(8, len(METRIC_NAMES)))
    metrics = {"a": base + 1.0, "best": base.copy(), "c": base.copy()}
    metrics["c"][:3] -= 0.5  # lower than the best in 3 scenarios, equal in 5
    got = paired_tests(metrics, comparison_pairs(list(metrics), "best"))
    assert list(got) == [("a", "best"), ("best", "c")]
    a = got[("a", "best")][0]
    assert (a.wins, a.losses, a.ties, a.n) == (0, 8, 0, 8)
    assert a.median_diff == pytest.approx(1.0, rel=1e-12)
    assert a.p_value == pytest.approx(2.0 / 2**8, rel=1e-9)  # exact two-sided, all one sign
    c = got[("best", "c")][0]  # differences best − c: +0.5 three times, 0 five times
    assert (c.wins, c.losses, c.ties) == (0, 3, 5)


def test_styles_are_fixed_and_distinct() -> None:
    assert controller_style("stabc") == ("STABC", "#1f5fbf")
    assert controller_style("bsmc") == ("BSMC", "#c8322b")
    assert controller_style("ctl_x") == controller_style("ctl_x")
    assert controller_style("ctl_x")[0] == "CTL_X"
    assert controller_style("ctl_x")[1] not in {"#1f5fbf", "#c8322b"}
    assert report_order(["bsmc", "zz", "stabc", "aa", "zz"]) == ["stabc", "bsmc", "zz", "aa"]


@pytest.fixture(scope="module")
def three(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Real STABC and BSMC trials plus ``ctl_x``: STABC's trials with every metric × 1.25."""
    path, _ = make_results_dir(
        tmp_path_factory.mktemp("three") / "three",
        {
            "study": {"name": "three", "seed": 4, "trials": 2, "controllers": ["stabc", "bsmc"]},
            "simulation": {"duration": 0.3},
            "uncertainty": {"scenarios": 5, "paper_case": True},
        },
    )
    res = load_results(path)
    copy = res.trials[res.trials["controller"] == "stabc"].copy()
    copy["controller"] = "ctl_x"
    copy[list(METRIC_NAMES)] = copy[list(METRIC_NAMES)] * 1.25
    copy[list(gain_columns())] = math.nan
    trials = pd.concat([res.trials, copy], ignore_index=True)
    write_results(path, res.study, trials, res.scenarios, res.meta)
    return path


def test_cli_report_of_three_controllers(three: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    env = {**os.environ}
    r = subprocess.run(
        [sys.executable, "-m", "ehstune", "report", str(three), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().splitlines()[-1] == f"report: {out / 'report.html'}"
    fr = pd.read_csv(out / "fronts.csv")
    assert set(fr["controller"]) == {"stabc", "bsmc", "ctl_x"}
    assert fr.groupby("controller")["recommended"].sum().to_dict() == {
        "bsmc": 1,
        "ctl_x": 1,
        "stabc": 1,
    }
    dom = pd.read_csv(out / "dominance.csv").set_index("controller")
    assert list(dom.index) == ["stabc", "bsmc", "ctl_x"]
    assert list(dom.columns) == ["hypervolume", "stabc", "bsmc", "ctl_x"]
    assert dom.loc["stabc", "ctl_x"] == 1.0  # each scaled point is dominated by its original
    assert dom.loc["ctl_x", "stabc"] == 0.0
    assert all(math.isnan(dom.loc[c, c]) for c in dom.index)
    assert (dom["hypervolume"] > 0).all()
    assert dom.loc["stabc", "hypervolume"] > dom.loc["ctl_x", "hypervolume"]
    md = (out / "report.md").read_text(encoding="utf-8")
    assert "| dominating ↓ / dominated → | STABC | BSMC | CTL_X |" in md
    names = {"stabc": "STABC", "bsmc": "BSMC", "ctl_x": "CTL_X"}
    for c, name in names.items():
        assert f"\n| {name} | 2 / 2 |" in md, name  # quality indicators
        cells = ["—" if i == c else f"{100 * dom.loc[c, i]:.0f} %" for i in names]
        assert f"\n| {name} | {' | '.join(cells)} |\n" in md, name  # its dominance row
    assert "CTL_X: not re-simulated" in md
    # paired tests: the best (by rms_error_deg at the recommended point) against each other
    # re-simulated controller; CTL_X is not simulated, so one pair remains
    assert "Paired comparison of the recommended points" in md
    assert "median STABC − BSMC" in md
    best = next(c for c in ("stabc", "bsmc") if f"compared with the best one, **{names[c]}**" in md)
    x, y = ("stabc", "ctl_x") if best == "stabc" else ("bsmc", "ctl_x")
    assert f"{names[x]} against {names[y]}: not available (CTL_X not re-simulated)." in md
    html = (out / "report.html").read_text(encoding="utf-8")
    assert html.count("data:image/png;base64,") == len(list(out.glob("*.png")))


REPORT_DIR = Path(__file__).resolve().parents[1] / "ehstune" / "report"
#: (lower, higher): the higher module may import the lower one, never the reverse.
LAYERS = (
    ("data", "statistics"),
    ("statistics", "verdict"),
    ("verdict", "build"),
    ("build", "blocks"),
    ("blocks", "render"),
    ("limits", "figures"),
)


def _report_imports() -> dict[str, set[str]]:
    """Module → the report modules it imports (TYPE_CHECKING and function-level included)."""
    import ast

    graph: dict[str, set[str]] = {}
    for f in sorted(REPORT_DIR.glob("*.py")):
        deps: set[str] = set()
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                if node.module:
                    deps.add(node.module.split(".")[0])
                else:
                    deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                "ehstune.report."
            ):
                deps.add(str(node.module).split(".")[2])
        graph[f.stem] = deps - {f.stem}
    return graph


def test_report_imports_form_one_way_layers() -> None:
    graph = _report_imports()
    done: list[str] = []
    pending = dict(graph)
    while pending:  # topological order; a cycle leaves modules that never become ready
        ready = sorted(m for m, deps in pending.items() if deps <= set(done))
        assert ready, f"import cycle among {sorted(pending)}"
        done += ready
        for m in ready:
            del pending[m]
    pos = {m: k for k, m in enumerate(done)}
    for low, high in LAYERS:
        assert pos[low] < pos[high], (low, high)
    assert "verdict" not in graph["data"] and "statistics" not in graph["data"]
    assert not graph["style"] and not graph["fmt"]


def test_no_report_module_names_a_controller() -> None:
    import ast

    from ehstune.controllers import names as controller_names

    for f in sorted(REPORT_DIR.glob("*.py")):
        if f.stem == "style":  # the one fallback table, until the registry provides styles
            continue
        tree = ast.parse(f.read_text(encoding="utf-8"))
        named = {
            n.value
            for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str)
            and n.value.lower() in controller_names()
        }  # fmt: skip
        assert not named, (f.name, named)
