"""C99 code of an exported controller: the SPEC §3 law in CasADi, generated to C, plus a wrapper.

The law (for the sliding-mode laws: surfaces, f̂, ĝ with its branch and floor, u_cmd, the
state update) is the controller spec's ``casadi_law``; :func:`law_function` adds the clipping
to u_max and CasADi's ``CodeGenerator`` turns it into C (``ehs_law.c``/``.h``). Each CasADi
law mirrors the spec's numba law operation by operation, in the same order, so that IEEE
double arithmetic gives the same bits up to CasADi's own simplifications.

What CasADi cannot express is a hand-written template (``templates/ehs_controller.*.in``): C
types (the gains struct and the controller struct that owns the integrator state ``v``), the
init/reset/step API with scalar arguments, argument validation in ``init`` and the pointer
marshalling into the generated function, and one fault policy (a non-finite u_cmd gives
0 V, rather than the full-scale command fmin/fmax would make of it, and the controller state
is not advanced). No law arithmetic lives in
the template. For a study with ``speed = "difference"`` the wrapper also carries the
simulator's speed estimator (``templates/ehs_speed.*.in``: ``ehs_speed_init``/``_step``, α as
a literal), which the rig firmware needs to feed the law the ω it was tuned on; it is
measurement processing, not law, and other studies' wrappers do not have it.

CasADi's ``sign`` returns ±0 for ±0 where the simulator's ``sgn`` returns +0; a gain times
either is a zero, which changes no sum that is not itself zero. Which gains and options a
controller has, its state and its joint validity conditions (checked by ``init``) all come
from its spec.
"""

from __future__ import annotations

import math
import re
import tempfile
from importlib import resources
from pathlib import Path
from string import Template
from typing import TYPE_CHECKING

import casadi as ca

from ..controllers import ControllerSpec, get
from ..controllers.base import MEASUREMENTS, REFERENCE
from ..controllers.outer import clip_casadi
from ..fileio import atomic_write_text
from ..sim.governor import NGS, UNLIMITED, gov_init, preview
from ..sim.sensors import speed_filter_alpha

if TYPE_CHECKING:
    from .gainsfile import GainsFile

#: Nominal plant parameters the law uses (SPEC §1 names).
LAW_PLANT: tuple[str, ...] = ("A", "I", "B", "V01", "V02", "Ps", "Pr", "kt", "beta")
#: Plant parameters that may be zero (the init check is ``>= 0`` for them).
_MAY_BE_ZERO = frozenset({"B", "Pr"})

#: Generated (CasADi) and hand-written (template) files of an export directory.
LAW_FILES: tuple[str, ...] = ("ehs_law.c", "ehs_law.h")
WRAPPER_FILES: tuple[str, ...] = ("ehs_controller.c", "ehs_controller.h")
C_FILES: tuple[str, ...] = (*LAW_FILES, *WRAPPER_FILES)

#: gcc flags every file must compile cleanly with; CasADi's generated functions keep unused
#: parameters (iw, w, mem) in their signature, so ehs_law.c alone adds GENERATED_EXTRA_FLAGS.
STRICT_FLAGS: tuple[str, ...] = ("-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-O2")
GENERATED_EXTRA_FLAGS: tuple[str, ...] = ("-Wno-unused-parameter",)

_PLANT_UNITS = {
    "sample_time": "s",
    "u_max": "V",
    "A": "m^3/rad",
    "I": "kg*m^2",
    "B": "N*m*s/rad",
    "V01": "m^3",
    "V02": "m^3",
    "Ps": "Pa",
    "Pr": "Pa",
    "kt": "m^3/s/V/sqrt(Pa)",
    "beta": "Pa",
}


def units(controller: str) -> dict[str, str]:
    """Unit of every gain, derived gain, state and plant field of ``controller``'s export."""
    spec = get(controller)
    out = dict(spec.units)
    for d in spec.derived:
        out[d.name] = f"{d.unit} (derived: {d.formula})"
    return {**out, **_PLANT_UNITS}


