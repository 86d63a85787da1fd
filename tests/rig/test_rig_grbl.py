"""GRBL 1.1 as it really behaves (issue 15, must-show 1): for each numbered behaviour,
the emulator does what the firmware does, and the driver copes; with the shipped rig
file's timeouts a capture completes with and without homing, in a negative machine
space with soft limits on. Emulator time is scaled (``timescale``): a homing cycle of
tens of seconds takes a second or two here."""
from __future__ import annotations

import json
import re
import time

import numpy as np
import pytest
import serial

import rig.emulator  # noqa: F401  (sim:// URLs)
from microfacet.errors import FormatError
from microfacet.exr import read_channel
from rig.capture import run_capture
from rig.config import DEFAULT_RIG, RigConfig
from rig.emulator import port_state, world
from rig.errors import RigError
from rig.grbl import GrblGantry
from rig.grbl_protocol import move_time_s, parse_status, trapezoid_s
from rig.session import check_capture
from rig_util import small_rig, urls

FAST = dict(poll_s=0.01, response_timeout_s=0.5, boot_timeout_s=2.0, reconnect_timeout_s=1.0)
#: A stock GRBL 1.1h with home switches: negative machine space, slow homing.
STOCK = "space=negative&seek=500&locate=25&debounce=250&pulloff=1&max_rate=1000&accel=50"


def lines_until(port, end: bytes, timeout=3.0) -> list[str]:
    """Lines read from a raw emulator port up to and including one equal to ``end``."""
    out, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        ln = port.readline()
        if ln:
            out.append(ln.decode("latin-1").strip())
            if ln.strip() == end:
                return out
    raise AssertionError(f"no {end!r} within {timeout} s; got {out}")


def raw(url, **kw):
    p = serial.serial_for_url(url, baudrate=115200, timeout=0.01, **kw)
    lines_until(p, b"Grbl 1.1h ['$' for help]")
    p.read(1000)
    return p


def report(port):
    """Ask a raw emulator port for a status report and parse it."""
    port.write(b"?")
    for _ in range(100):
        ln = port.readline().decode("latin-1").strip()
        if ln.startswith("<"):
            return parse_status(ln)
    raise AssertionError("no status report")


def assert_took(dt, expected_s, early):
    """The emulator's machine time passed in ``dt`` wall seconds: never earlier than
    planned, by more than the fraction ``early`` (polling), and not hung. A loaded host
    only delays the answers, so lateness is bounded loosely: 3 × plus 0.5 s."""
    assert (1 - early) * expected_s <= dt <= 3 * expected_s + 0.5, (dt, expected_s)


def world_of(url):
    return world(re.search(r"world=(\w+)", url).group(1))


# -- 1. homing: no status report, tens of seconds ------------------------------------------
def test_homing_answers_no_status_query_until_it_is_over():
    g, _ = urls(gantry_opts=STOCK + "&start=-100", timescale=0.02)
    p = raw(g)
    p.write(b"$H\n")
    t0 = time.monotonic()
    got = b""
    while b"ok\r\n" not in got and time.monotonic() - t0 < 5:
        p.write(b"?")                       # asked every 10 ms: none is answered meanwhile
        got += p.read(200)
    dt = time.monotonic() - t0
    # Seek 100 mm at 500 mm/min, pull off, locate 1 mm at 25 mm/min, pull off, 4 × 250 ms.
    expected = (trapezoid_s(100, 500, 50) + 2 * trapezoid_s(1, 500, 50) + trapezoid_s(1, 25, 50)
                + 1.0)
    assert expected > 15
    assert_took(dt, 0.02 * expected, early=0.25)
    # up to the cycle's ok: a '?' written after it (the loop writes until it reads the ok)
    # is answered after it, legitimately
    lines = got[:got.index(b"ok\r\n") + 4].decode().split("\r\n")
    assert lines[-2] == "ok" and lines[-3].startswith("<Home|MPos:-1.000,")
    assert sum(ln.startswith("<") for ln in lines) == 1      # one report, after the cycle
    p.close()


