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
from mpam_codegen.pipeline.effector import build_effector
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


def _row(label: str, inputs: str, target: int | None, st: dict) -> str:
    met = "" if target is None else ("met" if st["max"] <= target else "**not met**")
    tgt = "" if target is None else f"{target:,}"
    return (f"| {label} | {inputs} | {tgt} | {st['min']:,} | {st['median']:,.0f} | {st['max']:,} | "
            f"{_ms(st['max'])} | {met} |")


def render(eff: EffectorScene, r: dict, n_forward: int | None = None, n_reach: int | None = None,
           n_unreach: int | None = None) -> str:
    """The markdown of the section from the figures of :func:`check.effector.measure_avr`: each call's
    cycles beside its target (issue 16; a 1 kHz loop has 16,000 cycles)."""
    T = ev.CYCLE_TARGETS
    rows = [
        "| call | inputs | target | cycles min | median | max | max at 16 MHz | |",
        "|---|---|--:|--:|--:|--:|--:|---|",
        _row(f"forward{' + Jacobian' if eff.outputs.jacobian else ''}",
             f"{r['n_forward']:,} pressure triples (grid with the corners and P_c +- 1 ulp)",
             T["forward"] if eff.outputs.jacobian else T["tip"], r["forward"]),
    ]
    if "tip" in r:
        rows.append(_row("tip alone (`jacobian = false` build)", f"the same {r['n_tip']:,} triples", T["tip"],
                         r["tip"]))
    if eff.outputs.inverse:
        rows += [
            _row("inverse, reachable tip", f"{r['n_reachable']} tips of random pressures", T["inverse_reachable"],
                 r["inverse_reachable"]),
            _row("inverse, unreachable tip", f"{r['n_unreachable']} targets in every direction",
                 T["inverse_unreachable"], r["inverse_unreachable"]),
        ]
        if "actuator_inverse" in r:
            rows.append(_row("one MPAM's inverse (" + ", ".join(f"`{a}_inv`" for a in r["actuator_names"]) + ")",
                             f"{r['n_actuator_inverse']} dl over its box", T["actuator_inverse"],
                             r["actuator_inverse"]))
    return "\n".join([
        BEGIN,
        f"Measured by `{REGENERATE}` (mpam_codegen {__version__}) on the committed `generated/{eff.name}.c`"
        + (" and a `jacobian = false` build of the same scene" if "tip" in r else "") + ":",
        "simavr cycles of each call (Timer1 at clk/1, the empty call's overhead subtracted), exact",
        "and repeatable; the targets are issue 16's (a 1 kHz loop has 16,000 cycles).",
        "",
        *rows,
        "",
        f"Footprint of `{eff.name}.c` alone: flash {r['flash_bytes']:,} B, static RAM {r['ram_bytes']} B, "
        f"stack below the call {r['stack_bytes']} B (stack painting).",
        END,
    ])


def measure(eff: EffectorScene, gen_dir: Path, work: Path, log: Callable[[str], None] = print) -> dict:
    """The section's figures: the committed build, and a ``jacobian = false`` build of the scene (the tip
    alone) made into ``work`` by the pipeline (cached actuators: seconds)."""
    tip_dir = None
    if eff.outputs.jacobian:
        tip_dir = Path(work) / "tip_gen"
        build_effector(eff.changed("outputs", jacobian=False), tip_dir, measure_errors=False,
                       log=lambda *_: None)
    log(f"[{eff.name}] effector on the atmega2560 in simavr ...")
    return ev.measure_avr(eff, Path(gen_dir), Path(work), tip_gen_dir=tip_dir)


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
    with tempfile.TemporaryDirectory(prefix="mpam_effdoc_") as tmp:
        r = measure(eff, Path(gen_dir), Path(tmp), log)
    text = replace_section(doc_path.read_text(encoding="utf-8"), render(eff, r), doc_path)
    doc_path.write_text(text, encoding="utf-8")
    return doc_path
