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
(bpe_mav/swarm.py), from a run plan as ``run`` makes one (bpe_mav/plan.py), and reads its
answer back from the recordings, as ``run`` does.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bpe_mav.formation.excitation import ExcitationReport, desired_excitation
from bpe_mav.formation.metrics import Summary, summarize
from bpe_mav.scenario import LinkImpairment, Scenario
from bpe_mav.vehicle.simulate import simulate_sampled
from bpe_mav.errors import ConfigError
from bpe_mav.plan import FLAVOURS, STARTS, RunPlan, VehicleFlight, bringup_s, check_flight, one_of, positive, vehicle_flight
from bpe_mav.resources import require_offline_memory

__all__ = ["DEFAULT_WINDOW_S", "Flight", "VehicleFlight", "check", "fly", "load", "simulate", "vehicle_flight"]

DEFAULT_WINDOW_S = 10.0  # the PE window T of bpe-mav check


def load(scenario: str | Path) -> Scenario:
    """Read a scenario.

    Parameters
    ----------
    scenario
        A TOML file, or the name of a scenario shipped with the package
        (``bpe-mav scenarios`` lists them).

    Returns
    -------
    Scenario
        The validated scenario (frozen dataclasses; change one with ``dataclasses.replace``).

    Raises
    ------
    ConfigError
        Naming the file and the key of anything invalid.
    """
    from bpe_mav.config import load_scenario

    return load_scenario(scenario)


def _scenario(scenario: Scenario | str | Path) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if not isinstance(scenario, (str, Path)):
        raise ConfigError(f"scenario: must be a Scenario, a TOML file or a shipped scenario's name, got {scenario!r}")
    return load(scenario)


def check(scenario: Scenario | str | Path, *, window_s: float = DEFAULT_WINDOW_S, horizon_s: float | None = None) -> ExcitationReport:
    """Whether the desired formation is bearing persistently exciting (BPE).

    The margins of Definitions 2 and 3 of the paper over windows of ``window_s`` starting
    in [0, horizon - window]: each edge's PE margin, mu(T) and the lemma that applies.

    Parameters
    ----------
    scenario
        A scenario, a TOML file or a shipped scenario's name.
    window_s
        The PE window T in seconds.
    horizon_s
        The span of window starts (default: the scenario's duration).

    Returns
    -------
    ExcitationReport
        ``bpe`` (the verdict), ``mu``, the per-edge margins and the lemma, as
        ``bpe-mav check`` prints them.
    """
    positive("window_s", window_s)
    sc = _scenario(scenario)
    horizon = horizon_s if horizon_s is not None else sc.duration_s
    positive("horizon_s", horizon)
    if window_s >= horizon:
        raise ConfigError(f"window_s {window_s:g} s must be shorter than the horizon {horizon:g} s")
    return desired_excitation(sc.graph(), sc.motion(), horizon_s=horizon, window_s=window_s)


def simulate(scenario: Scenario | str | Path, *, duration_s: float | None = None, rate_hz: float | None = None,
             response: str | None = None, command: str | None = None, lead_s: float | None = None,
             autopilot: str = "px4") -> Summary:
    """Fly the law offline, without MAVLink: the prediction ``run`` prints beside a flight.

    The sampled law (eq. ui at the control rate, zero-order hold, the exact desired
    increment as feedforward) flown by the given vehicle response through the command
    path the controllers use.

    Parameters
    ----------
    scenario
        A scenario, a TOML file or a shipped scenario's name.
    duration_s
        Seconds of mission (default: the scenario's).
    rate_hz
        The control rate (default: the scenario's).
    response
        ``"ideal"``, ``"arducopter"``, ``"px4-sih"``, ``"autopilot"`` or a model file
        (default: the scenario's ``[vehicle] response``).
    command
        ``"position"``, ``"velocity"`` or ``"auto"`` (default: the scenario's).
    lead_s
        The position path's command lead (default: the response's phase lag).
    autopilot
        ``"px4"`` or ``"ardupilot"``: whose identified model ``"autopilot"`` means.

    Returns
    -------
    Summary
        The formation's errors over time (``delta_norm``, ``p_tilde_norm``, every 0.1 s)
        and the figures of ``simulate --json``.
    """
    for name, value in (("duration_s", duration_s), ("rate_hz", rate_hz)):
        if value is not None:
            positive(name, value)
    check_flight(response=response, command=command, lead_s=lead_s)
    one_of("autopilot", autopilot, FLAVOURS)
    sc = _scenario(scenario)
    rate = rate_hz or sc.control.rate_hz
    require_offline_memory(sc, duration_s if duration_s is not None else sc.duration_s, rate, "simulate")  # before any work
    flown = vehicle_flight(sc, response=response, command=command, lead_s=lead_s, autopilot=autopilot, rate_hz=rate)
    run = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=sc.control.kp, rate_hz=rate,
                           duration_s=duration_s if duration_s is not None else sc.duration_s,
                           max_speed_m_s=sc.control.max_speed_m_s, response=flown.model, command=flown.command,
                           lead_s=flown.lead_s)
    return summarize(run.t_s, run.positions_m, run.desired_m, run.saturated)


