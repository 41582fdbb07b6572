"""The host end of the NXT link (pyserial: /dev/rfcomm0, loop://, socket://, a pty, ...).

Rules the host keeps (docs/nxt.md):

* every message gets a fresh sequence number, also across reconnects; a
  message is never sent twice (a lost command is superseded by the next one);
* on (re)connect the host sends HELLO; the NXT answers with telemetry carrying
  the last sequence number it accepted, and the host continues above it;
* a parameter update is checked against the bounds of the app manifest before it is sent
  (each value as the float32 it travels as), confirmed by the ``param_seq`` field of telemetry
  (the NXT's control step uses it), or refused by the NXT (the telemetry's refusal fields name
  the seq, the reason and the entry): :class:`ParamRefused`; if neither comes in time the update
  is sent again as a *new* message;
* gaps in the NXT's telemetry sequence numbers are counted and reported.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..errors import ModelError, NhgenError
from . import protocol as P


class LinkError(NhgenError):
    """The port cannot be opened or the link failed."""


class ParamRefused(LinkError):
    """The NXT refused a parameter update: nothing of it was applied, the law runs on."""

    def __init__(self, seq: int, reason: int, name: str | None, text: str):
        super().__init__(text)
        self.seq, self.reason, self.name = seq, reason, name


def default_port_factory(url: str):
    import serial

    try:
        return serial.serial_for_url(url, baudrate=115200, timeout=0, write_timeout=1.0)
    except (serial.SerialException, ValueError, OSError) as exc:
        raise LinkError(f"--port {url}: cannot open: {exc}") from None


def load_manifest(app_or_json: str | Path | dict) -> dict:
    """The link manifest of an app: a dict, an nhgen_app.json, or an app name / .toml."""
    if isinstance(app_or_json, dict):
        return validate_manifest(app_or_json, "manifest")
    p = Path(app_or_json)
    if p.suffix == ".json":
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ModelError(p, None, f"cannot read the app manifest: {exc.strerror or exc}") from None
        except ValueError as exc:   # invalid JSON or not UTF-8
            raise ModelError(p, None, f"not a JSON app manifest: {exc}") from None
        return validate_manifest(data, p)
    from .app import load_app

    return load_app(app_or_json).manifest()


def _name(v) -> bool:
    return isinstance(v, str) and v.isidentifier() and len(v) <= 64


def _int(v, lo: int, hi: int) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi


def validate_manifest(m, file) -> dict:
    """The fields the host uses, with their types and ranges (an nhgen_app.json written by
    ``nhgen deploy nxt``); anything else is a one-line error naming the file and key."""
    def bad(key, msg):
        raise ModelError(file, key, msg)

    if not isinstance(m, dict):
        bad(None, f"expected a JSON object (an nhgen_app.json), got {type(m).__name__}")
    for key in ("period_ms", "link_timeout_ms", "modes", "params", "telemetry", "motors"):
        if key not in m:
            bad(key, "missing")
    for key in ("period_ms", "link_timeout_ms"):
        if not _int(m[key], 1, 10000):
            bad(key, f"must be a whole number of ms in 1..10000, got {m[key]!r}")
    modes = m["modes"]
    if not isinstance(modes, list) or not modes:
        bad("modes", "must be a non-empty list")
    for i, md in enumerate(modes):
        if not isinstance(md, dict):
            bad(f"modes[{i}]", "must be an object with name, id and sets")
        if not _name(md.get("name")):
            bad(f"modes[{i}].name", f"must be an identifier, got {md.get('name')!r}")
        if not _int(md.get("id"), 1, 255):
            bad(f"modes[{i}].id", f"must be 1..255, got {md.get('id')!r}")
        sets = md.get("sets")
        if not isinstance(sets, list) or not all(_name(x) for x in sets) or len(sets) > P.MAX_COMMAND_FLOATS:
            bad(f"modes[{i}].sets", f"must be a list of at most {P.MAX_COMMAND_FLOATS} variable names")
    params = m["params"]
    if not isinstance(params, list):
        bad("params", "must be a list")
    for i, pa in enumerate(params):
        if not isinstance(pa, dict) or not _int(pa.get("index"), 0, 255) or not isinstance(pa.get("name"), str):
            bad(f"params[{i}]", "must be an object with index (0..255) and name")
        for k in ("lo", "hi"):
            v = pa.get(k)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not abs(v) <= P.F32_MAX):
                bad(f"params[{i}].{k}", f"must be a finite float32 bound, got {v!r}")
        if pa.get("lo") is not None and pa.get("hi") is not None and not pa["lo"] <= pa["hi"]:
            bad(f"params[{i}]", f"lo {pa['lo']!r} is above hi {pa['hi']!r}")
    tel = m["telemetry"]
    if not isinstance(tel, list) or not all(isinstance(x, str) for x in tel) or len(tel) > P.MAX_TELEMETRY_FLOATS:
        bad("telemetry", f"must be a list of at most {P.MAX_TELEMETRY_FLOATS} names")
    mot = m["motors"]
    if not isinstance(mot, list) or not 1 <= len(mot) <= 3 or not all(x in ("A", "B", "C") for x in mot):
        bad("motors", "must list 1 to 3 ports out of A, B, C")
    return m


@dataclass
class SentRecord:
    seq: int
    mtype: int
    time: float


@dataclass
class Link:
    url: str
    manifest: dict
    port_factory: Callable = default_port_factory
    hello_timeout: float = 1.0
    hello_interval: float = 0.1
    seq: int = 0
    sent: list[SentRecord] = field(default_factory=list)
    telemetry: list[P.Telemetry] = field(default_factory=list)
    gaps: int = 0
    gap_events: list[tuple[int, int]] = field(default_factory=list)
    reconnects: int = 0
    bad_frames: int = 0

    def __post_init__(self):
        self.port = None
        self.decoder = P.FrameDecoder()
        self._last_tel_seq: int | None = None
        self._params = {p["name"]: p["index"] for p in self.manifest["params"]}
        self._pinfo = {p["index"]: p for p in self.manifest["params"]}
        #: (seq, {name: value}) of every parameter update the NXT refused, and of every one confirmed
        self.refused: list[tuple[int, str, str | None]] = []
        self.confirmed: list[tuple[int, dict]] = []
        self._modes = {m["name"]: m for m in self.manifest["modes"]}

    # ---------------------------------------------------------------- connection
    def open(self) -> "Link":
        self.port = self.port_factory(self.url)
        self.decoder = P.FrameDecoder()
        # HELLO always carries seq 0 (not a numbered message), so it may be repeated until the
        # NXT answers: a brick that is re-initialising its Bluetooth slave misses the first ones
        deadline = time.monotonic() + self.hello_timeout
        next_hello = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_hello:
                self._send(P.HELLO)
                next_hello = time.monotonic() + self.hello_interval
            for t in self.poll():
                self.seq = max(self.seq, t.last_rx_seq)
                return self
            time.sleep(0.002)
        return self   # no answer yet: keep going, the NXT rejects nothing new we send

    def close(self) -> None:
        if self.port is not None:
            try:
                self.port.close()
            except Exception:  # pragma: no cover - closing a vanished port
                pass
        self.port = None

    def reconnect(self, attempts: int = 20, delay: float = 0.05) -> None:
        self.close()
        last = None
        for _ in range(attempts):
            try:
                self.open()
                self.reconnects += 1
                return
            except LinkError as exc:
                last = exc
                time.sleep(delay)
        raise LinkError(f"--port {self.url}: reconnect failed: {last}")

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    # ---------------------------------------------------------------- sending
    def _send(self, mtype: int, body: bytes = b"") -> int:
        if self.port is None:
            raise LinkError(f"--port {self.url}: not open")
        if mtype == P.HELLO:
            seq = 0
        else:
            self.seq += 1
            seq = self.seq
        try:
            data = P.frame(P.encode_payload(mtype, seq, body))
        except P.ProtocolError as exc:
            raise LinkError(f"cannot send: {exc}") from None
        self.sent.append(SentRecord(seq, mtype, time.monotonic()))
        try:
            self.port.write(data)
        except Exception as exc:
            raise LinkError(f"--port {self.url}: write failed: {exc}") from None
        return seq

    def command(self, mode: str, values) -> int:
        m = self._modes.get(mode)
        if m is None:
            raise LinkError(f"unknown mode {mode!r} (modes: {', '.join(self._modes)})")
        values = list(values)
        if len(values) != len(m["sets"]):
            raise LinkError(f"mode {mode} takes {len(m['sets'])} values ({', '.join(m['sets'])})")
        try:
            body = P.command_body(m["id"], values)
        except P.ProtocolError as exc:
            raise LinkError(f"mode {mode}: {exc}") from None
        return self._send(P.COMMAND, body)

    def hello(self) -> int:
        """One HELLO (seq 0): the NXT answers with telemetry carrying the last seq it accepted."""
        return self._send(P.HELLO)

    def heartbeat(self) -> int:
        return self._send(P.HEARTBEAT)

    def stop(self) -> int:
        return self._send(P.STOP)

    def param_updates(self, assignments: dict[str, float], check: bool = True) -> list[tuple[int, float]]:
        """(index, value) of each assignment; with ``check`` every value, as the float32 it is
        sent as, must lie within the manifest's bounds [lo, hi] of its parameter (the bounds the
        NXT checks): a one-line error naming the parameter otherwise."""
        import struct

        out = []
        for name, value in assignments.items():
            if name not in self._params:
                raise LinkError(f"--set {name}: unknown parameter (known: {', '.join(self._params)})")
            idx = self._params[name]
            v = float(value)
            if check:
                try:
                    v32 = struct.unpack("<f", P.f32(v))[0]
                except P.ProtocolError as exc:
                    raise LinkError(f"--set {name}: {exc}") from None
                info = self._pinfo[idx]
                lo, hi = info.get("lo"), info.get("hi")
                if lo is not None and hi is not None and not lo <= v32 <= hi:
                    where = f" ({info['bounds']})" if info.get("bounds") else ""
                    raise LinkError(f"--set {name}: {v:.9g} is outside its bounds [{lo:.9g}, {hi:.9g}]{where}")
            out.append((idx, v))
        if len(out) > P.MAX_PARAM_ENTRIES:
            raise LinkError(f"--set: {len(out)} parameters do not fit one PARAM_SET (at most {P.MAX_PARAM_ENTRIES})")
        return out

    def send_params(self, assignments: dict[str, float], check: bool = True) -> int:
        """Send one PARAM_SET (checked against the manifest's bounds unless ``check`` is False);
        returns its seq.  :meth:`param_outcome` tells whether the NXT used or refused it."""
        updates = self.param_updates(assignments, check)
        try:
            body = P.param_body(updates)
        except P.ProtocolError as exc:
            raise LinkError(f"--set: {exc}") from None
        return self._send(P.PARAM_SET, body)

    def send_raw(self, mtype: int, body: bytes) -> int:
        """A numbered message with any body (no check): for tests of the NXT's own checks."""
        return self._send(mtype, body)

    def param_outcome(self, seq: int, t: P.Telemetry, names: list[str] | None = None):
        """"applied", a :class:`ParamRefused`, or None (not known yet) for the PARAM_SET ``seq``
        from one telemetry frame."""
        if t.refused_seq == seq:
            name = names[t.refused_entry] if names and t.refused_entry < len(names) else None
            what = f"{name}: " if name else ""
            return ParamRefused(seq, t.refusal, name, f"parameter update (seq {seq}) refused by the NXT: "
                                                        f"{what}{t.refusal_text}; the last parameters are kept")
        if t.param_seq >= seq:
            return "applied"
        return None

    def set_params(self, assignments: dict[str, float], timeout: float = 0.5, tries: int = 3,
                   check: bool = True) -> int:
        """Send a parameter update and wait until the NXT's control step uses it; returns the
        confirmed seq.  Raises :class:`ParamRefused` when the NXT refuses it (reason and
        parameter named), LinkError when it is confirmed after none of ``tries`` sends."""
        names = list(assignments)
        for _ in range(tries):
            seq = self.send_params(assignments, check)
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                for t in self.poll():
                    res = self.param_outcome(seq, t, names)
                    if isinstance(res, ParamRefused):
                        self.refused.append((seq, res.reason, res.name))
                        raise res
                    if res == "applied":
                        self.confirmed.append((seq, dict(assignments)))
                        return seq
                time.sleep(0.002)
        raise LinkError(f"parameter update not confirmed after {tries} tries")

    # ---------------------------------------------------------------- receiving
    def poll(self) -> list[P.Telemetry]:
        if self.port is None:
            return []
        try:
            n = getattr(self.port, "in_waiting", 0)
            data = self.port.read(n or 1)
        except Exception as exc:
            raise LinkError(f"--port {self.url}: read failed: {exc}") from None
        out = []
        for payload in self.decoder.feed(data or b""):
            try:
                mtype, seq, body = P.decode_payload(payload)
                if mtype != P.TELEMETRY:
                    raise P.ProtocolError(f"unexpected message type {mtype:#x}")
                t = P.parse_telemetry(seq, body, len(self.manifest["motors"]), self.manifest["telemetry"])
            except P.ProtocolError:
                self.bad_frames += 1
                continue
            if self._last_tel_seq is not None and seq > self._last_tel_seq + 1:
                self.gaps += seq - self._last_tel_seq - 1
                self.gap_events.append((self._last_tel_seq, seq))
            self._last_tel_seq = seq
            self.telemetry.append(t)
            out.append(t)
        return out


def format_telemetry(t: P.Telemetry) -> str:
    vals = " ".join(f"{k}={v:+.4g}" for k, v in t.values.items())
    state = "run" if t.running else f"stopped ({t.reason})"
    return (f"[{t.time_ms / 1000:9.3f}s #{t.seq}] {state} mode={t.mode} pwm={list(t.pwm)} law={t.law_status} "
            f"rx ok/crc/seq={t.rx_ok}/{t.rx_corrupt}/{t.rx_seq_err} txdrop={t.tx_dropped} {vals}")