def gains_fields(controller: str) -> tuple[str, ...]:
    """Fields of the C ``ehs_gains`` struct, in order (all ``double``)."""
    return (*get(controller).gain_names, "sample_time", "u_max", *LAW_PLANT)


def state_names(controller: str) -> tuple[str, ...]:
    """The controller state carried by ``ehs_controller`` (its spec's ``state``)."""
    return get(controller).state_names


def law_inputs(controller: str) -> tuple[str, ...]:
    """Scalar inputs of the generated function: measurements, reference, state, gains struct."""
    return (*MEASUREMENTS, *REFERENCE, *state_names(controller), *gains_fields(controller))


def law_outputs(controller: str) -> tuple[str, ...]:
    """Scalar outputs: applied command u [V], u_cmd [V], the two diagnostics (s1, s2) and the
    state after the step (``<name>_next``)."""
    return ("u", "u_cmd", "s1", "s2", *(f"{z}_next" for z in state_names(controller)))


def _options(spec: ControllerSpec, options: dict[str, str] | None) -> dict[str, str]:
    opts = {**spec.default_options(), **(options or {})}
    for o in spec.options:
        if opts[o.name] not in o.choices:
            raise ValueError(f"{o.name} must be one of {o.choices}, got {opts[o.name]!r}")
    return opts


def law_function(controller: str, options: dict[str, str] | None = None) -> ca.Function:
    """The law of ``controller`` (its spec's ``casadi_law``) as a CasADi SX function ``ehs_law``.

    Inputs and outputs are scalars named by :func:`law_inputs` and :func:`law_outputs`. The
    expression order is that of the spec's numba law (see the module docstring).
    """
    spec = get(controller)
    opts = _options(spec, options)
    names_in = list(law_inputs(controller))
    x = {n: ca.SX.sym(n) for n in names_in}
    u_cmd, s1, s2, z_next = spec.casadi_law(x, opts)
    u = clip_casadi(x, u_cmd)  # SPEC §3.5
    outs = [u, u_cmd, s1, s2, *z_next]
    return ca.Function(
        "ehs_law", [x[n] for n in names_in], outs, names_in, list(law_outputs(controller))
    )


def c_literal(x: float) -> str:
    """A C double literal that parses back to exactly ``x`` (shortest round-trip repr)."""
    if not math.isfinite(x):
        raise ValueError(f"cannot write a non-finite C literal ({x!r})")
    r = repr(float(x))
    return r if any(ch in r for ch in ".en") else r + ".0"


def comment_block(gf: GainsFile) -> list[str]:
    """Gains, law constants, objectives, margins and provenance as C comment lines."""
    pv = gf.provenance
    lines = [
        f"Exported {c_identifier(gf.controller)} controller (SPEC §3), options: "
        + (", ".join(f"{k} = {v}" for k, v in gf.options.items()) or "none")
        + ".",
        f"Generated by ehstune {pv.ehstune_version} from gains.json, sha256 {gf.sha256}.",
        "Do not edit: re-export instead (`ehstune export`), then `ehstune verify`.",
        "",
        "Provenance:",
        f"  study            {pv.study or 'none'}",
        f"  controller study {pv.controller_study or 'none'}",
        f"  trial            {'none' if pv.trial is None else pv.trial}",
        f"  seed             {pv.seed}",
        f"  scenario set     sha256 {pv.scenario_digest}",
        f"  git commit       {pv.git_commit or 'unknown'}",
        f"  exported         {pv.created_utc}",
        "",
        "Gains and law constants (SI):",
    ]
    values = {**gf.gains, "sample_time": gf.sample_time, "u_max": gf.plant.u_max}
    values.update({k: getattr(gf.plant, k) for k in LAW_PLANT})
    unit = units(gf.controller)
    for k, v in values.items():
        lines.append(f"  {k:<12} = {c_literal(v):<24} {unit.get(k, '')}")
    agg = gf.evaluation.aggregate
    only = ", the trackable ones only" if gf.evaluation.untrackable else ""
    lines += ["", f"Objectives at export ({agg} over {gf.evaluation.n_scenarios} scenarios{only}):"]
    for k, val in gf.objectives.values.items():
        lines.append(f"  {k:<15} = {'diverged' if val is None else f'{val:.6g}'}")
    lines += ["", "Stability margins at export (positive = condition holds):"]
    if not gf.stability.margins:
        lines.append(f"  not computed: {gf.stability.note}")
    else:
        for k, m in gf.stability.margins.items():
            shown = "n/a" if m.margin is None else f"{m.margin:.6g}"
            lines.append(f"  {k:<15} = {shown} ({'ok' if m.ok else 'NOT satisfied'})")
    return lines


