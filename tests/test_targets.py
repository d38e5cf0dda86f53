"""Targets (issue 9, part 2): the registry, the scene's ``[target] mcu``, the one subprocess runner,
the one UART parser, the one status table, and "a build needs Python and a C compiler".

Fast: the only compilations are the toy scenes of the last tests (one host harness, one AVR
firmware image). AVR tests fail, in one line, without the AVR toolchain.
"""
from __future__ import annotations

import ast
import os
import re
import threading
import time
from pathlib import Path

import pytest

from mpam_codegen import spec, targets
from mpam_codegen.spec import EffectorScene, Scene, SceneError, contract, load
from mpam_codegen.targets import avr, host, runner
from mpam_codegen.targets.avr import uart

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "mpam_codegen"


# --------------------------------------------------------------------------- registry
def test_registry_has_one_target_per_scene_mcu():
    assert set(targets.TARGETS) == set(spec.MCUS) == {"host", "atmega2560"}
    for name, t in targets.TARGETS.items():
        assert t.name == name and targets.get(name) is t
        assert set(t.reals) == set(spec.MCUS[name]), f"{name}: target and scene validator disagree on reals"
        for f in t.harness:
            assert (t.folder / f).is_file(), f"{name}: harness file {f} missing"
    assert targets.get("host") is host.TARGET and targets.get("atmega2560") is avr.TARGET
    with pytest.raises(KeyError, match="known: host, atmega2560"):
        targets.get("cortex-m4")


def test_target_of_a_scene_follows_its_mcu():
    sc = load("mpam60")
    assert targets.of(sc) is avr.TARGET
    assert targets.of(sc.changed("target", real="double")) is host.TARGET
    assert targets.of(sc.changed("target", mcu="host")) is host.TARGET
    assert targets.of(load("eff3")) is avr.TARGET


def test_flags_are_those_the_cycle_figures_were_measured_with():
    """The compile commands of docs/avr.md and docs/bench.md (changing them changes cycles or ns)."""
    assert avr.TARGET.flags() == ["-mmcu=atmega2560", "-Os", "-std=c99", "-fstack-usage", "-DF_CPU=16000000UL",
                                  "-Wall", "-Wextra", "-Wdouble-promotion", "-Werror"]
    assert avr.TARGET.ldflags == ("-mmcu=atmega2560",) and avr.TARGET.ldlibs == ("-lm",)
    assert avr.TARGET.run_command(Path("/x/fw.elf")) == ["simavr", "-m", "atmega2560", "-f", "16000000", "/x/fw.elf"]
    assert host.TARGET.flags() == ["-O2", "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Wdouble-promotion",
                                   "-Werror"]
    assert host.TARGET.flags(sanitize=True)[-3:] == ["-fsanitize=address,undefined", "-fno-sanitize-recover=all",
                                                     "-g"]
    assert host.TARGET.run_command(Path("/x/h")) == ["/x/h"]
    with pytest.raises(ValueError, match="no sanitizer"):
        avr.TARGET.flags(sanitize=True)


def test_no_makefile_inside_the_package():
    """The package compiles its harnesses from Python; c_harness/ keeps the user's Makefiles."""
    found = [p.relative_to(ROOT) for p in PKG.rglob("*") if p.name == "Makefile" or p.suffix == ".mk"]
    assert not found, found
    # one harness C file per target, serving actuator and effector; the host's bench, its exhaustive
    # sweep and its contract harness (docs/verify.md); one harness per target for q15 builds (docs/q15.md)
    assert sorted(p.name for p in (PKG / "targets").rglob("*.c")) == ["bench.c", "contract.c", "harness.c",
                                                                      "harness.c", "harness_q15.c",
                                                                      "harness_q15.c", "sweep.c"]


# --------------------------------------------------------------------------- [target] mcu
def _data(**target) -> dict:
    d = load("mpam60").to_dict()
    d["target"] = target
    return d


def test_mcu_defaults_follow_real():
    assert Scene.from_dict(_data()).target.mcu == "atmega2560"
    assert Scene.from_dict(_data(real="float")).target.mcu == "atmega2560"
    assert Scene.from_dict(_data(real="double")).target.mcu == "host"
    assert load("mpam60").target.mcu == "atmega2560"  # shipped scenes keep loading unchanged
    assert spec.DEFAULT_MCU == {"float": "atmega2560", "double": "host", "q15": "atmega2560"}


def test_mcu_explicit_values():
    assert Scene.from_dict(_data(real="float", mcu="host")).target.mcu == "host"
    assert Scene.from_dict(_data(real="double", mcu="host")).target.mcu == "host"
    assert Scene.from_dict(_data(real="float", mcu="atmega2560")).target.mcu == "atmega2560"


