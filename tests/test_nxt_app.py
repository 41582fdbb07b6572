"""NXT apps: generation, bad input, cross-compilation with nxtOSEK's flags, size, ARMv4T, timing."""
from __future__ import annotations

import json
import math
import re
import os
import struct
import subprocess
from pathlib import Path

import pytest

from conftest import require_tool
from nhgen import project

GENERATED_DIR = project.current().generated
from nhgen.cli import main
from nhgen.errors import NhgenError
from nhgen.nxt import protocol as P
from nhgen.nxt.app import STUB_INCLUDE, AppError, load_app, render_app, scan_controller_c
from nhgen.nxt.build import NXTOSEK_FLAGS, STRICT_FLAGS, cross_compile

FIX = Path(__file__).parent / "fixtures"
FIX_GEN = FIX / "nxt_generated"
FIX_APPS = FIX / "nxt_apps"


def _real_laws_present(app: str) -> bool:
    a = load_app(app)
    return all((GENERATED_DIR / m / "c" / f"{b}.c").is_file() for m, b in a.bundles)


APPS = [("robot", None), ("usv", None), (str(FIX_APPS / "robot.toml"), FIX_GEN), (str(FIX_APPS / "usv.toml"), FIX_GEN)]


def _app_params(a, g):
    """Real apps need the generated laws (a missing law fails the test); the fixture apps test
    the fixture path explicitly, with tests/fixtures/nxt_generated."""
    return pytest.param(a, g, id=Path(a).stem + ("-fixture" if g is not None else ""))


def test_real_laws_are_present():
    for app in ("robot", "usv"):
        assert _real_laws_present(app), f"{app}: generated laws missing: run `nhgen derive`"


# ------------------------------------------------------------------ protocol
def test_crc16_check_value_and_framing():
    assert P.crc16(b"123456789") == 0x29B1          # CRC-16/CCITT-FALSE check value
    pl = P.encode_payload(P.COMMAND, 0x01020304, P.command_body(1, [0.5, -0.25]))
    assert pl[:6] == bytes([2, 0x10, 4, 3, 2, 1])        # protocol 2: telemetry with the PARAM_SET refusals
    assert pl[6] == 1 and struct.unpack("<ff", pl[7:15]) == (0.5, -0.25)
    fr = P.frame(pl)
    assert fr[:2] == bytes([len(pl), 0])
    assert P.decode_payload(pl) == (0x10, 0x01020304, pl[6:-2])
    bad = bytearray(pl)
    bad[8] ^= 0x40
    with pytest.raises(P.ProtocolError):
        P.decode_payload(bytes(bad))
    with pytest.raises(P.ProtocolError):
        P.frame(b"x" * 127)
    dec = P.FrameDecoder()
    assert dec.feed(b"\xff\x07" + fr + fr[:5]) == [pl]
    assert dec.feed(fr[5:]) == [pl]


# ------------------------------------------------------------------ generation
def test_dry_run_writes_complete_app(tmp_path, capsys):
    out = tmp_path / "robot"
    assert main(["deploy", "nxt", "--app", str(FIX_APPS / "robot.toml"), "--out", str(out), "--dry-run",
                 "--generated", str(FIX_GEN)]) == 0
    names = sorted(p.name for p in out.iterdir())
    for f in ("robot.oil", "robot_app.c", "nh_app.c", "nh_proto.c", "kernel_cfg.c", "kernel_id.h", "Makefile",
              "odometry.c", "kanayama.c", "target.c", "nhgen_app.json"):
        assert f in names
    oil = (out / "robot.oil").read_text()
    assert '#include "implementation.oil"' in oil and "COUNTER SysTimerCnt" in oil
    assert "CYCLETIME = 10;" in oil and "CYCLETIME = 5;" in oil and "TASK Background" in oil
    mk = (out / "Makefile").read_text()
    assert "include $(NXTOSEK)/ecrobot/ecrobot.mak" in mk and "TOPPERS_OSEK_OIL_SOURCE = ./robot.oil" in mk
    cfg = (out / "kernel_cfg.c").read_text()
    assert "const TickType alminib_cycle[TNUM_ALARM] = { 10, 5, };" in cfg
    assert "make -C" in capsys.readouterr().out
    man = json.loads((out / "nhgen_app.json").read_text())
    assert [p["name"] for p in man["params"]][:3] == ["r", "l", "kx"]


