"""Measurements for ``fit``: a CSV of pressure against displacement, read strictly (docs/fit.md).

One header row names the columns: ``p_i`` and ``dl`` are required, ``beta``, ``direction``
(``inflate`` / ``deflate``) and ``run`` are optional, in any order.  Lines whose first
non-blank character is ``#`` are comments, blank lines are skipped (anywhere in the file,
also before the header).  Values are SI (Pa, m, rad) unless the caller names the units the
lab recorded.

Every error is one line that names the file, the row (the line number in the file, so an
editor jumps to it) and the column: ``<file>: row N, column C: ...``.  The checks that need
the actuator (a displacement longer than the actuator, every point before contact) are in
:func:`check_against_scene`.
"""
from __future__ import annotations

import csv
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpam_codegen.spec import SceneError

COLUMNS = ("p_i", "dl", "beta", "direction", "run")
REQUIRED = ("p_i", "dl")
DIRECTIONS = ("inflate", "deflate")

#: Factors to SI of the units a lab records.
PRESSURE_UNITS = {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "bar": 1e5, "psi": 6894.757293168361}
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}
ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180}

#: Highest pressure a measurement may report (Pa).  No pneumatic MPAM is driven near 100 MPa
#: (the paper's reservoir holds 1 MPa): a larger value is a unit mistake (kPa read as Pa...).
P_DATA_MAX = 1e8


class DataError(SceneError):
    """A measurement file that cannot be fitted; the message names the file, row and column."""


@dataclass(frozen=True)
class Data:
    """Measurements in SI units, one entry per data row (file order)."""

    source: str
    sha256: str
    rows: np.ndarray  # line number of each point in the file
    p: np.ndarray  # Pa (gauge)
    dl: np.ndarray  # m (negative = contraction)
    beta: np.ndarray | None  # rad
    direction: tuple[str, ...] | None
    run: tuple[str, ...] | None
    units: dict  # the units the file was read in: {"p_i": "kPa", "dl": "mm", "beta": "deg"}
    col: dict  # column name -> column number (1-based) in the file

    def __len__(self) -> int:
        return len(self.p)

    @property
    def both_directions(self) -> bool:
        return self.direction is not None and set(self.direction) == set(DIRECTIONS)

    def where(self, i: int, column: str) -> str:
        """``<file>: row N, column C`` of point ``i``."""
        return f"{self.source}: row {int(self.rows[i])}, column {column}"


def _fmt_unit(v: float, unit: str) -> str:
    return f"{v:.6g} {unit}"


