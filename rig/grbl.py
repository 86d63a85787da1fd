"""The gantry driver: a GRBL 1.1 controller over serial (real or ``sim://grbl``).

Session: open the port (the Arduino resets and prints its banner), home with ``$H``
(GRBL starts locked in Alarm when homing is enabled; ``$X`` unlocks without homing),
select millimetres and absolute coordinates (``G21 G90``), then for every step
``G1 X… F…`` followed by ``G4 P0`` — GRBL answers ``G1`` as soon as the move is
planned, but ``G4 P0`` only once the planner is empty, i.e. the carriage has stopped —
and a ``?`` status report whose ``MPos`` is the position we record. The reported
position is checked against the target (within ``tolerance_mm``; GRBL positions are
whole motor steps).

Alarms: ``ALARM:1`` (hard limit) and ``ALARM:3`` (reset in motion) lose the position:
the driver soft-resets (0x18), re-homes and repeats the move; ``ALARM:2`` (soft limit:
the target lies beyond ``$130``) and homing failures (``ALARM:6``–``9``) are
configuration or hardware problems and end in a clear error.
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass

import numpy as np

from .errors import ControllerAlarm, ControllerError, PositionError, RigError
from .link import Controller

GRBL_ERRORS = {
    1: "G-code words consist of a letter and a value; letter was not found",
    2: "numeric value format is not valid or missing an expected value",
    3: "'$' system command was not recognised or supported",
    5: "homing cycle is not enabled via settings",
    8: "'$' command can only be used when GRBL is idle",
    9: "G-code locked out during alarm or jog state",
    20: "unsupported or invalid G-code command",
    22: "feed rate has not yet been set or is undefined",
    25: "a G-code word was repeated in the block",
    28: "a G-code command is missing a required value word (P or L)",
}
GRBL_ALARMS = {
    1: "hard limit triggered; machine position is likely lost, re-homing required",
    2: "soft limit: the motion target exceeds machine travel",
    3: "reset while in motion; position lost, re-homing required",
    4: "probe fail", 5: "probe fail",
    6: "homing fail: reset during active homing cycle",
    7: "homing fail: safety door was opened during homing",
    8: "homing fail: pull off failed to clear limit switch",
    9: "homing fail: could not find limit switch within search distance",
}
AXES = "XYZ"
_STATUS = re.compile(r"^<([A-Za-z]+)(?::\d+)?((?:\|[^|>]*)*)>$")


@dataclass
class GrblStatus:
    state: str
    mpos: np.ndarray
    feed: float
    raw: str


def parse_status(line: str) -> GrblStatus:
    """Parse a GRBL 1.1 status report ``<State|MPos:x,y,z|FS:f,s|…>``."""
    from .errors import GarbledResponse
    m = _STATUS.match(line)
    fields = dict(f.split(":", 1) for f in m.group(2).strip("|").split("|") if ":" in f) if m else {}
    try:
        mpos = np.array([float(v) for v in fields["MPos"].split(",")])
        if len(mpos) < 1:
            raise ValueError
        feed = float(fields.get("FS", fields.get("F", "0")).split(",")[0])
    except (KeyError, ValueError):
        raise GarbledResponse(f"unreadable GRBL status report {line!r}")
    return GrblStatus(m.group(1), mpos, feed, line)


class GrblGantry(Controller):
    NAME = "gantry"
    BANNER_PREFIX = "Grbl "
    BUSY_STATES = ("Run", "Home", "Jog", "Hold", "Door")

    def __init__(self, url: str, axis: str = "X", travel_mm=(0.0, 200.0), feed_mm_min=3000.0,
                 tolerance_mm=0.02, homing_timeout_s=30.0, home=True, **kw):
        super().__init__(url, **kw)
        self.axis = axis
        self.axis_index = AXES.index(axis)
        self.travel_mm = tuple(float(v) for v in travel_mm)
        self.feed_mm_min = float(feed_mm_min)
        self.tolerance_mm = float(tolerance_mm)
        self.homing_timeout_s = float(homing_timeout_s)
        self.home_on_connect = home
        self.homed = False
        self.position_mm: float | None = None
        self.settings: dict[int, float] = {}

    @classmethod
    def from_rig(cls, url: str, gantry: dict, **kw) -> "GrblGantry":
        return cls(url, axis=gantry["axis"], travel_mm=gantry["travel_mm"],
                   feed_mm_min=gantry["feed_mm_min"], tolerance_mm=gantry["tolerance_mm"],
                   homing_timeout_s=gantry["homing_timeout_s"],
                   response_timeout_s=gantry["response_timeout_s"], poll_s=gantry["poll_s"],
                   retries=gantry["retries"], **kw)

    def parse_status(self, line):
        return parse_status(line)

    def explain_error(self, code):
        return GRBL_ERRORS.get(code, "")

    def explain_alarm(self, code):
        return GRBL_ALARMS.get(code, "")

    # -- set-up ------------------------------------------------------------------------------
    def connect(self) -> "GrblGantry":
        self._open_and_wait_banner()
        self.with_recovery("initialise", self.initialise)
        self._check_travel()
        return self

    def initialise(self) -> None:
        """Home (or unlock), then millimetres and absolute coordinates."""
        self.homed = False
        self.position_mm = None
        if self.home_on_connect:
            self.send("$H", max_wait_s=self.homing_timeout_s)
            self.homed = True
        else:
            self.send("$X")
        self.send("G21 G90")

    def read_settings(self) -> dict[int, float]:
        lines = self.with_recovery("read settings ($$)", lambda: self.send("$$"))
        out = {}
        for ln in lines:
            m = re.match(r"^\$(\d+)=([-\d.]+)$", ln)
            if m:
                out[int(m.group(1))] = float(m.group(2))
        self.settings = out
        return out

    def _check_travel(self) -> None:
        """The rig file's travel must fit the controller's own limit ($130 + axis)."""
        s = self.read_settings()
        key = 130 + self.axis_index
        if key in s and self.travel_mm[1] > s[key] + 1e-6:
            raise RigError(f"gantry {self.url}: the rig file allows travel up to "
                           f"{self.travel_mm[1]:g} mm but the controller's ${key} (max travel) "
                           f"is {s[key]:g} mm; fix gantry.travel_mm in the rig file")

    # -- recovery ----------------------------------------------------------------------------
    def recoverable(self, problem):
        if isinstance(problem, ControllerAlarm):
            return problem.code in (1, 3)
        if isinstance(problem, ControllerError):
            return problem.code == 9        # locked after a reset we did not see
        return super().recoverable(problem)

    def recover(self, problem):
        if isinstance(problem, (ControllerAlarm, ControllerError, PositionError)):
            self.reset_and_home()
        else:
            super().recover(problem)

    def resync(self) -> None:
        super().resync()
        if self.last_status is not None and self.last_status.state == "Alarm":
            # Locked (an alarm whose message went astray, or a reset): start afresh.
            self.reset_and_home()

    def reset_and_home(self) -> None:
        """Soft reset (0x18: clears a locked alarm), wait for the banner, home again."""
        self.link.write(b"\x18")
        if not self._wait_banner(self.boot_timeout_s):
            Controller.resync(self)
        self.initialise()

    # -- motion ------------------------------------------------------------------------------
    def expected_move_s(self, distance_mm: float) -> float:
        return abs(distance_mm) / (self.feed_mm_min / 60.0) + 1.0

    def move_to(self, target_mm: float) -> float:
        """Move the carriage to ``target_mm`` (machine coordinates) and return the position
        the controller reports once it has stopped."""
        lo, hi = self.travel_mm
        if not lo - 1e-9 <= target_mm <= hi + 1e-9:
            raise RigError(f"gantry {self.url}: target {target_mm:g} mm is outside the travel "
                           f"[{lo:g}, {hi:g}] mm of the rig file")

        def attempt():
            here = self.position_mm if self.position_mm is not None else lo
            self.send(f"G1 {self.axis}{target_mm:.3f} F{self.feed_mm_min:.0f}")
            # G4 P0 is answered only when the planner has emptied: the move is over.
            self.send("G4 P0", max_wait_s=max(5.0, 5 * self.expected_move_s(target_mm - here)))
            st = self.status()
            pos = float(st.mpos[self.axis_index])
            if st.state != "Idle":
                raise PositionError(f"gantry {self.url}: state {st.state} after the move to "
                                    f"{target_mm:g} mm (expected Idle)")
            if abs(pos - target_mm) > self.tolerance_mm:
                raise PositionError(f"gantry {self.url}: reports {self.axis}={pos:.3f} mm after "
                                    f"a move to {target_mm:.3f} mm (tolerance "
                                    f"{self.tolerance_mm:g} mm)")
            self.position_mm = pos
            return pos

        return self.with_recovery(f"move to {self.axis}={target_mm:g} mm", attempt)

    def position(self) -> float:
        st = self.with_recovery("status", self.status)
        return float(st.mpos[self.axis_index])

    def wait_idle(self, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.status().state == "Idle":
                return
            time.sleep(self.poll_s)
        raise RigError(f"gantry {self.url}: not idle after {timeout_s:g} s")
