"""Helpers for the rig tests: a small, fast rig and unique emulator URLs."""
from __future__ import annotations

import itertools
import json
from pathlib import Path

from rig.config import RigConfig

_ids = itertools.count()


def small_rig(tmp_path: Path, **over) -> Path:
    """The default rig shrunk for tests: 6 LEDs, 3 gantry steps, a 64 x 48 camera, fast
    driver polling. Keyword arguments override sections (dicts)."""
    d = RigConfig.load().to_json()
    d["leds"].update(count=6, pitch_mm=16.0)
    d["gantry"].update(start_mm=20.0, stop_mm=100.0, step_mm=40.0, poll_s=0.01,
                       response_timeout_s=0.5, homing_timeout_s=10.0)
    d["camera"].update(width=64, height=48)
    d["sample"].update(texels=[8, 8])
    for section, values in over.items():
        d[section].update(values)
    path = tmp_path / f"rig_{next(_ids)}.json"
    path.write_text(json.dumps(d))
    return path


def urls(leds: int = 6, world: str | None = None, gantry_opts: str = "", led_opts: str = "",
         timescale: float = 0.0) -> tuple[str, str]:
    """A (gantry, LED board) pair of emulator URLs in a fresh world of their own."""
    w = world or f"w{next(_ids)}"
    g = f"sim://grbl?timescale={timescale}&world={w}" + (f"&{gantry_opts}" if gantry_opts else "")
    led = f"sim://leds?timescale={timescale}&world={w}&n={leds}" + (f"&{led_opts}" if led_opts else "")
    return g, led
