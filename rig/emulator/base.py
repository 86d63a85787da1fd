"""What both controller emulators share: timed output, line input, fault injection and
the simulated physical world they act on.

Timing is lazy and thread-free: the device advances its state to the current time
whenever the port is read or written, and every byte it sends carries the time at
which it would have arrived over the wire (serial byte time at the baud rate plus the
controller's own latency). All durations are multiplied by ``timescale`` (1 =
realistic, 0 = instant, for tests).

Faults (the ``faults=`` URL option, comma separated):

    KIND@N    fire once, at the N-th command line the device receives (1-based,
              counted across re-opening the port)
    KIND:P    fire at each command line with probability P (``seed=`` makes it repeatable)

    lose        the response to that line is never sent
    garble      the response arrives with one character corrupted
    reset       the controller resets spontaneously (as on a power glitch): the line
                is lost and the start-up banner is printed
    disconnect  the port dies: every read and write raises SerialException; it can be
                opened again unless ``reopen=0``
    alarm       (gantry) a hard-limit alarm halfway through the next move
"""
from __future__ import annotations

import random
import threading
import time
from dataclasses import dataclass, field

import numpy as np

FAULT_KINDS = {"lose", "garble", "reset", "disconnect", "alarm"}


class FaultSpecError(ValueError):
    pass


@dataclass
class FaultPlan:
    """The faults of one emulated port (shared by every opening of the same URL)."""

    once: dict = field(default_factory=dict)       # kind -> set of line numbers
    rate: dict = field(default_factory=dict)       # kind -> probability per line
    seed: int = 0
    line_count: int = 0
    fired: list = field(default_factory=list)      # (line number, kind), for tests

    def __post_init__(self):
        self.rng = random.Random(self.seed)

    @classmethod
    def parse(cls, spec: str, seed: int = 0, allowed=FAULT_KINDS) -> "FaultPlan":
        plan = cls(seed=seed)
        for item in filter(None, (s.strip() for s in spec.split(","))):
            if "@" in item:
                kind, n = item.split("@", 1)
                if kind not in allowed:
                    raise FaultSpecError(f"unknown fault {kind!r} (known: {', '.join(sorted(allowed))})")
                try:
                    plan.once.setdefault(kind, set()).add(int(n))
                except ValueError:
                    raise FaultSpecError(f"fault {item!r}: expected KIND@LINE with an integer line")
            elif ":" in item:
                kind, p = item.split(":", 1)
                if kind not in allowed:
                    raise FaultSpecError(f"unknown fault {kind!r} (known: {', '.join(sorted(allowed))})")
                try:
                    plan.rate[kind] = float(p)
                except ValueError:
                    raise FaultSpecError(f"fault {item!r}: expected KIND:PROBABILITY")
            else:
                raise FaultSpecError(f"fault {item!r}: expected KIND@LINE or KIND:PROBABILITY")
        return plan

    def next_line(self) -> set[str]:
        """Count one received line; the faults that fire on it."""
        self.line_count += 1
        n = self.line_count
        kinds = {k for k, lines in self.once.items() if n in lines}
        for k, p in sorted(self.rate.items()):
            if self.rng.random() < p:
                kinds.add(k)
        for k in sorted(kinds):
            self.fired.append((n, k))
        return kinds


@dataclass
class World:
    """The physical truth the emulated controllers act on and the simulated camera
    sees: where the carriage really is and which LEDs really emit, how strongly."""

    name: str
    carriage_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    led_levels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    led_gain: np.ndarray = field(default_factory=lambda: np.ones((0, 3)))   # true / nominal
    stuck: set = field(default_factory=set)                                # LEDs that never light
    refresh: list = field(default_factory=list)                            # devices to update

    def update(self) -> None:
        """Bring every attached device to the present (motion in progress etc.)."""
        for dev in list(self.refresh):
            dev.update()

    def emitting(self) -> list[tuple[int, int]]:
        """(LED, level) of the LEDs that physically emit light now."""
        self.update()
        return [(int(n), int(v)) for n, v in enumerate(self.led_levels)
                if v > 0 and n not in self.stuck]

    def ensure_leds(self, count: int, spread: float, seed: int) -> None:
        if len(self.led_levels) != count:
            self.led_levels = np.zeros(count, dtype=np.int64)
            rng = np.random.default_rng(seed)
            # Optical efficiency differs from LED to LED (and a little per channel): the
            # board cannot see it, only a white-reference calibration can.
            self.led_gain = np.clip(1.0 + spread * rng.standard_normal((count, 3)), 0.3, None) \
                if spread > 0 else np.ones((count, 3))


_WORLDS: dict[str, World] = {}
_PORTS: dict[str, dict] = {}
_LOCK = threading.Lock()


def world(name: str = "default") -> World:
    """The named simulated world (created on first use)."""
    with _LOCK:
        if name not in _WORLDS:
            _WORLDS[name] = World(name)
        return _WORLDS[name]


def port_state(url: str) -> dict:
    """State that survives re-opening the same URL (fault counters, dead ports)."""
    with _LOCK:
        return _PORTS.setdefault(url, {})


