"""MAVLink transport and protocol: codec, links, frames, clocks, autopilot profiles.

Knows nothing of formations. Everything above it sees the small types defined here.
"""