def test_double_on_the_atmega2560_is_refused_with_the_reason():
    with pytest.raises(SceneError) as ei:
        Scene.from_dict(_data(real="double", mcu="atmega2560"), source="x.toml")
    msg = str(ei.value)
    assert msg.startswith("x.toml: [target] real = 'double'") and "mcu = 'atmega2560'" in msg
    assert "avr-gcc's double is 32 bits" in msg and "\n" not in msg


@pytest.mark.parametrize("bad", ["avr", "ATmega2560", "", 2560, ["host"], None])
def test_unknown_mcu_is_refused(bad):
    with pytest.raises(SceneError, match=r"\[target\] mcu = .* must be one of atmega2560, host"):
        Scene.from_dict(_data(mcu=bad))


def test_mcu_in_to_dict_and_round_trip():
    for sc in (load("mpam60"), load("mpam60").changed("target", mcu="host"),
               load("mpam60").changed("target", real="double")):
        d = sc.to_dict()
        assert d["target"]["mcu"] == sc.target.mcu
        assert Scene.from_dict(d, source=sc.source) == sc
    e = load("eff3")
    assert e.to_dict()["target"]["mcu"] == "atmega2560"
    assert EffectorScene.from_dict(e.to_dict(), source=e.source) == e


def test_changing_real_moves_a_default_mcu_and_keeps_an_explicit_one():
    sc = load("mpam60")
    assert sc.changed("target", real="double").target.mcu == "host"
    assert sc.changed("target", real="double").changed("target", real="float").target.mcu == "atmega2560"
    on_host = sc.changed("target", mcu="host")
    assert on_host.changed("target", real="double").target.mcu == "host"
    with pytest.raises(SceneError, match="32 bits"):
        sc.changed("target", real="double", mcu="atmega2560")
    e = load("eff3").changed("target", real="double")
    assert e.target.mcu == "host" and all(a.target.mcu == "host" for a in e.actuator_scenes())
    assert all(a.target.mcu == "atmega2560" for a in load("eff3").actuator_scenes())


def test_mcu_from_a_toml_file(tmp_path):
    text = (ROOT / "mpam_codegen" / "scenes" / "mpam60.toml").read_text()
    assert "mcu" not in text
    f = tmp_path / "m.toml"
    f.write_text(text.replace('real = "float"', 'real = "float"\nmcu = "host"'))
    assert load(f).target.mcu == "host"
    f.write_text(text.replace('real = "float"', 'real = "double"\nmcu = "atmega2560"'))
    with pytest.raises(SceneError, match=re.escape(f"{f}: [target] real = 'double' cannot run on mcu")):
        load(f)


# --------------------------------------------------------------------------- the runner
def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie waiting for a reaper counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_timeout_kills_the_whole_process_group():
    """A child that spawns a grandchild sleeping forever: both are gone after the timeout, and the
    call returns promptly although the grandchild held the output pipe (run in a thread, so that
    a runner killing the child alone makes this test fail instead of hanging)."""
    got: list = []

    def call():
        try:
            runner.run(["sh", "-c", "sleep 1000 & echo $!; wait"], timeout=1.0)
        except runner.Timeout as exc:
            got.append(exc)

    t0 = time.monotonic()
    th = threading.Thread(target=call, daemon=True)
    th.start()
    th.join(15)
    assert not th.is_alive(), "run() did not return 14 s after its 1 s timeout"
    assert got, "no Timeout raised"
    assert time.monotonic() - t0 < 10
    exc = got[0]
    pid = int(exc.stdout.split()[0])
    deadline = time.monotonic() + 5
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pid), f"grandchild {pid} survived the timeout"
    assert "timeout after 1 s" in str(exc) and "\n" not in str(exc)


def test_clean_environment(monkeypatch):
    monkeypatch.setenv("MPAM_TEST_LEAK", "1")
    monkeypatch.setenv("CFLAGS", "-O0")
    monkeypatch.setenv("ASAN_OPTIONS", "halt_on_error=0")
    env = dict(line.split("=", 1) for line in runner.run(["env"], timeout=10).stdout.splitlines())
    assert env == {"PATH": os.environ["PATH"], "LANG": "C"}
    env = dict(line.split("=", 1) for line in runner.run(["env"], timeout=10, sanitizer=True).stdout.splitlines())
    assert env == {"PATH": os.environ["PATH"], "LANG": "C", **runner.SANITIZER_ENV}


