"""``fit-material capture``: run the rig's capture plan into a capture folder."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from fitter.cli import rgb_option
from microfacet.exr import FormatError

DEFAULT_GANTRY_URL = "sim://grbl"
DEFAULT_LED_URL = "sim://leds"


def _world_of(url: str) -> str | None:
    """The emulated world a sim:// URL acts on (None for a real port)."""
    if not url.startswith("sim://"):
        return None
    from rig.emulator.protocol_sim import parse_url
    return parse_url(url)[1].get("world", "default")


def build_camera(spec: str, rig, material, gantry_url: str, led_url: str):
    from rig.camera import FolderWatcherCamera, SimulatedCamera
    if spec == "sim":
        worlds = {_world_of(gantry_url), _world_of(led_url)}
        if None in worlds or len(worlds) != 1:
            raise click.UsageError("the simulated camera needs both --port and --led-port to be "
                                   "sim:// emulators of the same world (world=…)")
        from rig.emulator import world
        return SimulatedCamera(rig, material, world(worlds.pop()))
    if spec.startswith("watch:"):
        return FolderWatcherCamera(spec[len("watch:"):], rig.camera())
    raise click.BadParameter(f"expected 'sim' or 'watch:FOLDER', got {spec!r}", param_hint="--camera")


def run(out, material, rig_path=None, port=DEFAULT_GANTRY_URL, led_port=DEFAULT_LED_URL,
        resume=False, camera="sim", reference=None, calibration=None, progress=True,
        on_image=None):
    """The capture as a function (the CLI and the tests call this)."""
    from rig.calibration import calibrate, intensities_from_calibration
    from rig.config import RigConfig
    from rig.grbl import GrblGantry
    from rig.leds import LedBoard
    from rig.session import CaptureSession, apply_calibration
    from microfacet.capture import Manifest

    rig = RigConfig.load(rig_path)
    led_intensity, cal = None, None
    if calibration is not None:
        cal = Manifest.load(calibration).calibration
        if "led_intensity_w_sr" not in cal:
            raise FormatError(Path(calibration) / "manifest.json",
                              "has no LED calibration (capture a white reference with --reference)")
        try:
            led_intensity, missing = intensities_from_calibration(cal, rig.led_count)
        except ValueError as e:
            raise FormatError(Path(calibration) / "manifest.json", str(e))
        lacking = [n for n in rig.active_leds() if n in missing]
        if lacking:
            raise FormatError(Path(calibration) / "manifest.json",
                              f"the calibration has no intensity for LED(s) {lacking}")
    backend = build_camera(camera, rig, material, port, led_port)
    gantry = GrblGantry.from_rig(port, rig.gantry)
    leds = LedBoard.from_rig(led_port, rig.leds, rig.gantry)
    session = CaptureSession(out, rig, backend, gantry, leds, material=str(material),
                             led_intensity=led_intensity, calibration=cal,
                             ports={"gantry": port, "leds": led_port, "camera": camera},
                             progress=progress, on_image=on_image)
    manifest = session.run(resume=resume)
    if reference is not None:
        cal = calibrate(out, manifest, reference, rig.led_count, rig.leds["level"])
        manifest = apply_calibration(out, cal, rig.led_count, rig.leds["level"])
    return manifest


@click.command()
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--material", "-m", required=True, metavar="MAT_OR_SCENE",
              help="material folder, RGL .bsdf file, Mitsuba BSDF .json/.xml, or "
                   "diffuse[:ALBEDO] / roughconductor[:ALPHA]")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), default=None,
              help="rig description (default: scenes/rig.json)")
@click.option("--port", default=DEFAULT_GANTRY_URL, show_default=True,
              help="gantry (GRBL) serial port or pyserial URL")
@click.option("--led-port", default=DEFAULT_LED_URL, show_default=True,
              help="LED-board serial port or pyserial URL")
@click.option("--camera", default="sim", show_default=True,
              help="'sim' (Mitsuba renders the emulated rig) or 'watch:FOLDER' (tethered camera)")
@click.option("--resume", is_flag=True, help="continue an interrupted capture in OUT")
@click.option("--reference", callback=rgb_option(0.0, 1.0, low_open=True), default=None, metavar="ALBEDO",
              help="OUT is a capture of a white diffuse reference of this albedo: calibrate "
                   "the LED intensities from it")
@click.option("--calibration", type=click.Path(file_okay=False), default=None,
              help="a calibrated reference capture whose LED intensities to use")
@click.option("--quiet", "-q", is_flag=True, help="no progress bar")
def capture(out, material, rig_path, port, led_port, camera, resume, reference, calibration, quiet):
    """Capture OUT: step the gantry, light each LED, take an image, write the capture
    folder (images + manifest.json) of method.md §4."""
    from rig.errors import LedFault, RigError
    from rig.session import CaptureExists
    t0 = time.monotonic()
    try:
        m = run(out, material, rig_path, port, led_port, resume, camera, reference, calibration,
                progress=not quiet)
    except CaptureExists as e:
        raise click.UsageError(str(e))
    except LedFault as e:
        click.echo(f"error: {e}", err=True)
        click.echo("a changed rig file starts a new plan: capture into a new folder", err=True)
        sys.exit(3)
    except RigError as e:
        click.echo(f"error: {e}", err=True)
        click.echo(f"the images taken so far are kept; continue with: fit-material capture "
                   f"{out} --material {material} --resume", err=True)
        sys.exit(3)
    except KeyboardInterrupt:
        click.echo(f"\ninterrupted; continue with: fit-material capture {out} --material "
                   f"{material} --resume", err=True)
        sys.exit(130)
    n = len(m.images)
    dt = time.monotonic() - t0
    cal = "calibrated" if "led_intensity_w_sr" in m.calibration else "nominal LED intensities"
    click.echo(f"wrote {out}: {n} images ({m.camera.width} x {m.camera.height}), {cal}, "
               f"{dt:.1f} s ({n / max(dt, 1e-9):.1f} images/s)")
