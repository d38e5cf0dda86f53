"""The surface a user meets (issue 9, part 7): every failure of a command is one line
``error: ...`` and exit status 2, never a traceback; builds write their pair atomically.

The command line runs as a subprocess, as a user runs it.  The read-only folder and the
full disk are real: a tmpfs mounted in a private mount namespace (``unshare --mount``; root
only, skipped otherwise), so nothing is left mounted should the test die.  Root ignores
permission bits, so ``chmod`` cannot make a folder read-only here; a read-only mount can.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest

from mpam_codegen.spec import Scene, SceneError, load
from mpam_codegen.spec.files import MAX_SCENE_BYTES

ROOT = Path(__file__).resolve().parents[1]
MPAM60 = (resources.files("mpam_codegen") / "scenes" / "mpam60.toml").read_text(encoding="utf-8")
EFF3 = (resources.files("mpam_codegen") / "scenes" / "eff3.toml").read_text(encoding="utf-8")
TMP_PREFIX = ".mpam_codegen."  # pipeline/files.py: the writer's temporaries
PREV_H, PREV_C = b"/* the previous mpam60.h */\n", b"/* the previous mpam60.c */\n"


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "MPAM_CODEGEN_DEBUG"}
    env["PYTHONPATH"] = str(ROOT)
    env.update(extra)
    return env


def cli(*args, env=None, timeout=300, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mpam_codegen", *map(str, args)], capture_output=True, text=True,
                          env=env or _env(), cwd=ROOT, timeout=timeout, **kw)


def one_error(r: subprocess.CompletedProcess, *parts: str) -> str:
    """Exit 2, exactly one line on stderr, ``error: ...`` holding every part, no traceback."""
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1, r.stderr
    line = lines[0]
    assert line.startswith("error: "), line
    for p in parts:
        assert p in line, (p, line)
    assert r.returncode == 2, (r.returncode, line)
    return line


def _temporaries(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name.startswith(TMP_PREFIX))


# ============================================================================ scene files
def test_dev_zero_is_refused_without_reading_it():
    one_error(cli("solve", "--scene", "/dev/zero", "1e5", timeout=60), "error: /dev/zero: ", "character device")


def test_fifo_is_refused_without_opening_it(tmp_path):
    fifo = tmp_path / "scene.toml"
    os.mkfifo(fifo)  # nobody writes: an open() for reading would wait forever
    one_error(cli("solve", "--scene", fifo, "1e5", timeout=60), f"error: {fifo}: ", "FIFO")


def test_directory_is_refused(tmp_path):
    one_error(cli("solve", "--scene", tmp_path, "1e5"), f"error: {tmp_path}: ", "directory")


def test_missing_file(tmp_path):
    path = tmp_path / "absent.toml"
    one_error(cli("solve", "--scene", path, "1e5"), f"error: {path}: cannot be read (No such file or directory)")


def _padded(size: int) -> bytes:
    """mpam60.toml followed by TOML comment lines, exactly ``size`` bytes."""
    body = MPAM60.encode() + b"#"
    return body + b"x" * (size - len(body) - 1) + b"\n"


def test_size_limit_is_one_mib(tmp_path):
    at = tmp_path / "at_limit.toml"
    at.write_bytes(_padded(MAX_SCENE_BYTES))
    r = cli("solve", "--scene", at, "--json", "1e5")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert MAX_SCENE_BYTES == 1 << 20
    over = tmp_path / "over_limit.toml"
    over.write_bytes(_padded(MAX_SCENE_BYTES + 1))
    one_error(cli("solve", "--scene", over, "1e5"), f"error: {over}: is 1,048,577 bytes", "at most 1,048,576 bytes")


def _rchar() -> int:
    return int(re.search(r"^rchar: (\d+)$", Path("/proc/self/io").read_text(), re.M).group(1))


def test_read_is_bounded_when_stat_says_nothing():
    """/proc/kallsyms is a regular file whose stat size is 0 and whose text is megabytes: the size
    check before the read cannot see it, the bounded read must (and reads no more than 1 MiB + 1)."""
    path = Path("/proc/kallsyms")
    if not path.is_file() or not Path("/proc/self/io").is_file():
        pytest.skip("no /proc/kallsyms or /proc/self/io here")
    assert os.stat(path).st_size == 0
    with open(path, "rb") as f:
        size = sum(len(b) for b in iter(lambda: f.read(1 << 20), b""))
    if size <= 3 * MAX_SCENE_BYTES:
        pytest.skip(f"/proc/kallsyms holds only {size} bytes here")
    before = _rchar()
    with pytest.raises(SceneError) as exc:
        load(path)
    read = _rchar() - before
    assert str(exc.value).startswith(f"{path}: is more than 1,048,576 bytes"), str(exc.value)
    assert MAX_SCENE_BYTES < read < MAX_SCENE_BYTES + 65536, (read, size)
    one_error(cli("solve", "--scene", path, "1e5"), f"error: {path}: is more than 1,048,576 bytes")


def test_binary_file(tmp_path):
    path = tmp_path / "binary.toml"
    data = MPAM60.encode()
    path.write_bytes(data[:40] + b"\0" + data[40:])
    one_error(cli("solve", "--scene", path, "1e5"), f"error: {path}: is binary (a NUL byte at offset 40)")


def test_not_utf8_names_the_offset(tmp_path):
    path = tmp_path / "latin1.toml"
    text = MPAM60.replace("# The paper's", "# The paper\u00e9s")
    data = text.encode("latin-1")
    off = data.index(b"\xe9")
    path.write_bytes(data)
    one_error(cli("solve", "--scene", path, "1e5"), f"error: {path}: is not UTF-8 text (byte 0xe9 at offset {off}")


def test_not_toml(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text(MPAM60.replace("[range]", "[range"), encoding="utf-8")
    one_error(cli("solve", "--scene", path, "1e5"), f"error: {path}: is not valid TOML (", "line ")


# ============================================================================ values as given
def _scene_error(section: str, key: str, value) -> str:
    d = load("mpam60").to_dict()
    d[section][key] = value
    with pytest.raises(SceneError) as exc:
        Scene.from_dict(d, source="s.toml")
    return str(exc.value)


@pytest.mark.parametrize("section, key, value, bound", [
    ("actuator", "nu", 0.5000001, "must lie in (0, 0.5]"),
    ("actuator", "nu", math.nextafter(0.5, 1), "must lie in (0, 0.5]"),
    ("actuator", "alpha_deg", math.nextafter(89.5, 90), "must lie in [0.5, 89.5] degrees"),
    ("actuator", "E", math.nextafter(1e12, math.inf), "must lie in [1e3, 1e12] Pa"),
    ("actuator", "l0", math.nextafter(1e-4, 0), "must lie in [1e-4, 10] m"),
    ("range", "p_max", math.nextafter(1e9, math.inf), "must be at most 1e+09 Pa"),
    ("target", "max_error", math.nextafter(1.0, 2), "must lie in (0, 1)"),
])
def test_value_is_printed_as_given(section, key, value, bound):
    """The number printed is the number given (shortest round trip): one that breaks a bound
    never reads as one that meets it (0.5000001 is not shown as 0.5)."""
    msg = _scene_error(section, key, value)
    m = re.match(rf"s\.toml: \[{section}\] {key} = (\S+) (.*)$", msg)
    assert m, msg
    assert float(m.group(1)) == value and m.group(2).startswith(bound), msg


def test_value_as_given_through_the_cli(tmp_path):
    path = tmp_path / "nu.toml"
    path.write_text(MPAM60.replace("nu = 0.4999", "nu = 0.5000000000000001"), encoding="utf-8")
    one_error(cli("solve", "--scene", path, "1e5"), f"error: {path}: [actuator] nu = 0.5000000000000001 must lie in (0, 0.5]")


def test_derived_bounds_stay_on_their_side_of_the_value():
    """Bounds computed from other values (r_b - gap, 1e-9 r_b, ...) get as many digits as keep them
    on the side of the value they are on."""
    sc = load("mpam60")
    r_o = sc.actuator.r_b - sc.actuator.gap
    # r_i below r_b - gap, but by less than the 1e-6 of it the model needs
    r_i = r_o * (1 - 3e-7)
    msg = _scene_error("actuator", "r_i", r_i)
    m = re.fullmatch(r"s\.toml: \[actuator\] r_i = (\S+) must be below r_b - gap = (\S+) \(the tube's outer radius\) "
                     r"by at least 1e-6 of it, below (\S+)", msg)
    assert m, msg
    assert float(m.group(1)) == r_i and float(m.group(2)) > r_i and float(m.group(3)) <= r_i, msg
    # a gap just under 1e-9 r_b
    gap = math.nextafter(1e-9 * sc.actuator.r_b, 0)
    msg = _scene_error("actuator", "gap", gap)
    m = re.fullmatch(r"s\.toml: \[actuator\] gap = (\S+) must be 0 or at least 1e-9 r_b = (\S+) m", msg)
    assert m and float(m.group(1)) == gap and float(m.group(2)) > gap, msg


def test_effector_overlap_distances_read_as_they_compare(tmp_path):
    """MPAMs 3e-9 closer than their braids allow: the distance printed is below the one needed."""
    need = 2 * 0.55e-3
    offset = need / math.sqrt(3) * (1 - 3e-9)
    path = tmp_path / "close.toml"
    path.write_text(EFF3.replace("offset = 7.5e-3", f"offset = {offset!r}"), encoding="utf-8")
    with pytest.raises(SceneError) as exc:
        load(path)
    msg = str(exc.value)
    m = re.search(r"puts MPAMs 1 and 2 (\S+) m apart at offset = (\S+) m: they would overlap \(their braids need "
                  r"r_b \+ r_b = (\S+) m; with phases 120 deg apart the offset must be at least (\S+) m\)", msg)
    assert m, msg
    dist, off, needed, least = (float(g) for g in m.groups())
    assert off == offset and dist < needed and least > offset, msg


# ============================================================================ solve and its range
def test_solve_refuses_pressures_outside_the_range():
    line = one_error(cli("solve", "--scene", "mpam60", "1e5", "800000.0000000001"),
                     "800000.0000000001 Pa", "p_min = 0 to p_max = 800000 Pa", "--extrapolate")
    assert line.startswith("error: solve: pressure ")
    one_error(cli("solve", "--scene", "mpam60", "-1"), "finite and >= 0")
    one_error(cli("solve", "--scene", "mpam60", "nan"), "finite and >= 0", "nan")


def test_solve_extrapolate_marks_rows():
    r = cli("solve", "--scene", "mpam60", "--json", "--extrapolate", "1e5", "900e3", "800e3")
    assert r.returncode == 0, r.stderr
    assert [row["in_range"] for row in json.loads(r.stdout)] == [True, False, True]
    r = cli("solve", "--scene", "mpam60", "--extrapolate", "1e5", "900e3")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[1].split()[-2:] == ["in", "range"] and lines[2].split()[-1] == "yes" and lines[3].split()[-1] == "NO"
    # without --extrapolate the output is as before: no in_range key
    r = cli("solve", "--scene", "mpam60", "--json", "1e5")
    assert r.returncode == 0 and "in_range" not in json.loads(r.stdout)[0]


def test_effector_solve_range():
    one_error(cli("solve", "--scene", "eff3", "0", "0", "900e3"), "pressure 900000 Pa", "scenes/eff3.toml",
              "p_max = 800000 Pa")
    one_error(cli("solve", "--scene", "eff3", "1", "2"), "triples")
    r = cli("solve", "--scene", "eff3", "--json", "--extrapolate", "0", "0", "900e3", "0", "0", "1e5")
    assert r.returncode == 0, r.stderr
    assert [row["in_range"] for row in json.loads(r.stdout)] == [False, True]


def test_broken_pipe_is_one_line():
    p = subprocess.Popen([sys.executable, "-m", "mpam_codegen", "solve", "--scene", "mpam60", "1e5"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
    p.stdout.close()  # before the command has written anything
    err = p.stderr.read()
    p.wait(timeout=120)
    one_error(subprocess.CompletedProcess(p.args, p.returncode, "", err), "broken pipe")


def test_usage_errors_stay_argparse():
    r = cli("solve", "--scene", "mpam60", "abc")
    assert r.returncode == 2 and "usage:" in r.stderr and "invalid float value: 'abc'" in r.stderr
    assert "Traceback" not in r.stderr


# ============================================================================ toolchain, internal, interrupt
def test_missing_host_toolchain(tmp_path):
    r = cli("build", "--quiet", "--scene", "mpam60", "--out", tmp_path / "gen",
            env=_env(PATH="/nonexistent", MPAM_CODEGEN_CACHE="off"))
    one_error(r, "gcc not found (not on PATH); Debian: apt-get install gcc")
    assert list((tmp_path / "gen").iterdir()) == []


def test_missing_avr_toolchain(tmp_path):
    r = cli("avr", "--scene", "mpam60", "--out", tmp_path / "avr.md", env=_env(PATH="/nonexistent"))
    one_error(r, "not found (not on PATH); Debian: apt-get install gcc-avr avr-libc simavr")


def test_internal_error_is_one_line_and_traceback_on_request():
    code = "import sys; from mpam_codegen.cli import run; sys.exit(run(lambda: {}['absent']))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(), timeout=120)
    one_error(r, "error: internal error: KeyError: 'absent' (set MPAM_CODEGEN_DEBUG=1 for the traceback)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(MPAM_CODEGEN_DEBUG="1"),
                       timeout=120)
    assert r.returncode == 2 and "Traceback" in r.stderr
    assert r.stderr.splitlines()[-1].startswith("error: internal error: KeyError")


def test_interrupt_exits_130(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "mpam_codegen", "build", "--scene", "mpam60", "--out", tmp_path / "gen"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         env=_env(MPAM_CODEGEN_CACHE="off"))
    first = p.stderr.readline()  # the build has started (inside main)
    assert first.startswith("[mpam60] "), first
    p.send_signal(signal.SIGINT)
    out, rest = p.communicate(timeout=120)
    err = first + rest
    assert p.returncode == 130, err
    assert "Traceback" not in err
    assert [ln for ln in err.splitlines() if ln.startswith("error: ")] == ["error: interrupted"], err
    assert err.splitlines()[-1] == "error: interrupted"
    assert not (tmp_path / "gen" / "mpam60.h").exists()


# ============================================================================ --out and atomic writes
@pytest.fixture(scope="module")
def fresh(tmp_path_factory) -> dict[str, bytes]:
    """A build of mpam60 (cached under ~/.cache/mpam_codegen after the first): the pair a build writes."""
    d = tmp_path_factory.mktemp("fresh")
    r = cli("build", "--quiet", "--scene", "mpam60", "--out", d)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    return {n: (d / n).read_bytes() for n in ("mpam60.h", "mpam60.c", "mpam60.json")}


def test_out_is_a_file(tmp_path):
    f = tmp_path / "out"
    f.write_text("not a folder\n")
    one_error(cli("build", "--scene", "mpam60", "--out", f), f"error: {f}: is not a folder")
    one_error(cli("build", "--scene", "mpam60", "--out", f / "sub"), f"error: {f / 'sub'}: cannot be created")
    assert f.read_text() == "not a folder\n"


def test_build_replaces_the_previous_pair(tmp_path, fresh):
    out = tmp_path / "gen"
    out.mkdir()
    (out / "mpam60.h").write_bytes(PREV_H)
    (out / "mpam60.c").write_bytes(PREV_C)
    r = cli("build", "--quiet", "--scene", "mpam60", "--out", out, preexec_fn=lambda: os.umask(0o022))
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["mpam60.c", "mpam60.h", "mpam60.json"]  # no temporaries left
    for n, data in fresh.items():
        assert (out / n).read_bytes() == data
        assert stat.S_IMODE((out / n).stat().st_mode) == 0o644  # not mkstemp's 0600


def _previous_pair(out: Path) -> None:
    out.mkdir(exist_ok=True)
    (out / "mpam60.h").write_bytes(PREV_H)
    (out / "mpam60.c").write_bytes(PREV_C)


def test_failed_build_leaves_the_previous_pair(tmp_path):
    """A build that fails after emission (an explicit tier that misses its max_error)."""
    scene = tmp_path / "mpam60.toml"
    scene.write_text(MPAM60.replace('tier = "auto"', 'tier = "newton:0"').replace("max_error = 2e-6", "max_error = 1e-9"),
                     encoding="utf-8")
    out = tmp_path / "gen"
    _previous_pair(out)
    one_error(cli("build", "--quiet", "--scene", scene, "--out", out), f"error: {scene}: [target] max_error = 1e-09 "
              "is not met by tier = 'newton:0'")
    assert (out / "mpam60.h").read_bytes() == PREV_H and (out / "mpam60.c").read_bytes() == PREV_C
    assert sorted(p.name for p in out.iterdir()) == ["mpam60.c", "mpam60.h"]


def test_failed_rename_is_undone(tmp_path, fresh):
    """The second rename fails (mpam60.c is a folder) after the first went through: mpam60.h is put back."""
    out = tmp_path / "gen"
    out.mkdir()
    (out / "mpam60.h").write_bytes(PREV_H)
    (out / "mpam60.c").mkdir()
    (out / "mpam60.c" / "keep").write_text("x")
    one_error(cli("build", "--quiet", "--scene", "mpam60", "--out", out), f"error: {out / 'mpam60.c'}: Is a directory")
    assert (out / "mpam60.h").read_bytes() == PREV_H
    assert (out / "mpam60.c" / "keep").read_text() == "x"
    assert _temporaries(out) == [] and sorted(p.name for p in out.iterdir()) == ["mpam60.c", "mpam60.h"]


# --------------------------------------------------------------------- a tmpfs of our own
DRIVER = r"""
import json, os, subprocess, sys
cfg = json.loads(sys.argv[1])
d = cfg["dir"]
subprocess.run(["mount", "-t", "tmpfs", "-o", "size=%d,mode=0755" % cfg["size"], "tmpfs", d], check=True)
for name, data in cfg["files"].items():
    with open(os.path.join(d, name), "wb") as f:
        f.write(bytes.fromhex(data))