def reset_all() -> None:
    """Forget every world and port (tests)."""
    with _LOCK:
        _WORLDS.clear()
        _PORTS.clear()


def corrupt(line: str, rng: random.Random) -> str:
    """One character of ``line`` changed (never into CR or LF, never a no-op)."""
    if not line:
        return "\x7f"
    i = rng.randrange(len(line))
    c = ord(line[i])
    for bit in rng.sample(range(7), 7):
        d = c ^ (1 << bit)
        if chr(d) not in "\r\n" and d != c:
            return line[:i] + chr(d) + line[i + 1:]
    return line[:i] + "\x7f" + line[i + 1:]


class LineDevice:
    """A controller that talks in CR LF terminated lines, with timed output."""

    BYTE_BITS = 10          # 8N1: start bit, 8 data bits, stop bit
    LATENCY_S = 0.0005      # firmware time to parse a line and answer
    REALTIME = b""          # bytes handled immediately, outside the line buffer

    def __init__(self, url: str, options: dict, baudrate: int, world_: World):
        self.url = url
        self.options = options
        self.timescale = float(options.get("timescale", 1.0))
        self.byte_s = self.BYTE_BITS / max(baudrate, 1)
        self.world = world_
        self.shared = port_state(url)
        if "faults" not in self.shared:
            self.shared["faults"] = FaultPlan.parse(options.get("faults", ""),
                                                    int(options.get("seed", 0)), self.FAULTS)
        self.faults: FaultPlan = self.shared["faults"]
        self.rng = random.Random(int(options.get("seed", 0)) + 7919 * self.faults.line_count)
        self._out: list[tuple] = []     # (time ready, order, bytes, time sending starts)
        self._order = 0
        self._rx = bytearray()
        self.busy_until = 0.0       # the firmware processes no line before this time
        self.dead = False
        self.world.refresh.append(self)

    FAULTS = FAULT_KINDS

    # -- time ---------------------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic()

    def dur(self, seconds: float) -> float:
        return seconds * self.timescale

    # -- output -------------------------------------------------------------------------
    def emit(self, text: str, at: float | None = None) -> None:
        """Queue ``text`` + CR LF at time ``at`` (default now); it arrives after the bytes
        already on the wire at that time, at the baud rate."""
        data = (text + "\r\n").encode("latin-1")
        at = self.now() if at is None else at
        start = max([at] + [o[0] for o in self._out if o[3] <= at])
        ready = start + self.dur(self.LATENCY_S + len(data) * self.byte_s)
        self._order += 1
        self._out.append((ready, self._order, data, start))
        self._out.sort()

    def cancel_output_after(self, t: float) -> None:
        """Drop output not yet sent at time ``t`` (reset, alarm)."""
        self._out = [o for o in self._out if o[0] <= t]

    def readable(self) -> bytes:
        """Bytes that have arrived by now (removed from the queue)."""
        self.update()
        t = self.now()
        ready = [o for o in self._out if o[0] <= t]
        self._out = [o for o in self._out if o[0] > t]
        return b"".join(o[2] for o in ready)

    def next_ready_time(self) -> float | None:
        return self._out[0][0] if self._out else None

    def pending_bytes(self) -> int:
        t = self.now()
        return sum(len(o[2]) for o in self._out if o[0] <= t)

    # -- input --------------------------------------------------------------------------
    def receive(self, data: bytes) -> None:
        self.update()
        for b in data:
            c = bytes([b])
            if c in self.REALTIME:
                self.realtime(c)
            elif c in (b"\n", b"\r"):
                line = self._rx.decode("latin-1")
                self._rx.clear()
                self._line_received(line)
            else:
                self._rx += c

    def _line_received(self, line: str) -> None:
        text = line.strip()
        kinds = self.faults.next_line() if text else set()
        if "disconnect" in kinds:
            self.dead = True
            self.power_off()
            return
        if "reset" in kinds:
            self.power_up()
            return
        responses = self.process_line(text, kinds)
        for at, resp in responses:
            if "lose" in kinds:
                continue
            if "garble" in kinds:
                resp = corrupt(resp, self.faults.rng)
            self.emit(resp, at)

    # -- to implement ---------------------------------------------------------------------
    def process_line(self, line: str, kinds: set[str]) -> list[tuple[float | None, str]]:
        """Responses (time or None for 'now', text) to one received line."""
        raise NotImplementedError

    def realtime(self, c: bytes) -> None:
        """The real-time bytes both protocols share: ``?`` (status) and 0x18 (soft
        reset), ignored while the device boots."""
        if self.now() < self.boot_until:
            return
        if c == b"?":
            self.emit(self.status_report())
        elif c == b"\x18":
            self.soft_reset()

    def status_report(self) -> str:
        raise NotImplementedError

    def soft_reset(self) -> None:
        raise NotImplementedError

    def update(self) -> None:
        """Advance the device state to now."""

    def power_up(self) -> None:
        """Start-up after power-on or a spontaneous reset."""
        raise NotImplementedError

    def power_off(self) -> None:
        """The device loses power or USB (disconnect)."""

    def close(self) -> None:
        if self in self.world.refresh:
            self.world.refresh.remove(self)
