"""The C contract's status codes (docs/contract.md): the one table of them in the package.

Every generated header defines ``<NAME>_<CODE>`` with these values; the target drivers,
the reports and the tests read them from here rather than from a header or a copy.
"""
from __future__ import annotations

from types import MappingProxyType
from typing import Mapping

OK = 0            #: input inside the range
BELOW_RANGE = 1   #: input below the range: outputs for the clamped input
ABOVE_RANGE = 2   #: input above the range: outputs for the clamped input
NOT_FINITE = 3    #: NaN or +-Inf input: outputs for p_min
UNREACHABLE = 4   #: inverse only: the requested output lies outside what the actuator reaches

#: name -> code, in code order (read-only).
STATUS: Mapping[str, int] = MappingProxyType({
    "OK": OK, "BELOW_RANGE": BELOW_RANGE, "ABOVE_RANGE": ABOVE_RANGE,
    "NOT_FINITE": NOT_FINITE, "UNREACHABLE": UNREACHABLE,
})

#: code -> name.
STATUS_NAMES: Mapping[int, str] = MappingProxyType({v: k for k, v in STATUS.items()})

__all__ = ["OK", "BELOW_RANGE", "ABOVE_RANGE", "NOT_FINITE", "UNREACHABLE", "STATUS", "STATUS_NAMES"]
