"""The project's own MCAP channels, shared by every process that writes them and by the tools
that read them.

Written every frame or step, so in CDR with a ros2msg schema (record/cdr.py; Foxglove plots
their fields directly):

- ``/truth/swarm`` (bpe_mav/msg/SwarmState): the simulator's ground truth each frame, or a
  telemetry log's positions (``convert``), in the shared ENU frame (x east, y north, z up)
  about the scenario origin: one [x, y, z] per vehicle in ``positions_m`` etc.;
- ``/truth/metrics`` (bpe_mav/msg/FormationMetrics): |p~|, |delta| and the closest pair
  (paper: p~ = p - p*, delta = p~ less the centroid of p~(0));
- ``/controller/step`` (bpe_mav/msg/ControlStep): one control step of a controller: its
  own position, the bearings used (unit vectors, with their ages), the desired state and
  the command sent.

Rare, so JSON with a JSON Schema: ``/sim/events``, ``/controller/events`` (bpe_mav.Event).
MAVLink (``/mavlink/*``) is recorded as it went on the wire: record/mavlink.py.
"""

from bpe_mav.record.cdr import Struct

SWARM_STATE = Struct(
    "bpe_mav/msg/SwarmState",
    (("t_s", "float64"),  # simulation time (s); mission time in a paper start
     ("time_boot_ms", "uint32"),
     ("positions_m", "float64[]"),
     ("velocities_m_s", "float64[]"),
     ("fix_ages_s", "float64[]"),  # from a telemetry log: how old each vehicle's newest position is (s)
     ("commands_m_s", "float64[]"),  # the velocity each vehicle flies to (NaN: none)
     ("armed", "bool[]"),
     ("modes", "string[]")),
    rows={"positions_m": 3, "velocities_m_s": 3, "commands_m_s": 3},
    nullable=frozenset({"fix_ages_s"}), nan_rows=frozenset({"commands_m_s"}),
)
METRICS = Struct(
    "bpe_mav/msg/FormationMetrics",
    (("t_s", "float64"),  # mission time (s)
     ("p_tilde_norm", "float64"),
     ("delta_norm", "float64"),
     ("min_distance_m", "float64")),  # NaN (None when read): a single vehicle
    nullable=frozenset({"min_distance_m"}),
)
STEP = Struct(
    "bpe_mav/msg/ControlStep",
    (("t_s", "float64"),  # mission time of the own position (s)
     ("time_boot_ms", "uint32"),
     ("position_m", "float64[]"),
     ("desired_position_m", "float64[]"),
     ("feedforward_m_s", "float64[]"),
     ("command_enu_m_s", "float64[]"),
     ("saturated", "bool"),
     ("command_lead_s", "float64"),  # measured lag from the position's time to the command taking effect (TIMESYNC)
     ("target_enu_m", "float64[]"),  # position target in the shared ENU frame (position command path), else empty
     ("response_lead_s", "float64"),  # how far ahead the position target is taken for the vehicle's response
     ("sigma_m", "float64[]"),  # the integral of the law's bearing feedback: rho = p*_i + sigma (position path)
     ("tracking_m", "float64[]"),  # the tracking correction added to the position target (position path)
     ("velocity_drift_enu_m_s", "float64[]"),  # the autopilot's velocity estimate less its position's rate (position path)
     ("bearing_vehicle", "uint8[]"),  # the bearings used: to which neighbour,
     ("bearing_g", "float64[]"),  # the unit vector (one row of the scenario's dimension each),
     ("bearing_age_s", "float64[]"),  # and how old (read back as "bearings": [{vehicle, g, age_s}, ...])
     ("stale", "uint8[]")),  # neighbours left out of this step
    nullable=frozenset({"target_enu_m", "sigma_m", "tracking_m", "velocity_drift_enu_m_s"}),
    zipped={"bearings": (("vehicle", "bearing_vehicle"), ("g", "bearing_g"), ("age_s", "bearing_age_s"))},
)
STRUCTS = {s.name: s for s in (SWARM_STATE, METRICS, STEP)}

EVENT_SCHEMA = {
    "type": "object",
    "properties": {"t_s": {"type": "number"}, "vehicle": {"type": "integer"}, "text": {"type": "string"}},
}
