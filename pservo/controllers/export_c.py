"""Export a controller as dependency-free C99: a header and a source file.

The C code runs the same arithmetic as :class:`SumOfPowersController`, in the
same order (first-order sections y = x + r v, v <- v + c (x - v); trapezoidal
accumulator; short-memory Grunwald-Letnikov ring buffer; clamping
anti-windup; output saturation), in ``double`` or ``float``. Compiled with
contraction off (``-ffp-contract=off``, the C99 default under ``-std=c99``)
it reproduces the Python controller to rounding (tests/test_export_c.py:
<= 1e-9 relative in double, <= 1e-4 in float).

Interface (``NAME`` is the prefix, default ``pservo_ctrl``)::

    typedef double NAME_real;                  /* or float */
    void NAME_init(NAME_state *s);             /* zero states */
    void NAME_reset(NAME_state *s);            /* zero states */
    void NAME_reset_bumpless(NAME_state *s, NAME_real measurement, NAME_real output);
    NAME_real NAME_step(NAME_state *s, NAME_real reference, NAME_real measurement);

``NAME_reset_bumpless`` is the Python ``reset(measurement, output)``: the
first step's command equals ``output`` (clamped), the states preloaded as in
:meth:`SumOfPowersController._bumpless`.
"""

from __future__ import annotations

import re
from pathlib import Path

from pservo.controllers.sumofpowers import SumOfPowersController
from pservo.errors import BadInput

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _lit(x: float, precision: str) -> str:
    text = repr(float(x))
    if text in ("inf", "-inf", "nan"):
        raise BadInput(f"cannot export a non-finite coefficient {text}")
    if "e" not in text and "." not in text:
        text += ".0"
    return text + ("f" if precision == "float" else "")


def _array(values, precision: str) -> str:
    if not values:
        return "{0}"
    items = [_lit(v, precision) for v in values]
    lines = []
    for i in range(0, len(items), 4):
        lines.append("    " + ", ".join(items[i : i + 4]))
    return "{\n" + ",\n".join(lines) + "\n}"


def _realisation_line(controller) -> str:
    """Which coefficients these are: the realisation's hash (docs/controllers.md) and where they came from."""
    real = getattr(controller, "realisation", None)
    if real is not None:
        return f"{real.hash} ({real.source}, design algorithm {real.version})"
    from pservo.controllers.realisation import DESIGN_VERSION, design_hash

    return f"{design_hash(controller.params)} (designed, design algorithm {DESIGN_VERSION})"


