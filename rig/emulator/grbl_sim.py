"""An emulated GRBL 1.1 controller driving the gantry (one carriage, axes X, Y, Z).

What it implements, byte for byte as GRBL 1.1h prints it:

- start-up banner ``\\r\\nGrbl 1.1h ['$' for help]\\r\\n`` after a boot delay (the
  Arduino boot loader eats bytes sent earlier), then ``[MSG:'$H'|'$X' to unlock]``
  (homing is enabled, so GRBL starts in the Alarm state);
- send-response protocol: every line gets ``ok`` or ``error:N``; an empty line gets
  ``ok`` (GRBL uses that for syncing);
- ``$H`` homing (ok when done, MPos 0), ``$X`` unlock, ``$$`` settings, ``$I`` build
  info, ``$G`` parser state, ``$`` help;
- G-code ``G0 G1 G4 G17 G20 G21 G54 G90 G91 G94 F N S T``; ``G1`` is answered when it
  is planned (motion continues in the background), ``G4 P…`` only once the planner has
  emptied and the dwell elapsed (so ``G4 P0`` means "wait until motion has finished");
- real-time ``?`` status ``<Idle|MPos:x,y,z|FS:f,s>`` (with ``|WCO:…`` and ``|Ov:…``
  every tenth report, as GRBL does), ``0x18`` soft reset (``ALARM:3`` when it aborts a
  motion), ``!`` feed hold and ``~`` resume (accepted, no effect here);
- error codes 1, 2, 3, 5, 9, 20, 22, 25, 28 and alarms 1 (hard limit), 2 (soft limit),
  3 (reset while in motion); alarms 1 and 2 lock the controller until a soft reset
  (``[MSG:Reset to continue]``);
- stepper quantisation: positions are whole steps (``$100`` = 80 steps/mm), so the
  reported MPos can differ from the commanded target by up to 1/160 mm.

Options in the URL: ``timescale``, ``faults``, ``seed``, ``world``, ``travel`` (mm,
``$130``), ``steps`` (steps/mm), ``accel`` (mm/s²), ``boot`` (s), ``reopen``.
"""
from __future__ import annotations

import math
import re

import numpy as np

from .base import LineDevice

AXES = "XYZ"
BANNER = "Grbl 1.1h ['$' for help]"
UNLOCK_MSG = "[MSG:'$H'|'$X' to unlock]"
_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")


class Move:
    """One planned linear move with a trapezoidal speed profile."""

    def __init__(self, t0, p0, p1, feed_mm_min, accel, timescale, homing=False):
        self.t0, self.p0, self.p1 = t0, np.asarray(p0, float), np.asarray(p1, float)
        self.homing = homing
        self.feed = feed_mm_min
        d = float(np.linalg.norm(self.p1 - self.p0))
        v = feed_mm_min / 60.0
        self.length, self.v, self.a = d, v, accel
        t_acc = v / accel
        if accel * t_acc * t_acc >= d:          # never reaches full speed
            t_acc = math.sqrt(d / accel) if d > 0 else 0.0
            self.t_acc, self.t_flat, self.v = t_acc, 0.0, accel * t_acc
        else:
            self.t_acc, self.t_flat = t_acc, (d - accel * t_acc * t_acc) / v
        self.duration = 2 * self.t_acc + self.t_flat          # seconds of machine time
        self.scale = timescale
        self.t1 = t0 + self.duration * timescale

    def distance_at(self, t: float) -> float:
        if self.scale == 0 or t >= self.t1:
            return self.length
        tau = max(0.0, (t - self.t0) / self.scale)
        a, ta, tf, v = self.a, self.t_acc, self.t_flat, self.v
        if tau < ta:
            return 0.5 * a * tau * tau
        if tau < ta + tf:
            return 0.5 * a * ta * ta + v * (tau - ta)
        r = max(0.0, self.duration - tau)
        return self.length - 0.5 * a * r * r

    def position(self, t: float) -> np.ndarray:
        if self.length == 0:
            return self.p1.copy()
        return self.p0 + (self.p1 - self.p0) * (self.distance_at(t) / self.length)


