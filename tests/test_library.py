"""Issue 13: the generated C in the user's firmware project, built as users build it.

``python -m mpam_codegen build --scene S --arduino DIR`` is run (as a subprocess, as a user
runs it) for every shipped float scene, and the folder it writes is used the three ways a
user uses it:

* as an **Arduino library**: Debian's arduino-builder compiles the demo sketch offline for
  ``arduino:avr:mega:cpu=atmega2560`` with the library's own flags (``-std=gnu11 -Os -flto``,
  checked in its command lines), ``-warnings all`` leaves no warning in the library's files;
  the sweep build (``-DMPAM_DEMO_SWEEP``) runs in simavr and prints, per ADC code, the
  pressure of the documented transducer scaling and a displacement within the scene's budget
  of the mpmath reference, with the contract's statuses below and above the range; the
  default build (``analogRead(A0)``; simavr's ADC reads 0) runs and prints too;
* the library's ``.c`` under Arduino's C flags with ``-Wall -Wextra -Wpedantic
  -Wdouble-promotion -Werror``; its header as C++ (g++ in four standards, avr-g++), linked
  with the C object (so ``extern "C"`` is right) and, on the host, run;
* as a **CMake library**: a host project that ``add_subdirectory``s it, configured, built
  with ``-Wall -Wextra -Werror``, run;
* as a **PlatformIO library**: ``library.json`` checked against PlatformIO's documented schema
  and the files it names (PlatformIO itself downloads its toolchains: it is not run here);
* the version: package version + scene hash, the same in the three manifests, different for
  two scenes;
* the contract (statuses for NaN, +-Inf, negative and out-of-range inputs; finite outputs;
  the clamped state) of the exported files on the AVR under the Arduino flags, with LTO.

A missing tool FAILS the test that needs it, in one line naming the Debian package.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mpam_codegen.check.accuracy import pressure_grid
from mpam_codegen.emit import library as elib
from mpam_codegen.physics.lookup import reference_at
from mpam_codegen.physics.model import Model
from mpam_codegen.reports import avr as avr_report
from mpam_codegen.spec import contract, load, shipped
from mpam_codegen.spec.contract import STATUS
from mpam_codegen.targets import avr
from mpam_codegen.targets.avr import arduino
from mpam_codegen.targets.avr.uart import serial_lines
from mpam_codegen.targets.runner import ToolMissing
from mpam_codegen.version import __version__

ROOT = Path(__file__).resolve().parents[1]
F32 = np.float32
SHIPPED_FLOAT = [n for n in shipped("actuator") if load(n).target.mcu == "atmega2560"]
#: the transducer scaling the demo documents (its defaults; c_harness/avr/controller/config.h)
XDCR = {"P_FS": 1034214.0, "OUT_MIN": 0.10, "OUT_SPAN": 0.80, "COUNTS": 1024.0, "CODE_OFFSET": 0.5}
#: semver 2.0.0 (semver.org's regular expression)
SEMVER = re.compile(r"^(0|[1-9]\d*)\.(0|[1-9]\d*)\.(0|[1-9]\d*)(?:-((?:0|[1-9]\d*|\d*[a-zA-Z-][0-9a-zA-Z-]*)"
                    r"(?:\.(?:0|[1-9]\d*|\d*[a-zA-Z-][0-9a-zA-Z-]*))*))?(?:\+([0-9a-zA-Z-]+(?:\.[0-9a-zA-Z-]+)*))?$")


def _need(tool: str, package: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.fail(f"{tool} not found; Debian: apt-get install {package}", pytrace=False)
    return path


def _run(cmd, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=kw.pop("timeout", 300), **kw)
    assert r.returncode == 0, f"$ {' '.join(map(str, cmd))}\n{r.stdout}\n{r.stderr}"
    return r


def _cli(*args, timeout=600) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "MPAM_CODEGEN_DEBUG"}
    env["PYTHONPATH"] = str(ROOT)
    return subprocess.run([sys.executable, "-m", "mpam_codegen", *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=timeout)


def _props(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip() and not line.startswith("#"):
            k, _, v = line.partition("=")
            out[k.strip()] = v.strip()
    return out


@pytest.fixture(scope="module")
def libs(tmp_path_factory) -> dict[str, Path]:
    """scene name -> the library folder ``build --scene <name> --arduino <folder>`` wrote (in a libraries folder)."""
    root = tmp_path_factory.mktemp("libraries")
    out = {}
    for name in SHIPPED_FLOAT:
        r = _cli("build", "--scene", name, "--arduino", root / name)
        assert r.returncode == 0, r.stderr
        out[name] = root / name
    return out


@pytest.fixture(scope="module")
def sketches(libs, tmp_path_factory) -> dict:
    """(scene, "sweep" | "a0") -> arduino.Sketch: the demo built by arduino-builder for the Mega."""
    cache: dict = {}

    def get(name: str, kind: str) -> arduino.Sketch:
        _need("arduino-builder", arduino.PACKAGES)
        if (name, kind) not in cache:
            lib = libs[name]
            build = tmp_path_factory.mktemp(f"build_{name}_{kind}")
            try:
                cache[(name, kind)] = arduino.build_sketch(
                    lib / "examples" / f"{name}_demo", build, [lib.parent],
                    cpp_defines=("-DMPAM_DEMO_SWEEP",) if kind == "sweep" else ())
            except ToolMissing as exc:
                pytest.fail(str(exc), pytrace=False)
        return cache[(name, kind)]

    return get


# ============================================================================ the folder
def test_every_shipped_float_scene_is_exported():
    assert {"mpam60", "mpam70"} <= set(SHIPPED_FLOAT)


@pytest.mark.parametrize("name", SHIPPED_FLOAT)
def test_layout_and_the_c_is_what_build_writes(name, libs):
    lib = libs[name]
    files = sorted(p.relative_to(lib).as_posix() for p in lib.rglob("*") if p.is_file())
    assert files == sorted(["library.properties", "library.json", "CMakeLists.txt", "cmake/avr-atmega2560.cmake",
                            f"src/{name}.h", f"src/{name}.c", f"src/{name}.json",
                            f"examples/{name}_demo/{name}_demo.ino"])
    for ext in (".h", ".c", ".json"):  # generated/ is the committed build (tests/test_c_generated.py: not stale)
        assert (lib / "src" / f"{name}{ext}").read_bytes() == (ROOT / "generated" / f"{name}{ext}").read_bytes(), ext
    assert contract.read_manifest(lib / "src", name)["name"] == name
    assert not [p for p in lib.parent.iterdir() if p.name.startswith(".mpam_codegen.")], "temporaries left"


def test_version_is_the_package_and_the_scene_hash(libs):
    seen = {}
    for name, lib in libs.items():
        props = _props(lib / "library.properties")
        pio = json.loads((lib / "library.json").read_text())
        cmake = (lib / "CMakeLists.txt").read_text()
        v = props["version"]
        assert v == pio["version"] == elib.library_version(load(name))
        assert f'set({name.upper()}_LIBRARY_VERSION "{v}"' in cmake
        core, _, build = v.partition("+")
        assert SEMVER.match(v) and core == __version__ and re.fullmatch(r"[0-9a-f]{8}", build), v
        assert f"project({name} VERSION {core} LANGUAGES C)" in cmake
        assert build == elib.scene_hash(load(name))
        seen[v] = name
    assert len(seen) == len(libs), f"two scenes, one version: {seen}"
    # a scene of the same name with another value is another library
    sc = load("mpam60")
    assert elib.library_version(sc.with_actuator(k1=0.99)) != elib.library_version(sc)
    assert elib.library_version(sc.changed("target", max_error=1e-6)) != elib.library_version(sc)


@pytest.mark.parametrize("name", SHIPPED_FLOAT)
def test_library_properties_follows_the_arduino_specification(name, libs):
    lib = libs[name]
    p = _props(lib / "library.properties")
    for key in ("name", "version", "author", "maintainer", "sentence", "paragraph", "category", "url",
                "architectures"):
        assert key in p, key
    assert p["name"] == name and re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9 _.-]*", p["name"])
    assert p["category"] in ("Display", "Communication", "Signal Input/Output", "Sensors", "Device Control", "Timing",
                             "Data Storage", "Data Processing", "Other")
    assert p["architectures"] == "*"
    assert p["includes"] == f"{name}.h" and (lib / "src" / p["includes"]).is_file()
    assert (lib / "library.properties").read_text().startswith(elib.MARKER)


@pytest.mark.parametrize("name", SHIPPED_FLOAT)
def test_library_json_against_platformios_schema(name, libs):
    """PlatformIO's library.json schema (docs.platformio.org manifests/library-json, platformio-core's
    package/manifest/schema.py): checked field by field; PlatformIO is not run here (it downloads toolchains)."""
    lib = libs[name]
    m = json.loads((lib / "library.json").read_text())
    allowed = {"name", "version", "description", "keywords", "homepage", "repository", "authors", "license",
               "frameworks", "platforms", "headers", "examples", "dependencies", "export", "scripts", "build"}
    assert set(m) <= allowed, set(m) - allowed
    assert 1 <= len(m["name"]) <= 50 and not re.search(r"[:;/,@<>]", m["name"])
    assert len(m["version"]) <= 20 and SEMVER.match(m["version"])
    assert 1 <= len(m["description"]) <= 255
    assert all(re.fullmatch(r"[a-z\d\-_+. ]{1,50}", k) for k in m["keywords"])
    for key in ("frameworks", "platforms"):
        vals = m[key] if isinstance(m[key], list) else [m[key]]
        assert all(re.fullmatch(r"([a-z\d\-_]+|\*)", v) for v in vals), key
    assert all(a["name"] and len(a["name"]) <= 100 for a in m["authors"])
    b = m["build"]
    assert set(b) <= {"flags", "unflags", "includeDir", "srcDir", "srcFilter", "extraScript", "libArchive",
                      "libLDFMode", "libCompatMode", "builder"}
    assert (lib / b["srcDir"] / f"{name}.c").is_file() and (lib / b["includeDir"] / f"{name}.h").is_file()
    assert [h for h in m["headers"]] == [f"{name}.h"]
    for ex in m["examples"]:
        assert re.fullmatch(r"[a-zA-Z\d\-_/. ]{1,255}", ex["name"])
        assert all((lib / ex["base"] / f).is_file() for f in ex["files"])


# ============================================================================ Arduino
@pytest.mark.parametrize("name", SHIPPED_FLOAT)
def test_arduino_builder_builds_the_demo_with_the_users_flags_warning_free(name, libs, sketches):
    lib = libs[name]
    for kind in ("sweep", "a0"):
        sk = sketches(name, kind)
        assert sk.elf.is_file() and sk.hex.is_file() and sk.hex.stat().st_size > 1000
        line = next(ln for ln in sk.output.splitlines() if f"src/{name}.c" in ln and "avr-gcc" in ln and " -o " in ln)
        for flag in ("-std=gnu11", "-Os", "-flto", "-ffunction-sections", "-fdata-sections", "-mmcu=atmega2560",
                     "-Wall", "-Wextra"):
            assert f" {flag} " in f" {line} ", f"{flag} not in Arduino's compile of {name}.c: {line}"
        assert f"Using library {name} at version {elib.library_version(load(name))}" in sk.output
        warned = arduino.warnings_in(sk.output, [lib])
        assert not warned, "\n".join(warned)
    # the scan does see warnings: the core's own are there under -warnings all
    assert arduino.warnings_in(sketches(name, "a0").output, [arduino.HARDWARE[0]])


def test_serial_lines_keep_decimal_points_and_drop_the_line_ends():
    """simavr shows '\\r\\n' as '..' at the end of a chunk; a chunk of 256 bytes goes on in the next one."""
    g = lambda text: f"\x1b[32m{text}\n\x1b[0m"  # noqa: E731
    out = g("adc 0 p_Pa -1.50 dl_um 0.000 status 1..") + "Loaded 7632 .text at address 0x0\n" + g("x" * 256) + g("y..")
    assert serial_lines(out) == ["adc 0 p_Pa -1.50 dl_um 0.000 status 1", "x" * 256 + "y"]
    assert serial_lines("adc 1 p_Pa 2.25..\nsimavr: sleeping\n") == ["adc 1 p_Pa 2.25"]


def _demo_rows(lines: list[str]) -> list[dict]:
    assert lines and lines[-1] == "done", lines[-3:]
    rows = []
    for ln in lines[:-1]:
        m = re.fullmatch(r"adc (\d+) p_Pa (-?\d+\.\d\d) dl_um (-?\d+\.\d\d\d) status (\d)", ln)
        assert m, f"not a demo line: {ln!r}"
        rows.append({"adc": int(m[1]), "p": float(m[2]), "dl": float(m[3]) * 1e-6, "status": int(m[4])})
    return rows


def _pressure_of(adc: int) -> float:
    """The demo's scaling, in float32 as the AVR computes it (one rounding per operation)."""
    x = (F32(adc) + F32(XDCR["CODE_OFFSET"])) / F32(XDCR["COUNTS"])
    return float((x - F32(XDCR["OUT_MIN"])) / F32(XDCR["OUT_SPAN"]) * F32(XDCR["P_FS"]))