def test_driver_waits_out_a_homing_cycle_far_longer_than_its_response_timeout():
    g, _ = urls(gantry_opts=STOCK + "&start=-100", timescale=0.02)
    t0 = time.monotonic()
    gantry = GrblGantry(g, travel_mm=(-200, 0), machine_space="negative",
                        **dict(FAST, response_timeout_s=0.1)).connect()
    assert time.monotonic() - t0 > 2.5 * 0.1 and gantry.homed and not gantry.recoveries
    assert gantry.position() == pytest.approx(-1.0)           # pulled off the switch
    assert gantry.homing_limit_s() > 1.25 * 2 * 1.5 * 200 / 500 * 60   # from $25, $130


# -- 2. homing is optional; $X only where the rig says so ------------------------------------
def test_homing_disabled_controller_starts_idle_and_refuses_h():
    g, _ = urls(gantry_opts="homing=0")
    p = serial.serial_for_url(g, baudrate=115200, timeout=0.05)
    assert lines_until(p, b"Grbl 1.1h ['$' for help]")[-1] == "Grbl 1.1h ['$' for help]"
    assert p.read(100) == b""                                  # no alarm lock message
    p.write(b"$H\n")
    assert lines_until(p, b"error:5") == ["error:5"]
    p.write(b"$20=1\n")                                        # soft limits need homing
    assert lines_until(p, b"error:10") == ["error:10"]
    p.write(b"G1 X5 F500\n")
    assert lines_until(p, b"ok") == ["ok"]
    p.close()


def test_rig_decides_whether_to_home_and_whether_x_may_unlock():
    g, _ = urls(gantry_opts="homing=0")
    with pytest.raises(RigError, match=r"gantry.home = true.*\$22=0.*error:5"):
        GrblGantry(g, **FAST).connect()
    g, _ = urls(gantry_opts="homing=0")
    gantry = GrblGantry(g, home=False, **FAST).connect()
    assert not gantry.homed and gantry.move_to(40.0) == pytest.approx(40.0, abs=1 / 160)
    g, _ = urls()                                              # $22=1: Alarm at power-up
    with pytest.raises(RigError, match=r"locked in Alarm.*gantry.unlock"):
        GrblGantry(g, home=False, **FAST).connect()
    g, _ = urls()
    gantry = GrblGantry(g, home=False, unlock=True, **FAST).connect()
    assert gantry.status().state == "Idle" and not gantry.homed


# -- 3. machine space ---------------------------------------------------------------------
def test_stock_machine_space_is_negative_and_soft_limits_alarm():
    g, _ = urls(gantry_opts="space=negative")
    p = raw(g)
    p.write(b"$H\n")
    lines_until(p, b"ok")
    assert report(p).mpos[0] == pytest.approx(-1.0)              # pull-off $27 = 1 mm
    p.write(b"G21 G90 G1 X-150 F3000\n")
    assert lines_until(p, b"ok") == ["ok"]
    p.write(b"G1 X10\n")                                           # beyond MPos 0
    assert lines_until(p, b"ALARM:2") == ["ALARM:2"]
    p.close()
    g, _ = urls(gantry_opts="space=positive")                     # HOMING_FORCE_SET_ORIGIN
    gantry = GrblGantry(g, **FAST).connect()
    assert gantry.position() == pytest.approx(0.0)


def test_rig_file_states_the_machine_space():
    g, _ = urls(gantry_opts="space=negative")
    with pytest.raises(RigError, match=r"X=-1.000 with \$23=0: its machine space is negative.*set it to \"negative\""):
        GrblGantry(g, **FAST).connect()
    g, _ = urls(gantry_opts="space=negative&travel=150")
    with pytest.raises(RigError, match=r"travel_mm \[-200, 0\].*\[-150, 0\].*\$130"):
        GrblGantry(g, travel_mm=(-200, 0), machine_space="negative", **FAST).connect()
    d = json.loads(DEFAULT_RIG.read_text())
    for edit, msg in ((dict(machine_space="negative"), "reaches above 0"),
                      (dict(machine_space="up"), "machine_space must be"),
                      (dict(home=False, unlock=1), "unlock: expected true or false"),
                      (dict(unlock=True), "unlock = true needs home = false"),
                      (dict(reconnect_timeout_s=0), "reconnect_timeout_s must be positive")):
        bad = json.loads(json.dumps(d))
        bad["gantry"].update(edit)
        with pytest.raises(FormatError, match=r"<rig>: \[gantry\] .*" + msg):
            RigConfig.from_dict(bad)