class GrblDevice(LineDevice):
    REALTIME = b"?\x18!~"

    def __init__(self, url, options, baudrate, world_):
        super().__init__(url, options, baudrate, world_)
        self.steps = float(options.get("steps", 80.0))           # $100-$102
        self.max_rate = float(options.get("max_rate", 5000.0))   # $110-$112, mm/min
        self.accel = float(options.get("accel", 500.0))          # $120-$122, mm/s²
        self.travel = float(options.get("travel", 200.0))        # $130-$132, mm
        self.homing_feed = float(options.get("homing_feed", 3000.0))  # $25, mm/min
        self.boot_s = float(options.get("boot", 0.5))
        self.reports = 0
        self._init_state()

    # -- state ------------------------------------------------------------------------------
    def _init_state(self):
        self.moves: list[Move] = []
        self.state = "Alarm"
        self.critical = False           # a hard/soft limit alarm: only a reset helps
        self.offset = self.world.carriage_mm.copy()   # physical = MPos + offset
        self.alarm_at = None
        self.alarm_armed = False
        self.boot_until = 0.0
        self._modal_defaults()

    def _modal_defaults(self):
        self.absolute = True
        self.mm = True
        self.motion = 0
        self.feed = None

    @property
    def physical(self) -> np.ndarray:
        return self.world.carriage_mm

    def mpos(self) -> np.ndarray:
        return self.physical - self.offset

    def update(self) -> None:
        t = self.now()
        if self.alarm_at is not None and t >= self.alarm_at:
            self._hard_limit(self.alarm_at)
        while self.moves and t >= self.moves[0].t1:
            m = self.moves.pop(0)
            self.world.carriage_mm = m.p1.copy()
            if m.homing:
                self.offset = m.p1.copy()           # the home switch defines MPos 0
                self.state = "Idle"
        if self.moves and t >= self.moves[0].t0:
            self.world.carriage_mm = self.moves[0].position(t)
        if self.state in ("Run", "Home") and not self.moves:
            self.state = "Idle"
        elif self.moves and self.state == "Idle" and t >= self.moves[0].t0:
            self.state = "Home" if self.moves[0].homing else "Run"

    def _stop_motion(self, t: float) -> None:
        if self.moves and t >= self.moves[0].t0:
            self.world.carriage_mm = self.moves[0].position(t)
        self.moves.clear()
        self.alarm_at = None

    def _hard_limit(self, t: float) -> None:
        """The injected mid-move alarm: a limit switch trips (noise on the line, a
        crash), motion stops dead, everything queued after it is lost."""
        self._stop_motion(t)
        self.cancel_output_after(t)
        self.busy_until = t
        self.state, self.critical = "Alarm", True
        self.emit("ALARM:1", at=t)
        self.emit("[MSG:Reset to continue]", at=t)

    # -- power and reset ------------------------------------------------------------------------
    def power_up(self) -> None:
        self._stop_motion(self.now())
        self.cancel_output_after(self.now())
        self._init_state()
        t = self.now() + self.dur(self.boot_s)
        self.boot_until = t
        self.busy_until = t
        self.emit("", at=t)
        self.emit(BANNER, at=t)
        self.emit(UNLOCK_MSG, at=t)

    def power_off(self) -> None:
        self._stop_motion(self.now())
        self.cancel_output_after(self.now())

    def soft_reset(self) -> None:
        t = self.now()
        moving = bool(self.moves) and self.state in ("Run", "Home")
        alarm = self.state == "Alarm" or moving
        self._stop_motion(t)
        self.cancel_output_after(t)
        self._rx.clear()
        self.busy_until = t
        self.critical = False
        self._modal_defaults()
        if moving:
            self.emit("ALARM:3")
        self.state = "Alarm" if alarm else "Idle"
        self.emit("")
        self.emit(BANNER)
        if alarm:
            self.emit(UNLOCK_MSG)

    # -- real-time commands -------------------------------------------------------------------
    def status_report(self) -> str:
        self.update()
        p = self.mpos()
        feed = self.moves[0].feed if self.moves and self.state in ("Run", "Home") else 0
        s = f"<{self.state}|MPos:{p[0]:.3f},{p[1]:.3f},{p[2]:.3f}|FS:{feed:.0f},0"
        self.reports += 1
        if self.reports % 10 == 1:
            s += "|WCO:0.000,0.000,0.000"
        elif self.reports % 10 == 2:
            s += "|Ov:100,100,100"
        return s + ">"

    # -- lines --------------------------------------------------------------------------------
    def process_line(self, line, kinds):
        t = max(self.now(), self.busy_until)
        if self.now() < self.boot_until or self.critical:
            return []                      # boot loader / locked: the line is lost
        if "alarm" in kinds:
            self.alarm_armed = True
        text = re.sub(r"\(.*?\)|;.*$", "", line).replace(" ", "").upper()
        if not text:
            return [(t, "ok")]
        if text.startswith("$"):
            return self._system(text, t)
        if self.state == "Alarm":
            return [(t, "error:9")]
        return self._gcode(text, t)

    def _system(self, text, t):
        if text == "$H":
            return self._home(t)
        if text == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                return [(t, "[MSG:Caution: Unlocked]"), (t, "ok")]
            return [(t, "ok")]
        if text == "$$":
            settings = {0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002,
                        13: 0, 20: 1, 21: 0, 22: 1, 23: 0, 24: 25.000, 25: self.homing_feed,
                        26: 250, 27: 1.000, 30: 1000, 31: 0, 32: 0}
            out = [(t, f"${k}={v:.3f}" if isinstance(v, float) else f"${k}={v}")
                   for k, v in settings.items()]
            for base, v in ((100, self.steps), (110, self.max_rate), (120, self.accel),
                            (130, self.travel)):
                out += [(t, f"${base + i}={v:.3f}") for i in range(3)]
            return out + [(t, "ok")]
        if text == "$I":
            return [(t, "[VER:1.1h.20190825:]"), (t, "[OPT:V,15,128]"), (t, "ok")]
        if text == "$G":
            g = f"G{self.motion} G54 G17 {'G21' if self.mm else 'G20'} {'G90' if self.absolute else 'G91'}"
            return [(t, f"[GC:{g} G94 M5 M9 T0 F{self.feed or 0:g} S0]"), (t, "ok")]
        if text == "$":
            return [(t, "[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]"),
                    (t, "ok")]
        return [(t, "error:3")]

    def _home(self, t):
        if self.moves:
            return [(t, "error:8")]       # $ commands need Idle
        self.state = "Home"
        move = Move(t, self.physical.copy(), np.zeros(3), self.homing_feed, self.accel,
                    self.timescale, homing=True)
        # Seek, locate and pull-off take about half a second on top of the travel.
        move.t1 += self.dur(0.5)
        self.moves.append(move)
        self.busy_until = move.t1
        return [(move.t1, "ok")]

    def _gcode(self, text, t):
        pos, words = 0, {}
        while pos < len(text):
            if not text[pos].isalpha():
                return [(t, "error:1")]
            m = _WORD.match(text, pos)
            if not m:
                return [(t, "error:2")]
            letter, value = m.group(1), float(m.group(2))
            pos = m.end()
            if letter == "G":
                words.setdefault("G", []).append(value)
                continue
            if letter in words:
                return [(t, "error:25")]
            words[letter] = value
        for g in words.get("G", []):
            if g not in (0, 1, 4, 17, 20, 21, 54, 90, 91, 94):
                return [(t, "error:20")]
        if any(k not in "GMXYZFPNST" for k in words):
            return [(t, "error:20")]
        if "M" in words:
            return [(t, "error:20")]
        gs = words.get("G", [])
        if 20 in gs:
            self.mm = False
        if 21 in gs:
            self.mm = True
        if 90 in gs:
            self.absolute = True
        if 91 in gs:
            self.absolute = False
        unit = 1.0 if self.mm else 25.4
        if "F" in words:
            self.feed = words["F"] * unit
        if 4 in gs:
            if "P" not in words:
                return [(t, "error:28")]
            end = max([t] + [m.t1 for m in self.moves]) + self.dur(words["P"])
            self.busy_until = end
            return [(end, "ok")]
        for g in gs:
            if g in (0, 1):
                self.motion = int(g)
        axes = [a for a in AXES if a in words]
        if not axes:
            return [(t, "ok")]
        feed = self.max_rate if self.motion == 0 else self.feed
        if feed is None:
            return [(t, "error:22")]
        start = self.moves[-1].p1 - self.offset if self.moves else self.mpos()
        target = start.copy()
        for i, a in enumerate(AXES):
            if a in words:
                target[i] = words[a] * unit + (0.0 if self.absolute else start[i])
        if np.any(target < -1e-9) or np.any(target > self.travel + 1e-9):
            self.state, self.critical = "Alarm", True
            return [(t, "ALARM:2"), (t, "[MSG:Reset to continue]")]
        target = np.round(target * self.steps) / self.steps        # whole steps
        t0 = max([t] + [m.t1 for m in self.moves])
        move = Move(t0, start + self.offset, target + self.offset, min(feed, self.max_rate),
                    self.accel, self.timescale)
        self.moves.append(move)
        if self.alarm_armed and move.length > 0:
            self.alarm_armed = False
            self.alarm_at = t0 + 0.5 * (move.t1 - t0)
        if self.state == "Idle":
            self.state = "Run"
        return [(t, "ok")]