@pytest.mark.parametrize("name", SHIPPED_FLOAT)
def test_demo_prints_values_within_budget_in_simavr(name, libs, sketches):
    _need("simavr", "simavr")
    sc, m = load(name), Model(load(name))
    man = contract.read_manifest(libs[name] / "src", name)
    rows = _demo_rows(arduino.run_sketch(sketches(name, "sweep").elf, timeout=120))
    assert [r["adc"] for r in rows] == list(range(0, elib.SWEEP_LAST + 1, elib.SWEEP_STEP))
    lo, hi = F32(sc.range.p_min), F32(sc.range.p_max)
    p = np.array([_pressure_of(r["adc"]) for r in rows])
    for r, q in zip(rows, p):  # the printed pressure is the scaling's (2 decimals of a float)
        assert abs(r["p"] - q) <= 0.01 + abs(q) * 2.0 ** -23, (r, q)
        want = STATUS["BELOW_RANGE"] if q < lo else STATUS["ABOVE_RANGE"] if q > hi else STATUS["OK"]
        assert r["status"] == want, (r, q)
    assert {r["status"] for r in rows} == {STATUS["OK"], STATUS["BELOW_RANGE"], STATUS["ABOVE_RANGE"]}
    clamped = np.clip(p, float(lo), float(hi))
    ref = reference_at(m, clamped)["dl"]
    dl = np.array([r["dl"] for r in rows])
    scale = float(np.max(np.abs(reference_at(m, pressure_grid(sc, m, 64))["dl"])))
    err = np.abs(dl - ref) / scale
    # budget: the scene's max_error; the printout adds < 0.5 nm of rounding (3 decimals of um) and its float
    # arithmetic a few ulp of |dl| (printFloat): at most 3 nm here, 2.6e-7 of max|dl|
    stated = man["errors"]["dl"]
    print(f"{name}: demo dl against the reference: max normalized error {err.max():.2g} "
          f"(stated for the C: {stated:g}; budget max_error = {sc.target.max_error:g}; {len(rows)} lines)")
    assert err.max() <= sc.target.max_error, f"{name}: {err.max():.3g} > max_error"
    assert err.max() <= stated + 3e-9 / scale, f"{name}: {err.max():.3g} beyond the stated {stated:g} + printing"


