"""The Python API, for scripts and parameter studies::

    import dataclasses
    import bpe_mav

    sc = bpe_mav.load("paper_2d_square")              # a shipped scenario, or a TOML file
    assert bpe_mav.check(sc).bpe                      # Lemma: the desired formation is BPE
    for kp in (0.5, 1.0, 2.0):
        s = dataclasses.replace(sc, control=dataclasses.replace(sc.control, kp=kp))
        predicted = bpe_mav.simulate(s, duration_s=60)  # the offline sampled law
        flown = bpe_mav.fly(s, duration_s=60)           # simulator + controllers over MAVLink, in this process
        print(kp, predicted.delta_norm[-1], flown.summary.delta_norm[-1])

``fly`` runs the same simulator and controllers as ``bpe-mav run``, over in-memory links
(bpe_mav/swarm.py), and reads its answer back from the recording, as ``run`` does.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bpe_mav.formation.command import choose
from bpe_mav.formation.excitation import ExcitationReport, desired_excitation
from bpe_mav.formation.metrics import Summary, summarize
from bpe_mav.formation.response import ResponseModel, command_lead_s, for_vehicle
from bpe_mav.formation.scenario import LinkImpairment, Scenario
from bpe_mav.formation.simulate import simulate_sampled

DEFAULT_WINDOW_S = 10.0  # the PE window T of bpe-mav check


def load(scenario: str | Path) -> Scenario:
    """A scenario from a TOML file, or a shipped one by name (``bpe-mav scenarios``).
    Raises ConfigError naming the file and key of anything invalid."""
    from bpe_mav.config import load_scenario

    return load_scenario(scenario)


def _scenario(scenario: Scenario | str | Path) -> Scenario:
    return scenario if isinstance(scenario, Scenario) else load(scenario)


def check(scenario: Scenario | str | Path, *, window_s: float = DEFAULT_WINDOW_S, horizon_s: float | None = None) -> ExcitationReport:
    """Whether the desired formation is bearing persistently exciting (BPE) over windows of
    ``window_s`` starting in [0, horizon - window] (default horizon: the scenario's
    duration): each edge's PE margin, mu(T) and the lemma that applies."""
    sc = _scenario(scenario)
    return desired_excitation(sc.graph(), sc.motion(), horizon_s=horizon_s if horizon_s is not None else sc.duration_s,
                              window_s=window_s)


@dataclass(frozen=True, slots=True)
class VehicleFlight:
    """How the vehicles follow targets (the response model), the command path and its lead."""

    model: ResponseModel
    command: str
    lead_s: float

    def describe(self) -> str:
        return f"{self.model.name} response, {self.command} targets" + (f" led {self.lead_s:.3g} s" if self.command == "position" else "")


def vehicle_flight(scenario: Scenario, *, response: str | None = None, command: str | None = None, lead_s: float | None = None,
                   autopilot: str = "px4", rate_hz: float | None = None) -> VehicleFlight:
    """The response, command path and lead flown: those given, else the scenario's [vehicle],
    the lead by default the response's phase lag at the formation's rotation rate."""
    v = scenario.vehicle
    model = for_vehicle(response or v.response, autopilot)
    path = choose(command or v.command, model.ideal)
    if lead_s is None:
        dt = 1.0 / (rate_hz or scenario.control.rate_hz)
        lead_s = v.lead_s if v.lead_s is not None else command_lead_s(model, scenario.desired.rotation_rate_rad_s, dt)
    return VehicleFlight(model, path, lead_s)


def simulate(scenario: Scenario | str | Path, *, duration_s: float | None = None, rate_hz: float | None = None,
             response: str | None = None, command: str | None = None, lead_s: float | None = None,
             autopilot: str = "px4") -> Summary:
    """The offline sampled law (eq. ui at the control rate, zero-order hold) flown by the
    given vehicle response: the prediction ``run`` prints beside a flight."""
    sc = _scenario(scenario)
    rate = rate_hz or sc.control.rate_hz
    flown = vehicle_flight(sc, response=response, command=command, lead_s=lead_s, autopilot=autopilot, rate_hz=rate)
    run = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=sc.control.kp, rate_hz=rate,
                           duration_s=duration_s if duration_s is not None else sc.duration_s,
                           max_speed_m_s=sc.control.max_speed_m_s, response=flown.model, command=flown.command,
                           lead_s=flown.lead_s)
    return summarize(run.t_s, run.positions_m, run.desired_m, run.saturated)


@dataclass(frozen=True, slots=True)
class Flight:
    """What ``fly`` measured: the formation's errors from the simulator's ground truth
    (``summary``), the offline law flown by the same plant (``predicted``), the report
    ``run`` writes to summary.json (``report``), where the recordings are (None when not
    kept), the wall time, the frames and each controller's commands."""

    summary: Summary
    predicted: Summary
    report: dict[str, Any]
    out: Path | None
    wall_s: float
    frames: int
    commands_sent: tuple[int, ...]


def fly(scenario: Scenario | str | Path, *, duration_s: float | None = None, out: str | Path | None = None,
        lockstep: bool = True, speedup: float = 1.0, flavour: str = "px4", start: str = "paper",
        response: str | None = None, command: str | None = None, lead_s: float | None = None,
        impairment: LinkImpairment | None = None, stamp_bearings: bool = True) -> Flight:
    """Fly the scenario: the built-in simulator (flavour "px4" or "ardupilot", starting
    "paper": airborne at the initial positions, or "ground") and one controller per vehicle,
    speaking MAVLink over in-memory links in this process; in lockstep by default, else in
    real time times ``speedup``. ``out``: a directory for the MCAP recordings (default: not
    kept). ``response``, ``command``, ``lead_s`` as for ``simulate``; ``impairment`` on
    every vehicle link (default: the scenario's [link])."""
    from bpe_mav.report import report_run
    from bpe_mav.swarm import Swarm, SwarmOptions

    sc = _scenario(scenario)
    duration = duration_s if duration_s is not None else sc.duration_s
    link = impairment if impairment is not None else sc.link
    opts = SwarmOptions(lockstep=lockstep, speedup=speedup, flavour=flavour, start=start,
                        bringup_s=0.0 if start == "paper" else (60.0 if flavour == "ardupilot" else 20.0),
                        response=for_vehicle(response or sc.vehicle.response, flavour), controller_response=response,
                        command=command, lead_s=lead_s, stamp_bearings=stamp_bearings, impairment=link)
    flown = vehicle_flight(sc, response=response, command=command, lead_s=lead_s, autopilot=flavour)
    mode = "lockstep" if lockstep else f"real time x{speedup:g}"
    with tempfile.TemporaryDirectory(prefix="bpe-mav-") as tmp:
        where = Path(out) if out is not None else Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        swarm = Swarm(sc, duration, opts, out=where)
        frames = swarm.run()
        rep = report_run(sc, where, where / "sim.mcap", duration_s=duration, flown=flown, link=link, stamp_bearings=stamp_bearings,
                         mode=f"mavlink {mode} in process", extra={"flavour": flavour, "start": start, "wall_s": swarm.wall_s,
                                                                    "controller_processes": 0})
    return Flight(summary=rep.summary, predicted=rep.predicted, report=rep.data, out=Path(out) if out is not None else None,
                  wall_s=swarm.wall_s, frames=frames, commands_sent=tuple(c.commands_sent for c in swarm.controllers))
