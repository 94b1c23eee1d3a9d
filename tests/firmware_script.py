"""A scripted host for board tests: talks the link over TCP to a served board (Python model or
firmware in simavr) and records what the board answers.

``run_conformance_script`` drives one board through the sequence of the conformance test and
returns, per step, the frames the board answered with (timing fields aside) and the
telemetry flags it ended the step in, so that two boards can be compared step by step.
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Any

from protocols.arduino_link import (
    Ack,
    Arm,
    Estop,
    FrameDecoder,
    Hello,
    Nack,
    Ping,
    ReceivedFrame,
    SetParams,
    SetWheels,
    Telemetry,
    TelemetryFlags,
    cobs_encode,
    crc16_ccitt_false,
    encode_frame,
)

GAINS_Q8 = (20 * 256, 40 * 256, 0, 25 * 256)
"""The host's default PID gains (robots/arduino.py PidGains) in Q8.8."""


def raw_wire(type_byte: int, seq: int, payload: bytes = b"", *, crc_delta: int = 0) -> bytes:
    """A frame on the wire built by hand (any type, optionally a wrong CRC)."""
    raw = bytes([type_byte, seq]) + payload
    crc = (crc16_ccitt_false(raw) + crc_delta) & 0xFFFF
    return cobs_encode(raw + crc.to_bytes(2, "little")) + b"\x00"


class LinkClient:
    """A TCP client of a served board; collects (monotonic time, frame) in a thread."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(0.05)
        self.frames: list[tuple[float, ReceivedFrame]] = []
        self.raw = bytearray()
        self.decoder = FrameDecoder()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._seq = 0
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            now = time.monotonic()
            with self._lock:
                self.raw += data
                for received in self.decoder.feed(data):
                    self.frames.append((now, received))

    def send(self, frame: Any) -> int:
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFF
        self.sock.sendall(encode_frame(frame, seq))
        return seq

    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def next_seq(self) -> int:
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFF
        return seq

    def mark(self) -> int:
        with self._lock:
            return len(self.frames)

    def since(self, mark: int) -> list[ReceivedFrame]:
        with self._lock:
            return [f for _, f in self.frames[mark:]]

    def wait_for(self, kind: type, *, since: int = 0, timeout_s: float = 3.0) -> ReceivedFrame:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for f in self.since(since):
                if isinstance(f.frame, kind):
                    return f
            time.sleep(0.01)
        raise AssertionError(f"no {kind.__name__} within {timeout_s} s; got "
                             f"{[type(f.frame).__name__ for f in self.since(since)][-10:]}")

    def wait_answer(self, seq: int, *, since: int = 0, timeout_s: float = 3.0) -> Ack | Nack:
        """The ACK or NACK of the host frame numbered ``seq``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for f in self.since(since):
                if isinstance(f.frame, (Ack, Nack)) and f.frame.acked_seq == seq:
                    return f.frame
            time.sleep(0.01)
        raise AssertionError(f"no answer to seq {seq} within {timeout_s} s")

    def latest_flags(self, *, since: int) -> int:
        telemetry = [f.frame for f in self.since(since) if isinstance(f.frame, Telemetry)]
        assert telemetry, "no telemetry"
        return telemetry[-1].flags

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        self._thread.join(timeout=2.0)


def _answers(frames: list[ReceivedFrame]) -> list[tuple[Any, ...]]:
    """The non-telemetry frames, timing fields aside (the board's own seq counts telemetry
    too, so only HELLO's seq, 0 after every boot, is compared)."""
    out: list[tuple[Any, ...]] = []
    for f in frames:
        frame = f.frame
        if isinstance(frame, Hello):
            out.append(("HELLO", f.seq, frame.protocol_version, frame.fw_major, frame.fw_minor,
                        frame.fw_patch, frame.reset_flags))
        elif isinstance(frame, Ack):
            out.append(("ACK", frame.acked_seq, frame.status))
        elif isinstance(frame, Nack):
            out.append(("NACK", frame.acked_seq, frame.status))
        elif not isinstance(frame, Telemetry):
            out.append((type(frame).__name__,))
    return out


