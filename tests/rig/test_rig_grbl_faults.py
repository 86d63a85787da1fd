"""Faults of a real GRBL 1.1 during a capture (issue 15, must-show 2): a hard-limit alarm
mid-move, a reset during a move, a reset while idle, the controller killed and
restarted, a limit switch that stays pressed. Each is recovered from or reported
clearly, and ``--resume`` then gives the same images as a clean run, none lost and
none doubled. Also: a board that never connected leaves no recovery in the manifest,
an LED stuck on, the resume hint, ``--camera sim`` with a real gantry port."""
from __future__ import annotations

import json
import re
import shlex
import time

import pytest
from click.testing import CliRunner

from fit_material.main import cli
from microfacet.capture import Manifest
from rig.capture import run_capture
from rig.emulator import port_state, world
from rig.errors import LedFault, LimitSwitchPressed, PositionLost
from rig.leds import LedBoard
from rig_util import PtyBridge, same_images, small_rig, urls

MATERIAL = "diffuse:0.6"
# Gantry lines of a session: 1 $$, 2 $H, 3 G21 G90, then G1 and G4 P0 per step (4-5, 6-7, 8-9).
G1_STEP1, G4_STEP1 = 6, 7


def journal_indices(folder) -> list[int]:
    lines = (folder / "journal.jsonl").read_text().splitlines()[1:]
    return [json.loads(ln)["index"] for ln in lines if ln.strip()]


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("clean")
    rig = small_rig(tmp, camera={"shot_noise": 1e-4, "read_noise": 1e-4})
    g, led = urls()
    m = run_capture(tmp / "full", MATERIAL, rig, g, led, progress=False)
    return rig, tmp / "full", m


def world_name(url: str) -> str:
    return re.search(r"world=(\w+)", url).group(1)


@pytest.mark.parametrize("fault, recovered_from", [
    (f"alarm@{G1_STEP1}", "ALARM:1"),            # a limit trips halfway through a move
    # reset while the carriage moves; on a loaded machine the reset can land after the
    # carriage stopped, where the firmware sends no ALARM:3 and the banner is the sign
    (f"softreset@{G4_STEP1}", ("ALARM:3", "reset unexpectedly")),
    (f"softreset@{G1_STEP1}", "reset unexpectedly"),   # reset while idle
    (f"power@{G1_STEP1}&down=2", "read failed"),       # controller killed, restarted
])
def test_fault_is_recovered_and_the_images_equal_a_clean_run(tmp_path, clean, fault,
                                                             recovered_from):
    rig, full, m = clean
    g, led = urls(gantry_opts=f"faults={fault}", timescale=0.05)
    got = run_capture(tmp_path / "cap", MATERIAL, rig, g, led, progress=False)
    signs = recovered_from if isinstance(recovered_from, tuple) else (recovered_from,)
    assert any(sign in r for r in got.rig["recoveries"] for sign in signs), got.rig["recoveries"]
    assert port_state(g)["faults"].fired and port_state(g).get("overlaps", 0) == 0
    same_images(tmp_path / "cap", full)
    assert journal_indices(tmp_path / "cap") == list(range(len(m.images)))


def test_stuck_limit_switch_is_reported_and_resume_after_freeing_it_completes(tmp_path, clean):
    rig, full, m = clean
    g, led = urls(gantry_opts=f"faults=limit@{G1_STEP1}", timescale=0.05)
    t0 = time.monotonic()
    with pytest.raises(LimitSwitchPressed, match="Check Limits.*--resume"):
        run_capture(tmp_path / "cap", MATERIAL, rig, g, led, progress=False)
    assert time.monotonic() - t0 < 5
    taken = journal_indices(tmp_path / "cap")
    assert 0 < len(taken) < len(m.images)
    assert not Manifest.load(tmp_path / "cap").rig["recoveries"]   # nothing was recovered
    world(world_name(g)).limit_pressed.clear()          # freed by hand, controller restarted
    run_capture(tmp_path / "cap", MATERIAL, rig, g, led, progress=False, resume=True)
    same_images(tmp_path / "cap", full)
    assert journal_indices(tmp_path / "cap") == list(range(len(m.images)))    # none doubled