# -- 4. after ALARM:1: 500 ms, a reset before that is dropped, no ? until reset -------------
def test_hard_limit_alarm_deafness_and_dropped_reset():
    g, _ = urls(gantry_opts="faults=alarm@2", timescale=0.2)
    p = raw(g)
    p.write(b"$H\n")
    lines_until(p, b"ok")
    p.write(b"G1 X100 F3000\n")                # line 2: the limit trips halfway
    lines_until(p, b"ok")
    p.write(b"G4 P0\n")
    assert lines_until(p, b"ALARM:1") == ["ALARM:1"]
    t_alarm = time.monotonic()
    p.write(b"\x18?")                           # too early: dropped, and no report
    msg = lines_until(p, b"[MSG:Reset to continue]")
    assert msg == ["[MSG:Reset to continue]"]
    assert_took(time.monotonic() - t_alarm, 0.2 * 0.5, early=0.5)
    p.write(b"?")
    time.sleep(0.05)
    assert p.read(200) == b""                   # critical: nothing answers but a reset
    p.write(b"\x18")
    after = lines_until(p, b"[MSG:'$H'|'$X' to unlock]")
    assert after == ["ok", "", "Grbl 1.1h ['$' for help]", "[MSG:'$H'|'$X' to unlock]"]
    p.close()


def test_limit_switch_that_stays_pressed_ends_in_seconds_with_shipped_timeouts():
    d = RigConfig.load().gantry
    g, _ = urls(gantry_opts="faults=limit@6&debounce=25&boot=0.1", timescale=1.0)
    gantry = GrblGantry.from_rig(g, dict(d, travel_mm=[0.0, 200.0]))
    gantry.connect()
    gantry.move_to(5.0)
    t0 = time.monotonic()
    with pytest.raises(RigError, match=r"limit switch stays pressed.*Check Limits.*--resume"):
        gantry.move_to(40.0)
    assert time.monotonic() - t0 < 3.0 and world_of(g).limit_pressed == {0}


# -- 5. a reset banner while a move may still run: wait for Idle before $H/$X ---------------
def test_h_and_settings_are_refused_while_moving():
    g, _ = urls(timescale=0.05)
    p = raw(g)
    p.write(b"$X\nG1 X150 F3000\n")
    lines_until(p, b"ok")
    lines_until(p, b"ok")
    p.write(b"$H\n")
    assert lines_until(p, b"error:8") == ["error:8"]
    p.write(b"$$\n")
    assert lines_until(p, b"error:8") == ["error:8"]
    p.close()


def test_driver_waits_for_idle_on_a_board_found_moving():
    """A board without DTR reset, left moving by a driver that was killed: the next
    driver hears no banner, finds it running, waits for Idle, and only then homes."""
    g, _ = urls(gantry_opts="dtr=0", timescale=0.05)
    p = serial.serial_for_url(g, baudrate=115200, timeout=0.01)
    p.write(b"$X\nG1 X180 F3000\n")                # 3.7 s of motion, × 0.05
    time.sleep(0.03)
    p.close()
    gantry = GrblGantry(g, **dict(FAST, boot_timeout_s=0.05)).connect()
    assert gantry.homed and not gantry.recoveries and gantry.position() == pytest.approx(0.0)
    assert world_of(g).carriage_mm[0] == pytest.approx(0.0, abs=1e-3)


# -- 6. F capped by $110; time limits from the real rate; never two lines in flight ---------
def test_feed_is_capped_by_max_rate_and_limits_follow_it(monkeypatch):
    g, _ = urls(gantry_opts="max_rate=600&accel=100", timescale=0.05)
    gantry = GrblGantry(g, **FAST).connect()
    assert (gantry.settings[110], gantry.settings[120]) == (600.0, 100.0)
    assert gantry.move_time_s(100) == pytest.approx(trapezoid_s(100, 600, 100))
    assert move_time_s(100, 3000, gantry.settings, 0) == pytest.approx(100 / 10 + 10 / 100)
    limits = []
    send = gantry.send

    def spy(line, max_wait_s=None, silent=False):
        if line == "G4 P0":
            limits.append(max_wait_s)
        return send(line, max_wait_s, silent)
    monkeypatch.setattr(gantry, "send", spy)
    t0 = time.monotonic()
    gantry.move_to(100.0)
    dt = time.monotonic() - t0
    assert_took(dt, 0.05 * (100 / 10 + 10 / 100), early=0.3)    # at 600 (3000: 0.125 s)
    assert limits[0] >= 1.5 * gantry.move_time_s(100)
    assert port_state(g).get("overlaps", 0) == 0