def read_csv(path: str | Path, pressure_unit: str = "Pa", length_unit: str = "m",
             angle_unit: str = "rad") -> Data:
    """Read and validate a measurement CSV (raises :class:`DataError`)."""
    path = Path(path)
    src = str(path)
    for name, unit, table in (("--pressure-unit", pressure_unit, PRESSURE_UNITS),
                              ("--length-unit", length_unit, LENGTH_UNITS),
                              ("--angle-unit", angle_unit, ANGLE_UNITS)):
        if unit not in table:
            raise DataError(f"{src}: {name} {unit!r} is not one of {', '.join(table)}")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{src}: cannot be read ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DataError(f"{src}: is not UTF-8 text (byte {exc.start})") from None
    sha = hashlib.sha256(raw).hexdigest()

    lines = [(n, line) for n, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise DataError(f"{src}: row 1, column p_i: the file has no header row (wanted: {', '.join(COLUMNS)}, "
                        "p_i and dl required)")
    head_row, head_line = lines[0]
    header = [h.strip() for h in next(csv.reader([head_line]))]
    col: dict[str, int] = {}
    for j, h in enumerate(header, start=1):
        if h not in COLUMNS:
            hint = ""
            if any(s in h for s in (";", "\t")):
                hint = " (the delimiter is a comma)"
            elif any(s in h for s in ("[", "(", " ")):
                hint = " (units are not part of the name: use --pressure-unit, --length-unit, --angle-unit)"
            raise DataError(f"{src}: row {head_row}, column {j}: {h!r} is not a known column "
                            f"(known: {', '.join(COLUMNS)}; p_i and dl required){hint}")
        if h in col:
            raise DataError(f"{src}: row {head_row}, column {j}: {h!r} is named twice (also column {col[h]})")
        col[h] = j
    for r in REQUIRED:
        if r not in col:
            raise DataError(f"{src}: row {head_row}, column {r}: is missing from the header "
                            f"(required: {', '.join(REQUIRED)}; optional: beta, direction, run)")
    if len(lines) == 1:
        raise DataError(f"{src}: row {head_row}, column p_i: the file has a header but no data rows")

    scale = {"p_i": PRESSURE_UNITS[pressure_unit], "dl": LENGTH_UNITS[length_unit], "beta": ANGLE_UNITS[angle_unit]}
    unit = {"p_i": pressure_unit, "dl": length_unit, "beta": angle_unit}
    vals: dict[str, list] = {k: [] for k in col}
    rows: list[int] = []
    for n, line in lines[1:]:
        cells = next(csv.reader([line]))
        if len(cells) > len(header):
            raise DataError(f"{src}: row {n}, column {len(header) + 1}: extra value {cells[len(header)].strip()!r} "
                            f"(the header has {len(header)} columns)")
        if len(cells) < len(header):
            missing = header[len(cells)]
            raise DataError(f"{src}: row {n}, column {missing}: is missing (the row has {len(cells)} values, "
                            f"the header {len(header)})")
        for name, j in col.items():
            cell = cells[j - 1].strip()
            where = f"{src}: row {n}, column {name}"
            if cell == "":
                raise DataError(f"{where}: is empty (a column is given for every row or left out)")
            if name in ("p_i", "dl", "beta"):
                try:
                    v = float(cell)
                except ValueError:
                    raise DataError(f"{where}: {cell!r} is not a number") from None
                if not math.isfinite(v):
                    raise DataError(f"{where}: {cell!r} is not a finite number")
                vals[name].append(v * scale[name])
                if name == "p_i":
                    if v < 0:
                        raise DataError(f"{where}: {_fmt_unit(v, pressure_unit)} is negative "
                                        "(gauge pressure, must be >= 0)")
                    if v * scale[name] > P_DATA_MAX:
                        raise DataError(f"{where}: {_fmt_unit(v, pressure_unit)} = {v * scale[name]:.3g} Pa is "
                                        f"beyond any pneumatic actuator (at most {P_DATA_MAX:g} Pa): is "
                                        f"--pressure-unit {pressure_unit} right?")
                if name == "beta" and not 0 < v * scale[name] < math.pi / 2:
                    raise DataError(f"{where}: {_fmt_unit(v, angle_unit)} is not a braid angle in (0, 90) deg: "
                                    f"is --angle-unit {angle_unit} right?")
            elif name == "direction":
                d = cell.lower()
                if d not in DIRECTIONS:
                    raise DataError(f"{where}: {cell!r} is not one of {', '.join(DIRECTIONS)}")
                vals[name].append(d)
            else:
                vals[name].append(cell)
        rows.append(n)

    p = np.array(vals["p_i"])
    dl = np.array(vals["dl"])
    beta = np.array(vals["beta"]) if "beta" in col else None
    direction = tuple(vals["direction"]) if "direction" in col else None
    run = tuple(vals["run"]) if "run" in col else None
    data = Data(src, sha, np.array(rows), p, dl, beta, direction, run,
                {k: unit[k] for k in ("p_i", "dl", "beta") if k in col}, col)
    _check_duplicates(data)
    return data


def _check_duplicates(d: Data) -> None:
    """A run measures each pressure once per direction; without a run column, a row repeated
    exactly (every value equal) is a copy."""
    seen: dict[tuple, int] = {}
    for i in range(len(d)):
        if d.run is not None:
            key = (d.run[i], d.direction[i] if d.direction else None, d.p[i])
            what = "run, direction and p_i" if d.direction else "run and p_i"
        else:
            key = (d.p[i], d.dl[i], d.beta[i] if d.beta is not None else None,
                   d.direction[i] if d.direction else None)
            what = "values (add a run column if these are separate runs)"
        if key in seen:
            raise DataError(f"{d.where(i, 'p_i')}: duplicates row {int(d.rows[seen[key]])} (same {what})")
        seen[key] = i


def check_against_scene(d: Data, l0: float, alpha_deg: float, P_c: float, n_free: int, free: tuple[str, ...],
                        dl_base=None) -> None:
    """The checks that need the actuator: displacement within what an actuator of length l0 can do,
    enough distinct pressures for the free parameters, some point in contact (p >= P_c of the
    base scene), and the sign convention (``dl_base``: the base model at the data pressures)."""
    u = d.units["dl"]
    k = LENGTH_UNITS[u]
    lim_hi = l0 * max(1.0, math.cos(math.atan(math.sqrt(2))) / math.cos(math.radians(alpha_deg)))
    for i in range(len(d)):
        if not -l0 < d.dl[i] < lim_hi:
            raise DataError(f"{d.where(i, 'dl')}: {_fmt_unit(d.dl[i] / k, u)} = {d.dl[i]:.4g} m cannot be the "
                            f"displacement of an actuator of length l0 = {l0:.4g} m (it lies outside "
                            f"({-l0:.4g}, {lim_hi:.4g}) m): is --length-unit {u} right?")
    levels = np.unique(d.p)
    if len(levels) <= n_free:
        i = len(d) - 1
        raise DataError(f"{d.where(i, 'p_i')}: {len(levels)} distinct pressure(s) for {n_free} free parameter(s) "
                        f"({', '.join(free)}): at least {n_free + 1} are needed")
    top = int(np.argmax(d.p))
    if d.p[top] < P_c:
        pu = d.units["p_i"]
        raise DataError(f"{d.where(top, 'p_i')}: every point lies below the contact pressure P_c = "
                        f"{P_c / PRESSURE_UNITS[pu]:.6g} {pu} of the base scene (the highest is "
                        f"{d.p[top] / PRESSURE_UNITS[pu]:.6g} {pu}): before contact the actuator barely moves, "
                        f"nothing to fit (is --pressure-unit {pu} right?)")
    if dl_base is not None:
        j = int(np.argmax(np.abs(d.dl)))
        if d.dl[j] * dl_base[j] < 0 and abs(d.dl[j]) > 1e-4:
            kind = "an elongation" if d.dl[j] > 0 else "a contraction"
            base = "contracts" if dl_base[j] < 0 else "elongates"
            raise DataError(f"{d.where(j, 'dl')}: {_fmt_unit(d.dl[j] / k, u)} is {kind} where the base scene "
                            f"{base} ({dl_base[j] / k:.4g} {u}): dl is negative for a contraction "
                            "(MODEL.md section 4); negate the column if it records contraction as positive")