@pytest.mark.parametrize("name", SHIPPED_FLOAT)
def test_demo_reads_a0_in_the_default_build(name, sketches):
    """Without -DMPAM_DEMO_SWEEP the demo reads analogRead(A0) forever; simavr's ADC gives 0: a pressure below
    the range (the transducer's 10 % offset), BELOW_RANGE, the p_min state."""
    _need("simavr", "simavr")
    lines = arduino.run_sketch(sketches(name, "a0").elf, run_for=3.0)
    assert len(lines) >= 2 and "done" not in lines, lines[:3]
    q = _pressure_of(0)
    for ln in lines:
        m = re.fullmatch(r"adc 0 p_Pa (-?\d+\.\d\d) dl_um (-?\d+\.\d\d\d) status (\d)", ln)
        assert m and abs(float(m[1]) - q) <= 0.01 and int(m[3]) == STATUS["BELOW_RANGE"], ln


# ============================================================================ the files under the users' compilers
ARDUINO_C = ["-c", "-Os", "-std=gnu11", "-ffunction-sections", "-fdata-sections", "-flto", "-fno-fat-lto-objects",
             "-mmcu=atmega2560", "-DF_CPU=16000000L", "-DARDUINO=10600", "-DARDUINO_AVR_MEGA2560",
             "-DARDUINO_ARCH_AVR"]
