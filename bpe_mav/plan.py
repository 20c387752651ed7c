"""One run, resolved once: the plan that every process of it starts from.

``bpe-mav run`` resolves its command line into a ``RunPlan`` (the scenario as written,
the overrides, the response, command path and lead flown, bring-up, hosting, ports,
seeds), writes it into the run directory as ``plan.json``, and starts every process from
that file (``sim --plan``, ``controller --plan``) or flies it in one process (the
in-process swarm; ``bpe_mav.fly`` makes a plan too). ``bpe-mav run --plan
runs/X/plan.json`` flies the same run again. What is decided only when a run starts
(its clock: the epoch and the mission start; the signing key) is not in the plan.

The policy of a run lives here, where the command line and the API both use it: the
bring-up time before mission time 0, the response flown on real firmware, how many
vehicles a controller process hosts.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bpe_mav.errors import ConfigError
from bpe_mav.vehicle.command import choose
from bpe_mav.config import response_files, response_model
from bpe_mav.vehicle.response import ResponseModel, command_lead_s
from bpe_mav.scenario import LinkImpairment, Scenario, parse_scenario

PLAN_FORMAT = "bpe-mav run plan 1"
SITL_BRINGUP_S = {"ardupilot": 90.0, "px4": 30.0}  # boot, EKF, arming and the climb, with margin
GROUND_BRINGUP_S = {"ardupilot": 60.0, "px4": 20.0}  # the simulator's vehicles, from the ground
PACK_AUTO_FROM = 17  # from this many vehicles on, run packs them ...
PACK_AUTO_PROCESSES = 8  # ... into this many controller processes
HOSTINGS = ("processes", "in-process")


FLAVOURS = ("px4", "ardupilot")
STARTS = ("paper", "ground")


def _want(name: str, ok: bool, want: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"{name}: must be {want}, got {value!r}")


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def positive(name: str, value: Any) -> None:
    """ConfigError naming ``name`` unless ``value`` is a finite number > 0."""
    _want(name, _number(value) and value > 0, "a finite number > 0", value)


def non_negative(name: str, value: Any) -> None:
    _want(name, _number(value) and value >= 0, "a finite number >= 0", value)


def one_of(name: str, value: Any, choices: tuple[str, ...]) -> None:
    _want(name, value in choices, "one of " + ", ".join(repr(c) for c in choices), value)


def check_flight(*, response: str | None = None, command: str | None = None, lead_s: float | None = None) -> None:
    """The vehicle overrides a flight is given, checked as the command line checks them."""
    from bpe_mav.vehicle.command import AUTO, PATHS
    from bpe_mav.vehicle.response import MODELS, is_model_file

    if response is not None:
        _want("response", isinstance(response, str) and (response in MODELS or response == "autopilot" or is_model_file(response)),
              f"one of {', '.join(MODELS)}, autopilot or a .json file from identify --model", response)
    if command is not None:
        one_of("command", command, (*PATHS, AUTO))
    if lead_s is not None:
        non_negative("lead_s", lead_s)


def bringup_s(flavour: str, start: str, *, sitl: bool) -> float:
    """Seconds from the start to mission time 0 when none is given: real firmware boots,
    converges and climbs (ArduPilot 90 s, PX4 30 s); the simulator's vehicles spawned on
    the ground are taken up (60 s, 20 s); spawned flying (the paper's start), none."""
    if sitl:
        return SITL_BRINGUP_S[flavour]
    return 0.0 if start == "paper" else GROUND_BRINGUP_S[flavour]


def pack_size(given: str | int, n: int) -> int:
    """Vehicles per controller process (``run --pack``): the number given, or with "auto"
    one each up to 16 vehicles and from 17 on the swarm spread over 8 processes."""
    if given != "auto":
        return int(given)
    return 1 if n < PACK_AUTO_FROM else math.ceil(n / PACK_AUTO_PROCESSES)


@dataclass(frozen=True, slots=True)
class VehicleFlight:
    """How the vehicles follow targets, and what the controllers send them.

    Attributes
    ----------
    model
        The response model (vehicle/response.py).
    command
        ``"position"`` or ``"velocity"``: the command path.
    lead_s
        The position path's command lead (s).
    """

    model: ResponseModel
    command: str
    lead_s: float

    def describe(self) -> str:
        """In words, as ``run`` prints it."""
        return f"{self.model.name} response, {self.command} targets" + (f" led {self.lead_s:.3g} s" if self.command == "position" else "")


def vehicle_flight(scenario: Scenario, *, response: str | None = None, command: str | None = None, lead_s: float | None = None,
                   autopilot: str = "px4", rate_hz: float | None = None) -> VehicleFlight:
    """The vehicle response, command path and lead a flight uses.

    Parameters
    ----------
    scenario
        The scenario; its ``[vehicle]`` table gives what is not given here.
    response, command, lead_s
        As for `simulate`.
    autopilot
        ``"px4"`` or ``"ardupilot"``: whose identified model ``autopilot`` means.
    rate_hz
        The control rate (default: the scenario's).

    Returns
    -------
    VehicleFlight
        The model, the command path and the lead (by default the response's phase lag at
        the formation's rotation rate).
    """
    v = scenario.vehicle
    model = response_model(response or v.response, autopilot)
    path = choose(command or v.command, model.ideal)
    if lead_s is None:
        dt = 1.0 / (rate_hz or scenario.control.rate_hz)
        lead_s = v.lead_s if v.lead_s is not None else command_lead_s(model, scenario.desired.rotation_rate_rad_s, dt)
    return VehicleFlight(model, path, lead_s)


@dataclass(frozen=True, slots=True)
class SitlSpec:
    """Real firmware instead of the simulator: which autopilot, its SITL binary, its data."""

    autopilot: str
    binary: str
    data: str | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class RunPlan:
    """Everything one run is, resolved (see the module docstring).

    ``scenario_toml`` is the scenario file's text and ``scenario_source`` where it came
    from; ``response``, ``command``, ``lead_s``: the overrides of its ``[vehicle]`` given
    to the simulator, every controller and the prediction (None: the scenario's);
    ``impairment`` the links' (the scenario's ``[link]`` with the flags applied);
    ``hosting``: "processes" (``pack`` vehicles per controller process) or "in-process";
    ``sitl``: real firmware instead of the simulator.
    """

    scenario_toml: str
    scenario_source: str
    duration_s: float
    lockstep: bool = True
    speedup: float = 1.0
    flavour: str = "px4"
    start: str = "paper"
    bringup_s: float = 0.0
    response: str | None = None
    command: str | None = None
    lead_s: float | None = None
    stamp_bearings: bool = True
    impairment: LinkImpairment = LinkImpairment()
    clock_offsets_s: tuple[float, ...] = ()
    hosting: str = "processes"
    pack: int = 1
    base_port: int = 14540
    swarm_base_port: int = 15540
    gcs_port: int | None = 14550
    sign: bool = False
    restart: bool = False
    sitl: SitlSpec | None = None
    frame_rate_hz: float | None = None  # the simulator's frames (default: the control rate)
    telemetry_rate_hz: float | None = None  # the position streams the controllers ask for (default: the control rate)
    live: str | None = None  # [HOST:]PORT of the live view (bpe_mav/live.py), or none

    def __post_init__(self) -> None:
        """Every value checked where the plan is made (a plan.json read back included)."""
        one_of("hosting", self.hosting, HOSTINGS)
        positive("duration_s", self.duration_s)
        positive("speedup", self.speedup)
        non_negative("bringup_s", self.bringup_s)
        one_of("flavour", self.flavour, FLAVOURS)
        one_of("start", self.start, STARTS)
        check_flight(response=self.response, command=self.command, lead_s=self.lead_s)
        _want("pack", isinstance(self.pack, int) and not isinstance(self.pack, bool) and self.pack >= 1, "a whole number >= 1", self.pack)
        for name in ("base_port", "swarm_base_port", "gcs_port"):
            port = getattr(self, name)
            if port is not None or name != "gcs_port":
                _want(name, isinstance(port, int) and not isinstance(port, bool) and 1 <= port <= 65535, "a UDP port (1-65535)", port)
        for name in ("frame_rate_hz", "telemetry_rate_hz"):
            if getattr(self, name) is not None:
                positive(name, getattr(self, name))
        _want("clock_offsets_s", all(_number(x) for x in self.clock_offsets_s), "finite numbers", self.clock_offsets_s)
        _want("impairment", isinstance(self.impairment, LinkImpairment), "a LinkImpairment", self.impairment)
        if self.live is not None:
            from bpe_mav.live import parse_address

            parse_address(self.live, "live")

    def check_ports(self, n: int) -> None:
        """ConfigError naming the flag when the ground-station port falls inside the vehicles'
        or the controllers' block of ``n`` ports, or those two blocks overlap."""
        vehicles = range(self.base_port, self.base_port + n)
        swarm = range(self.swarm_base_port, self.swarm_base_port + n)
        if self.sitl is None and self.hosting == "processes" and set(vehicles) & set(swarm):
            raise ConfigError(f"--swarm-base-port {self.swarm_base_port}: its ports {swarm.start}-{swarm.stop - 1} overlap the vehicles' "
                              f"{vehicles.start}-{vehicles.stop - 1} (--base-port); give another")
        for name, block in (("the vehicles'", vehicles), ("the controllers'", swarm)):
            if self.gcs_port is not None and self.gcs_port in block:
                raise ConfigError(f"--gcs-port {self.gcs_port}: inside {name} ports {block.start}-{block.stop - 1}; give another, or 0 for none")

    # ------------------------------------------------------------ what it means

    def scenario(self) -> Scenario:
        return parse_scenario(self.scenario_toml, self.scenario_source)

    def flight(self, scenario: Scenario | None = None) -> VehicleFlight:
        """The response, command path and lead flown (and predicted)."""
        sc = scenario or self.scenario()
        return vehicle_flight(sc, response=self.response, command=self.command, lead_s=self.lead_s, autopilot=self.flavour,
                              rate_hz=sc.control.rate_hz)

    def flush_s(self, process: str) -> float:
        """How often ``process``'s recording flushes a chunk: often enough for a live view to follow."""
        from bpe_mav.live import flush_s

        return flush_s(process, bool(self.live))

    @property
    def mode(self) -> str:
        return "lockstep" if self.lockstep else f"real time x{self.speedup:g}"

    def sim_config(self, scenario: Scenario, *, epoch_unix_us: int, mission_start_unix_us: int, signing_key: bytes | None = None):
        """The simulator's configuration for this run (sim/server.py: SimConfig)."""
        from bpe_mav.sim.server import SimConfig

        return SimConfig(flavour=self.flavour, start=self.start, lockstep=self.lockstep, speedup=self.speedup,
                         rate_hz=self.frame_rate_hz, duration_s=self.duration_s + self.bringup_s, base_port=self.base_port,
                         gcs_port=self.gcs_port,
                         epoch_unix_us=epoch_unix_us, mission_start_unix_us=mission_start_unix_us,
                         response=response_model(self.response or scenario.vehicle.response, self.flavour),
                         clock_offsets_s=self.clock_offsets_s, impairment=self.impairment, signing_key=signing_key,
                         progress_every_s=10.0, record_flush_s=self.flush_s("sim"))

    def controller_config(self, vehicle: int, *, link: str, mission_start_unix_us: int, signing_key: bytes | None = None,
                          swarm_hosts: tuple[str, ...] = ()):
        """Vehicle ``vehicle``'s (0-based) controller for this run (controller/core.py: ControllerConfig);
        ``swarm_hosts``: each vehicle's controller's host, when they are not all this one."""
        from bpe_mav.controller.core import ControllerConfig

        return ControllerConfig(response_files=response_files(self.response, self.scenario().vehicle.response),vehicle=vehicle, link=link, mission_start_unix_us=mission_start_unix_us, lockstep=self.lockstep,
                                swarm_base_port=self.swarm_base_port, swarm_hosts=swarm_hosts, signing_key=signing_key,
                                stamp_bearings=self.stamp_bearings, telemetry_rate_hz=self.telemetry_rate_hz,
                                response=self.response, command=self.command, lead_s=self.lead_s, record_flush_s=self.flush_s("controller"))

    def swarm_options(self):
        """The in-process swarm's options (bpe_mav/swarm.py: SwarmOptions)."""
        from bpe_mav.swarm import SwarmOptions

        sc = self.scenario()
        return SwarmOptions(lockstep=self.lockstep, speedup=self.speedup, flavour=self.flavour, start=self.start,
                            bringup_s=self.bringup_s, response=response_model(self.response or sc.vehicle.response, self.flavour),
                            controller_response=self.response, command=self.command, lead_s=self.lead_s,
                            stamp_bearings=self.stamp_bearings, impairment=self.impairment, clock_offsets_s=self.clock_offsets_s,
                            progress_every_s=10.0, live=bool(self.live))

    # ------------------------------------------------------------ the file

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["clock_offsets_s"] = list(self.clock_offsets_s)
        return {"format": PLAN_FORMAT, **data}

    def write(self, path: Path) -> None:
        """plan.json; ConfigError naming the file when it cannot be written."""
        try:
            path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        except OSError as exc:
            raise ConfigError(f"{path}: cannot write the run's plan: {exc.strerror or exc}") from None

    @classmethod
    def read(cls, path: Path) -> RunPlan:
        """A plan.json that ``run`` wrote; ConfigError naming the file and key of anything wrong."""
        try:
            data = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such plan (a run writes plan.json into its directory)") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path}: not a run plan: {exc}") from None
        if not isinstance(data, dict) or data.get("format") != PLAN_FORMAT:
            raise ConfigError(f"{path}: not a run plan of this bpe-mav (format {PLAN_FORMAT!r} expected)")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(fields) - {"format"})
        if unknown:
            raise ConfigError(f"{path}: {unknown[0]}: unknown key")
        missing = sorted(k for k in ("scenario_toml", "scenario_source", "duration_s") if k not in data)
        if missing:
            raise ConfigError(f"{path}: {missing[0]}: missing (required)")
        kw: dict[str, Any] = {}
        for name, value in data.items():
            if name == "format":
                continue
            try:
                kw[name] = _field(name, value)
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{path}: {name}: {exc}") from None
        try:
            plan = cls(**kw)
            plan.scenario()  # the scenario it holds must still read
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
        return plan


