"""What a round trip does (:class:`RoundTripConfig`), where its inputs live, and the demo's
settings."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from fitter.baseline_capture import BASELINES

SCENES = Path(__file__).resolve().parents[1] / "scenes"
DEFAULT_GT = SCENES / "default_gt.json"
RGL_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "rgl"

FIT = "tabulated"                  # our fitted model's name in tables and figures
GT = "ground truth"
LABELS = {"ward_iso": "Ward iso", "ward_aniso": "Ward aniso", "ggx_aniso": "GGX aniso"}

#: The demo's rig file: the seed's camera at 45° and a second one at 75°, 15° from the
#: normal (the placement measured in docs/benchmarks.md); the demo and bench_roundtrip
#: use it unless given another rig file.
DEMO_RIG_FILE = Path(__file__).resolve().parents[1] / "scenes" / "rig_two_cameras.json"
#: The demo's overrides of its rig: a coarser gantry step and smaller cameras, and the
#: demo's texel grid, so capture + fit + renders take a few minutes on 2 cores.
DEMO_RIG = {"gantry": {"step_mm": 10.0}, "camera": {"width": 192, "height": 144}}
DEMO_TEXELS = (24, 24)


@dataclass
class RoundTripConfig:
    """What the round trip does; the defaults are the ``roundtrip`` command's."""

    geometry: str = "rig"                  # "rig" (the rig file) or "reference" (see capture_manifest)
    rig: str | None = None                 # rig file (default scenes/rig.json)
    rig_overrides: dict = field(default_factory=dict)   # e.g. {"gantry": {"step_mm": 10}}
    cameras: list | None = None            # camera tables (as the rig file's cameras list,
                                           # applied after rig_overrides) replacing the rig's
    texels: tuple[int, int] | None = None  # texel grid for BSDF ground truths
    heldout_every: int = 5                 # every k-th light position is held out (every camera)
    capture: str = "mitsuba"               # the rig's simulated camera, or "closed-form" (numpy)
    noise: float = 0.0                     # relative sensor noise of the capture
    lobes: int | str = "auto"              # GGX lobes of the fitter's shape prior (fit --lobes)
    eta_pooling: str = "median"            # how a material's texels share η (fit --eta-pooling)
    lobe_fallback: bool = True             # texels whose lobe predicts better take it (fitter.validation)
    dictionary: int | None = None          # fit --dictionary K: K canonical NDFs, index and rotation
    baselines: tuple[str, ...] = tuple(BASELINES)
    views: tuple = None                    # default: novel_views.VIEWS
    resolution: int = 128
    spp: int = 256                         # samples per pixel of each method's views
    reference_spp: int = 1024              # of the ground truth's views (own seed)
    render: bool = True
    export: bool = False                   # export the fit (glTF, MaterialX) and measure the loss
    ndf_texels: int = 3
    progress: bool = True
    seed: int = 0

    def to_json(self) -> dict:
        return asdict(self)


def parse_second_camera(text: str) -> dict:
    """The camera table of ``--second-camera ELEV_DEG[,AZIMUTH_DEG]``: the primary camera's
    table (same distance, size and field of view) at that elevation above the sample
    plane and, when given, that azimuth (degrees from +x, as the rig file's), named after
    them. ValueError when ``text`` is not one or two numbers."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        if not 1 <= len(parts) <= 2:
            raise ValueError
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"expected ELEV_DEG or ELEV_DEG,AZIMUTH_DEG (degrees), got {text!r}") from None
    if not 0.0 < values[0] < 90.0:
        raise ValueError(f"the elevation must be in (0, 90) degrees, got {values[0]:g}")
    table = {"elevation_deg": values[0]}
    name = f"second (elevation {values[0]:g}"
    if len(values) == 2:
        table["azimuth_deg"] = values[1]
        name += f", azimuth {values[1]:g}"
    return dict(table, name=name + ")")


def cameras_adding(table: dict, geometry: str = "rig", rig=None) -> list[dict]:
    """``RoundTripConfig.cameras`` that add the camera ``table`` to the cameras of the
    capture geometry (the rig file ``rig``'s, default scenes/rig.json, or the reference
    geometry's one camera): every existing camera as it is, then a copy of the primary
    camera updated by ``table``."""
    n = 1
    if geometry == "rig":
        from rig.config import RigConfig
        n = RigConfig.load(rig).n_cameras
    return [{} for _ in range(n)] + [dict(table)]
