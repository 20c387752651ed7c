"""JSON schemas of the project's own MCAP channels, shared by every process that writes
them and by the tools that read them (Foxglove shows the descriptions).

- ``/truth/swarm`` (bpe_mav.SwarmState): the simulator's ground truth each frame, or a
  telemetry log's positions (``convert``);
- ``/truth/metrics`` (bpe_mav.FormationMetrics): |p~|, |delta| and the closest pair;
- ``/sim/events``, ``/controller/events`` (bpe_mav.Event);
- ``/controller/step`` (bpe_mav.ControlStep): one control step of a controller.

MAVLink messages (``/mavlink/*``) have theirs beside their encoder, record/mavlink.py.
"""

SWARM_STATE_SCHEMA = {
    "type": "object",
    "description": "Ground truth of every vehicle at one frame, shared ENU frame (x east, y north, z up) about the scenario origin",
    "properties": {
        "t_s": {"type": "number", "description": "simulation time (s); equals mission time in a paper start"},
        "time_boot_ms": {"type": "integer"},
        "positions_m": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "velocities_m_s": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "fix_ages_s": {"type": "array", "items": {"type": "number"}, "description": "from a telemetry log: how old each vehicle's newest position is (s)"},
        "commands_m_s": {"type": "array", "items": {"type": ["array", "null"], "items": {"type": "number"}}},
        "armed": {"type": "array", "items": {"type": "boolean"}},
        "modes": {"type": "array", "items": {"type": "string"}},
    },
}
METRICS_SCHEMA = {
    "type": "object",
    "description": "Convergence scalars at one frame (paper: p_tilde = p - p*, delta = p_tilde - centroid of p_tilde(0))",
    "properties": {"t_s": {"type": "number", "description": "mission time (s)"}, "p_tilde_norm": {"type": "number"},
                   "delta_norm": {"type": "number"}, "min_distance_m": {"type": ["number", "null"]}},
}
EVENT_SCHEMA = {
    "type": "object",
    "properties": {"t_s": {"type": "number"}, "vehicle": {"type": "integer"}, "text": {"type": "string"}},
}

STEP_SCHEMA = {
    "type": "object",
    "description": "One control step: own position, bearings used (unit vectors, with ages), desired state and the command sent",
    "properties": {
        "t_s": {"type": "number", "description": "mission time of the own position (s)"},
        "time_boot_ms": {"type": "integer"},
        "position_m": {"type": "array", "items": {"type": "number"}},
        "desired_position_m": {"type": "array", "items": {"type": "number"}},
        "feedforward_m_s": {"type": "array", "items": {"type": "number"}},
        "command_enu_m_s": {"type": "array", "items": {"type": "number"}},
        "saturated": {"type": "boolean"},
        "command_lead_s": {"type": "number", "description": "measured lag from the position's time to the command taking effect (TIMESYNC); the feedforward is taken that much later"},
        "target_enu_m": {"type": ["array", "null"], "items": {"type": "number"}, "description": "position target in the shared ENU frame (position command path), or null"},
        "response_lead_s": {"type": "number", "description": "how far ahead the position target is taken for the vehicle's response (position command path)"},
        "sigma_m": {"type": ["array", "null"], "items": {"type": "number"}, "description": "the integral of the law's bearing feedback: the reference is rho = p*_i + sigma (position command path)"},
        "tracking_m": {"type": ["array", "null"], "items": {"type": "number"}, "description": "the tracking correction added to the position target (position command path, after the fade-in; command.py)"},
        "velocity_drift_enu_m_s": {"type": ["array", "null"], "items": {"type": "number"}, "description": "the autopilot's velocity estimate less its position estimate's rate, added to the velocity target (position command path)"},
        "bearings": {"type": "array", "items": {"type": "object"}},
        "stale": {"type": "array", "items": {"type": "integer"}},
    },
}