STRICT = ["-Wall", "-Wextra", "-Wpedantic", "-Wdouble-promotion", "-Werror"]
USER_CPP = """\
#include "{name}.h"
#ifdef HOST
#include <stdio.h>
#endif
volatile {name}_real sink;
int main()
{{
    {name}_state s;
    {name}_real p = 0;
    int st = {name}_forward(400e3f, &s) + {name}_inverse(s.dl, &p);
    sink = s.dl + p;
#ifdef HOST
    printf("%d %.9g %.9g\\n", st, (double)s.dl, (double)p);
#endif
    return st;
}}
"""


@pytest.mark.parametrize("name", SHIPPED_FLOAT)
def test_library_c_is_warning_free_under_arduinos_flags(name, libs, tmp_path):
    _need("avr-gcc", "gcc-avr avr-libc")
    src = libs[name] / "src"
    _run(["avr-gcc", *ARDUINO_C, *STRICT, f"-I{src}", src / f"{name}.c", "-o", tmp_path / "m.o"])


@pytest.mark.parametrize("name", SHIPPED_FLOAT)
def test_header_compiles_and_links_as_cpp(name, libs, tmp_path):
    gxx, avrgxx = _need("g++", "g++"), _need("avr-g++", "gcc-avr")
    src = libs[name] / "src"
    (tmp_path / "user.cpp").write_text(USER_CPP.format(name=name))
    _run(["gcc", "-std=c99", "-O2", f"-I{src}", "-c", src / f"{name}.c", "-o", tmp_path / "m.o"])
    for std in ("c++98", "c++11", "c++17", "c++20"):
        exe = tmp_path / f"user_{std}"
        _run([gxx, f"-std={std}", *STRICT, "-DHOST", f"-I{src}", tmp_path / "user.cpp", tmp_path / "m.o", "-o", exe,
              "-lm"])
    st, dl, p = _run([tmp_path / "user_c++17"]).stdout.split()
    ref = reference_at(Model(load(name)), np.array([4e5]))["dl"][0]
    assert int(st) == 0 and abs(float(dl) - ref) <= load(name).target.max_error * abs(ref) * 2
    assert abs(float(p) - 4e5) <= 1.0
    # the ATmega2560 as an Arduino sketch is built (C++, gnu++11), linked with the C object
    _run(["avr-gcc", "-mmcu=atmega2560", "-Os", "-std=gnu11", f"-I{src}", "-c", src / f"{name}.c", "-o",
          tmp_path / "m_avr.o"])
    _run([avrgxx, "-mmcu=atmega2560", "-Os", "-std=gnu++11", "-fno-exceptions", *STRICT, f"-I{src}",
          tmp_path / "user.cpp", tmp_path / "m_avr.o", "-o", tmp_path / "user.elf", "-lm"])


