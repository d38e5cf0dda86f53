"""The C contract's status codes (docs/contract.md): the one table of them in the package.

Every generated header defines ``<NAME>_<CODE>`` with these values; the target drivers,
the reports and the tests read them from here rather than from a header or a copy.
"""
from __future__ import annotations

import json
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

from mpam_codegen.spec.scene import SceneError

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

#: The codes a ``real = "q15"`` build returns (docs/q15.md): every uint16 code lies inside the range
#: and no int16 is NaN, so BELOW_RANGE, ABOVE_RANGE and NOT_FINITE do not exist there.
Q15_STATUS: Mapping[str, int] = MappingProxyType({"OK": OK, "UNREACHABLE": UNREACHABLE})


def status_of(real: str) -> Mapping[str, int]:
    """The status codes a build of real type ``real`` defines."""
    return Q15_STATUS if real == "q15" else STATUS

#: Version of the build manifest ``<name>.json`` written beside ``<name>.h`` / ``<name>.c``.
MANIFEST_VERSION = 1


class ManifestError(SceneError):
    """A manifest that is missing, unreadable or not the one of the named scene."""


def manifest_file(gen_dir, name: str) -> Path:
    """Where the build manifest of scene ``name`` lives in an output folder."""
    return Path(gen_dir) / f"{name}.json"


def manifest_text(manifest: Mapping) -> str:
    """The manifest as written: JSON, keys sorted, one trailing newline (byte-stable for ``build --check``)."""
    return json.dumps(manifest, indent=1, sort_keys=True, allow_nan=False) + "\n"


def read_manifest(gen_dir, name: str) -> dict:
    """The facts of one build (fields, range, P_C, DL_MIN/DL_MAX, the tier, the stated errors, ...).

    Written once by the build beside the emitted pair; the targets' drivers, the reports and
    the tests read a build's facts from here, never by parsing the generated header.
    """
    path = manifest_file(gen_dir, name)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ManifestError(f"{path}: cannot be read ({exc.strerror}); rebuild with "
                            "`python -m mpam_codegen build`") from None
    except ValueError as exc:
        raise ManifestError(f"{path}: is not a build manifest ({exc})") from None
    if not isinstance(data, dict) or data.get("manifest") != MANIFEST_VERSION or data.get("name") != name:
        raise ManifestError(f"{path}: is not the version-{MANIFEST_VERSION} manifest of scene {name!r}; rebuild with "
                            "`python -m mpam_codegen build`")
    return data


__all__ = ["OK", "BELOW_RANGE", "ABOVE_RANGE", "NOT_FINITE", "UNREACHABLE", "STATUS", "STATUS_NAMES", "Q15_STATUS",
           "status_of",
           "MANIFEST_VERSION", "ManifestError", "manifest_file", "manifest_text", "read_manifest"]
