"""The capture plan: every (gantry step, LED, camera, exposure) the rig visits, in order
(docs/method.md §4).

The order minimises motion: the gantry sweeps once from the end nearest its home
(position 0 after ``$H``) to the other, and never goes back; at each step the LEDs are
switched one at a time (only electronics, no motion), alternating direction from one
step to the next (a serpentine over the step × LED grid, so consecutive images are
always lit from neighbouring positions); with the LED on, every camera takes its whole
HDR bracket (camera 0 first, then camera 1, ...) before the LED is switched.

Each entry has a stable index and file name, so a resumed capture knows exactly
which images exist and never takes one twice. Image file names::

    img_NNNNN_sSSS_ledLL_eB.exr        a one-camera rig (as before several cameras existed)
    img_NNNNN_sSSS_ledLL_cC_eB.exr     a rig with several cameras: C is the camera index

(NNNNN plan index, SSS gantry step, LL LED, B bracket index.)
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

from .config import RigConfig


@dataclass(frozen=True)
class PlanEntry:
    index: int          # position in the plan (and in the manifest's image list)
    step: int           # gantry step number
    gantry_mm: float    # commanded gantry position
    led: int
    bracket: int        # index into the camera's exposure bracket
    exposure_s: float
    camera: int = 0     # index into the rig's cameras
    n_cameras: int = field(default=1, repr=False)   # cameras in the plan (file naming)

    @property
    def file(self) -> str:
        cam = f"_c{self.camera}" if self.n_cameras > 1 else ""
        return f"img_{self.index:05d}_s{self.step:03d}_led{self.led:02d}{cam}_e{self.bracket}.exr"

    def to_json(self) -> dict:
        d = asdict(self)
        del d["n_cameras"]
        d["file"] = self.file
        return d


def serpentine(n_rows: int, row_items: list) -> list[tuple[int, object]]:
    """(row, item) pairs visiting ``row_items`` forwards on even rows, backwards on odd."""
    out = []
    for r in range(n_rows):
        items = row_items if r % 2 == 0 else row_items[::-1]
        out.extend((r, it) for it in items)
    return out


def make_plan(rig: RigConfig) -> list[PlanEntry]:
    """The capture plan of a rig (docs/method.md §4: a 2D grid of light positions P_q).

    Parameters
    ----------
    rig : RigConfig
        The rig description; each of its cameras shoots every light position with its
        own ``exposures_s`` bracket.

    Returns
    -------
    list of PlanEntry
        In capture order: gantry steps in one sweep, LEDs serpentine, then cameras, then
        brackets; ``index`` is the position in the list.
    """
    positions = list(rig.gantry_positions())
    # Start from the end nearest home (0) so homing and the first move are short.
    if abs(positions[-1]) < abs(positions[0]):
        positions = positions[::-1]
    brackets = [c["exposures_s"] for c in rig.camera_cfgs]
    entries = []
    for step, led in serpentine(len(positions), rig.active_leds()):
        for cam, exposures in enumerate(brackets):
            for b, t in enumerate(exposures):
                entries.append(PlanEntry(len(entries), step, float(positions[step]), int(led), b,
                                         float(t), cam, len(brackets)))
    return entries


def plan_digest(plan: list[PlanEntry]) -> str:
    """A short hash of the plan, stored with a capture so a resume can check it (a
    one-camera plan hashes as it did before plans named cameras)."""
    single = all(e.n_cameras == 1 for e in plan)
    rows = [e.to_json() for e in plan]
    if single:
        for r in rows:
            del r["camera"]
    text = json.dumps(rows, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def motion_mm(plan: list[PlanEntry], start_mm: float = 0.0) -> float:
    """Total gantry travel of a plan (mm) starting from ``start_mm``."""
    total, here = 0.0, start_mm
    for e in plan:
        total += abs(e.gantry_mm - here)
        here = e.gantry_mm
    return total
