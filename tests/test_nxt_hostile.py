"""Hostile input to the NXT host tools: random bytes on the link (generated with hypothesis,
derandomized), silence, garbage, values that do not fit a float32, malformed manifests, a
non-UTF-8 app file, and verify's argument checks.  Every case ends in exit code 0, 1 or 2
with no traceback."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import nhgen.nxt.link as link_mod
from nhgen.cli import main
from nhgen.nxt import protocol as P
from nhgen.nxt.app import load_app

FIX = Path(__file__).parent / "fixtures"
FIX_APPS = FIX / "nxt_apps"


class BytesPort:
    """A serial port that hands the host a fixed byte string, then silence; writes are kept."""

    def __init__(self, data: bytes, chunk: int = 4096):
        self.data, self.chunk, self.written = bytearray(data), chunk, bytearray()

    @property
    def in_waiting(self):
        return min(len(self.data), self.chunk)

    def read(self, n):
        out = bytes(self.data[:max(n, 0)])
        del self.data[:len(out)]
        return out

    def write(self, b):
        self.written += b
        return len(b)

    def close(self):
        pass


@pytest.fixture(scope="module")
def manifest_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("manifest") / "nhgen_app.json"
    p.write_text(json.dumps(load_app(FIX_APPS / "robot.toml", generated=FIX / "nxt_generated").manifest()))
    return p


def _telemetry_frame(man: dict, seq: int, corrupt: bool = False) -> bytes:
    body = P.telemetry_body(10 * seq, 0, 0, 10 * seq, 1, 0, 0, 1, (seq, 0, 0, 0), pwm=(0,) * len(man["motors"]),
                            values=[0.5] * len(man["telemetry"]))
    pl = bytearray(P.encode_payload(P.TELEMETRY, seq, body))
    if corrupt:
        pl[7] ^= 0x41
    return P.frame(bytes(pl), P.MAX_FROM_NXT)


def _run_link(monkeypatch, capsys, manifest_file, data: bytes, *extra, chunk: int = 4096):
    port = BytesPort(data, chunk)
    monkeypatch.setattr(link_mod, "default_port_factory", lambda url: port)
    code = main(["link", "--port", "fake://", "--manifest", str(manifest_file), "--duration", "0.02",
                 "--interval", "0.01", *extra])
    out, err = capsys.readouterr()
    assert code in (0, 1, 2) and "Traceback" not in out + err
    return code, out, err, port


def test_link_exits_1_on_silence(monkeypatch, capsys, manifest_file):
    code, out, err, port = _run_link(monkeypatch, capsys, manifest_file, b"", "--command", "onboard=0.5,0.3")
    assert code == 1 and "heard nothing" in err and "telemetry frames 0" in out
    assert port.written     # it did send (HELLO, commands, STOP) while it heard nothing


def test_link_exits_1_on_garbage_and_counts_bad_frames(monkeypatch, capsys, manifest_file):
    man = json.loads(manifest_file.read_text())
    data = b"\xff\x13" * 40 + _telemetry_frame(man, 1, corrupt=True) + _telemetry_frame(man, 2, corrupt=True)
    code, out, err, _ = _run_link(monkeypatch, capsys, manifest_file, data)
    assert code == 1 and "only garbage" in err
    assert "bad frames 2" in out and "garbage bytes skipped" in out


def test_link_exits_0_when_telemetry_arrives(monkeypatch, capsys, manifest_file):
    man = json.loads(manifest_file.read_text())
    data = _telemetry_frame(man, 1) + b"\x00\x01\x02" + _telemetry_frame(man, 2, corrupt=True) + _telemetry_frame(man, 3)
    code, out, err, _ = _run_link(monkeypatch, capsys, manifest_file, data)
    assert code == 0, err
    assert "telemetry frames 2" in out and "bad frames 1" in out and "gaps 1 missing" in out


@settings(max_examples=60, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.binary(max_size=700))
def test_random_bytes_to_the_link_end_in_0_1_or_2(monkeypatch, capsys, manifest_file, data):
    code, out, err, _ = _run_link(monkeypatch, capsys, manifest_file, data, chunk=97)
    assert code in (0, 1)
    assert (code == 0) == (not out.startswith("telemetry frames 0"))


@settings(max_examples=2000, derandomize=True, deadline=None)
@given(data=st.binary(max_size=600), split=st.integers(0, 600))
def test_random_bytes_to_the_decoder_only_raise_protocol_errors(data, split):
    """The host's frame decoder and message parser: every payload either parses or raises
    ProtocolError; the buffer stays bounded."""
    dec = P.FrameDecoder()
    for part in (data[:split], data[split:]):
        for payload in dec.feed(part):
            assert P.OVERHEAD <= len(payload) <= P.MAX_FROM_NXT
            try:
                mtype, seq, body = P.decode_payload(payload)
                P.parse_telemetry(seq, body, 2, ["a", "b"])
            except P.ProtocolError:
                pass
    assert len(dec.buf) <= P.MAX_FROM_NXT + 2


def _err(capsys, argv):
    code = main(argv)
    out, err = capsys.readouterr()
    err = err.strip()
    assert code == 2, (code, out, err)
    assert err.startswith("nhgen: error:") and "\n" not in err and "Traceback" not in err
    return err


@pytest.mark.parametrize("argv, words", [
    (["--command", "onboard=1e300,0"], "--command"),
    (["--command", "onboard=0,-3.5e38"], "--command"),
    (["--set", "kx=1e300"], "--set"),
])
def test_link_values_beyond_float32_are_one_line_errors(capsys, manifest_file, argv, words):
    err = _err(capsys, ["link", "--port", "/dev/nhgen-no-such-port", "--manifest", str(manifest_file), *argv])
    assert words in err and "float32" in err


def test_float32_pack_refuses_out_of_range():
    assert P.f32(3.4028234663852886e38) == struct.pack("<f", 3.4028234663852886e38)
    for v in (1e300, -1e39, float("inf"), float("nan")):
        with pytest.raises(P.ProtocolError):
            P.command_body(1, [v])


@pytest.mark.parametrize("text, key", [("{}", "period_ms"), ("[]", "expected a JSON object"), ("3", "JSON object"),
                                       ('{"period_ms": 10, "link_timeout_ms": 150, "modes": [{}], "params": [], '
                                        '"telemetry": [], "motors": ["A"]}', "modes[0].name"),
                                       ("not json", "not a JSON app manifest")])
def test_malformed_manifest_is_a_one_line_error(tmp_path, capsys, text, key):
    m = tmp_path / "m.json"
    m.write_text(text)
    err = _err(capsys, ["link", "--port", "loop://", "--manifest", str(m), "--duration", "0.05"])
    assert str(m) in err and key in err


def test_non_utf8_app_file_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "boat.toml"
    bad.write_bytes(b'[app]\nname = "b\xff\xfe"\n')
    err = _err(capsys, ["deploy", "nxt", "--app", str(bad), "--out", str(tmp_path / "o"), "--dry-run"])
    assert str(bad) in err and "UTF-8" in err and not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv, words", [(["--seed", "-1"], "--seed"), (["--points", "0"], "--points"),
                                         (["--seed", str(2**64)], "--seed")])
def test_verify_argument_checks(capsys, argv, words):
    err = _err(capsys, ["verify", "diffdrive", "--no-arm", *argv])
    assert words in err


def test_verify_bundle_checks_its_arguments():
    from nhgen.errors import ArgumentError
    from nhgen.verify.compare import check_verify_args
    for points, seed in ((0, 0), (10, -1), (True, 0), (10, 1.5), (2_000_000, 0)):
        with pytest.raises(ArgumentError):
            check_verify_args(points, seed)
    check_verify_args(1, 0)