def test_run_returns_status_and_output():
    r = runner.run(["sh", "-c", "cat; echo err >&2; exit 3"], input="in\n", timeout=10)
    assert (r.returncode, r.stdout, r.stderr) == (3, "in\n", "err\n")


def _path_with(tmp_path: Path, tools) -> str:
    d = tmp_path / "bin"
    d.mkdir(exist_ok=True)
    for t in tools:
        src = runner.which(t)
        assert src, f"{t} is needed for this test"
        (d / t).symlink_to(src)
    return str(d)


def test_tool_missing_is_one_line_naming_the_debian_packages(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))          # an empty directory
    with pytest.raises(runner.ToolMissing) as ei:
        runner.run(["avr-gcc", "--version"])
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith("avr-gcc not found")
    assert msg.endswith("apt-get install gcc-avr avr-libc simavr")
    with pytest.raises(avr.AvrToolchainMissing) as ei:
        avr.check_toolchain()
    assert isinstance(ei.value, runner.ToolMissing) and "\n" not in str(ei.value)
    assert "apt-get install gcc-avr avr-libc simavr" in str(ei.value)
    with pytest.raises(runner.ToolMissing, match="^gcc not found.*apt-get install gcc$"):
        runner.run(["gcc", "--version"])


def test_tool_missing_names_the_one_missing_tool(tmp_path, monkeypatch):
    """PATH has simavr and binutils-avr but not avr-gcc: the message names avr-gcc alone."""
    path = _path_with(tmp_path, ("avr-size", "avr-nm", "avr-objdump", "simavr"))
    monkeypatch.setenv("PATH", path)
    with pytest.raises(avr.AvrToolchainMissing) as ei:
        avr.build_firmware("toy", tmp_path, tmp_path / "out", [1.0])
    msg = str(ei.value)
    assert msg == "avr-gcc not found (not on PATH); Debian: apt-get install gcc-avr avr-libc simavr", msg


# --------------------------------------------------------------------------- the UART parser
def _simavr(*lines: str) -> str:
    """What simavr 1.6 prints for UART0 text: green chunks, '\\n' shown as '.'."""
    text = "".join(f"{ln}." for ln in lines)
    return "Loaded 1234 bytes\n" + "".join(f"\x1b[32m{text[i:i + 40]}\n\x1b[0m" for i in range(0, len(text), 40))


ACT = (uart.Layout(("stage",), ("dl", "beta")), uart.Layout((), ("p_i",)))


def test_uart_parse_rows_calibration_stack():
    out = _simavr("o 12 14 40", "f 0 1 3f800000 c0000000 1234", "i 4 7f800000 99", "s 300 120", "done")
    r = uart.parse(out, *ACT)
    assert r.forward == [{"status": 0, "stage": 1, "dl": 1.0, "beta": -2.0, "cycles": 1234}]
    assert r.inverse == [{"status": 4, "p_i": float("inf"), "cycles": 99}]
    assert r.overhead == (12, 14, 40) and r.stack == (300, 120)
    eff = uart.Layout((), ("x", "y", "z")), uart.Layout((), ("p1", "p2", "p3"))
    r = uart.parse(_simavr("f 2 00000000 3f800000 40000000 7", "done"), *eff)
    assert r.forward == [{"status": 2, "x": 0.0, "y": 1.0, "z": 2.0, "cycles": 7}]


@pytest.mark.parametrize("lines,match", [
    (("f 0 1 3f800000 1234", "done"), "expected 6 tokens"),
    (("f 0 1 3f80000g c0000000 1", "done"), "bad hex32"),
    (("e inverse not available", "done"), "firmware error"),
    (("f 0 1 3f800000 c0000000 1234",), "did not print 'done'"),
])
def test_uart_parse_errors(lines, match):
    with pytest.raises(uart.UartError, match=match):
        uart.parse(_simavr(*lines), *ACT)


def test_one_uart_parser():
    """The AVR drivers (actuator and effector) parse through targets/avr/uart.py only."""
    for f in PKG.rglob("*.py"):
        if f.name == "uart.py":
            continue
        assert "\\x1b[32m" not in f.read_text(encoding="utf-8"), f"{f}: its own simavr output parser"