def generate_c(controller: SumOfPowersController, name: str = "pservo_ctrl", precision: str = "double") -> tuple[str, str]:
    """(header text, source text) of the controller as C99."""
    if precision not in ("double", "float"):
        raise BadInput(f"precision must be 'double' or 'float', got {precision!r}")
    if not _NAME.match(name):
        raise BadInput(f"C name prefix {name!r} is not a C identifier")
    ops = controller.operators
    for op in ops:
        if op.design.kind == "gl" and op.design.full_memory:
            raise BadInput("a full-memory Grunwald-Letnikov controller grows without bound: it cannot be exported (set memory > 0)")
    n_int = len(controller._int_terms)
    real = f"{name}_real"
    guard = name.upper() + "_H"
    state_fields = []
    for idx, op in enumerate(ops):
        d = op.design
        if d.kind == "gl":
            state_fields.append(f"    {real} h{idx}[{max(1, len(d.gl_weights) - 1)}]; /* GL inputs, ring buffer */")
            state_fields.append(f"    int head{idx}, count{idx};")
        else:
            n = max(1, len(d.r))
            state_fields.append(f"    {real} v{idx}[{n}], vn{idx}[{n}]; /* section states */")
            state_fields.append(f"    {real} acc{idx}, accn{idx}, xp{idx}, xpn{idx}; /* accumulator */")
    header = f"""/* {name}: real-time controller exported by pservo (C99, no dependencies).
 * C(s) ideal: {controller.ideal_tf()}
 * realisation: {_realisation_line(controller)}
 * ts = {controller.ts!r} s, output limits [{controller.u_min!r}, {controller.u_max!r}] V relative to the valve centre.
 * Anti-windup: clamping (the integral terms hold while the command is saturated
 * and the error drives it further). Derivative on the {controller.params.derivative_on}.
 */
#ifndef {guard}
#define {guard}

typedef {precision} {real};

#define {name.upper()}_TS {_lit(controller.ts, "double")}

typedef struct {{
{chr(10).join(state_fields) if state_fields else "    int unused;"}
    {real} i_out; /* held integral output (anti-windup) */
    int pending; /* bumpless start waiting for the first step */
    {real} pending_output;
}} {name}_state;

void {name}_init({name}_state *s);
void {name}_reset({name}_state *s);
/* The first step's command equals output (clamped to the limits): no bump. */
void {name}_reset_bumpless({name}_state *s, {real} measurement, {real} output);
{real} {name}_step({name}_state *s, {real} reference, {real} measurement);

#endif
"""
    lit = lambda x: _lit(x, precision)  # noqa: E731
    coef = []
    reset = []
    steps = []
    for idx, op in enumerate(ops):
        d = op.design
        if d.kind == "gl":
            w = d.gl_weights
            coef.append(f"static const {real} W{idx}[{len(w)}] = {_array(w, precision)};")
            coef.append(f"static const {real} S{idx}[{len(w)}] = {_array(op.wsum, precision)}; /* prefix sums of W */")
            reset.append(f"    for (i = 0; i < {max(1, len(w) - 1)}; ++i) s->h{idx}[i] = 0;\n    s->head{idx} = 0; s->count{idx} = 0;")
            steps.append(
                f"""static {real} op{idx}_step({name}_state *s, {real} x)
{{
    {real} acc = 0;
    int j, pos = s->head{idx};
    for (j = 1; j <= s->count{idx}; ++j) {{ /* most recent input first */
        pos = (pos == 0) ? {len(w) - 2} : pos - 1;
        acc = acc + W{idx}[j] * (s->h{idx}[pos] - x);
    }}
    return {lit(op.k)} * (x * S{idx}[s->count{idx}] + acc);
}}
static void op{idx}_commit({name}_state *s, {real} x)
{{
    s->h{idx}[s->head{idx}] = x;
    s->head{idx} = (s->head{idx} + 1) % {max(1, len(w) - 1)};
    if (s->count{idx} < {len(w) - 1}) s->count{idx} += 1;
}}"""
            )
        else:
            n = len(d.r)
            coef.append(f"static const {real} R{idx}[{max(1, n)}] = {_array(d.r, precision)};")
            coef.append(f"static const {real} C{idx}[{max(1, n)}] = {_array(d.c, precision)};")
            reset.append(
                f"    for (i = 0; i < {max(1, n)}; ++i) {{ s->v{idx}[i] = 0; s->vn{idx}[i] = 0; }}\n"
                f"    s->acc{idx} = 0; s->accn{idx} = 0; s->xp{idx} = 0; s->xpn{idx} = 0;"
            )
            integ = ""
            if d.integrator:
                integ = (
                    f"    s->accn{idx} = s->acc{idx} + {lit(d.ts * 0.5)} * (x + s->xp{idx});\n"
                    f"    s->xpn{idx} = x;\n    x = s->accn{idx};\n"
                )
            steps.append(
                f"""static {real} op{idx}_step({name}_state *s, {real} x)
{{
    int i;
    for (i = 0; i < {n}; ++i) {{
        {real} vi = s->v{idx}[i];
        {real} y = x + R{idx}[i] * vi;
        s->vn{idx}[i] = vi + C{idx}[i] * (x - vi);
        x = y;
    }}
{integ}    return {lit(op.k)} * x;
}}
static void op{idx}_commit({name}_state *s, {real} x)
{{
    int i;
    (void)x;
    for (i = 0; i < {n}; ++i) s->v{idx}[i] = s->vn{idx}[i];
    s->acc{idx} = s->accn{idx};
    s->xp{idx} = s->xpn{idx};
}}"""
            )
    for idx, op in enumerate(ops):
        steps.append(_preload_c(name, real, idx, op, lit, is_first_integral=(idx == 0 and n_int > 0)))
    steps.append(_bumpless_c(name, real, controller, ops, n_int, lit))
    d_in = "-measurement" if controller.params.derivative_on == "measurement" else "e"
    body = [f"    {real} e = reference - measurement;", f"    {real} d_in = {d_in};", f"    {real} d = 0;", f"    {real} u, u_pd;"]
    body.append("    if (s->pending) bumpless(s, e, measurement);")
    body.append("    (void)d_in;")
    for idx in range(n_int, len(ops)):
        body.append(f"    {{ {real} y = op{idx}_step(s, d_in); op{idx}_commit(s, d_in); d = d + y; }}")
    body.append(f"    u_pd = {lit(controller.kp)} * e + d;")
    if n_int:
        outs = ", ".join(f"y{idx}" for idx in range(n_int))
        body.append(f"    {{\n        {real} i_new = 0, {outs};")
        for idx in range(n_int):
            body.append(f"        y{idx} = op{idx}_step(s, e); i_new = i_new + y{idx};")
        body.append("        u = u_pd + i_new;")
        body.append(f"        if ((u > {lit(controller.u_max)} && e > 0) || (u < {lit(controller.u_min)} && e < 0)) {{")
        body.append("            u = u_pd + s->i_out; /* clamping: hold the integrals */")
        body.append("        } else {")
        for idx in range(n_int):
            body.append(f"            op{idx}_commit(s, e);")
        body.append("            s->i_out = i_new;\n        }\n    }")
    else:
        body.append("    u = u_pd;")
    body.append(f"    if (u > {lit(controller.u_max)}) return {lit(controller.u_max)};")
    body.append(f"    if (u < {lit(controller.u_min)}) return {lit(controller.u_min)};")
    body.append("    return u;")
    source = f"""/* {name}: generated by pservo; see {name}.h. Coefficients: first-order
 * sections y = x + r v, v <- v + c (x - v) (c = 1 - pole), as in Python. */
#include "{name}.h"

{chr(10).join(coef)}

{chr(10).join(steps)}

void {name}_reset({name}_state *s)
{{
    int i;
    (void)i;
{chr(10).join(reset)}
    s->i_out = 0;
    s->pending = 0;
    s->pending_output = 0;
}}

void {name}_reset_bumpless({name}_state *s, {real} measurement, {real} output)
{{
    (void)measurement;
    {name}_reset(s);
    s->pending = 1;
    s->pending_output = output;
}}

void {name}_init({name}_state *s)
{{
    {name}_reset(s);
}}

{real} {name}_step({name}_state *s, {real} reference, {real} measurement)
{{
{chr(10).join(body)}
}}
"""
    return header, source


