"""Real autopilot firmware in software-in-the-loop, one instance per vehicle.

The user brings the firmware build (ArduPilot's ``arducopter``, PX4's ``px4`` built as
``px4_sitl_default``; each project documents its own build). This module knows how to
start instance i of each so that it looks like vehicle i of a scenario:

- ArduCopter: ``arducopter --model + -I i --sysid i+1 -w --home LAT,LON,ALT,0
  --defaults copter.parm --start-time T0 --speedup K``. MAVLink on TCP 5760+10i (the
  controller) and 5762+10i (the telemetry recorder); every instance gets the same
  ``--start-time``, so their GPS clocks (SYSTEM_TIME) agree within tens of ms.
- PX4 with SIH: ``PX4_SIM_MODEL=sihsim_quadx PX4_HOME_LAT/LON/ALT=... px4 -d -i i ETC``
  (PX4_SIM_SPEED_FACTOR for K). Instance i sends its onboard stream to UDP 14540+i (the
  controller) and its ground-station stream to UDP 14550 (the recorder, one socket for
  all instances); sysid i+1. At most 10 instances: PX4 gives the 11th and later one port.

``TelemetryRecorder`` listens to every vehicle's second link and writes what the
autopilots said, unchanged, to a standard telemetry log (``vehicles.tlog``); ``convert``
turns it into the truth file that ``analyze`` reads. It also tells the launcher how far
each vehicle's mission clock has got (SYSTEM_TIME and GLOBAL_POSITION_INT).
"""

from __future__ import annotations

import select
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from bpe_mav.errors import ConfigError
from bpe_mav.mavlink.clock import MissionClock
from bpe_mav.mavlink.codec import Codec, mavlink
from bpe_mav.mavlink.transport import Address, Link, open_link
from bpe_mav.mavlink.translate import command_long
from bpe_mav.record.tlog import TlogWriter

AUTOPILOTS = ("ardupilot", "px4")
PX4_MAX_INSTANCES = 10
ARDUPILOT_PORT = 5760  # + 10 i: the controller's link (SERIAL0)
ARDUPILOT_SECOND_PORT = 5762  # + 10 i: the recorder's link (SERIAL1, SITL's default "tcp:2")
PX4_ONBOARD_PORT = 14540  # + i
PX4_GCS_PORT = 14550
RECORDER_SYSID, RECORDER_COMPID = 255, 190  # a ground station (MAV_COMP_ID_MISSIONPLANNER)
MAV_CMD_SET_MESSAGE_INTERVAL = 511
STREAMS_US = {33: 20_000, 2: 1_000_000}  # GLOBAL_POSITION_INT at 50 Hz, SYSTEM_TIME at 1 Hz