# ============================================================================ CMake
CMAKE_USER = """\
cmake_minimum_required(VERSION 3.12)
project(user_firmware C)
add_subdirectory({lib} {name})
message(STATUS "library {name} ${{{NAME}_LIBRARY_VERSION}}")
add_executable(user main.c)
target_compile_options(user PRIVATE -Wall -Wextra -Wpedantic -Werror)
target_link_libraries(user PRIVATE {name}::{name})
"""
CMAKE_MAIN = """\
#include <stdio.h>
#include "{name}.h"
int main(void)
{{
    {name}_state s;
    int st = {name}_forward(400e3f, &s);
#ifdef __AVR__
    volatile int keep = st;
    (void)keep;
    for (;;) {{ }}
#else
    printf("%d %.9g\\n", st, (double)s.dl);
    return st;
#endif
}}
"""


@pytest.mark.parametrize("name", SHIPPED_FLOAT)
def test_cmake_project_adds_the_library_as_a_subdirectory(name, libs, tmp_path):
    cmake = _need("cmake", "cmake")
    proj = tmp_path / "proj"
    proj.mkdir()
    (proj / "CMakeLists.txt").write_text(CMAKE_USER.format(lib=libs[name].as_posix(), name=name, NAME=name.upper()))
    (proj / "main.c").write_text(CMAKE_MAIN.format(name=name))
    conf = _run([cmake, "-S", proj, "-B", tmp_path / "build", "-DCMAKE_BUILD_TYPE=Release",
                 "-DCMAKE_C_FLAGS=-Wall -Wextra -Wpedantic -Wdouble-promotion -Werror"])
    assert f"library {name} {elib.library_version(load(name))}" in conf.stdout
    _run([cmake, "--build", tmp_path / "build"])
    st, dl = _run([tmp_path / "build" / "user"]).stdout.split()
    ref = reference_at(Model(load(name)), np.array([4e5]))["dl"][0]
    assert int(st) == 0 and abs(float(dl) - ref) <= load(name).target.max_error * abs(ref) * 2
    # the same project for the Mega, with the toolchain file the library ships (README's CMake recipe)
    _need("avr-gcc", "gcc-avr avr-libc")
    tc = libs[name] / "cmake" / "avr-atmega2560.cmake"
    _run([cmake, "-S", proj, "-B", tmp_path / "avr", f"-DCMAKE_TOOLCHAIN_FILE={tc}", "-DCMAKE_BUILD_TYPE=MinSizeRel"])
    _run([cmake, "--build", tmp_path / "avr"])
    head = (tmp_path / "avr" / "user").read_bytes()[:20]
    assert head[:4] == b"\x7fELF" and int.from_bytes(head[18:20], "little") == 83, "not an AVR ELF (e_machine 83)"


