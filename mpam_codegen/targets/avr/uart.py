"""The one parser of the AVR harness's UART0 output (``targets/avr/harness.c``), as simavr prints it.

The harness prints, one line each ('\\n' terminated; reals as the 8 hex digits of their
IEEE-754 float32 bit pattern, integers in decimal)::

    o <overhead_fwd> <overhead_inv> <isr_cycles>
    f <status> <int>... <hex32>... <cycles>       (one per forward input)
    i <status> <int>... <hex32>... <cycles>       (one per inverse input)
    e <message>                                   (a firmware error)
    s <below_main> <below_call>
    done

How many integers and reals follow the status of an ``f`` / ``i`` line depends on the
harness (actuator or end-effector): the caller names them with a :class:`Layout`, and each
row comes back as a dict ``{"status", <int names>..., <real names>..., "cycles"}``.

Standard library only.
"""
from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field
from typing import Dict, List, Sequence, Tuple

__all__ = ["Layout", "UartRun", "UartError", "uart_lines", "serial_lines", "hex_to_float", "parse"]

_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
# simavr 1.6 prints UART0 bytes via AVR_LOG(LOG_OUTPUT, FONT_GREEN "%s\n" FONT_DEFAULT):
# buffered until '\n' or 256 bytes, control characters (our '\n') shown as '.'.
_GREEN_CHUNK = re.compile(r"\x1b\[32m(.*?)\n\x1b\[0m", re.S)
_LINE = re.compile(r"(?:^|\s)((?:[fiose]\s.*)|done)\s*$")
_HEX32 = re.compile(r"[0-9a-fA-F]{8}")


class UartError(ValueError):
    """The output is not what the harness prints (a malformed line, a firmware error, no 'done')."""


@dataclass(frozen=True)
class Layout:
    """The columns of an ``f`` or ``i`` line after the status: integers, then reals (then cycles)."""

    ints: Tuple[str, ...] = ()
    reals: Tuple[str, ...] = ()

    @property
    def width(self) -> int:
        """Tokens of a line: the letter, the status, the columns, the cycles."""
        return 3 + len(self.ints) + len(self.reals)


@dataclass
class UartRun:
    """What one firmware image printed."""

    forward: List[Dict[str, float]] = field(default_factory=list)
    inverse: List[Dict[str, float]] = field(default_factory=list)
    overhead: Tuple[int, int, int] = (0, 0, 0)   # empty-call forward, inverse; one Timer1 ISR
    stack: Tuple[int, int] = (0, 0)              # peak bytes below main()'s SP, below the call's SP


def uart_lines(output: str) -> List[str]:
    """The harness's lines in simavr's output (ANSI colours, simavr's own messages removed)."""
    chunks = _GREEN_CHUNK.findall(output)
    if chunks:
        raw = "".join(chunks).replace("\n", ".").split(".")
    else:                      # other simavr builds: plain lines, maybe prefixed
        raw = re.split(r"[\n.]", _ANSI.sub("", output))
    lines = []
    for r in raw:
        m = _LINE.search(_ANSI.sub("", r).strip())
        if m:
            lines.append(m.group(1).strip())
    return lines


def serial_lines(output: str) -> List[str]:
    """What a program (an Arduino sketch) printed on USART0, one string per line, as simavr shows it.

    simavr 1.6 prints a chunk per '\\n' (or per 256 bytes) with every control character shown
    as '.': the '\\r\\n' of ``Serial.println`` ends a chunk as "..", which is removed; a
    '.' inside a line (a decimal point) is kept.  Without simavr's colour codes, lines are
    split at '\\n' and trailing dots are removed likewise.
    """
    chunks = _GREEN_CHUNK.findall(output)
    if not chunks:
        chunks = [c for c in _ANSI.sub("", output).split("\n") if c.endswith(".")]
    lines, part = [], ""
    for c in chunks:
        part += c
        if c.endswith("."):      # a '\\n' ended this chunk (a chunk of 256 bytes goes on in the next one)
            lines.append(part.rstrip("."))
            part = ""
    if part:
        lines.append(part)
    return lines


def hex_to_float(h: str) -> float:
    """The float32 whose bit pattern is the 8 hex digits ``h``."""
    if not _HEX32.fullmatch(h):
        raise ValueError(f"bad hex32 {h!r}")
    return struct.unpack("<f", struct.pack("<I", int(h, 16)))[0]


def _row(tok: Sequence[str], layout: Layout) -> Dict[str, float]:
    if len(tok) != layout.width:
        raise ValueError(f"expected {layout.width} tokens")
    row: Dict[str, float] = {"status": int(tok[1])}
    k = 2
    for name in layout.ints:
        row[name] = int(tok[k])
        k += 1
    for name in layout.reals:
        row[name] = hex_to_float(tok[k])
        k += 1
    row["cycles"] = int(tok[k])
    return row


def parse(output: str, forward: Layout, inverse: Layout) -> UartRun:
    """Parse one image's simavr output; :class:`UartError` unless it is complete and well formed."""
    run = UartRun()
    done = False
    for line in uart_lines(output):
        tok = line.split()
        try:
            if tok[0] == "f":
                run.forward.append(_row(tok, forward))
            elif tok[0] == "i":
                run.inverse.append(_row(tok, inverse))
            elif tok[0] == "o":
                a, b, c = (int(x) for x in tok[1:4])
                run.overhead = (a, b, c)
            elif tok[0] == "s":
                a, b = (int(x) for x in tok[1:3])
                run.stack = (a, b)
            elif tok[0] == "e":
                raise UartError(f"firmware error: {line}")
            elif tok[0] == "done":
                done = True
        except (ValueError, IndexError) as exc:
            if isinstance(exc, UartError):
                raise
            raise UartError(f"cannot parse UART line {line!r}: {exc}") from None
    if not done:
        raise UartError("firmware did not print 'done' (crash or early exit)")
    return run