@dataclass(frozen=True, slots=True)
class Flight:
    """What ``fly`` measured.

    Attributes
    ----------
    summary
        The formation's errors from the simulator's ground truth.
    predicted
        The offline law flown by the same plant.
    report
        What ``run`` writes to summary.json.
    out
        Where the recordings are (None when not kept).
    wall_s
        The flight's wall time (s).
    frames
        Frames simulated.
    commands_sent
        Each controller's commands.
    """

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
        impairment: LinkImpairment | None = None, stamp_bearings: bool = True, live: str | None = None) -> Flight:
    """Fly the scenario through MAVLink, in this process.

    The built-in simulator and one controller per vehicle, the same as ``bpe-mav run``
    starts, speaking MAVLink over in-memory links; the answer is read back from the
    recordings, as ``run`` does.

    Parameters
    ----------
    scenario
        A scenario, a TOML file or a shipped scenario's name.
    duration_s
        Seconds of mission (default: the scenario's).
    out
        A directory for the MCAP recordings (default: not kept).
    lockstep
        Simulated time waits for every controller (deterministic, as fast as the machine
        allows); False: real time times ``speedup``.
    speedup
        Real time's multiple, without lockstep.
    flavour
        ``"px4"`` or ``"ardupilot"``: which autopilot the simulator speaks as.
    start
        ``"paper"``: airborne at the initial positions; ``"ground"``: on the ground,
        taken up by the controllers.
    response, command, lead_s
        As for `simulate`.
    impairment
        Loss, delay, duplication and reordering on every vehicle link (default: the
        scenario's ``[link]``).
    stamp_bearings
        False: the naive law, pairing each bearing with the current p*_ij.
    live
        ``"[HOST:]PORT"``: serve the flight to Foxglove as it flies (a WebSocket on
        127.0.0.1 unless a host is given; port 0: a free one; the address is printed).

    Returns
    -------
    Flight
        The errors from the simulator's ground truth, the offline prediction for the same
        plant, the run's report, the wall time, the frames and each controller's commands.

    Raises
    ------
    ConfigError
        A bad scenario or value, or a flight cut short (say by SIGINT).
    BpeMavError
        A flight whose vehicles did not fly it: nothing their controllers sent got through.
    """
    from bpe_mav.launcher import RunError, fly_plan, not_flown

    one_of("flavour", flavour, FLAVOURS)  # (the plan checks the rest; bring-up depends on these two)
    one_of("start", start, STARTS)
    if duration_s is not None:
        positive("duration_s", duration_s)
    sc = _scenario(scenario)
    plan = RunPlan(scenario_toml=sc.to_toml(), scenario_source=sc.source, duration_s=duration_s if duration_s is not None else sc.duration_s,
                   lockstep=lockstep, speedup=speedup, flavour=flavour, start=start, bringup_s=bringup_s(flavour, start, sitl=False),
                   response=response, command=command, lead_s=lead_s, stamp_bearings=stamp_bearings,
                   impairment=impairment if impairment is not None else sc.link, hosting="in-process", gcs_port=None, live=live)
    require_offline_memory(sc, plan.duration_s, sc.control.rate_hz, "fly")  # its prediction, before anything flies
    with tempfile.TemporaryDirectory(prefix="bpe-mav-") as tmp:
        where = Path(out) if out is not None else Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        flown = fly_plan(plan, where, progress=None)
    why = not_flown(flown.data, flown.truth.frames)
    if why is not None:
        raise RunError(why)
    return Flight(summary=flown.summary, predicted=flown.predicted, report=flown.data, out=Path(out) if out is not None else None,
                  wall_s=flown.data["wall_s"], frames=flown.frames, commands_sent=flown.commands_sent)