# ============================================================================ the contract under the users' flags
@pytest.mark.parametrize("name", SHIPPED_FLOAT)
def test_contract_holds_under_gnu11_os_flto_on_the_avr(name, libs, tmp_path):
    """The exported src/ built into the AVR harness with -std=gnu11 -Os -flto (targets/avr ARDUINO_FLAGS)."""
    try:
        avr.check_toolchain()
    except avr.AvrToolchainMissing as exc:
        pytest.fail(str(exc), pytrace=False)
    sc, m = load(name), Model(load(name))
    src = libs[name] / "src"
    man = contract.read_manifest(src, name)
    grid = pressure_grid(sc, m, 64)
    bad = avr_report.bad_forward_inputs(sc)
    inv_bad = avr_report.bad_inverse_inputs(man["dl_min"], man["dl_max"])
    elf = avr.build_firmware(name, src, tmp_path, list(grid) + [x for _, x, _, _ in bad],
                             [float(F32(x)) for _, x in inv_bad], target=avr.ARDUINO_FLAGS)
    # built with LTO indeed: the model object holds LTO bytecode, no machine code
    sections = avr._sections(tmp_path / f"{name}_model.o")
    assert any(k.startswith(".gnu.lto_") for k in sections) and sections.get(".text", 0) == 0, sections
    run = avr.run_firmware_report(elf)
    fwd, rows_bad = run.forward[:len(grid)], run.forward[len(grid):]
    ref = reference_at(m, grid)
    for k in sc.outputs.fields:
        got = np.array([r[k] for r in fwd])
        err = float(np.max(np.abs(got - ref[k])) / np.max(np.abs(ref[k])))
        assert err <= sc.target.max_error, f"{name} {k}: {err:.3g} under the Arduino flags"
    keys = list(sc.outputs.fields) + ["stage"]
    at = {"p_min": fwd[0], "p_max": fwd[-1]}
    for (label, _, want, state), r in zip(bad, rows_bad):
        assert r["status"] == want, f"{name} forward({label}): status {r['status']}, want {want}"
        assert all(math.isfinite(r[k]) for k in sc.outputs.fields), f"{name} forward({label}): {r}"
        if state:
            assert {k: r[k] for k in keys} == {k: at[state][k] for k in keys}, f"{name} forward({label})"
    lo, hi = float(F32(sc.range.p_min)), float(F32(sc.range.p_max))
    for (label, _), r in zip(inv_bad, run.inverse):
        assert math.isfinite(r["p_i"]) and lo <= r["p_i"] <= hi, (label, r)
        if label in ("nan", "+inf", "-inf"):
            assert r["status"] == STATUS["NOT_FINITE"] and r["p_i"] == lo, (label, r)
        else:
            assert r["status"] == STATUS["UNREACHABLE"], (label, r)
    assert len(run.inverse) == len(inv_bad) and len(rows_bad) == len(bad)


def test_linked_footprint_gives_the_object_figures_without_lto(libs, tmp_path):
    """docs/avr.md's flash under the Arduino flags is measured in the linked image; with the default flags that
    method gives model_footprint's object figures (so the two columns compare like with like)."""
    try:
        avr.check_toolchain()
    except avr.AvrToolchainMissing as exc:
        pytest.fail(str(exc), pytrace=False)
    name = SHIPPED_FLOAT[0]
    src = libs[name] / "src"
    elf = avr.build_firmware(name, src, tmp_path, [0.0, 4e5], [])
    obj, linked = avr.model_footprint(name, src, tmp_path), avr.linked_footprint(name, src, tmp_path, elf)
    assert (linked["flash_bytes"], linked["ram_bytes"]) == (obj["flash_bytes"], obj["ram_bytes"])
    assert linked["flash_bytes"] > 1000 and f"{name}_forward" in {s["name"] for s in linked["symbols"]}


