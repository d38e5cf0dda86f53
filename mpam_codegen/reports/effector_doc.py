"""docs/effector.md's AVR section, generated like docs/avr.md: ``python -m mpam_codegen avr``.

The section between the markers ``<!-- BEGIN generated: effector-avr -->`` and
``<!-- END generated: effector-avr -->`` is measured (simavr cycles, flash, RAM, stack of
the committed ``generated/<name>.c``) and rewritten; the rest of the page is prose.
"""
from __future__ import annotations

import re
import tempfile
from pathlib import Path
from typing import Callable

from mpam_codegen.check import effector as ev
from mpam_codegen.spec import EffectorScene, load
from mpam_codegen.version import __version__

BEGIN = "<!-- BEGIN generated: effector-avr -->"
END = "<!-- END generated: effector-avr -->"
F_CPU = 16e6
REGENERATE = "python -m mpam_codegen avr"


class EffectorDocError(RuntimeError):
    """docs/effector.md lacks its markers, or the scene is not a float effector scene."""


def _ms(cycles: float) -> str:
    return f"{cycles / F_CPU * 1e3:.2f} ms"


def render(eff: EffectorScene, r: dict, n_forward: int, n_reach: int, n_unreach: int) -> str:
    """The markdown of the section from the figures of :func:`check.effector.measure_avr`."""
    f, ir, iu = r["forward"], r["inverse_reachable"], r["inverse_unreachable"]
    rows = [
        "| call | cycles min | median | max | max at 16 MHz |",
        "|---|--:|--:|--:|--:|",
        f"| forward{' + Jacobian' if eff.outputs.jacobian else ''}, {n_forward} pressure triples "
        f"| {f['min']:,} | {f['median']:,.0f} | {f['max']:,} | {_ms(f['max'])} |",
    ]
    if eff.outputs.inverse:
        rows += [
            f"| inverse, reachable tip, {n_reach} tips | {ir['min']:,} | {ir['median']:,.0f} | {ir['max']:,} "
            f"| {_ms(ir['max'])} |",
            f"| inverse, unreachable tip, {n_unreach} targets | {iu['min']:,} | {iu['median']:,.0f} "
            f"| {iu['max']:,} | {_ms(iu['max'])} |",
        ]
    return "\n".join([
        BEGIN,
        f"Measured by `{REGENERATE}` (mpam_codegen {__version__}) on the committed `generated/{eff.name}.c`:",
        "simavr cycles of each call (Timer1 at clk/1, the empty call's overhead subtracted), exact",
        "and repeatable.",
        "",
        *rows,
        "",
        f"Footprint of `{eff.name}.c` alone: flash {r['flash_bytes']:,} B, static RAM {r['ram_bytes']} B, "
        f"stack below the call {r['stack_bytes']} B (stack painting).",
        END,
    ])


def replace_section(doc: str, section: str, path: Path) -> str:
    pat = re.compile(re.escape(BEGIN) + r".*?" + re.escape(END), re.S)
    if not pat.search(doc):
        raise EffectorDocError(f"{path}: no section between {BEGIN} and {END}")
    return pat.sub(lambda _m: section, doc, count=1)


def write_section(spec, gen_dir: Path, doc_path: Path, log: Callable[[str], None] = print,
                  n: int = 8, n_inverse: int = 40) -> Path:
    """Measure the committed effector scene ``spec`` in simavr and rewrite its section of ``doc_path``."""
    eff = spec if isinstance(spec, EffectorScene) else load(spec)
    if not isinstance(eff, EffectorScene) or eff.target.real != "float":
        raise EffectorDocError(f"{getattr(eff, 'source', spec)}: the effector AVR section needs a float "
                               "[effector] scene")
    log(f"[{eff.name}] effector on the atmega2560 in simavr ...")
    with tempfile.TemporaryDirectory(prefix="mpam_effdoc_") as tmp:
        r = ev.measure_avr(eff, Path(gen_dir), Path(tmp), n=n, n_inverse=n_inverse)
    text = replace_section(doc_path.read_text(encoding="utf-8"),
                           render(eff, r, r["n_forward"], r["n_reachable"], r["n_unreachable"]), doc_path)
    doc_path.write_text(text, encoding="utf-8")
    return doc_path
