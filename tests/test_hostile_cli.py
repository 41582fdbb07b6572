"""Random command-line argument values (hypothesis): every run ends in exit 0, 1 or 2, with at
most a one-line error and no traceback, within a time bound, and nothing written on failure.

The values are hostile on purpose (negative, zero, huge, NaN, inf, text, empty, separators); the
durations are kept short or are refused by the step bounds, so that a valid draw runs quickly."""
from __future__ import annotations

import signal

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from nhgen.cli import main

# generated runs of whole commands
pytestmark = pytest.mark.slow

NUMBERS = st.one_of(
    st.sampled_from(["0", "-1", "1e9", "1e300", "-1e-300", "nan", "inf", "-inf", "", " ", "1,2", "abc",
                     "0x10", "1_000", "1e-9", "--", "=", "\x00", "é", "2.5", "100", "0.05"]),
    st.floats(allow_nan=True, allow_infinity=True, width=32).map(repr),
    st.integers(min_value=-10**6, max_value=10**6).map(str),
)
TRIPLES = st.one_of(NUMBERS, st.tuples(NUMBERS, NUMBERS, NUMBERS).map(",".join))


class _Timeout(BaseException):
    pass


def _alarm(signum, frame):  # noqa: ARG001
    raise _Timeout()


def _run(argv, capsys, tmp_path, seconds=30):
    before = sorted(p.name for p in tmp_path.iterdir())
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(seconds)
    try:
        code = main(argv)
    except SystemExit as exc:                     # argparse errors exit through SystemExit(2)
        code = exc.code
    except _Timeout:
        pytest.fail(f"{argv} ran longer than {seconds} s")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    out, err = capsys.readouterr()
    assert code in (0, 1, 2), (argv, code, err)
    assert "Traceback" not in err and "Traceback" not in out, (argv, err)
    if code == 2:
        lines = [line for line in err.splitlines() if line.strip()]
        assert lines and lines[-1].startswith("nhgen: error:") and len(lines) <= 2, (argv, err)
        assert sorted(p.name for p in tmp_path.iterdir()) == before, (argv, "wrote on failure")
    return code


SETTINGS = settings(max_examples=25, deadline=None, derandomize=True, database=None,
                    phases=[Phase.explicit, Phase.generate],
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@SETTINGS
@given(opt=st.sampled_from(["--rate", "--f-max", "--velocity-filter", "--noise-seed", "--mismatch", "--pose-noise"]),
       value=NUMBERS)
def test_usv_setpoint_numeric_options(capsys, tmp_path, opt, value):
    _run(["simulate", "usv-setpoint", "--case", "1", "--duration", "0.2", opt, value,
          "--json", str(tmp_path / "r.json")], capsys, tmp_path)


@SETTINGS
@given(opt=st.sampled_from(["--duration", "--start", "--setpoint", "--gain"]), value=TRIPLES)
def test_usv_setpoint_pose_and_gain_options(capsys, tmp_path, opt, value):
    if opt == "--gain":
        value = f"lam={value}"
    argv = ["simulate", "usv-setpoint", opt, value]
    if opt != "--duration":
        argv += ["--duration", "0.2"]
    _run(argv, capsys, tmp_path)


@SETTINGS
@given(opt=st.sampled_from(["--speed", "--radius", "--rate", "--duration"]), value=NUMBERS,
       target=st.sampled_from(["line", "circle", "", "square"]))
def test_usv_track_options(capsys, tmp_path, opt, value, target):
    argv = ["simulate", "usv-track", "--target", target, opt, value]
    if opt != "--duration":
        argv += ["--duration", "0.2"]
    _run(argv, capsys, tmp_path)


@SETTINGS
@given(depth=NUMBERS, timeout=NUMBERS, model=st.sampled_from(["diffdrive", "kinematic_car", "nope", "", "../x"]))
def test_check_options(capsys, tmp_path, depth, timeout, model):
    _run(["check", model, "--depth", depth, "--timeout", timeout], capsys, tmp_path)


@settings(max_examples=12, deadline=None, derandomize=True, database=None, phases=[Phase.explicit, Phase.generate],
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(points=NUMBERS, seed=NUMBERS)
def test_verify_options(capsys, tmp_path, points, seed):
    _run(["verify", "kinematic_car", "--no-arm", "--points", points, "--seed", seed], capsys, tmp_path, seconds=60)