if cfg.get("leave") is not None:  # fill the disk, then free `leave` bytes
    with open(os.path.join(d, "filler"), "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError:
            pass
        f.truncate(max(0, f.tell() - cfg["leave"]))
if cfg.get("ro"):
    subprocess.run(["mount", "-o", "remount,ro", d], check=True)
st = os.statvfs(d)
r = subprocess.run([sys.executable, "-m", "mpam_codegen"] + cfg["argv"], capture_output=True, text=True)
files = {n: open(os.path.join(d, n), "rb").read().hex() for n in sorted(os.listdir(d)) if n != "filler"}
print(json.dumps({"rc": r.returncode, "stdout": r.stdout, "stderr": r.stderr, "files": files,
                  "free": st.f_bavail * st.f_frsize}))
"""


def _in_own_tmpfs(d: Path, argv, size: int, files: dict[str, bytes], leave=None, ro=False) -> dict:
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("mount") is None:
        pytest.skip("needs root and unshare(1) to mount a tmpfs in a private mount namespace")
    probe = subprocess.run(["unshare", "--mount", "--propagation", "private", "mount", "-t", "tmpfs", "tmpfs", str(d)],
                           capture_output=True, text=True, timeout=60)
    if probe.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {probe.stderr.strip()}")
    cfg = {"dir": str(d), "size": size, "files": {k: v.hex() for k, v in files.items()}, "leave": leave, "ro": ro,
           "argv": [str(a) for a in argv]}
    r = subprocess.run(["unshare", "--mount", "--propagation", "private", sys.executable, "-c", DRIVER, json.dumps(cfg)],
                       capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    res["files"] = {k: bytes.fromhex(v) for k, v in res["files"].items()}
    assert list(d.iterdir()) == []  # the tmpfs lived in its own namespace only
    return res


def test_full_disk_leaves_the_previous_pair(tmp_path, fresh):
    """Room for the new header but not the new source: the write fails on mpam60.c; the previous
    pair is byte-identical and no temporary is left.  (Written in place, the new header would
    have fitted where the old one was, and the old source would have been cut short.)"""
    d = tmp_path / "disk"
    d.mkdir()
    assert len(fresh["mpam60.h"]) <= 4096 < len(fresh["mpam60.c"]) - 2 * 4096
    res = _in_own_tmpfs(d, ["build", "--quiet", "--scene", "mpam60", "--out", d], 256 * 1024,
                        {"mpam60.h": PREV_H, "mpam60.c": PREV_C}, leave=2 * 4096)
    assert res["free"] == 2 * 4096
    r = subprocess.CompletedProcess([], res["rc"], res["stdout"], res["stderr"])
    one_error(r, f"error: {d / 'mpam60.c'}: No space left on device")
    assert res["files"] == {"mpam60.h": PREV_H, "mpam60.c": PREV_C}  # and nothing else: no temporaries


def test_read_only_out(tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    res = _in_own_tmpfs(d, ["build", "--quiet", "--scene", "mpam60", "--out", d], 64 * 1024,
                        {"mpam60.h": PREV_H, "mpam60.c": PREV_C}, ro=True)
    one_error(subprocess.CompletedProcess([], res["rc"], res["stdout"], res["stderr"]),
              f"error: {d}: cannot be written (Read-only file system)")
    assert res["files"] == {"mpam60.h": PREV_H, "mpam60.c": PREV_C}
    res = _in_own_tmpfs(d, ["build", "--quiet", "--scene", "mpam60", "--out", d / "sub"], 64 * 1024, {}, ro=True)
    one_error(subprocess.CompletedProcess([], res["rc"], res["stdout"], res["stderr"]),
              f"error: {d / 'sub'}: cannot be created (Read-only file system)")
