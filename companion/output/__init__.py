"""The autopilot side: steady-rate pose propagation and MAVLink external-navigation output."""
