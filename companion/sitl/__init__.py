"""Autopilot emulator and ArduPilot SITL support for tests and `companion demo`."""
