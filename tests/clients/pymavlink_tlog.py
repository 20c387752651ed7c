"""A ground-station recorder built on pymavlink: listen on a port and write a telemetry log
in the standard format (big-endian Unix microseconds, then the frame), the format
pymavlink's mavfile.setup_logfile, MAVProxy and QGroundControl write.

    MAVLINK20=1 python pymavlink_tlog.py PORT LOG.tlog SECONDS
"""

import struct
import sys
import time

from pymavlink import mavutil


def main() -> None:
    port, path, seconds = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="ardupilotmega")
    end = time.monotonic() + seconds
    n = 0
    with open(path, "wb") as log:
        while time.monotonic() < end:
            msg = conn.recv_match(blocking=True, timeout=0.2)
            if msg is not None and msg.get_type() != "BAD_DATA":
                log.write(struct.pack(">Q", int(time.time() * 1e6) & ~3) + msg.get_msgbuf())
                n += 1
    conn.close()
    print(n)


if __name__ == "__main__":
    main()
