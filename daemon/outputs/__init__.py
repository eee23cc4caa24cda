"""Outputs: MAVLink to the autopilot and Zenoh to the fleet, fed from typed estimates."""