def test_restart_without_homing_is_reported_and_resume_completes(tmp_path, clean):
    """A rig that does not home cannot know where a restarted controller is: a clear
    error; the operator puts the carriage back at its power-up place and resumes."""
    _, full, m = clean
    rig = small_rig(tmp_path, camera={"shot_noise": 1e-4, "read_noise": 1e-4},
                    gantry={"home": False})
    g, led = urls(gantry_opts=f"homing=0&faults=power@{G1_STEP1 - 1}&down=2", timescale=0.05)
    with pytest.raises(PositionLost, match=r"restarted \(MPos 20.000 → 0.000\).*--resume"):
        run_capture(tmp_path / "cap", MATERIAL, rig, g, led, progress=False)
    w = world(world_name(g))
    w.carriage_mm[:] = 0.0
    time.sleep(0.1)                                       # its power is back
    run_capture(tmp_path / "cap", MATERIAL, rig, g, led, progress=False, resume=True)
    same_images(tmp_path / "cap", full)
    assert journal_indices(tmp_path / "cap") == list(range(len(m.images)))


def test_cli_resume_hint_names_every_option_and_works(tmp_path, clean):
    rig, full, _ = clean
    g, led = urls(gantry_opts=f"faults=limit@{G1_STEP1}", timescale=0.05)
    args = ["capture", str(tmp_path / "c d"), "--material", MATERIAL, "--rig", str(rig),
            "--port", g, "--led-port", led, "-q"]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 3 and "limit switch stays pressed" in r.output
    hint = r.output.split("continue with: ")[1].strip()
    words = shlex.split(hint)
    assert words[:3] == ["fit-material", "capture", str(tmp_path / "c d")]
    assert words[3:] == args[2:-1] + ["--resume", "-q"]
    world(world_name(g)).limit_pressed.clear()
    r = CliRunner().invoke(cli, words[1:])
    assert r.exit_code == 0, r.output
    same_images(tmp_path / "c d", full)


def test_board_that_never_connected_leaves_no_recovery(tmp_path, clean):
    rig, _, _ = clean
    g, _ = urls()
    with pytest.raises(Exception, match="cannot open"):
        run_capture(tmp_path / "cap", MATERIAL, rig, g, "/dev/no-such-led-board", progress=False)
    m = Manifest.load(tmp_path / "cap")
    assert m.rig["recoveries"] == [] and not m.images


def test_led_stuck_on_is_a_clear_error():
    _, led = urls(leds=8, led_opts="stuckon=2")
    w = world(world_name(led))
    with pytest.raises(LedFault, match=r"20\.\d\d mA flow with every LED off: an LED is stuck on"
                                       r".*--resume") as e:
        LedBoard(led, 8, poll_s=0.01, response_timeout_s=0.5).connect()
    assert e.value.resumable and (2, 255) in w.emitting()
    _, led = urls(leds=8, led_opts="stuckon=2")
    board = LedBoard(led, 8, poll_s=0.01, response_timeout_s=0.5)
    board.link.open()
    board.connected = True
    with pytest.raises(LedFault, match="with LED 5 alone lit.*stuck on"):
        board.light(5, 255)


def test_simulated_camera_with_a_real_gantry_port(tmp_path, clean):
    """--camera sim with the gantry on a real serial device (here a pseudo-terminal in
    front of an emulator): the images are rendered where the controller reports the
    carriage, and equal those of the all-emulated rig."""
    _, full, _ = clean
    # Opening a tty flushes what arrived before: the banner is missed, as on a board
    # without DTR reset, and the driver finds the controller by its status report.
    rig = small_rig(tmp_path, camera={"shot_noise": 1e-4, "read_noise": 1e-4},
                    gantry={"boot_timeout_s": 0.2})
    g, _ = urls()
    _, led = urls()         # another world: its carriage never moves, only the reports do
    bridge = PtyBridge(g)
    try:
        assert not bridge.path.startswith("sim://")
        m = run_capture(tmp_path / "cap", MATERIAL, rig, bridge.path, led, progress=False)
    finally:
        bridge.close()
    assert m.rig["ports"]["gantry"] == bridge.path
    assert world(world_name(led)).carriage_mm[0] == 0.0
    same_images(tmp_path / "cap", full)
