"""The decision rule: which candidate to deploy, from validated numbers only.

Pure: a validated candidates frame (one row per candidate, the columns of
:func:`ehstune.decide.validation.validate`: ``controller``, ``trial``, ``replicate``,
``val_<m>``, ``tuning_<m>``, ``diverged``, ...) and the effective requirements in, a
:class:`Decision` out. No simulation, no files.

1. **Deployable**: every limit of ``[requirements.limits]`` met on the validated statistic
   (``val_<name> <= limit``; NaN or a diverged validation fails every limit).
2. **Not dominated**: a deployable point dominated by another deployable point on the study's
   objectives (their validated statistics, ``val_<objective>``) is never deployed.
3. **Lowest** ``val_<minimise>`` among the remaining points: the leader.
4. **Equivalent** to the leader: a remaining point whose ``val_<minimise>`` differs from the
   leader's by at most ``tie_tolerance`` relative to the larger of the two, by at most the
   ``resolution`` (absolute, in the metric's unit: a difference the rig cannot resolve), or by
   at most the replicate spread (the larger of the two controllers' spreads; a controller's
   spread is max − min over replicates of its best deployable ``val_<minimise>``; not measured,
   0, with one replicate).
5. Among the leader and its equivalents, the **requirement-free objectives** decide, in the
   study's order (objectives that are neither limited nor the minimised one, lowest validated
   value first), then ``val_<minimise>``, then the controller's registry order, the
   replicate and the trial number: the same inputs in any row order give the same decision.

Replicates: each replicate's candidates also get the rule on their own (tie band only: one
replicate has no spread); the decision says which controller wins each and whether the
deployed one wins them all, and the spread (min, max) of its best ``val_<minimise>``.

Verdict: ``clear`` (the leader has no equivalent), ``equivalent`` (it has; the point chosen
by rule 5 is deployed), ``none`` (no deployable candidate: nothing is deployed, and the reason
names the limits the closest candidate fails and by how much). With one replicate the seed
spread is not measured, so a verdict holds for this run only: the reason and
:attr:`Decision.verdict_text` say so ("clear on this run, seed spread not measured").
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ..requirements import Requirements
from .reasons import none_reason, reason

#: The decision's verdicts.
VERDICTS = ("clear", "equivalent", "none")

Key = tuple[str, int, int]  # (controller, trial, replicate)


@dataclass(frozen=True)
class Violation:
    """A limit a candidate fails: ``value`` (validated statistic) above ``limit``."""

    name: str
    value: float
    limit: float

    @property
    def excess(self) -> float:
        """How far above the limit: relative to it (absolute when the limit is 0); inf for
        a NaN or infinite value."""
        if not math.isfinite(self.value):
            return math.inf
        return (self.value - self.limit) / self.limit if self.limit > 0 else self.value

    def text(self) -> str:
        if self.name == "diverged":
            return "diverged on a validation scenario"
        if not math.isfinite(self.value):
            return f"{self.name} {'infinite' if math.isinf(self.value) else 'not measured'}"
        by = f"+{100 * self.excess:.3g} %" if self.limit > 0 else f"+{self.value:.4g}"
        return f"{self.name} {self.value:.4g} > {self.limit:.4g} ({by})"


@dataclass(frozen=True)
class CandidateVerdict:
    """One candidate as the rule saw it."""

    controller: str
    trial: int
    replicate: int
    deployable: bool
    dominated_by: Key | None
    violations: tuple[Violation, ...]
    validated: dict[str, float]
    tuning: dict[str, float]
    layer: int = 1

    @property
    def key(self) -> Key:
        return (self.controller, self.trial, self.replicate)


@dataclass(frozen=True)
class ReplicateInfo:
    """Replicate agreement: the winning controller of each replicate's own decision (None when
    it has no deployable point), whether the deployed controller wins every replicate, and the
    spread (min, max) of the deployed controller's best ``val_<minimise>`` over replicates."""

    count: int
    replicates: tuple[int, ...]
    winners: tuple[str | None, ...]
    wins_every: bool
    spread: tuple[float, float] | None


@dataclass(frozen=True)
class Decision:
    """What to deploy and why. ``controller`` None: nothing is deployable (``verdict`` none).

    ``validated`` / ``tuning``: the chosen point's numbers (validated statistics and stored
    tuning-set aggregates) by metric name; ``equivalent``: the keys of the points found
    equivalent to the leader (rule 4), the chosen one excluded; ``decided_by``: what settled
    the choice among them (a metric name or ``order``).
    """

    controller: str | None
    trial: int | None
    replicate: int | None
    gains: dict[str, float] | None
    governor: dict[str, float] | None
    reason: str
    verdict: str
    requirements: dict[str, Any]
    statistic: str
    minimise: str
    validated: dict[str, float]
    tuning: dict[str, float]
    equivalent: tuple[Key, ...]
    replicates: ReplicateInfo
    candidates: tuple[CandidateVerdict, ...]
    decided_by: str = ""
    margins: dict[str, float | None] | None = None
    validation: dict[str, Any] = field(default_factory=dict)
    digest: str = ""

    def candidate(self, key: Key) -> CandidateVerdict | None:
        return next((c for c in self.candidates if c.key == key), None)

    @property
    def verdict_text(self) -> str:
        """The verdict with how far it holds: with one replicate the seed spread is not
        measured, so ``clear`` / ``equivalent`` hold on this run only."""
        if self.verdict == "none" or self.replicates.count > 1:
            return self.verdict
        return f"{self.verdict} on this run, {UNMEASURED}"