# ============================================================================ the command
def test_refusals_are_one_line(tmp_path, libs):
    other = tmp_path / "notalib"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    cases = [
        (("--scene", "eff3", "--arduino", tmp_path / "e"), "end-effector"),
        (("--arduino", tmp_path / "x"), "exactly one --scene"),
        (("--scene", "mpam60", "--scene", "mpam70", "--arduino", tmp_path / "x"), "exactly one --scene"),
        (("--scene", "mpam60", "--arduino", other), "not a library exported by mpam_codegen"),
    ]
    for args, words in cases:
        r = _cli("build", *args)
        lines = r.stderr.splitlines()
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], r.stderr
    assert [p.name for p in other.iterdir()] == ["keep.txt"] and (other / "keep.txt").read_text() == "mine"
    assert not (tmp_path / "e").exists() and not (tmp_path / "x").exists()


def test_re_export_replaces_the_folder_and_check_compares_it(libs, tmp_path):
    lib = tmp_path / "mpam60"
    shutil.copytree(libs["mpam60"], lib)
    assert _cli("build", "--scene", "mpam60", "--check", "--arduino", lib).returncode == 0
    (lib / "src" / "stray.c").write_text("int stray;\n")
    (lib / "library.json").write_text("{}\n")
    r = _cli("build", "--scene", "mpam60", "--check", "--arduino", lib)
    assert r.returncode == 2 and "library.json" in r.stderr and "stray.c" in r.stderr, r.stderr
    r = _cli("build", "--scene", "mpam60", "--arduino", lib)
    assert r.returncode == 0, r.stderr
    assert not (lib / "src" / "stray.c").exists()
    assert (lib / "library.json").read_bytes() == (libs["mpam60"] / "library.json").read_bytes()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".mpam_codegen.")]


def test_bootstrap_installs_what_these_tests_need():
    text = (ROOT / "tools" / "bootstrap").read_text()
    for pkg in ("arduino-builder", "arduino-core-avr", "cmake", "g++"):
        assert re.search(rf"need_apt=\"\$need_apt {re.escape(pkg)}\"", text), pkg


def _readme_section() -> str:
    text = (ROOT / "README.md").read_text()
    start = text.index("## Use it in your firmware project")
    end = text.index("\n## ", start + 3)
    return text[start:end]


def test_readme_has_the_three_recipes():
    sec = _readme_section()
    parts = re.split(r"^### ", sec, flags=re.M)[1:]
    assert [p.splitlines()[0] for p in parts] == ["Use it in an Arduino sketch", "Use it in a PlatformIO project",
                                                  "Use it in a CMake project"]
    for p in parts:  # each recipe: the export, and the avrdude line of docs/controller.md
        assert "python -m mpam_codegen build --scene my_mpam.toml --arduino" in p
        assert "avrdude -p atmega2560 -c wiring -P /dev/ttyACM0 -b 115200 -D -U flash:w:" in p
    assert "arduino-builder -compile" in parts[0] and "-DDECIMAL_DIG=__DECIMAL_DIG__" in parts[0]
    assert "board = megaatmega2560" in parts[1] and "symlink://" in parts[1]
    assert "add_subdirectory(third_party/mpam60)" in parts[2] and "avr-atmega2560.cmake" in parts[2]


def test_readme_sketch_compiles_with_arduino_builder(libs, tmp_path):
    """The sketch of README's Arduino recipe, as written there, against the exported mpam60."""
    _need("arduino-builder", arduino.PACKAGES)
    _need("simavr", "simavr")
    sec = _readme_section()
    code = re.search(r"```cpp\n(.*?)```", sec, flags=re.S).group(1)
    assert "#include <mpam60.h>" in code
    sk = tmp_path / "my_sketch"
    sk.mkdir()
    (sk / "my_sketch.ino").write_text(code)
    try:
        built = arduino.build_sketch(sk, tmp_path / "build", [libs["mpam60"].parent])
    except ToolMissing as exc:
        pytest.fail(str(exc), pytrace=False)
    assert not arduino.warnings_in(built.output, [sk, libs["mpam60"]])
    lines = arduino.run_sketch(built.elf, run_for=2.0)   # simavr's ADC: 0 -> below the range, status 1
    assert lines and all(re.fullmatch(r"-?\d+\.\d{3} 1", ln) for ln in lines), lines[:3]
