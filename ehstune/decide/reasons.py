"""The sentences of a decision (:mod:`ehstune.decide.choose`): why a point is deployed, or
why nothing is."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

from ..requirements import Requirements

if TYPE_CHECKING:
    from .choose import CandidateVerdict, Key


def name(k: CandidateVerdict | Key, replicates: int = 1) -> str:
    """``pidf trial 7``, with ``(replicate r)`` when r > 0 or the study has several."""
    c, t, r = k if isinstance(k, tuple) else k.key
    return f"{c} trial {t}" + (f" (replicate {r})" if r or replicates > 1 else "")


def none_reason(cands: Sequence[CandidateVerdict]) -> str:
    if not cands:
        return "no candidate: no controller has a feasible completed trial, nothing to deploy"
    closest = min(cands, key=lambda c: (sum(min(v.excess, 1e300) for v in c.violations), c.key))
    why = "; ".join(v.text() for v in closest.violations)
    return (
        f"no deployable candidate: none of the {len(cands)} candidates meets every limit on "
        f"the validated numbers; the closest, {name(closest)}, fails {why}"
    )


def or_list(items: Sequence[str]) -> str:
    """``a``, ``a or b``, ``a, b or c``."""
    return ", ".join(items[:-1]) + (" or " if len(items) > 1 else "") + items[-1]


def _bands(req: Requirements, spread: str | None) -> str:
    """The equivalence bands of rule 4, as the reason names them (``spread``: the replicate
    spread's text, None with one replicate)."""
    out = [f"the tie band ({100 * float(req.tie_tolerance or 0):.3g} %)"]
    if float(req.resolution or 0) > 0:
        out.append(f"the resolution ({float(req.resolution or 0):.3g})")
    if spread is not None:
        out.append(f"the replicate spread ({spread})")
    return or_list(out)


def reason(
    chosen: CandidateVerdict | None, leader: CandidateVerdict | None,
    equivalent: Sequence[CandidateVerdict], decided_by: str, req: Requirements,
    counts: tuple[int, int, int], widths: Mapping[str, float], replicates: int,
) -> str:  # fmt: skip
    """Why ``chosen`` is deployed: ``counts`` (deployable, of them dominated, candidates),
    ``leader`` (lowest validated ``minimise``), ``equivalent`` (the group of rule 4 but the
    chosen one), ``widths`` (controller → replicate spread), ``replicates`` (how many)."""
    assert chosen is not None and leader is not None
    n_ok, n_dom, n = counts
    m = str(req.minimise)
    head = (
        f"{n_ok} of {n} candidates meet every limit on the validated numbers, {n_dom} of them "
        f"dominated by another deployable point and left out"
    )
    lv = leader.validated[m]
    rn = replicates
    # the points equivalent to the leader (equivalent: the group but the chosen one)
    others = [c for c in (chosen, *equivalent) if c is not leader]
    if rn <= 1:
        spread = None
    elif others:  # the widest spread of the controllers involved: the band that applied
        w = max(widths.get(c.controller, 0.0) for c in (leader, *others))
        spread = f"up to {w:.3g}"
    else:  # each pair's band is the larger of the two controllers' spreads
        w = widths.get(leader.controller, 0.0)
        spread = f"{leader.controller}'s {w:.3g}, or the other controller's when larger"
    bands = _bands(req, spread)
    tail = (
        ""
        if replicates > 1
        else f"; {'clear' if not equivalent else 'equivalent'} on this run only: with one "
        "replicate the seed spread is not measured (tune with replicates >= 2 to measure it)"
    )
    if not equivalent:
        return (
            f"{head}; {name(chosen, rn)} has the lowest validated {m} ({lv:.4g}), and no "
            f"other point is within {bands} of it{tail}"
        )
    eq = ", ".join(name(c, rn) for c in others)
    by = (
        f"the lowest validated {decided_by} among them"
        if decided_by != "order"
        else "the controller order, replicate and trial (every objective equal)"
    )
    return (
        f"{head}; {name(leader, rn)} has the lowest validated {m} ({lv:.4g}), but "
        f"{eq} {'is' if len(others) == 1 else 'are'} within {bands} of it, so they are "
        f"equivalent; {name(chosen, rn)} is deployed by {by}{tail}"
    )