#: What a decision of one replicate says about the seed spread.
UNMEASURED = "seed spread not measured: tune with replicates >= 2"


def _num(row: Mapping[str, Any], col: str) -> float:
    v = row.get(col, math.nan)
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x


def _prefixed(row: Mapping[str, Any], prefix: str) -> dict[str, float]:
    out = {}
    for k in row:
        name = str(k)
        if name.startswith(prefix) and not name.endswith(("_scenario", "_median")):
            out[name.removeprefix(prefix)] = _num(row, name)
    return out


def _violations(row: Mapping[str, Any], limits: Mapping[str, float]) -> tuple[Violation, ...]:
    diverged = bool(row.get("diverged", False))
    if diverged:  # every limit fails; one entry says why
        return (Violation("diverged", math.inf, 0.0),)
    out = []
    for name, lim in limits.items():
        v = math.inf if diverged else _num(row, f"val_{name}")
        if not v <= lim:
            out.append(Violation(name, v, float(lim)))
    return tuple(out)


def _dominates(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.all(a <= b) and np.any(a < b))


def _order_key(order: Sequence[str]) -> Any:
    rank = {c: i for i, c in enumerate(order)}

    def key(c: CandidateVerdict) -> tuple[int, str, int, int]:
        return (rank.get(c.controller, len(rank)), c.controller, c.replicate, c.trial)

    return key


def _close(x: float, y: float, tol: float, spread: float, floor: float = 0.0) -> bool:
    if not (math.isfinite(x) and math.isfinite(y)):
        return False
    d = abs(x - y)
    return d <= tol * max(abs(x), abs(y)) or d <= spread or d <= floor


def _best_by_replicate(
    cands: Sequence[CandidateVerdict], minimise: str
) -> dict[str, dict[int, float]]:
    """controller → replicate → lowest deployable ``val_<minimise>``."""
    out: dict[str, dict[int, float]] = {}
    for c in cands:
        if not c.deployable:
            continue
        v = c.validated.get(minimise, math.nan)
        if not math.isfinite(v):
            continue
        d = out.setdefault(c.controller, {})
        d[c.replicate] = min(v, d.get(c.replicate, math.inf))
    return out


def _spread_width(best: Mapping[int, float]) -> float:
    return max(best.values()) - min(best.values()) if best else 0.0


def _free_objectives(objectives: Sequence[str], req: Requirements) -> list[str]:
    limits = req.limits or {}
    return [m for m in objectives if m not in limits and m != req.minimise]


@dataclass(frozen=True)
class _Pick:
    chosen: CandidateVerdict | None
    leader: CandidateVerdict | None
    equivalent: tuple[CandidateVerdict, ...]
    decided_by: str


def _pick(
    cands: Sequence[CandidateVerdict],
    objectives: Sequence[str],
    req: Requirements,
    order: Sequence[str],
    widths: Mapping[str, float],
) -> _Pick:
    """Rules 2–5 on candidates whose deployability and dominance are already set."""
    minimise = str(req.minimise)
    pool = [c for c in cands if c.deployable and c.dominated_by is None]
    pool = [c for c in pool if math.isfinite(c.validated.get(minimise, math.nan))]
    if not pool:
        return _Pick(None, None, (), "")
    okey = _order_key(order)
    leader = min(pool, key=lambda c: (c.validated[minimise], okey(c)))
    tol = float(req.tie_tolerance or 0.0)
    floor = float(req.resolution or 0.0)
    eq = [
        c
        for c in pool
        if c is not leader
        and _close(
            c.validated[minimise],
            leader.validated[minimise],
            tol,
            max(widths.get(c.controller, 0.0), widths.get(leader.controller, 0.0)),
            floor,
        )
    ]
    if not eq:
        return _Pick(leader, leader, (), minimise)
    free = _free_objectives(objectives, req)

    def lex(c: CandidateVerdict) -> tuple[Any, ...]:
        vals = [c.validated.get(m, math.nan) for m in (*free, minimise)]
        return (*(v if math.isfinite(v) else math.inf for v in vals), okey(c))

    group = [leader, *eq]
    ranked = sorted(group, key=lex)
    chosen, second = ranked[0], ranked[1]
    decided_by = "order"
    for m, a, b in zip((*free, minimise), lex(chosen), lex(second), strict=False):
        if a != b:
            decided_by = m
            break
    others = tuple(sorted((c for c in group if c is not chosen), key=okey))
    return _Pick(chosen, leader, others, decided_by)


