"""The tool as a user installs it: a wheel built from the repository, in a fresh venv, run from elsewhere.

Issue 9, "Installable": a wheel built from this repository and installed into a new
virtual environment runs ``mpam-codegen build --scene my.toml --out DIR`` from a folder
outside the checkout, with no avr-gcc and no simavr on PATH (only Python and a C
compiler), and whatever C the package compiles (the host harness) ships inside it.

The venv is made without access to the checkout (no editable install, no PYTHONPATH,
cwd a temporary folder); the dependencies come from the package index like a user's,
through pip's cache after the first run.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: tools the build may use: Python's own, a C compiler and the binutils it calls
HOST_TOOLS = ("gcc", "cc", "as", "ld", "ld.bfd", "ld.gold", "collect2")

USER_SCENE = """\
name = "mine"
[actuator]
E = 1.1e6
nu = 0.5
r_i = 0.3e-3
r_b = 0.6e-3
gap = 0.01e-3
alpha_deg = 33.0
l0 = 45e-3
[range]
p_min = 20e3
p_max = 500e3
[outputs]
fields = ["dl", "ddl_dp"]
inverse = true
[target]
real = "float"
"""


def _run(cmd, **kw):
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=900, **kw)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} exited {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(venv python, a PATH with only Python and the host C compiler) after installing the wheel."""
    tmp = tmp_path_factory.mktemp("install")
    dist = tmp / "dist"
    # built from a copy of the sources, so the checkout gets no build/ or egg-info/ of setuptools'
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "__pycache__", "build", "*.egg-info",
                                                             ".pytest_cache", ".hypothesis"))
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", dist, src])
    wheels = list(dist.glob("mpam_codegen-*.whl"))
    assert len(wheels) == 1, wheels
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", venv])
    py = venv / "bin" / "python"
    _run([py, "-m", "pip", "install", "-q", wheels[0]], cwd=tmp)
    tools = tmp / "bin"
    tools.mkdir()
    for t in HOST_TOOLS:
        w = shutil.which(t)
        if w:
            (tools / t).symlink_to(w)
    path = f"{venv / 'bin'}{os.pathsep}{tools}"
    return py, path, wheels[0], tmp


def test_wheel_ships_the_c_it_compiles(installed):
    """Harness C and templates are inside the wheel; nothing from c_harness/ (that is the user's)."""
    _, _, wheel, _ = installed
    names = zipfile.ZipFile(wheel).namelist()
    assert "mpam_codegen/targets/host/harness.c" in names
    assert "mpam_codegen/targets/avr/harness.c" in names
    assert any(n.startswith("mpam_codegen/emit/templates/") for n in names)
    assert "mpam_codegen/scenes/mpam60.toml" in names
    assert not [n for n in names if n.startswith("c_harness/") or n.startswith("tests/")]


def test_build_from_the_wheel_outside_the_checkout_without_avr_tools(installed):
    py, path, _, tmp = installed
    env = {"PATH": path, "HOME": os.environ.get("HOME", str(tmp)), "LANG": "C.UTF-8",
           "MPAM_CODEGEN_CACHE": str(tmp / "cache")}
    for tool in ("avr-gcc", "simavr", "make"):
        assert shutil.which(tool, path=path) is None, f"{tool} is on the test PATH"
    work = tmp / "elsewhere"
    work.mkdir()
    (work / "my.toml").write_text(USER_SCENE)
    r = _run([Path(py).parent / "mpam-codegen", "build", "--scene", "my.toml", "--out", "out"], cwd=work, env=env)
    h, c = work / "out" / "mine.h", work / "out" / "mine.c"
    assert h.is_file() and c.is_file(), r.stderr
    assert "mine_forward" in h.read_text()
    # the installed package is the one that ran, not the checkout
    r = _run([py, "-c", "import mpam_codegen, sys; print(mpam_codegen.__file__)"], cwd=work, env=env)
    assert str(ROOT) not in r.stdout and "site-packages" in r.stdout
    # the emitted pair compiles with the strict flags of the contract
    _run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Wdouble-promotion", "-Werror", "-c",
          c, "-o", work / "mine.o"], cwd=work, env=env)
    # a shipped scene by name works from there too; with this session's build cache (the cache key is the
    # package's file contents, the same in the wheel), so the every-float sweep of mpam60 runs once a session
    env2 = {**env, "MPAM_CODEGEN_CACHE": os.environ.get("MPAM_CODEGEN_CACHE", str(Path.home() / ".cache" / "mpam_codegen"))}
    _run([py, "-m", "mpam_codegen", "build", "--scene", "mpam60", "--out", "out2"], cwd=work, env=env2)
    assert (work / "out2" / "mpam60.c").read_bytes() == (ROOT / "generated" / "mpam60.c").read_bytes()