#: C99 keywords: never usable as a struct field or macro value identifier.
C_KEYWORDS: frozenset[str] = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if "
    "inline int long register restrict return short signed sizeof static struct switch typedef "
    "union unsigned void volatile while _Bool _Complex _Imaginary".split()
)
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,62}")


def c_identifier(name: str) -> str:
    """``name`` if it is a plain C identifier (ASCII, not a keyword, ≤ 63 chars), else ValueError.

    Every name the generated code uses as a token (struct fields, the controller kind) passes
    through here: no other user string reaches the C code outside an escaped comment.
    """
    if not isinstance(name, str) or not _IDENT.fullmatch(name) or name in C_KEYWORDS:
        raise ValueError(f"{name!r} is not a valid C identifier")
    return name


def c_comment_text(text: str) -> str:
    """``text`` as printable ASCII that cannot end, nest or splice a C comment.

    Every character outside printable ASCII (0x20-0x7e: control characters, DEL, newlines,
    non-ASCII) and every backslash becomes ``<U+XXXX>``; a ``?`` after a ``?`` (the start of
    a trigraph such as ``??/``, a backslash in C99) becomes ``<U+003F>``; the ``/`` of ``*/``
    and the ``*`` of ``/*`` become ``<U+002F>`` and ``<U+002A>``. The result holds no ``*/``,
    ``/*``, ``??``, backslash or line break, so nothing in it can leave the comment.
    """
    out: list[str] = []
    prev = ""
    for ch in text:
        code = ord(ch)
        bad = (
            not 0x20 <= code <= 0x7E
            or ch == "\\"
            or (ch == "?" and prev == "?")
            or (ch == "/" and prev == "*")
            or (ch == "*" and prev == "/")
        )
        piece = f"<U+{code:04X}>" if bad else ch
        out.append(piece)
        prev = piece[-1]
    return "".join(out)


def _c_comment(lines: list[str]) -> str:
    """A C block comment of ``lines``, each escaped by :func:`c_comment_text`."""
    body = "\n".join((" * " + c_comment_text(ln)).rstrip() for ln in lines)
    return "/*\n" + body + "\n */\n"


def _hex64(digest: str) -> str:
    if not re.fullmatch(r"[0-9a-f]{64}", digest):
        raise ValueError(f"not a SHA-256 hex digest: {digest!r}")
    return digest


def _template(name: str) -> Template:
    return Template(
        resources.files("ehstune.deploy").joinpath("templates", name).read_text("utf-8")
    )


def speed_alpha(gf: GainsFile) -> float | None:
    """α of the speed-by-difference filter the simulator used for ``gf`` (SPEC §10), or None
    when the study's speed is not by difference."""
    sens = gf.evaluation.sensor_model()
    if sens.speed != "difference":
        return None
    return float(speed_filter_alpha(sens.speed_filter_hz, gf.evaluation.simulation.sample_time))