# --------------------------------------------------------------------------- one status table
def test_one_status_table():
    assert dict(contract.STATUS) == {"OK": 0, "BELOW_RANGE": 1, "ABOVE_RANGE": 2, "NOT_FINITE": 3,
                                     "UNREACHABLE": 4}
    doc = (ROOT / "docs" / "contract.md").read_text(encoding="utf-8")
    assert {k: int(v) for k, v in re.findall(r"#define <NAME>_([A-Z_]+)\s+(\d+)\s", doc)
            if k in contract.STATUS} == dict(contract.STATUS)
    for h in sorted((ROOT / "generated").glob("*.h")):
        up = h.stem.upper()
        got = {k: int(v) for k, v in re.findall(rf"^#define\s+{up}_([A-Z_]+)\s+(\d+)\b", h.read_text(), flags=re.M)
               if k in contract.STATUS}
        real = contract.read_manifest(ROOT / "generated", h.stem)["real"]
        assert got == dict(contract.status_of(real)), h.name  # a q15 build has OK and UNREACHABLE only
    # no second copy of the table in the package or the test helpers
    copies = [str(f.relative_to(ROOT)) for f in [*PKG.rglob("*.py"), ROOT / "tests" / "c_helpers.py"]
              if f.name != "contract.py" and re.search(r"""["']UNREACHABLE["']\s*:\s*4""", f.read_text())]
    assert not copies, copies


# --------------------------------------------------------------------------- one runner
#: modules still running a program themselves (owned elsewhere; see docs/targets.md)
RUNNER_EXCEPTIONS: set[str] = set()


def test_subprocesses_go_through_the_runner():
    own = []
    for f in PKG.rglob("*.py"):
        rel = str(f.relative_to(ROOT))
        if rel == "mpam_codegen/targets/runner.py" or rel in RUNNER_EXCEPTIONS:
            continue
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) else []
            if "subprocess" in names:
                own.append(rel)
    assert not own, f"modules running subprocesses outside targets/runner.py: {own}"


# --------------------------------------------------------------------------- Python and a C compiler
TOY_H = """\
#ifndef T_H
#define T_H
typedef float t_real;
typedef struct { t_real dl; unsigned char stage; } t_state;
%s
#define T_P_MIN 0.0f
#define T_P_MAX 1.0e5f
#define T_FIELD_LIST MPAM_FIELD(dl)
#define T_NFIELDS 1
#define T_HAS_INVERSE 0
int t_forward(t_real p_i, t_state *out);
#endif
""" % "\n".join(f"#define T_{k} {v}" for k, v in contract.STATUS.items())
TOY_C = """\
#include "t.h"
int t_forward(t_real p_i, t_state *out)
{
    out->stage = 0;
    out->dl = 2.0f * p_i;
    return p_i > T_P_MAX ? T_ABOVE_RANGE : T_OK;
}
"""


def _toy(tmp_path: Path) -> Path:
    gen = tmp_path / "gen"
    gen.mkdir()
    (gen / "t.h").write_text(TOY_H)
    (gen / "t.c").write_text(TOY_C)
    (gen / "t.json").write_text(contract.manifest_text(  # what a build would record beside the pair
        {"manifest": contract.MANIFEST_VERSION, "kind": "actuator", "name": "t", "fields": ["dl"],
         "inverse": False, "real": "float"}))
    return gen


def test_host_build_needs_gcc_not_make(tmp_path, monkeypatch):
    """PATH holds gcc and the binutils it calls (as, ld) and nothing else: no make."""
    if host.TARGET.missing_tools():
        pytest.fail("gcc not found; Debian: apt-get install gcc", pytrace=False)
    gen = _toy(tmp_path)
    monkeypatch.setenv("PATH", _path_with(tmp_path, ("gcc", "as", "ld")))
    assert runner.which("make") is None
    exe = host.build_harness("t", gen, tmp_path / "b")
    assert host.run_forward(exe, [1.5, 2e5]) == [{"status": contract.OK, "stage": 0, "dl": 3.0},
                                                 {"status": contract.ABOVE_RANGE, "stage": 0, "dl": 4e5}]


def test_avr_build_needs_the_avr_toolchain_not_make(tmp_path, monkeypatch):
    """PATH holds the AVR toolchain and simavr only: the firmware builds and runs without make."""
    try:
        avr.check_toolchain()
    except avr.AvrToolchainMissing as exc:
        pytest.fail(str(exc), pytrace=False)
    gen = _toy(tmp_path)
    monkeypatch.setenv("PATH", _path_with(tmp_path, avr.REQUIRED_TOOLS))
    assert runner.which("make") is None
    fwd, inv = avr.run_firmware(avr.build_firmware("t", gen, tmp_path / "avr", [1.5, 2e5]))
    assert [(r["status"], r["dl"]) for r in fwd] == [(contract.OK, 3.0), (contract.ABOVE_RANGE, 4e5)]
    assert inv == [] and all(r["cycles"] > 0 for r in fwd)
