"""Emulated controllers behind serial URLs: ``sim://grbl?…`` (the gantry, GRBL 1.1) and
``sim://leds?…`` (the LED board). Importing this package registers the ``sim://``
scheme with pyserial, so the drivers open emulators and real ports the same way::

    serial.serial_for_url("sim://grbl?timescale=0&faults=lose@4,alarm:0.1&seed=2")
"""
import serial

from .base import FaultPlan, World, port_state, reset_all, world

if __name__ not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(__name__)

__all__ = ["FaultPlan", "World", "port_state", "reset_all", "world"]