def _speed_sources(gf: GainsFile) -> dict[str, str]:
    """The speed estimator of the wrapper (only for ``speed = "difference"``, else empty, which
    leaves the wrapper of other studies as it was)."""
    alpha = speed_alpha(gf)
    if alpha is None:
        return {"speed_decl": "", "speed_impl": ""}
    sens = gf.evaluation.sensor_model()
    vals = {"speed_filter_hz": c_literal(sens.speed_filter_hz), "speed_alpha": c_literal(alpha)}
    return {
        "speed_decl": _template("ehs_speed.h.in").substitute(vals),
        "speed_impl": _template("ehs_speed.c.in").substitute(vals),
    }


def _wrapper_sources(gf: GainsFile, law: ca.Function) -> dict[str, str]:
    ctl = c_identifier(gf.controller)
    spec = get(ctl)
    unit = units(ctl)
    fields = tuple(c_identifier(f) for f in gains_fields(ctl))
    state = tuple(c_identifier(z) for z in state_names(ctl))
    values = {**gf.gains, "sample_time": gf.sample_time, "u_max": gf.plant.u_max}
    values.update({k: getattr(gf.plant, k) for k in LAW_PLANT})
    struct = "\n".join(
        f"    double {f + ';':<12} /* {c_comment_text(unit.get(f, ''))} */" for f in fields
    )
    init = ", \\\n".join(f"    .{f} = {c_literal(values[f])}" for f in fields)
    low = {g.name: (g.low, g.inclusive) for g in spec.gains}
    low.update({f: (0.0, f in _MAY_BE_ZERO) for f in fields if f not in low})
    checks = [
        f"    if (!(isfinite(g->{f}) && g->{f} {'>=' if low[f][1] else '>'} "
        f"{c_literal(low[f][0])})) return -{i + 1};"
        for i, f in enumerate(fields)
    ]
    conds = ["g->Pr < g->Ps", *(spec.c_conditions(gf.options) if spec.c_conditions else ())]
    checks += [f"    if (!({c})) return -{len(fields) + 1 + k};" for k, c in enumerate(conds)]
    state_fields = "".join(
        f"\n    double {z + ';':<12} /* controller state [{unit[z]}] */" for z in state
    )
    args = [f"    arg[{i}] = &{n};" for i, n in enumerate(MEASUREMENTS + REFERENCE)]
    args += [f"    arg[{len(args) + i}] = &ctl->{z};" for i, z in enumerate(state)]
    j = len(args)
    args += [f"    arg[{j + i}] = &g->{f};" for i, f in enumerate(fields)]
    outs = {"u": "&u", "u_cmd": "&ctl->u_cmd", "s1": "&ctl->s1", "s2": "&ctl->s2"}
    outs.update({f"{z}_next": f"&{z}_next" for z in state})
    res = [f"    res[{i}] = {outs[n]};" for i, n in enumerate(law_outputs(ctl))]
    defines = "".join(
        f'#define EHS_OPTION_{c_identifier(k).upper()} "{c_identifier(v)}"\n'
        for k, v in gf.options.items()
    )
    subs = {
        **_speed_sources(gf),
        "comment": _c_comment(comment_block(gf)),
        "controller": ctl,
        "option_defines": defines,
        "sha256": _hex64(gf.sha256),
        "n_state": str(len(state)),
        "gains_struct": struct,
        "gains_init": init,
        "state_fields": state_fields,
        "checks": "\n".join(checks),
        "reset_state": "".join(f"    ctl->{z} = 0.0;\n" for z in state),
        "n_arg": str(law.sz_arg()),
        "n_res": str(law.sz_res()),
        "n_iw": str(max(1, law.sz_iw())),
        "n_w": str(max(1, law.sz_w())),
        "args": "\n".join(args),
        "res": "\n".join(res),
        "v_next_decl": "".join(f"    double {z}_next = 0.0;\n" for z in state),
        "v_store": "".join(f"    ctl->{z} = {z}_next;\n" for z in state),
        **_governor_subs(gf),
    }
    return {
        "ehs_controller.h": _template("ehs_controller.h.in").substitute(subs),
        "ehs_controller.c": _template("ehs_controller.c.in").substitute(subs),
    }