@dataclass(frozen=True, slots=True, kw_only=True)
class Firmware:
    """A firmware build to start as SITL instances.

    autopilot: "ardupilot" or "px4". binary: ``arducopter`` or ``px4``. data: ArduPilot's
    parameter defaults file (``Tools/autotest/default_params/copter.parm`` of its source
    tree), PX4's ``etc`` folder of the build (beside ``bin/``).
    """

    autopilot: str
    binary: Path
    data: Path

    @classmethod
    def locate(cls, autopilot: str, binary: Path, data: Path | None = None) -> "Firmware":
        """Check the build and find its data beside it; a ConfigError names what is missing."""
        if autopilot not in AUTOPILOTS:
            raise ConfigError(f"--sitl {autopilot!r}: expected one of {', '.join(AUTOPILOTS)}")
        binary = Path(binary).expanduser().resolve()
        if not binary.is_file():
            raise ConfigError(f"--sitl-bin {binary}: no such file (the firmware's SITL build: arducopter or px4)")
        if not binary.stat().st_mode & 0o111:
            raise ConfigError(f"--sitl-bin {binary}: not executable")
        if data is None:
            if autopilot == "ardupilot":  # build/sitl/bin/arducopter in the source tree
                data = binary.parents[3] / "Tools" / "autotest" / "default_params" / "copter.parm" if len(binary.parents) > 3 else Path("copter.parm")
            else:  # build/px4_sitl_default/bin/px4
                data = binary.parent.parent / "etc"
        data = Path(data).expanduser().resolve()
        if not data.exists():
            what = "ArduPilot's copter.parm (Tools/autotest/default_params/ in its source tree)" if autopilot == "ardupilot" else "the build's etc/ folder"
            raise ConfigError(f"--sitl-data {data}: not found; give {what}")
        return cls(autopilot=autopilot, binary=binary, data=data)

    def command(self, i: int, *, home: tuple[float, float, float], start_unix_s: int, speedup: float) -> tuple[list[str], dict[str, str]]:
        """Command line and extra environment of instance ``i`` (vehicle i+1)."""
        lat, lon, alt = home
        if self.autopilot == "ardupilot":
            return ([str(self.binary), "--model", "+", "--speedup", f"{speedup:g}", "-I", str(i), "--sysid", str(i + 1), "-w",
                     "--home", f"{lat:.7f},{lon:.7f},{alt:.2f},0", "--defaults", str(self.data), "--start-time", str(start_unix_s)], {})
        env = {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_HOME_LAT": f"{lat:.7f}", "PX4_HOME_LON": f"{lon:.7f}", "PX4_HOME_ALT": f"{alt:.2f}"}
        if speedup != 1.0:
            env["PX4_SIM_SPEED_FACTOR"] = f"{speedup:g}"
        return [str(self.binary), "-d", "-i", str(i), str(self.data)], env  # -d: no pxh shell (it prompts 290 MB a run onto /dev/null input)

    def controller_link(self, i: int) -> str:
        if self.autopilot == "ardupilot":
            return f"tcp:127.0.0.1:{ARDUPILOT_PORT + 10 * i}"
        return f"udpin:127.0.0.1:{PX4_ONBOARD_PORT + i}"

    def check_count(self, n: int) -> None:
        if self.autopilot == "px4" and n > PX4_MAX_INSTANCES:
            raise ConfigError(f"--sitl px4: {n} vehicles; PX4 SITL gives instances past {PX4_MAX_INSTANCES} one shared port")

    def telemetry_links(self, n: int) -> list[str]:
        if self.autopilot == "ardupilot":
            return [f"tcp:127.0.0.1:{ARDUPILOT_SECOND_PORT + 10 * i}" for i in range(n)]
        return [f"udpin:127.0.0.1:{PX4_GCS_PORT}"]


class TelemetryRecorder(threading.Thread):
    """Every vehicle's own telemetry, as sent, to a tlog; each vehicle's mission time.

    Asks each vehicle for GLOBAL_POSITION_INT (50 Hz) and SYSTEM_TIME (1 Hz) with
    MAV_CMD_SET_MESSAGE_INTERVAL every few seconds (ArduPilot streams nothing unasked, per
    link), and sends a ground station's HEARTBEAT at 1 Hz.
    """

    def __init__(self, links: list[str], n: int, tlog: Path, mission_start_unix_us: int) -> None:
        super().__init__(name="telemetry-recorder", daemon=True)
        self.n = n
        self.links: list[Link] = [open_link(url) for url in links]
        self.codecs = [Codec(RECORDER_SYSID, RECORDER_COMPID) for _ in self.links]
        self.writer = TlogWriter(tlog)
        self.clock = MissionClock(mission_start_unix_us)
        self.mission_t_s: dict[int, float] = {}  # sysid -> newest mission time of a position
        self.heard: set[int] = set()
        self._senders: list[dict[int, Address]] = [{} for _ in self.links]  # per link: sysid -> where it sends from
        self._halt = threading.Event()
        self.error: str | None = None

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5.0)
        for link in self.links:
            link.close()
        self.writer.close()

    def reached(self, t_s: float) -> bool:
        """Whether every vehicle's positions have reached mission time ``t_s``."""
        return len(self.mission_t_s) == self.n and min(self.mission_t_s.values()) >= t_s

    def _send(self, k: int, msg) -> None:
        link, codec = self.links[k], self.codecs[k]
        data = codec.encode(msg)
        senders = self._senders[k]
        if not senders:
            link.send(data)  # a point-to-point link (or nobody heard yet)
        for addr in set(senders.values()):  # one socket for all: answer each vehicle where it sends from
            link.send_to(data, addr)

    def _ask(self) -> None:
        heartbeat = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)  # GCS, MAV_AUTOPILOT_INVALID, active
        for k in range(len(self.links)):
            self._send(k, heartbeat)
            for sysid in range(1, self.n + 1):
                for msg_id, interval in STREAMS_US.items():
                    self._send(k, command_long(sysid, MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval))

    def run(self) -> None:
        next_ask = 0.0
        try:
            while not self._halt.is_set():
                now = time.monotonic()
                if now >= next_ask:
                    self._ask()
                    next_ask = now + (1.0 if len(self.heard) < self.n else 3.0)
                fds = {}
                for k, link in enumerate(self.links):  # a TCP link reconnects with a new socket
                    fd = link.fileno()
                    if fd >= 0:
                        fds[fd] = k
                if not fds:
                    time.sleep(0.1)
                    continue
                ready, _, _ = select.select(list(fds), [], [], 0.1)
                for fd in ready:
                    self._read(fds[fd])
        except OSError as exc:
            self.error = f"telemetry recorder: {exc}"

    def _read(self, k: int) -> None:
        link, codec = self.links[k], self.codecs[k]
        chunks = link.recv()
        stamp = int(time.time() * 1e6)
        for data, addr in chunks:
            for msg in codec.decode(data, stream=link.stream):
                sysid = msg.get_srcSystem()
                self.writer.write(stamp, bytes(msg.get_msgbuf()))
                if not 1 <= sysid <= self.n or msg.get_srcComponent() != 1:
                    continue
                self.heard.add(sysid)
                if addr is not None:
                    self._senders[k][sysid] = addr
                kind = msg.get_type()
                if kind == "SYSTEM_TIME":
                    self.clock.observe(sysid, msg.time_unix_usec, msg.time_boot_ms)
                elif kind == "GLOBAL_POSITION_INT":
                    t = self.clock.mission_time_s(sysid, msg.time_boot_ms)
                    if t is not None:
                        self.mission_t_s[sysid] = t
