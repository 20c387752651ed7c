"""What a controller relays of its own vehicle to its neighbours' controllers.

Its vehicle's SYSTEM_TIME, LOCAL_POSITION_NED and GLOBAL_POSITION_INT (as the autopilot
sent them, sysid kept): what the neighbours need for bearings timed on its clock and for
position fusion. In lockstep all of them; in real time the positions at the control rate
only (a neighbour steps no faster), the time always. The caller sends what is chosen in
one datagram to each neighbour.
"""

from __future__ import annotations

from typing import Any

from bpe_mav.controller.cadence import Cadence
from bpe_mav.mavlink.codec import MAV_COMP_ID_AUTOPILOT1, mavlink

SYSTEM_TIME_ID, GLOBAL_POSITION_INT_ID = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
RELAYED = (SYSTEM_TIME_ID, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, GLOBAL_POSITION_INT_ID)


class RelayPolicy:
    def __init__(self, sysid: int, control_period_ms: float, *, lockstep: bool) -> None:
        self.sysid, self.lockstep = sysid, lockstep
        self.cadence = Cadence(control_period_ms)

    def select(self, msgs: list[Any]) -> list[Any]:
        """Of the pymavlink messages just read from our vehicle's link, those to relay now."""
        ours = [m for m in msgs if m.get_msgId() in RELAYED
                and m.get_srcSystem() == self.sysid and m.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1]
        if not ours or self.lockstep:
            return ours
        gpi = [m for m in ours if m.get_msgId() == GLOBAL_POSITION_INT_ID]
        if gpi and not self.cadence.due(gpi[-1].time_boot_ms):
            return [m for m in ours if m.get_msgId() == SYSTEM_TIME_ID]  # positions between control instants stay here
        return ours