_GOV_C = """
/*
 * Reference governor (ehstune.sim.governor, kind "rate"; see docs/model.md): the law gets the
 * shaped reference theta_r instead of theta_d. The same operations in the same order as
 * gov_step, on the state ctl->gov (half-cycle index, r+, r-, phase, peak speed, peak error,
 * sum and count of sigma * clip(u_cmd) on the ramp, which estimate is a copied guess) at
 * t_k = k * sample_time. The preview is the exported reference's over the evaluation horizon
 * (after its last half-cycle the reference passes through).
 */
#define EHS_GOV_N_EVENTS ${n_events}
static const double ehs_gov_p[8] = {${params}};
static const double ehs_gov_events[EHS_GOV_N_EVENTS][4] = {
${events}
};

static double ehs_gov_learn(double r, double wc, double wpk, double emax, double usum,
                            double un, int *spare)
{
    const double *gp = ehs_gov_p;
    double r_eff = fmin(r, fabs(wc));
    double f, r_new;
    *spare = 0;
    if (emax > gp[3] && wpk < r_eff)
        return fmin(fmax(r_eff + gp[1] * (gp[4] * wpk - r_eff), 0.0), ${unlimited});
    if (r >= fabs(wc)) return r;
    f = 1.0 + gp[2];
    if (un > 0.0) f = usum > 0.0 ? fmax(f, gp[6] * un / usum) : ${unlimited};
    r_new = fmin(r_eff * f, ${unlimited});
    *spare = r_new >= fabs(wc) && f > 1.0 + gp[2];
    return r_new;
}

static void ehs_gov_step(ehs_controller *ctl, double t, double th, double om, double uc,
                         double *r)
{
    const double *gp = ehs_gov_p;
    int i = (int)ctl->gov[0];
    int spare, was_guess;
    double rp = ctl->gov[1], rn = ctl->gov[2], phase = ctl->gov[3];
    double wpk = ctl->gov[4], emax = ctl->gov[5], usum = ctl->gov[6], un = ctl->gov[7];
    double guess = ctl->gov[8];
    double t_c, th_c, wc, sg, rr, ramp, d, r_old, r_oth, r_new;
    while (i + 1 < EHS_GOV_N_EVENTS && t >= ehs_gov_events[i + 1][0]) {
        wc = ehs_gov_events[i][3];
        if (wc != 0.0) {
            sg = wc > 0.0 ? 1.0 : -1.0;
            r_old = wc > 0.0 ? rp : rn;
            r_oth = wc > 0.0 ? rn : rp;
            r_new = ehs_gov_learn(r_old, wc, wpk, emax, usum, un, &spare);
            was_guess = guess == sg;
            if (was_guess) guess = 0.0;
            if (spare) {
                r_new = ${unlimited};
                if (!was_guess) {
                    r_oth = ${unlimited};
                    guess = 0.0;
                }
            } else if (r_new < fabs(wc) && fabs(wc) <= r_old && r_oth >= ${unlimited}) {
                r_oth = r_new;
                guess = -sg;
            }
            if (wc > 0.0) {
                rp = r_new;
                rn = r_oth;
            } else {
                rn = r_new;
                rp = r_oth;
            }
        }
        i += 1;
        phase = 0.0;
        wpk = -${unlimited};
        emax = 0.0;
        usum = 0.0;
        un = 0.0;
    }
    t_c = ehs_gov_events[i][1];
    th_c = ehs_gov_events[i][2];
    wc = ehs_gov_events[i][3];
    sg = wc >= 0.0 ? 1.0 : -1.0;
    rr = fmax(wc >= 0.0 ? rp : rn, gp[5] * fabs(wc));
    ramp = th_c + sg * rr * (t - t_c);
    d = sg * (ramp - r[0]);
    if (rr < fabs(wc)) {
        if (phase == 0.0 && (d < 0.0 || t_c <= ehs_gov_events[i][0])) phase = 1.0;
        if (phase == 1.0 && ((t < t_c && d > 0.0) || (t >= t_c && t_c <= ehs_gov_events[i][0])))
            phase = 2.0;
        else if (phase == 2.0 && t > t_c && d > 0.0) phase = 3.0;
        else if (phase == 1.0 && t >= t_c) phase = 3.0;
    }
    if (phase == 2.0) {
        r[0] = ramp;
        r[1] = sg * rr;
        r[2] = 0.0;
        r[3] = 0.0;
        usum += sg * fmin(fmax(uc, -gp[7]), gp[7]);
        un += 1.0;
    }
    wpk = fmax(wpk, sg * om);
    emax = fmax(emax, fabs(th - r[0]));
    ctl->gov[0] = (double)i;
    ctl->gov[1] = rp;
    ctl->gov[2] = rn;
    ctl->gov[3] = phase;
    ctl->gov[4] = wpk;
    ctl->gov[5] = emax;
    ctl->gov[6] = usum;
    ctl->gov[7] = un;
    ctl->gov[8] = guess;
}
"""