_TYPES: dict[str, tuple[type, ...]] = {
    "scenario_toml": (str,), "scenario_source": (str,), "flavour": (str,), "start": (str,), "hosting": (str,),
    "lockstep": (bool,), "stamp_bearings": (bool,), "sign": (bool,), "restart": (bool,),
    "duration_s": (int, float), "speedup": (int, float), "bringup_s": (int, float),
    "pack": (int,), "base_port": (int,), "swarm_base_port": (int,),
}
_OPTIONAL: dict[str, tuple[type, ...]] = {"response": (str,), "command": (str,), "lead_s": (int, float), "gcs_port": (int,),
                                           "frame_rate_hz": (int, float), "telemetry_rate_hz": (int, float), "live": (str,)}


def _field(name: str, value: Any) -> Any:
    """One key of plan.json as the plan holds it (TypeError/ValueError saying what is wrong)."""
    if name in _TYPES or name in _OPTIONAL:
        kinds = _TYPES.get(name) or _OPTIONAL[name]
        if value is None and name in _OPTIONAL:
            return None
        if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
            raise TypeError(f"must be {' or '.join(k.__name__ for k in kinds)}, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"must be finite, got {value!r}")
        return value
    if name == "impairment":
        if not isinstance(value, dict):
            raise TypeError(f"must be a table, got {value!r}")
        return LinkImpairment(**value)
    if name == "clock_offsets_s":
        if not isinstance(value, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
            raise TypeError(f"must be a list of numbers, got {value!r}")
        return tuple(float(x) for x in value)
    if name == "sitl":
        if value is None:
            return None
        if not isinstance(value, dict):
            raise TypeError(f"must be a table or null, got {value!r}")
        return SitlSpec(**value)
    raise ValueError("unknown key")  # pragma: no cover - the caller checked the names