def _preload_c(name: str, real: str, idx: int, op, lit, is_first_integral: bool) -> str:
    """C of OperatorState.preload (and preload_for_output for the first integral)."""
    d = op.design
    out = []
    if d.kind == "gl":
        length = len(d.gl_weights) - 1
        out.append(
            f"""static {real} op{idx}_preload({name}_state *s, {real} x0)
{{
    int i;
    for (i = 0; i < {length}; ++i) s->h{idx}[i] = x0;
    s->head{idx} = 0; s->count{idx} = {length};
    return {lit(op.dc_gain())} * x0;
}}"""
        )
        if is_first_integral:
            out.append(
                f"""static {real} op{idx}_preload_for_output({name}_state *s, {real} x_in, {real} y_target)
{{
    {real} y0, y1;
    op{idx}_preload(s, 0); y0 = op{idx}_step(s, x_in);
    op{idx}_preload(s, 1); y1 = op{idx}_step(s, x_in);
    op{idx}_preload(s, (y1 != y0) ? (y_target - y0) / (y1 - y0) : 0);
    return y_target;
}}"""
            )
        return "\n".join(out)
    n = len(d.r)
    integ = ""
    if d.integrator:
        integ = (
            f"    s->xp{idx} = x;\n"
            f"    s->acc{idx} = y_target / {lit(op.k)} - {lit(d.ts)} * x; /* the next step adds ts/2 (x + x) */\n"
            f"    return y_target;\n"
        )
    else:
        integ = f"    (void)y_target;\n    return {lit(op.k)} * x;\n"
    uses_chain = is_first_integral and not d.integrator and n > 0
    if not uses_chain:  # (the first integral's chain start needs no plain preload)
        out.append(
            f"""static {real} op{idx}_preload({name}_state *s, {real} x, {real} y_target)
{{
    int i;
    for (i = 0; i < {n}; ++i) {{ s->v{idx}[i] = x; x = x * (1 + R{idx}[i]); }}
{integ}}}"""
        )
    if is_first_integral:
        if d.integrator or n == 0:
            body = f"    return op{idx}_preload(s, x_in, y_target);"
        else:
            j = min(range(n), key=lambda i: op.c[i])
            body = f"""    {real} y0, y1;
    chain{idx}(s, x_in, x_in); y0 = op{idx}_step(s, x_in);
    chain{idx}(s, x_in, x_in + 1); y1 = op{idx}_step(s, x_in);
    chain{idx}(s, x_in, x_in + ((y1 != y0) ? (y_target - y0) / (y1 - y0) : 0));
    return y_target;"""
            out.append(
                f"""static void chain{idx}({name}_state *s, {real} x, {real} vj)
{{
    int i;
    for (i = 0; i < {n}; ++i) {{ s->v{idx}[i] = (i == {j}) ? vj : x; x = x + R{idx}[i] * s->v{idx}[i]; }}
}}"""
            )
        out.append(
            f"""static {real} op{idx}_preload_for_output({name}_state *s, {real} x_in, {real} y_target)
{{
{body}
}}"""
        )
    return "\n".join(out)