_GOV_CALL = """    {
        double ref[4];
        ref[0] = theta_d;
        ref[1] = theta_d1;
        ref[2] = theta_d2;
        ref[3] = theta_d3;
        ehs_gov_step(ctl, (double)ctl->gov_k * g->sample_time, theta, omega, ctl->u_cmd, ref);
        ctl->gov_k += 1;
        theta_d = ref[0];
        theta_d1 = ref[1];
        theta_d2 = ref[2];
        theta_d3 = ref[3];
    }
"""


def _governor_subs(gf: GainsFile) -> dict[str, str]:
    """The template pieces of the reference governor (all empty when it is off)."""
    gov = gf.governor_on()
    if gov is None:
        return dict.fromkeys(
            ("governor_code", "governor_reset", "governor_call", "governor_fields"), ""
        )
    gp = gov.row(gf.plant)
    ev = preview(gf.evaluation.reference, gf.evaluation.simulation.duration)
    events = ",\n".join("    {" + ", ".join(c_literal(float(x)) for x in row) + "}" for row in ev)
    code = Template(_GOV_C).substitute(
        n_events=str(ev.shape[0]),
        params=", ".join(c_literal(x) for x in gp),
        events=events,
        unlimited=c_literal(UNLIMITED),
    )
    init = gov_init(tuple(gp))
    reset = "".join(f"    ctl->gov[{j}] = {c_literal(v)};\n" for j, v in enumerate(init))
    return {
        "governor_code": code,
        "governor_reset": reset + "    ctl->gov_k = 0;\n",
        "governor_call": _GOV_CALL,
        "governor_fields": f"\n    double gov[{NGS}]; "
        "     /* reference governor state (sim.governor) */"
        "\n    unsigned long gov_k; /* samples since the reset */",
    }


def generate_sources(gf: GainsFile) -> dict[str, str]:
    """The four C files of an export (name → text) for the gains file ``gf``; deterministic."""
    law = law_function(gf.controller, gf.options)
    head = _c_comment(comment_block(gf))
    with tempfile.TemporaryDirectory(prefix="ehstune-cg-") as tmp:
        cg = ca.CodeGenerator("ehs_law.c", {"with_header": True})
        cg.add(law)
        cg.generate(str(Path(tmp)) + "/")
        out = {n: head + (Path(tmp) / n).read_text("utf-8") for n in LAW_FILES}
    out.update(_wrapper_sources(gf, law))
    return out


def write_sources(gf: GainsFile, out_dir: str | Path) -> list[Path]:
    """Write :func:`generate_sources` into ``out_dir`` (atomically); returns the paths."""
    return [atomic_write_text(Path(out_dir) / n, t) for n, t in generate_sources(gf).items()]
