"""Issue 9 (5, 7): C text only in the emitter's templates, tiers that describe themselves, the
end-effector emitted from its actuators' data, scene names, and a cached build equal to a fresh one.

* every template renders with StrictUndefined: a value the emitter forgot is an error, not an empty
  string in the C;
* the header's tier line is what the tier says of itself (``Tier.describe``);
* the end-effector's C depends on its actuators' emission data only: with their header and source
  text replaced, it is byte for byte the same; each actuator block is the actuator's own rendering
  (static, CasADi internals under ``<name>_ca_``); a generic-tier effector (CasADi keeps sparsity
  patterns ``casadi_s1``, ... there, which a rename to ``<name>_s1`` used to collide with the stage
  function) compiles warning-free, and its object holds the prefixed internals;
* the files name the scene, not the path it was read from: two spellings of one file emit the
  same bytes and share one cache key; ``build --check`` passes for another spelling;
* a scene name that would collide with generated or library symbols is refused with file, key,
  value and reason; other unusual names compile (host harness, strict flags);
* ``build_scene`` from the cache returns what the fresh build returned.
"""
from __future__ import annotations

import dataclasses
import re
import shutil
import subprocess
from pathlib import Path

import jinja2
import pytest

from mpam_codegen.emit import actuator as ea
from mpam_codegen.emit import effector as eb
from mpam_codegen.emit.render import environment, render
from mpam_codegen.physics import effector as ef
from mpam_codegen.physics.model import Model
from mpam_codegen.pipeline import actuator as pa
from mpam_codegen.pipeline.build import build_scenes
from mpam_codegen.spec import EffectorScene, Scene, SceneError, load
from mpam_codegen.targets import host as vh
from mpam_codegen.tiers import make_tier

TEMPLATES = Path(ea.__file__).resolve().parent / "templates"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Wdouble-promotion", "-Werror"]
HAVE_GCC = shutil.which("gcc") is not None and shutil.which("make") is not None
needs_gcc = pytest.mark.skipif(not HAVE_GCC, reason="gcc and make are required")
QUIET = lambda s: None  # noqa: E731


def _scene(name: str = "tt", tier: str = "newton", real: str = "double", **outputs) -> Scene:
    sc = load("mpam60").changed("target", tier=tier, real=real,
                                max_error=1e-12 if real == "double" else 2e-6)
    if outputs:
        sc = sc.changed("outputs", **outputs)
    return sc.changed(name=name)


def _toml(name: str, fields: str, inverse: str) -> str:
    """The shipped mpam60.toml as a user's double newton-tier scene ``name``."""
    text = (Path(pa.__file__).resolve().parents[1] / "scenes" / "mpam60.toml").read_text()
    for old, new in (('name = "mpam60"', f'name = "{name}"'), ('real = "float"', 'real = "double"'),
                     ('tier = "auto"', 'tier = "newton"'), ("max_error = 2e-6", "max_error = 1e-12"),
                     ('fields = ["dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp"]', f"fields = {fields}"),
                     ("inverse = true", f"inverse = {inverse}")):
        assert old in text, old
        text = text.replace(old, new)
    return text