# -- 7. $10: every status report variant -----------------------------------------------------
def test_every_status_report_variant_parses():
    st = parse_status("<Idle|MPos:1.000,2.000,3.000|FS:0,0>")
    assert st.state == "Idle" and list(st.mpos) == [1, 2, 3]
    st = parse_status("<Run|WPos:5.000,0.000,0.000|Bf:14,127|FS:500,0|WCO:10.000,0.000,0.000>")
    assert st.mpos[0] == 15 and st.buffer == (14, 127) and st.feed == 500
    st = parse_status("<Hold:0|WPos:5.000,0.000,0.000|F:300|Pn:XZ|Ov:100,100,100|A:SF>",
                      wco=np.array([1.0, 0.0, 0.0]))
    assert (st.state, st.substate, st.mpos[0], st.pins, st.feed) == ("Hold", 0, 6.0, "XZ", 300)
    assert parse_status("<Idle|WPos:5.000,0.000,0.000|FS:0,0>").mpos is None   # no WCO yet
    st = parse_status("<Alarm|MPos:-1.000,0.000,0.000|Ln:99|FS:0,0|Pn:X|WCO:0.000,0.000,0.000>")
    assert st.line_number == 99 and st.pins == "X" and st.mpos[0] == -1


@pytest.mark.parametrize("mask, wco", [(0, "10,0,0"), (2, "0,0,0"), (3, "5,0,0")])
def test_driver_reads_every_status_report_variant(mask, wco):
    g, _ = urls(gantry_opts=f"mask={mask}&wco={wco}")
    gantry = GrblGantry(g, **FAST).connect()
    for x in (20.0, 60.0, 35.0):
        assert gantry.move_to(x) == pytest.approx(x, abs=1 / 160)
    raw_ = gantry.last_status.raw
    assert ("WPos" in raw_) == (mask & 1 == 0) and ("Bf:" in raw_) == bool(mask & 2)


# -- must-show 1: full captures with the shipped timeouts -----------------------------------
def stock_rig(tmp_path, **gantry):
    """The shipped rig's gantry timing on a negative machine space, 3 steps, 6 LEDs."""
    shipped = {k: v for k, v in RigConfig.load().gantry.items()
               if k.endswith("_s") or k == "retries"}
    return small_rig(tmp_path, gantry=dict(shipped, travel_mm=[-200.0, 0.0], start_mm=-100.0,
                                           stop_mm=-20.0, machine_space="negative",
                                           origin_world_mm=60.0, **gantry))


def test_full_captures_with_shipped_timeouts_homing_and_not(tmp_path):
    homed = tmp_path / "homed"
    g, led = urls(gantry_opts=STOCK + "&soft=1&start=-150", timescale=0.1)
    t0 = time.monotonic()
    m = run_capture(homed, "diffuse:0.6", stock_rig(tmp_path), g, led, progress=False)
    assert time.monotonic() - t0 > 2.0      # homing alone: ~21 s of machine time × 0.1
    assert m.provenance["complete"] and not m.rig["recoveries"]
    assert sorted({im.gantry_mm for im in m.images}) == [-100.0, -60.0, -20.0]
    ref = check_capture(homed)
    for kind, opts, gantry in (("off", "homing=0", dict(home=False)),
                               ("unlocked", "homing=1&soft=1", dict(home=False, unlock=True))):
        g, led = urls(gantry_opts=f"{STOCK}&{opts}&start=0", timescale=0.1)
        got = run_capture(tmp_path / kind, "diffuse:0.6", stock_rig(tmp_path, **gantry), g, led,
                          progress=False)
        # The carriage stood at true MPos 0 at power-up: the same images as when homed.
        assert [im.to_json() for im in got.images] == [im.to_json() for im in ref.images]
        for im in got.images:
            assert np.array_equal(read_channel(tmp_path / kind / im.file, "RGB"),
                                  read_channel(homed / im.file, "RGB"))