def _bumpless_c(name: str, real: str, controller, ops, n_int: int, lit) -> str:
    """C of SumOfPowersController._bumpless, in the same order."""
    d_in = "-measurement" if controller.params.derivative_on == "measurement" else "e"

    def call(idx, x):
        return f"op{idx}_preload(s, {x})" if ops[idx].design.kind == "gl" else f"op{idx}_preload(s, {x}, 0)"

    lines = [f"    {real} d_in = {d_in}, d_sum = 0, wanted, out = s->pending_output, i_sum = 0;", "    (void)d_in;"]
    lines.append("    s->pending = 0;")
    for idx in range(n_int, len(ops)):
        lines.append(f"    d_sum = d_sum + {call(idx, 'd_in')};")
    lines.append(f"    if (out > {lit(controller.u_max)}) out = {lit(controller.u_max)};")
    lines.append(f"    if (out < {lit(controller.u_min)}) out = {lit(controller.u_min)};")
    lines.append(f"    wanted = out - {lit(controller.kp)} * e - d_sum;")
    ys = []
    for idx in range(1, n_int):
        lines.append(f"    {{ {real} y = {call(idx, 'e')}; wanted = wanted - y; y{idx}_b = y; }}")
        ys.append(idx)
    decl = "".join(f" y{idx}_b = 0," for idx in ys)
    if ys:
        lines.insert(1, f"    {real}{decl[:-1]};")
    if n_int:
        lines.append("    { " + f"{real} y0 = op0_preload_for_output(s, e, wanted);")
        lines.append("      i_sum = i_sum + y0;" + "".join(f" i_sum = i_sum + y{idx}_b;" for idx in ys) + " }")
    lines.append("    s->i_out = i_sum;")
    return f"""static void bumpless({name}_state *s, {real} e, {real} measurement)
{{
{chr(10).join(lines)}
    (void)wanted; (void)measurement;
}}"""


def export_c(controller: SumOfPowersController, directory, name: str = "pservo_ctrl", precision: str = "double") -> list[Path]:
    """Write ``NAME.h`` and ``NAME.c`` into ``directory`` (created); returns their paths."""
    header, source = generate_c(controller, name, precision)
    out = Path(directory)
    try:
        out.mkdir(parents=True, exist_ok=True)
        h, c = out / f"{name}.h", out / f"{name}.c"
        h.write_text(header)
        c.write_text(source)
    except OSError as exc:
        raise BadInput(f"cannot write the C files into {out}: {exc.strerror}") from None
    return [h, c]
