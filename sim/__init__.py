"""The multi-vehicle MAVLink simulator (point-mass SITL stand-in)."""
