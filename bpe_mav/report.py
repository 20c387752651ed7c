"""What a flight came to: its ground truth against the offline law flown by the same
plant, as ``bpe-mav run`` prints it and writes ``summary.json`` (and ``bpe_mav.fly``
returns it)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bpe_mav.errors import ConfigError
from bpe_mav.formation.metrics import Summary, linearised_rate, summarize
from bpe_mav.scenario import LinkImpairment, Scenario
from bpe_mav.vehicle.simulate import simulate_sampled

if TYPE_CHECKING:  # both import this module's neighbours at run time
    from bpe_mav.analysis import Truth
    from bpe_mav.plan import VehicleFlight


def summary_json(scenario: Scenario, summary: Summary, *, mode: str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The keys of ``simulate --json``: the errors every 0.1 s, the figures, the linearised rate."""
    data = {"scenario": scenario.name, "mode": mode, **summary.to_json(0.1)}
    data["linearised_rate_per_s"] = linearised_rate(scenario.graph(), scenario.motion(), scenario.control.kp)
    if extra:
        data.update(extra)
    return data


def round_trip_s(link: LinkImpairment, rate_hz: float) -> float:
    """The impairment's mean round trip, position down and command up, in whole frames (the
    simulator delivers on its frames): the bearing delay of the offline prediction."""
    return 2 * math.ceil(round((link.latency_s + link.jitter_s / 2) * rate_hz, 6)) / rate_hz


def process_stats(out: Path, n: int, truth_path: Path) -> dict[str, Any]:
    """Per-vehicle command counts (controllers, a restarted one's files summed) and link
    statistics (the simulator's /sim/stats)."""
    from bpe_mav.record.reader import read_last, read_metadata

    last = read_last(truth_path, "/sim/stats")
    stats = last.data if last is not None else None
    vehicles = []
    for i in range(n):
        files = [out / f"controller_{i + 1}.mcap", *sorted(out.glob(f"controller_{i + 1}.r*.mcap"))]
        per_file = [read_metadata(f).get("stats", {}) for f in files]  # a killed controller's file has none
        ctl = per_file[-1]
        sim_v = stats["vehicles"][i] if stats else {}
        vehicles.append({"vehicle": i + 1, "commands_sent": sum(int(st.get("commands_sent", 0)) for st in per_file),
                         "latency_p50_ms": float(ctl.get("latency_p50_ms", "nan")),
                         "latency_p99_ms": float(ctl.get("latency_p99_ms", "nan")), **{f"sim_{k}": v for k, v in sim_v.items() if k != "sysid"}})
    return {"vehicles": vehicles, "lockstep_timeouts": stats.get("lockstep_timeouts") if stats else None}


@dataclass(frozen=True, slots=True)
class RunReport:
    """A flight's ground truth (``truth``), its errors (``summary``), the offline prediction
    for the same plant and round trip (``predicted``, ``delay_s``) and summary.json (``data``)."""

    truth: Truth
    summary: Summary
    predicted: Summary
    delay_s: float
    data: dict[str, Any]


def report_run(scenario: Scenario, out: Path, truth_path: Path, *, duration_s: float, flown: VehicleFlight, link: LinkImpairment,
               stamp_bearings: bool, mode: str, extra: dict[str, Any], source: str = "the simulator", log_hint: str = "sim.log") -> RunReport:
    """The report of a flight recorded in ``out`` (ground truth in ``truth_path``). ``flown``:
    the response, command path and lead (api.VehicleFlight). ConfigError when the truth is
    missing or ends before the mission did (a run cut short is a failure)."""
    from bpe_mav.analysis import load_truth, truth_summary

    truth = load_truth(truth_path, scenario)
    if truth.frames == 0:
        raise ConfigError(f"{truth_path}: no ground truth was recorded")
    if truth.t_s[-1] < duration_s - 2.0 / scenario.control.rate_hz:
        raise ConfigError(f"the run was cut short: {source} ended at mission time {truth.t_s[-1]:.1f} s of {duration_s:g} s "
                          f"(recordings kept in {out}/; see {log_hint})")
    summary = truth_summary(truth, scenario)
    rate = scenario.control.rate_hz
    delay = round_trip_s(link, rate)
    offline = simulate_sampled(scenario.graph(), scenario.motion(), scenario.initial_positions(), kp=scenario.control.kp,
                               rate_hz=rate, duration_s=duration_s, max_speed_m_s=scenario.control.max_speed_m_s,
                               delay_s=delay, stamp_bearings=stamp_bearings, response=flown.model, command=flown.command, lead_s=flown.lead_s)
    predicted = summarize(offline.t_s, offline.positions_m, offline.desired_m, offline.saturated)
    data = summary_json(scenario, summary, mode=mode, extra={
        **extra, "offline_delay_s": delay, "naive_bearings": not stamp_bearings,
        "response": flown.model.to_dict(), "command": flown.command, "lead_s": flown.lead_s,
        "offline_final_delta_norm": float(predicted.delta_norm[-1]),
        "offline_final_p_tilde_norm": float(predicted.p_tilde_norm[-1]),
    })
    data.update(process_stats(out, scenario.n, truth_path))
    return RunReport(truth, summary, predicted, delay, data)