def _verdicts(
    frame: pd.DataFrame, objectives: Sequence[str], req: Requirements, order: Sequence[str]
) -> list[CandidateVerdict]:
    limits = dict(req.limits or {})
    rows = [{str(k): v for k, v in r.items()} for r in frame.to_dict("records")]
    base = []
    for r in rows:
        viol = _violations(r, limits)
        base.append(
            CandidateVerdict(
                controller=str(r["controller"]),
                trial=int(r["trial"]),
                replicate=int(r.get("replicate", 0) or 0),
                deployable=not viol,
                dominated_by=None,
                violations=viol,
                validated=_prefixed(r, "val_"),
                tuning=_prefixed(r, "tuning_"),
                layer=int(r.get("layer", 1) or 1),
            )
        )
    base.sort(key=_order_key(order))
    ok = [c for c in base if c.deployable]
    F = np.array(
        [[_inf(c.validated.get(m, math.nan)) for m in objectives] for c in ok], dtype=float
    ).reshape(len(ok), len(objectives))
    out = []
    for c in base:
        by = None
        if c.deployable:
            i = ok.index(c)
            by = next((ok[j].key for j in range(len(ok)) if _dominates(F[j], F[i])), None)
        out.append(_replace_dom(c, by))
    return out


def _inf(v: float) -> float:
    return v if not math.isnan(v) else math.inf


def _replace_dom(c: CandidateVerdict, by: Key | None) -> CandidateVerdict:
    from dataclasses import replace

    return replace(c, dominated_by=by)


def choose(
    frame: pd.DataFrame,
    objectives: Sequence[str],
    requirements: Requirements,
    order: Sequence[str],
    gains: Mapping[Key, dict[str, float]] | None = None,
    governors: Mapping[Key, dict[str, float]] | None = None,
) -> Decision:
    """Apply the rule of the module docstring to the validated candidates ``frame``.

    ``objectives``: the study's, in order; ``requirements``: effective (every default filled,
    :meth:`ehstune.study.Study.effective_requirements`); ``order``: controller order of the
    final tie-break (the registry's); ``gains`` / ``governors``: per candidate key, copied
    into the decision for the chosen one.
    """
    req = requirements
    minimise = str(req.minimise)
    cands = _verdicts(frame, objectives, req, order)
    best = _best_by_replicate(cands, minimise)
    widths = {c: _spread_width(b) for c, b in best.items()}
    p = _pick(cands, objectives, req, order, widths)
    reps = tuple(sorted({c.replicate for c in cands})) or (0,)
    winners = []
    for r in reps:
        sub = [c for c in cands if c.replicate == r]
        sub = _verdicts(_frame_of(frame, r), objectives, req, order) if len(reps) > 1 else sub
        pr = _pick(sub, objectives, req, order, {}) if len(reps) > 1 else p
        winners.append(pr.chosen.controller if pr.chosen is not None else None)
    chosen = p.chosen
    spread = None
    if chosen is not None and best.get(chosen.controller):
        b = best[chosen.controller]
        spread = (min(b.values()), max(b.values()))
    rinfo = ReplicateInfo(
        count=len(reps),
        replicates=reps,
        winners=tuple(winners),
        wins_every=chosen is not None and all(w == chosen.controller for w in winners),
        spread=spread,
    )
    common: dict[str, Any] = dict(
        requirements=req.model_dump(mode="json"),
        statistic=req.statistic,
        minimise=minimise,
        replicates=rinfo,
        candidates=tuple(cands),
    )
    if chosen is None:
        return Decision(None, None, None, None, None, none_reason(cands), "none",
                        validated={}, tuning={}, equivalent=(), **common)  # fmt: skip
    n_ok = sum(c.deployable for c in cands)
    n_dom = sum(c.deployable and c.dominated_by is not None for c in cands)
    counts = (n_ok, n_dom, len(cands))
    why = reason(chosen, p.leader, p.equivalent, p.decided_by, req, counts, widths, len(reps))
    return Decision(
        controller=chosen.controller,
        trial=chosen.trial,
        replicate=chosen.replicate,
        gains=dict((gains or {}).get(chosen.key, {})) or None,
        governor=(governors or {}).get(chosen.key),
        reason=why,
        verdict="equivalent" if p.equivalent else "clear",
        validated=dict(chosen.validated),
        tuning=dict(chosen.tuning),
        equivalent=tuple(c.key for c in p.equivalent),
        decided_by=p.decided_by,
        **common,
    )


def _frame_of(frame: pd.DataFrame, replicate: int) -> pd.DataFrame:
    rep = frame["replicate"] if "replicate" in frame else pd.Series(0, index=frame.index)
    return frame[rep.fillna(0).astype(int) == replicate]
