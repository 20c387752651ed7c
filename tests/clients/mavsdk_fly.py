"""MAVSDK (the PyPI binding) flies one simulated PX4-flavour vehicle; prints one JSON line.

    python mavsdk_fly.py PORT SYSID
"""

import json
import sys
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
from mavsdk.plugins.telemetry import Telemetry


def wait_for(pred, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(0.05)
    raise SystemExit(f"timeout waiting for {what}")


def main() -> None:
    port, sysid = int(sys.argv[1]), int(sys.argv[2])
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    result = sdk.add_any_connection(f"udpin://0.0.0.0:{port}")
    out = {"connection": result.name}

    def system():
        for s in sdk.get_systems():
            if s.get_system_id() == sysid and s.is_connected() and s.has_autopilot():
                return s
        return None

    s = wait_for(system, 10, "system")
    tel, act, off = Telemetry(s), Action(s), Offboard(s)
    health = wait_for(lambda: (h := tel.health()) and h.is_global_position_ok and h.is_home_position_ok and h.is_armable and h, 10, "health")
    out["health"] = {"global": health.is_global_position_ok, "home": health.is_home_position_ok, "armable": health.is_armable}
    p0 = tel.position()
    out["start"] = {"lat": p0.latitude_deg, "lon": p0.longitude_deg, "rel_alt": p0.relative_altitude_m}
    act.arm()
    out["armed"] = wait_for(tel.armed, 3, "armed telemetry")
    off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 0.0))
    off.start()
    out["mode_after_start"] = wait_for(lambda: tel.flight_mode().name == "OFFBOARD" and "OFFBOARD", 3, "OFFBOARD")
    time.sleep(3.0)  # climb 3 m
    off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
    time.sleep(2.0)  # 2 m north
    off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    time.sleep(0.5)
    p1 = tel.position()
    v = tel.velocity_ned()
    out["end"] = {"lat": p1.latitude_deg, "lon": p1.longitude_deg, "rel_alt": p1.relative_altitude_m}
    out["velocity_ned"] = [v.north_m_s, v.east_m_s, v.down_m_s]
    off.stop()
    out["mode_after_stop"] = wait_for(lambda: tel.flight_mode().name == "HOLD" and "HOLD", 3, "HOLD")
    print(json.dumps(out), flush=True)
    sdk.destroy()


if __name__ == "__main__":
    main()