def _compile(c_file: Path, include: Path, cc: str = "gcc", opt: str = "-O1") -> Path:
    obj = c_file.with_suffix(".o")
    r = subprocess.run([cc, *STRICT, opt, "-I", str(include), "-c", str(c_file), "-o", str(obj)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"{cc} {c_file.name}:\n{r.stderr}"
    return obj


# ============================================================================ templates
def test_templates_are_jinja_and_strict():
    names = sorted(p.name for p in TEMPLATES.iterdir() if p.is_file())
    assert names and all(n.endswith(".j2") for n in names), names
    env = environment()
    assert env.undefined is jinja2.StrictUndefined and env.keep_trailing_newline
    em = ea.emit_scene(_scene())
    broken = dataclasses.asdict(em.code)
    del broken["p_max_lit"]
    with pytest.raises(jinja2.UndefinedError):
        render("actuator.h.j2", a=broken, static=False, casadi_prefix=None)
    # the data renders to exactly what emit_scene returned
    assert ea.render_actuator(em.code) == (em.header, em.source)


def test_no_string_template_left():
    pkg = TEMPLATES.parent
    for py in pkg.glob("*.py"):
        text = py.read_text(encoding="utf-8")
        assert "string import Template" not in text and "Template(" not in text, py.name


# ============================================================================ tiers
@pytest.mark.parametrize("tier", ["generic", "newton", "newton:1", "surrogate"])
def test_header_tier_line_is_the_tiers_description(tier):
    sc = _scene(tier=tier, real="float")
    m = Model(sc)
    t = make_tier(sc, m, tier)
    h = ea.emit_scene(sc, m, t).header
    block = re.search(r"^ \*   tier      (.*?)\n \*   real", h, flags=re.S | re.M).group(1)
    said = " ".join(line.strip(" *") for line in block.splitlines())
    assert said == t.describe()
    assert t.describe().startswith(t.name + " (")
    # float newton: a node table and one step (issue 14); newton:N: the rational guess and N steps
    words = {"generic": "fast_newton", "newton": "nodes on the branch", "newton:1": "safeguarded Newton",
             "surrogate": "pieces x degree"}
    assert words[tier] in t.describe()


# ============================================================================ the effector from data
@pytest.fixture(scope="module")
def eff_double(tmp_path_factory):
    """eff3 with two distinct actuators, double, tier generic: emitted (actuators unmeasured)."""
    e = load("eff3")
    d = e.to_dict()
    a = d.pop("actuator")
    d["actuators"] = [a, dict(a, l0=0.05), a]
    d["name"] = "effg"
    d["target"] = {"real": "double", "tier": "generic", "max_error": 1e-10}
    e = EffectorScene.from_dict(d, source="effg.toml")
    m = ef.EffectorModel(e)
    work = tmp_path_factory.mktemp("effg")
    ems = [pa.build_scene(sc, work / "act", measure=False, log=QUIET) for sc in m.scenes]
    return e, m, ems, eb.emit_effector(e, m, ems), work


def test_effector_depends_on_the_actuators_data_not_their_text(eff_double):
    e, m, ems, em, _ = eff_double
    assert len(ems) == 2
    blind = [dataclasses.replace(a, header="/* not C */", source="/* not C */") for a in ems]
    again = eb.emit_effector(e, m, blind)
    assert (again.header, again.source) == (em.header, em.source)
    for a in ems:
        h, c = ea.render_actuator(a.code, static=True, casadi_prefix=eb.casadi_prefix(a.scene.name))
        assert h.strip() in em.source and c in em.source
        assert f"static int {a.scene.name}_forward(" in c and f'#include "{a.scene.name}.h"' not in c
        assert f"#define CODEGEN_PREFIX {a.scene.name}_ca_" in c
    assert re.findall(r"^int (\w+)\(", em.source, flags=re.M) == ["effg_forward", "effg_inverse"]


@needs_gcc
def test_generic_tier_effector_compiles_with_prefixed_internals(eff_double):
    e, m, ems, em, work = eff_double
    gen = work / "gen"
    eb.write(em, gen)
    obj = _compile(gen / "effg.c", gen, opt="-O0")  # -O0: every static function keeps its symbol
    syms = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
    names = {line.split()[-1] for line in syms.splitlines() if line.strip()}
    for a in ems:
        n = a.scene.name
        assert {f"{n}_forward", f"{n}_s1", f"{n}_ca_f0"} <= names, n
        # CasADi's sparsity pattern s1 under the prefix, apart from the stage function <n>_s1
        assert any(x.startswith(f"{n}_ca_s") for x in names), n
    assert "effg_ca_f0" in names  # the kinematics
    assert not [x for x in names if re.fullmatch(r"_?casadi_\w+|_f\d+|_s\d+", x)]
    external = {line.split()[-1] for line in syms.splitlines() if re.search(r"\s[TD]\s", line)}
    assert external == {"effg_forward", "effg_inverse"}


# ============================================================================ the scene by its name
def test_header_names_the_scene_not_the_path(tmp_path, monkeypatch):
    (tmp_path / "my.toml").write_text(_toml("mine", '["dl", "beta"]', "true"))
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    a, b = load("my.toml"), load(str(tmp_path / "sub" / ".." / "my.toml"))
    assert a.source != b.source and a.name == b.name == "mine"
    ea_, eb_ = ea.emit_scene(a), ea.emit_scene(b)
    assert (ea_.header, ea_.source) == (eb_.header, eb_.source)
    for text in (ea_.header, ea_.source):
        assert "from scene mine. Do not edit" in text.splitlines()[0]
        assert "my.toml" not in text
    assert pa.build_key(a) == pa.build_key(b)


def test_build_check_passes_for_another_spelling(tmp_path, monkeypatch):
    """A measured build from the file's absolute path, then ``build --check`` from ``my.toml``: up to date."""
    monkeypatch.setenv("MPAM_CODEGEN_CACHE", str(tmp_path / "cache"))
    (tmp_path / "my.toml").write_text(_toml("spell", '["dl", "ddl_dp"]', "false"))
    monkeypatch.chdir(tmp_path)
    build_scenes([str(tmp_path / "my.toml")], Path("out"), verbose=False)
    build_scenes(["my.toml"], Path("out"), check=True, verbose=False)  # raises SceneError when stale
    (Path("out") / "spell.c").write_text("/* stale */\n")
    with pytest.raises(SceneError, match="stale or missing"):
        build_scenes(["my.toml"], Path("out"), check=True, verbose=False)


# ============================================================================ scene names
REFUSED = ["casadi", "casadi_s", "errno", "math_errhandling", "stdout", "harness_common"]
ACCEPTED = ["codegen", "x_ca", "s0", "main", "ca"]


@pytest.mark.parametrize("name", REFUSED)
def test_colliding_scene_name_is_refused(name):
    d = _scene().to_dict()
    d["name"] = name
    with pytest.raises(SceneError) as exc:
        Scene.from_dict(d, source="probe.toml")
    msg = str(exc.value)
    assert msg.startswith(f"probe.toml: name = '{name}' is refused: "), msg
    e = load("eff3").to_dict()
    e["name"] = name
    with pytest.raises(SceneError, match=rf"^eprobe.toml: name = '{name}' is refused: "):
        EffectorScene.from_dict(e, source="eprobe.toml")


@needs_gcc
@pytest.mark.parametrize("name", ACCEPTED)
def test_unusual_scene_name_compiles(name, tmp_path):
    sc = _scene(name, tier="newton", real="float", inverse=True)
    ea.write(ea.emit_scene(sc), tmp_path / "gen")
    vh.build_harness(name, tmp_path / "gen", tmp_path / "b")  # strict flags, -Werror


@needs_gcc
def test_unusual_effector_name_compiles(tmp_path):
    e = load("eff3").changed(name="ca").changed("target", tier="newton")
    m = ef.EffectorModel(e)
    ems = [pa.build_scene(sc, tmp_path / "act", measure=False, log=QUIET) for sc in m.scenes]
    eb.write(eb.emit_effector(e, m, ems), tmp_path / "gen")
    _compile(tmp_path / "gen" / "ca.c", tmp_path / "gen")


# ============================================================================ the cache
@needs_gcc
def test_cached_build_returns_what_the_fresh_build_returned(tmp_path, monkeypatch):
    monkeypatch.setenv("MPAM_CODEGEN_CACHE", str(tmp_path / "cache"))
    sc = _scene("cached", tier="newton", real="double", fields=["dl", "ddl_dp"], inverse=True)
    logs: list[list[str]] = [[], []]
    fresh = pa.build_scene(sc, tmp_path / "a", log=logs[0].append)
    hit = pa.build_scene(sc, tmp_path / "b", log=logs[1].append)
    assert not any("unchanged since the last build" in s for s in logs[0])
    assert any("unchanged since the last build" in s for s in logs[1]), logs[1]
    assert type(hit) is type(fresh) is ea.Emitted
    assert hit.scene == fresh.scene and type(hit.model) is type(fresh.model) is Model
    assert (hit.header, hit.source) == (fresh.header, fresh.source)
    assert type(hit.tier) is type(fresh.tier)
    assert (hit.tier.name, hit.tier.info, hit.tier.describe(), hit.tier.label()) == \
        (fresh.tier.name, fresh.tier.info, fresh.tier.describe(), fresh.tier.label())
    assert hit.errors == fresh.errors and fresh.errors and set(fresh.errors) == {"dl", "ddl_dp"}
    assert hit.code == fresh.code and ea.render_actuator(hit.code) == (fresh.header, fresh.source)
    for suffix in (".h", ".c"):
        assert (tmp_path / "a" / f"cached{suffix}").read_bytes() == (tmp_path / "b" / f"cached{suffix}").read_bytes()
    # the tier's CasADi functions came back too: the same numbers
    assert float(hit.tier.s1(2e5)[0]) == float(fresh.tier.s1(2e5)[0])


@needs_gcc
def test_committed_eff3_internals_static_and_forward_path_plain():
    """generated/eff3.c as the compiler sees it (preprocessed): the fixed-point build (docs/effector.md,
    "In real time") has no CasADi internals left, defines only eff3_forward and eff3_inverse, and its
    forward path (wrapper, the MPAMs' fixed-point surrogates, the kinematics) has no atan2, acos, sqrt
    and no division."""
    gen = Path(pa.__file__).resolve().parents[2] / "generated"
    r = subprocess.run(["gcc", "-std=c99", "-E", "-P", "-I", str(gen), str(gen / "eff3.c")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    code = r.stdout
    assert not re.search(r"\b(casadi_\w+|_f\d+|_s\d+)\s*\(", code)
    # definitions only (the header's prototypes are in the preprocessed text too)
    assert re.findall(r"^int (\w+)\([^;{]*\)\s*\{", code, flags=re.M) == ["eff3_forward", "eff3_inverse"]

    def body(sig):
        i = code.index(sig)
        return code[i:code.index("\n}\n", i)]

    fwd = (body("int eff3_forward(const eff3_real p[3], eff3_tip *out)\n{") + body("static void eff3_kin(")
           + body("static int eff3_m0_fwd("))
    assert not re.search(r"\b(atan2?f?|acosf?|sqrtf?)\s*\(", fwd)
    assert "/" not in fwd