_STATE_FLAGS = (TelemetryFlags.ARMED | TelemetryFlags.WATCHDOG_TRIPPED
                | TelemetryFlags.ESTOP_LATCHED | TelemetryFlags.HW_WATCHDOG_RESET)
"""Telemetry flags that are board state; SATURATED depends on the motor, not compared."""


def run_conformance_script(port: int, *, settle_s: float = 0.12) -> list[dict[str, Any]]:
    """Drive the board served on ``port`` through the conformance sequence.

    Returns one entry per step: its name, the board's answers and its state flags after it.
    """
    steps: list[dict[str, Any]] = []
    client = LinkClient(port)  # connecting resets the board (DTR)
    try:
        def step(name: str, action: Any, wait_s: float = settle_s) -> None:
            mark = client.mark()
            action()
            time.sleep(wait_s)
            steps.append({"step": name, "answers": _answers(client.since(mark)),
                          "flags": client.latest_flags(since=mark) & _STATE_FLAGS})

        client.wait_for(Hello)
        time.sleep(0.1)
        steps.append({"step": "hello", "answers": _answers(client.since(0)),
                      "flags": client.latest_flags(since=0) & _STATE_FLAGS,
                      "delimiter_first": client.raw[:1] == b"\x00"})
        step("wheels before arm", lambda: client.send(SetWheels(1000, 1000, 200)))
        step("params", lambda: client.send(SetParams(1440, *GAINS_Q8, 300)))
        step("params zero ticks", lambda: client.send(SetParams(0, *GAINS_Q8, 300)))
        step("arm", lambda: client.send(Arm()))
        for speed in (2000, -3000, 6000, 0):
            step(f"wheels {speed} mrad/s",
                 lambda s=speed: client.send(SetWheels(s, s, 250)))
        # Stale TTL: one command valid 80 ms, then silence: the motor watchdog trips.
        step("stale ttl", lambda: client.send(SetWheels(2000, 2000, 80)), wait_s=0.3)
        step("wheels after trip", lambda: client.send(SetWheels(2000, 2000, 200)))
        step("ping after trip", lambda: client.send(Ping()))
        step("re-arm", lambda: client.send(Arm()))
        step("wheels ttl 0 (watchdog default)", lambda: client.send(SetWheels(1000, 1000, 0)))
        # Malformed frames: none may be answered or acted on. Each is followed by a valid
        # zero-speed command that keeps the motor watchdog fed (and shows the board alive).
        def malformed(name: str, data: Any) -> None:
            def action() -> None:
                client.send_raw(data() if callable(data) else data)
                client.send(SetWheels(0, 0, 300))
            step(name, action)

        malformed("bad crc estop", lambda: raw_wire(0x04, client.next_seq(), crc_delta=1))
        malformed("bad cobs", b"\x05\x01\x02\x00")
        malformed("oversized", b"\x01" * 40 + b"\x00")
        malformed("truncated", b"\x02\x05\x00")
        malformed("unknown type", lambda: raw_wire(0x06, client.next_seq()))
        malformed("wrong length arm", lambda: raw_wire(0x03, client.next_seq(), b"\x01"))
        malformed("board-to-host type", lambda: raw_wire(0x83, client.next_seq(), b"\x00\x00"))
        step("keep alive", lambda: client.send(SetWheels(1000, 1000, 250)))
        step("estop", lambda: client.send(Estop()))
        step("wheels while estopped", lambda: client.send(SetWheels(1000, 1000, 200)))
        step("arm after estop", lambda: client.send(Arm()))
        step("params clamp watchdog", lambda: client.send(SetParams(1440, *GAINS_Q8, 5000)))
    finally:
        client.close()
    # Reset: a new connection is a DTR reset: a fresh HELLO, disarmed.
    client = LinkClient(port)
    try:
        client.wait_for(Hello)
        time.sleep(0.1)
        steps.append({"step": "reset (reconnect)", "answers": _answers(client.since(0)),
                      "flags": client.latest_flags(since=0) & _STATE_FLAGS,
                      "delimiter_first": client.raw[:1] == b"\x00"})
    finally:
        client.close()
    return steps
