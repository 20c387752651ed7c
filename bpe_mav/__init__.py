"""bpe-mav: bearing-only formation control of drone swarms over MAVLink.

Layers (each knows only those below it):

- ``bpe_mav.formation``: the paper's mathematics in numpy, no I/O.
- ``bpe_mav.mavlink``: MAVLink bytes, frames, clocks and links; knows nothing of formations.
- ``bpe_mav.controller``: one vehicle's controller without I/O (``core``) and the loop that
  hosts one or many (``host``).
- ``sim``: the point-mass multi-vehicle simulator.
- ``bpe_mav.swarm``: the simulator and every controller in one process.
- ``bpe_mav.cli``: the ``bpe-mav`` command line.

For scripts: ``load``, ``check``, ``simulate`` and ``fly`` (bpe_mav/api.py), and ``sweep``:
a study of many points on Dask (bpe_mav/study.py, bpe_mav/sweeps.py).
"""

from bpe_mav.api import Flight, VehicleFlight, check, fly, load, simulate, vehicle_flight
from bpe_mav.errors import BpeMavError, ConfigError
from bpe_mav.sweeps import sweep

__version__ = "0.1.0"
__all__ = ["BpeMavError", "ConfigError", "Flight", "VehicleFlight", "check", "fly", "load", "simulate", "sweep", "vehicle_flight"]