def test_period_option_changes_oil(tmp_path):
    out = tmp_path / "usv"
    assert main(["deploy", "nxt", "--app", str(FIX_APPS / "usv.toml"), "--out", str(out), "--dry-run",
                 "--generated", str(FIX_GEN), "--period", "40"]) == 0
    assert "CYCLETIME = 40;" in (out / "usv.oil").read_text()


def _err(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("nhgen: error:") and "\n" not in err and "Traceback" not in err
    return err


def test_unknown_app(tmp_path, capsys):
    err = _err(capsys, ["deploy", "nxt", "--app", "boat", "--out", str(tmp_path / "x")])
    assert "unknown app 'boat'" in err and not (tmp_path / "x").exists()


def test_unwritable_out_dir(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):   # root ignores permissions: use a directory nobody can create in
            target, words = Path("/proc/nhgen-nxt/app"), "--out"
        else:
            target, words = ro / "app", "not writable"
        err = _err(capsys, ["deploy", "nxt", "--app", str(FIX_APPS / "robot.toml"), "--out", str(target),
                            "--dry-run", "--generated", str(FIX_GEN)])
        assert "--out" in err and words in err
        assert list(ro.iterdir()) == [] and not target.exists()
    finally:
        ro.chmod(0o700)
    f = tmp_path / "file"
    f.write_text("x")
    err = _err(capsys, ["deploy", "nxt", "--app", str(FIX_APPS / "robot.toml"), "--out", str(f), "--dry-run",
                        "--generated", str(FIX_GEN)])
    assert "not a directory" in err


def _copy_fixture(tmp_path, patch):
    import shutil

    gen = tmp_path / "gen"
    shutil.copytree(FIX_GEN, gen)
    p = gen / "diffdrive" / "c" / "kanayama.c"
    p.write_text(patch(p.read_text()))
    return gen


@pytest.mark.parametrize("patch, words", [
    (lambda s: s.replace("float v = ref[3]", "double v = ref[3]"), "double"),
    (lambda s: s.replace("2.0F * p->r", "2.0 * p->r"), "unsuffixed"),
    (lambda s: s.replace("nhf_cos(et)", "cos(et)"), "double-precision math"),
    (lambda s: s.replace("return 0;", "{ float *q = malloc(4); (void)q; }\n    return 0;"), "dynamic memory"),
])
def test_law_needing_double_or_heap_is_refused(tmp_path, capsys, patch, words):
    gen = _copy_fixture(tmp_path, patch)
    out = tmp_path / "app"
    err = _err(capsys, ["deploy", "nxt", "--app", str(FIX_APPS / "robot.toml"), "--out", str(out), "--dry-run",
                        "--generated", str(gen)])
    assert words in err and "kanayama.c:" in err
    assert not out.exists()


def test_scan_ignores_comments_and_strings():
    scan_controller_c("x.c", '/* 1.5 double malloc( */ const char *s = "2.5";\nfloat f = 1.5F; // cos(x)\n')
    with pytest.raises(AppError):
        scan_controller_c("x.c", "float f = 1e3;\n")


def test_missing_generated_laws_named(tmp_path, capsys):
    err = _err(capsys, ["deploy", "nxt", "--app", str(FIX_APPS / "robot.toml"), "--out", str(tmp_path / "a"),
                        "--generated", str(tmp_path / "nothing")])
    assert "nhgen derive" in err


def test_wrong_binding_is_caught(tmp_path):
    src = (FIX_APPS / "robot.toml").read_text().replace('outputs = [["w_r_sp", "w_l_sp"]]',
                                                        'outputs = [["w_r_sp", "w_l_sp"], ["v_r"]]')
    p = tmp_path / "robot.toml"
    p.write_text(src)
    with pytest.raises(NhgenError, match="takes 4 arguments"):
        render_app(load_app(p), FIX_GEN)


@pytest.mark.arm
def test_period_too_short_for_the_cycle_count(tmp_path, capsys):
    """The USV app's costliest control step, mode track with the tracking law (3.33)-(3.56), about
    19k ARM7TDMI cycles (0.4 ms at 48 MHz, with the integer pow and sincos of nh_math.h), is over a
    10 % budget of a 1 ms period and is refused, naming that mode."""
    require_tool("arm-none-eabi-gcc")
    require_tool("py:unicorn")
    from nhgen import project

    app = tmp_path / "usv.toml"
    text = (project.current().root / "models" / "nxt" / "usv.toml").read_text()
    assert "max_utilisation = 0.5" in text
    app.write_text(text.replace("max_utilisation = 0.5", "max_utilisation = 0.1"))
    out = tmp_path / "app"
    err = _err(capsys, ["deploy", "nxt", "--app", str(app), "--out", str(out), "--dry-run", "--period", "1"])
    assert "too short" in err and "instructions" in err and "ARM7TDMI cycles" in err and "mode track" in err
    assert "over the 100 us budget (10% of the period)" in err
    cycles = int(re.search(r"(\d+) ARM7TDMI cycles", err).group(1))
    assert 100e-6 * 48e6 < cycles < 500e-6 * 48e6
    assert not out.exists()


def test_port_that_does_not_open(capsys):
    err = _err(capsys, ["link", "--port", "/dev/nhgen-no-such-port", "--app", str(FIX_APPS / "robot.toml"),
                        "--duration", "0.1"])
    assert "cannot open" in err


def test_link_unknown_parameter_before_opening(capsys):
    err = _err(capsys, ["link", "--port", "loop://", "--app", str(FIX_APPS / "robot.toml"), "--set", "nope=1"])
    assert "unknown parameter" in err


# ------------------------------------------------------------------ cross-compilation
@pytest.mark.arm
@pytest.mark.parametrize("app, gen", [_app_params(a, g) for a, g in APPS])
def test_app_cross_compiles_warning_free_v4t_under_64k(tmp_path, app, gen):
    require_tool("arm-none-eabi-gcc")
    a = load_app(app)
    d = tmp_path / "app"
    d.mkdir()
    for n, t in render_app(a, gen).items():
        (d / n).write_text(t)
    rep = cross_compile(d, tmp_path / "obj")
    assert rep.warnings.strip() == ""
    assert rep.cpu_arch == "v4T"
    assert 0 < rep.total < 64 * 1024
    print(f"\n{a.name}: app footprint text={rep.text} data={rep.data} bss={rep.bss} total={rep.total} bytes")
    for f in ("-Wcast-align=strict", "-Wdouble-promotion", "-Werror", "-mthumb", "-mcpu=arm7tdmi"):
        assert f in NXTOSEK_FLAGS + STRICT_FLAGS


@pytest.mark.arm
def test_unaligned_cast_is_rejected_by_the_flags(tmp_path):
    require_tool("arm-none-eabi-gcc")
    c = tmp_path / "bad.c"
    c.write_text("unsigned long get(const unsigned char *p) { return *(const unsigned long *)(p + 1); }\n")
    proc = subprocess.run(["arm-none-eabi-gcc", *NXTOSEK_FLAGS, *STRICT_FLAGS, "-I", str(STUB_INCLUDE), "-c",
                           str(c), "-o", str(tmp_path / "bad.o")], capture_output=True, text=True)
    assert proc.returncode != 0 and "cast-align" in proc.stderr


# ------------------------------------------------------------------ one source for every value
def test_values_come_from_the_model_and_controller_files():
    """Table 3.2, the diffdrive geometry and the gains are read at deploy time from their files;
    the app description keeps only its own values (docs/nxt.md)."""
    import tomllib
    from nhgen.model import load_model
    from nhgen.symbolic.robot_laws import load_kanayama
    from nhgen.symbolic.smc import load_controller
    usv, dd = load_model("usv"), load_model("diffdrive")
    ctl, kan = load_controller("usv_setpoint"), load_kanayama()
    a = load_app("usv")
    smc = dict(next(p for p in a.params if p["var"] == "P_smc")["fields"])
    for n in ("m11", "m22", "m33", "d1", "d2", "d3"):
        assert smc[n] == usv.parameters[n].value
    for n in ("lam", "beta1", "gamma1", "beta2", "beta3", "gamma2", "eps_z5", "beta_s2"):
        assert smc[n] == ctl.gains[n].value
    tt = usv.actuators["thrust_table"]
    assert a.drive["table_thrust"] == list(tt["thrust"]) and a.drive["table_pwm"] == list(tt["pwm"])
    # the on-board force limit: what both propellers give in either direction (reverse is weaker)
    assert smc["f_lim"] == 2 * min(max(tt["thrust"]), -min(tt["thrust"]))
    assert -smc["f_lim"] >= 2 * min(tt["thrust"]) and smc["f_lim"] <= 2 * max(tt["thrust"])
    assert smc["T_lim"] == usv.limits["T_max"].value
    assert a.hybrid["switch"] == ctl.gains["z5_switch"].value and a.hybrid["dwell"] == ctl.hybrid["dwell"]
    r = load_app("robot")
    kp = dict(next(p for p in r.params if p["var"] == "P_kan")["fields"])
    assert (kp["kx"], kp["ky"], kp["ktheta"]) == (kan.kx, kan.ky, kan.ktheta)
    assert (kp["r"], kp["l"]) == (dd.parameters["r"].value, dd.parameters["l"].value)
    # nothing typed twice: no numeric parameter value, no thrust table in the descriptions
    for name in ("usv", "robot"):
        raw = tomllib.loads((Path(__file__).parent.parent / "models" / "nxt" / f"{name}.toml").read_text())
        for p in raw["params"].values():
            assert all(isinstance(v, str) for v in p.get("values", {}).values()), p
        assert "thrust_table" not in raw["drive"]


def test_generated_values_follow_the_controller_file(tmp_path, monkeypatch):
    """A changed gain in the controller file reaches the app without editing the app description."""
    import shutil
    import nhgen.symbolic.smc as smc_mod
    src = Path(smc_mod.resolve_controller_path("usv_setpoint"))
    ctl = tmp_path / "usv_setpoint.toml"
    shutil.copy(src, ctl)
    ctl.write_text(ctl.read_text().replace("beta_s2 = { value = 1.0", "beta_s2 = { value = 1.25"))
    import nhgen.nxt.app as app_mod
    real = smc_mod.load_controller
    monkeypatch.setattr(app_mod, "_controller", lambda name: real(ctl if name == "usv_setpoint" else name))
    a = load_app("usv")
    assert dict(next(p for p in a.params if p["var"] == "P_smc")["fields"])["beta_s2"] == 1.25
    assert ".beta_s2 = 1.25F" in render_app(a)["nh_app.c"]


def test_output_is_byte_identical_across_checkouts(tmp_path):
    """No file of a generated app depends on where the tree is checked out."""
    import shutil
    import sys
    from nhgen import project
    ROOT = project.current().root
    from nhgen.nxt.deploy import deploy_nxt
    root = tmp_path / "elsewhere" / "nhgen-tree"
    for d in ("nhgen", "models", "generated"):
        shutil.copytree(ROOT / d, root / d, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "nhgen.toml", root / "nhgen.toml")
    code = ("import sys; from nhgen.nxt.deploy import deploy_nxt; "
            "[deploy_nxt(a, sys.argv[1] + '/' + a, dry_run=True, check_timing=False) for a in ('robot', 'usv')]")
    env = {**os.environ, "PYTHONPATH": str(root), "NHGEN_PROJECT": str(root)}
    env.pop("NXTOSEK", None)
    outs = [tmp_path / "out0", tmp_path / "out1"]
    subprocess.run([sys.executable, "-c", code, str(outs[1])], cwd=root, env=env, check=True)
    for app in ("robot", "usv"):
        deploy_nxt(app, outs[0] / app, dry_run=True, check_timing=False, nxtosek="")
    for app in ("robot", "usv"):
        a = {p.name: p.read_bytes() for p in (outs[0] / app).iterdir()}
        b = {p.name: p.read_bytes() for p in (outs[1] / app).iterdir()}
        assert a.keys() == b.keys() and len(a) > 10
        for n in a:
            assert a[n] == b[n], n
            assert str(tmp_path).encode() not in b[n] and str(ROOT).encode() not in a[n], n
        assert b"Generated by nhgen from models/nxt/" + app.encode() + b".toml" in a["nh_app.c"]


def test_failed_build_preconditions_write_nothing(tmp_path, monkeypatch, capsys):
    """A bad NXTOSEK, or --upload without one, is refused before the app is written."""
    monkeypatch.setenv("NXTOSEK", str(tmp_path / "nonexist"))
    out = tmp_path / "D"
    err = _err(capsys, ["deploy", "nxt", "--app", str(FIX_APPS / "usv.toml"), "--out", str(out),
                        "--generated", str(FIX_GEN)])
    assert "NXTOSEK" in err and not out.exists()
    monkeypatch.delenv("NXTOSEK")
    err = _err(capsys, ["deploy", "nxt", "--app", str(FIX_APPS / "usv.toml"), "--out", str(out), "--upload",
                        "--generated", str(FIX_GEN)])
    assert "--upload" in err and not out.exists()


@pytest.mark.parametrize("argv, words", [
    (["--duration", "nan"], "--duration"), (["--duration", "-1"], "--duration"), (["--duration", "0"], "--duration"),
    (["--duration", "inf"], "--duration"), (["--interval", "nan"], "--interval"), (["--interval", "-0.1"], "--interval"),
    (["--interval", "0"], "--interval"), (["--interval", "0.5"], "link timeout"),
    (["--command", "onboard=1,nan"], "--command"),
])
def test_link_numeric_options_are_validated(capsys, argv, words):
    err = _err(capsys, ["link", "--port", "/dev/nhgen-no-such-port", "--app", str(FIX_APPS / "robot.toml"), *argv])
    assert words in err and "cannot open" not in err


def test_onboard_heading_wrap_matches_the_simulation(tmp_path):
    """nh_wrap_pi of the USV app (the setpoint heading brought within pi of the heading, as
    nhgen/sim/usv_scenarios.py does before z1 (3.11)), compiled for the host."""
    import re
    import shutil
    import numpy as np
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.fail("no host C compiler")
    src = render_app(load_app("usv"))["nh_app.c"]
    fin = re.search(r"static int nh_finite\(float x\)\n\{.*?\n\}\n", src, re.S).group(0)
    wrap = re.search(r"static float nh_wrap_pi\(float a\)\n\{.*?\n\}\n", src, re.S).group(0)
    vals = [0.0, 1.0, -1.0, 3.0, -3.0, 3.2, -3.2, 6.0, -6.0, 6.3, -6.3, 10.0, -10.0, 20.0, -25.0, 100.0]
    c = tmp_path / "w.c"
    c.write_text("#include <stdio.h>\n#include <string.h>\n#define NH_PI_F 0x1.921fb6p+1F\n" + fin + wrap +
                 "int main(void) { static const float v[] = {" + ", ".join(f"{x!r}F" for x in vals) + "};\n"
                 "unsigned i; for (i = 0; i < sizeof v / sizeof v[0]; i++) printf(\"%.9g\\n\", (double)nh_wrap_pi(v[i]));"
                 " return 0; }\n")
    exe = tmp_path / "w"
    subprocess.run([cc, "-std=gnu99", "-O2", "-Wall", "-Werror", "-o", str(exe), str(c)], check=True)
    got = [float(x) for x in subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()]
    for x, w in zip(vals, got):
        assert -math.pi - 1e-6 <= w <= math.pi + 1e-6, (x, w)
        k = round((x - w) / (2 * math.pi))
        assert abs(x - w - 2 * math.pi * k) < 1e-5, (x, w)        # the same angle
        ref = float(np.mod(x + np.pi, 2 * np.pi) - np.pi)         # nhgen.sim.common.wrap_angle
        assert abs(abs(w - ref) % (2 * math.pi)) < 1e-5 or abs(abs(w - ref) - 2 * math.pi) < 1e-5
