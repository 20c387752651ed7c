"""``bpe-mav identify``: how a vehicle follows its targets, fitted from a flight log.

Reads telemetry logs (.tlog, .tlog.gz: MAVProxy, QGroundControl, pymavlink) and this
project's MCAP recordings (a controller's ``/mavlink/in`` and ``/mavlink/out``). Per
vehicle (sysid) it pairs the SET_POSITION_TARGET_LOCAL_NED it was sent, timed by their
own ``time_boot_ms`` on the vehicle's clock, with the LOCAL_POSITION_NED (position and
velocity) or, lacking it, GLOBAL_POSITION_INT (velocity) it reported; splits the
commands into segments of one kind of target (velocity; position + velocity; position +
velocity + acceleration: by type_mask), and fits each segment
(``vehicle.identification``): the first-order velocity response (delay, lag) for every
kind, and for targets with a position the whole cascade (delay, tau, K, gamma).
The result is also a response model (``vehicle.response.ResponseModel``) that
``sim --response`` and ``simulate --response`` fly.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bpe_mav.errors import ConfigError
from bpe_mav.vehicle.drift import DriftModel, VelocityDrift, correlation_time_constant
from bpe_mav.vehicle.identification import Fit, fit_drift, fit_position, fit_velocity, unseen_push
from bpe_mav.vehicle.response import Response, ResponseModel

SETPOINT, LOCAL, GLOBAL = "SET_POSITION_TARGET_LOCAL_NED", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"
KINDS = {"velocity": "velocity only", "posvel": "position + velocity", "posvelacc": "position + velocity + acceleration",
         "position": "position only"}
MIN_SEGMENT_S = 5.0
GAP_S = 0.5  # commands further apart than this end a segment
STILL_M_S = 0.02  # a stretch whose commanded velocity varies less than this (std) is not fitted
DRIFT_GRID_S = 0.02  # the drift series is resampled at this step for its correlation
DRIFT_FIT_WINDOW_S = 0.2  # the drift's averaging window in a fit (centred: no lag after the flight)
DRIFT_MODELLED_M_S = 0.1  # a drift under this (RMS) is left out of the model
DRIFT_ROUNDS = 3  # the drift and the cascade fitted in turn, this many times


def target_kind(type_mask: int) -> str:
    """The kind of a SET_POSITION_TARGET_LOCAL_NED by what its type_mask leaves in."""
    pos = (type_mask & 0x7) != 0x7
    vel = (type_mask & 0x38) != 0x38
    acc = (type_mask & 0x1C0) != 0x1C0
    if pos and vel:
        return "posvelacc" if acc else "posvel"
    return "position" if pos else "velocity"


@dataclass
class Track:
    """One vehicle's commands and measurements on its own clock (s)."""

    cmd_t: list[float] = field(default_factory=list)
    cmd_mask: list[int] = field(default_factory=list)
    cmd: list[tuple[float, ...]] = field(default_factory=list)  # x, y, vx, vy, afx, afy
    local_t: list[float] = field(default_factory=list)
    local: list[tuple[float, ...]] = field(default_factory=list)  # x, y, vx, vy
    global_t: list[float] = field(default_factory=list)
    global_v: list[tuple[float, float]] = field(default_factory=list)


def _add(tracks: dict[int, Track], kind: str, f: dict, src: int) -> None:
    if kind == SETPOINT:
        if f.get("coordinate_frame") != 1:
            return  # LOCAL_NED only: the frame of LOCAL_POSITION_NED
        tr = tracks.setdefault(int(f["target_system"]), Track())
        tr.cmd_t.append(f["time_boot_ms"] / 1000.0)
        tr.cmd_mask.append(int(f["type_mask"]))
        tr.cmd.append(tuple(float(f[k] or 0.0) for k in ("x", "y", "vx", "vy", "afx", "afy")))
    elif kind == LOCAL:
        tr = tracks.setdefault(src, Track())
        tr.local_t.append(f["time_boot_ms"] / 1000.0)
        tr.local.append((f["x"], f["y"], f["vx"], f["vy"]))
    elif kind == GLOBAL:
        tr = tracks.setdefault(src, Track())
        tr.global_t.append(f["time_boot_ms"] / 1000.0)
        tr.global_v.append((f["vx"] / 100.0, f["vy"] / 100.0))


def read_tracks(paths: list[Path]) -> dict[int, Track]:
    """Commands and measurements per sysid from tlogs and MCAP recordings."""
    tracks: dict[int, Track] = {}
    for path in paths:
        name = path.name.lower()
        if name.endswith(".mcap"):
            from bpe_mav.record.reader import RecordingReadError, read_messages

            try:
                # only the three message types (a recording keeps one topic per type), else a
                # file of the JSON format before (one topic per direction)
                wanted = [f"/mavlink/{d}/{kind}" for d in ("in", "out") for kind in (SETPOINT, LOCAL, GLOBAL)]
                found = False
                for topics in (wanted, ["/mavlink/in", "/mavlink/out"]):
                    for rec in read_messages(path, topics):
                        found = True
                        d = rec.data
                        if d.get("type") in (SETPOINT, LOCAL, GLOBAL):
                            _add(tracks, d["type"], d["fields"], int(d.get("sysid", 0)))
                    if found:
                        break
            except RecordingReadError as exc:
                raise ConfigError(str(exc)) from None
        else:
            from bpe_mav.record.tlog import read_tlog

            for _, msg in read_tlog(path):
                kind = msg.get_type()
                if kind in (SETPOINT, LOCAL, GLOBAL):
                    _add(tracks, kind, msg.to_dict(), msg.get_srcSystem())
    return tracks


def segments(t: np.ndarray, masks: np.ndarray) -> list[tuple[str, float, float]]:
    """(kind, start, end) of every run of one kind of target without a gap, in time order."""
    out: list[tuple[str, float, float]] = []
    if len(t) == 0:
        return out
    kinds = [target_kind(int(m)) for m in masks]
    start = 0
    for k in range(1, len(t) + 1):
        if k == len(t) or kinds[k] != kinds[start] or t[k] - t[k - 1] > GAP_S:
            out.append((kinds[start], float(t[start]), float(t[k - 1])))
            start = k
    return out


@dataclass(frozen=True)
class SegmentFit:
    sysid: int
    kind: str
    start_s: float
    end_s: float
    velocity: Fit  # first-order velocity response (effective for targets with a position)
    cascade: Fit | None  # the whole cascade, for targets with a position and a local position stream
    source: str
    drift_rms_m_s: float | None = None  # the velocity estimate's drift from the position's rate (drift.py)
    drift_time_constant_s: float | None = None  # ... and T of its two-lag model

    def to_dict(self) -> dict:
        out = {"sysid": self.sysid, "kind": self.kind, "start_s": round(self.start_s, 3), "end_s": round(self.end_s, 3),
               "source": self.source, "velocity_drift_rms_m_s": None if self.drift_rms_m_s is None else round(self.drift_rms_m_s, 4),
               "velocity_drift_time_constant_s": None if self.drift_time_constant_s is None else round(self.drift_time_constant_s, 3),
               "velocity": {**_rounded(self.velocity.response.to_dict(), ("position_gain_per_s", "accel_gain")),
                            "residual_m_s": round(self.velocity.residual, 4), "samples": self.velocity.samples}}
        if self.cascade is not None:
            out["cascade"] = {**_rounded(self.cascade.response.to_dict()), "residual_m": round(self.cascade.residual, 4),
                              "samples": self.cascade.samples}
        return out


def _rounded(d: dict, drop: tuple[str, ...] = ()) -> dict:
    return {k: round(v, 4) for k, v in d.items() if k not in drop}


def identify(tracks: dict[int, Track], *, window: tuple[float, float] | None = None,
             min_segment_s: float = MIN_SEGMENT_S) -> list[SegmentFit]:
    """Fit every segment of every vehicle (optionally only inside ``window``, vehicle seconds)."""
    fits: list[SegmentFit] = []
    for sysid in sorted(tracks):
        tr = tracks[sysid]
        if not tr.cmd_t:
            continue
        order = np.argsort(tr.cmd_t, kind="stable")
        t_cmd = np.array(tr.cmd_t)[order]
        masks = np.array(tr.cmd_mask)[order]
        cmd = np.array(tr.cmd)[order]
        drift = None
        if tr.local_t:
            t_meas, p_meas, v_meas, removed, drift = _local(tr)
            source = LOCAL
            followed = cmd.copy()
            followed[:, 2:4] -= _at(t_meas, removed, t_cmd)  # the velocity the position follows (drift.py)
        elif tr.global_t:
            go = np.argsort(tr.global_t, kind="stable")
            t_meas, v_meas, p_meas, source = np.array(tr.global_t)[go], np.array(tr.global_v)[go], None, GLOBAL
        else:
            continue
        for kind, t0, t1 in segments(t_cmd, masks):
            if window is not None:
                t0, t1 = max(t0, window[0]), min(t1, window[1])
            if t1 - t0 < min_segment_s or kind == "position":
                continue
            inside = (t_meas >= t0) & (t_meas <= t1)
            commanded = cmd[(t_cmd >= t0) & (t_cmd <= t1), 2:4]
            if inside.sum() < 20 or float(commanded.std(axis=0).max()) < STILL_M_S:
                continue  # too short, or a hold: a constant command says nothing of the response
            vel = fit_velocity(t_cmd, cmd[:, 2:4], t_meas, v_meas if drift is None else v_meas + removed, t0, t1)
            cascade = None
            if kind != "velocity" and p_meas is not None:
                cascade = fit_position(t_cmd, _targets(followed, masks), t_meas, p_meas, v_meas, [(t0, t1)])
            drift_rms = drift_t = None
            if drift is not None:
                drift_rms = float(np.sqrt(np.mean(np.sum(drift[inside] ** 2, axis=1))))
                grid = np.arange(t0, t1, DRIFT_GRID_S)
                drift_t = correlation_time_constant(_at(t_meas, drift, grid), DRIFT_GRID_S)
            fits.append(SegmentFit(sysid, kind, t0, t1, vel, cascade, source, drift_rms, drift_t))
    return fits


def _local(tr: Track) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A vehicle's LOCAL_POSITION_NED in time order: times, positions, the rate of its
    position estimate (the velocity estimate less its drift), the drift taken out and the
    drift b measured (vehicle/drift.py; zero until measured). A drift under
    DRIFT_MODELLED_M_S RMS is left in, as the model leaves it. An autopilot's velocity loop drives the
    *estimated* velocity to the target, so the position follows the target less b: the
    cascade's fit takes u - b as the velocity target and v - b as the velocity (the
    velocity loop's own fit, the estimate against the target, needs neither)."""
    lo = np.argsort(tr.local_t, kind="stable")
    t, meas = np.array(tr.local_t)[lo], np.array(tr.local)[lo]
    est = VelocityDrift(DRIFT_FIT_WINDOW_S)
    trailing = np.zeros((len(t), 2))
    for k in range(len(t)):
        est.update(float(t[k]), meas[k, 0:2], meas[k, 2:4])
        b = est.drift()
        if b is not None:
            trailing[k] = b
    drift = _at(t - 0.5 * est.window_s, trailing, t)  # centred on its window: after the flight, no lag is needed
    removed = drift if float(np.sqrt(np.mean(np.sum(drift ** 2, axis=1)))) >= DRIFT_MODELLED_M_S else np.zeros_like(drift)
    return t, meas[:, 0:2], meas[:, 2:4] - removed, removed, drift


def _at(t: np.ndarray, x: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Columns of x (at times t) linearly interpolated at ``at``."""
    return np.stack([np.interp(at, t, x[:, k]) for k in range(x.shape[1])], axis=1)


def _targets(cmd: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """(M, 3, 2) position, velocity and acceleration targets, 0 where the type_mask leaves one out."""
    targets = np.stack([cmd[:, 0:2], cmd[:, 2:4], cmd[:, 4:6]], axis=1)
    targets[masks & 0x7 == 0x7, 0] = 0.0
    targets[masks & 0x38 == 0x38, 1] = 0.0
    targets[masks & 0x1C0 == 0x1C0, 2] = 0.0
    return targets


def response_model(tracks: dict[int, Track], fits: list[SegmentFit], name: str = "identified") -> ResponseModel:
    """One model for the fleet: for velocity-only targets, the median of the segments'
    delays and lags; for targets with a position, one cascade fitted jointly over every
    such segment of the vehicle with the most of them (an acceleration-free segment
    cannot tell gamma, a joint fit can); the velocity estimate's drift, the median of the
    segments' RMS and T when the RMS is DRIFT_MODELLED_M_S or more (ArduCopter's 0.02 m/s
    is left to the tracking integral)."""
    vel = [f.velocity.response for f in fits if f.kind == "velocity"]
    pos = [f for f in fits if f.cascade is not None]
    if not vel and not pos:
        raise ConfigError("no segment of commands long enough to fit (need 5 s of one kind of target with positions)")
    velocity = Response(statistics.median(r.delay_s for r in vel), statistics.median(r.tau_s for r in vel), 0.0) if vel \
        else Response(position_gain_per_s=0.0)
    position = Response()
    gain, lag, unseen = 1.0, 0.0, 0.0
    if pos:
        sysid = max({f.sysid for f in pos}, key=lambda s: sum(f.end_s - f.start_s for f in pos if f.sysid == s))
        tr = tracks[sysid]
        order = np.argsort(tr.cmd_t, kind="stable")
        t_cmd, cmd = np.array(tr.cmd_t)[order], np.array(tr.cmd)[order]
        masks = np.array(tr.cmd_mask)[order]
        windows = [(f.start_s, f.end_s) for f in pos if f.sysid == sysid]
        t_meas, p_meas, v_meas, removed, _ = _local(tr)
        b_cmd = _at(t_meas, removed, t_cmd)
        sent = _targets(cmd, masks)
        cmd[:, 2:4] -= b_cmd
        position = fit_position(t_cmd, _targets(cmd, masks), t_meas, p_meas, v_meas, windows).response
        given = masks & 0x38 != 0x38

        def flown_with(resp: Response) -> np.ndarray:  # the targets less the push of b, as resp delays them
            flown = sent.copy()
            flown[:, 1] -= gain * _at(t_meas, removed, t_cmd + resp.delay_s - lag) * given[:, None]
            return flown

        if removed.any():
            for _ in range(DRIFT_ROUNDS):  # how b moves the position, with that cascade; then the cascade again, flown with it
                gain, lag = fit_drift(position, t_cmd, sent, given, removed, t_meas, p_meas, v_meas, windows)
                position = fit_position(t_cmd, flown_with(position), t_meas, p_meas, v_meas, windows).response
            # and what moved it beyond that, which no estimate shows
            unseen = unseen_push(position, t_cmd, flown_with(position), t_meas, p_meas, v_meas, windows)
    drifts = [f for f in fits if f.drift_rms_m_s is not None and f.drift_time_constant_s is not None]
    drift = DriftModel()
    if drifts and statistics.median(f.drift_rms_m_s for f in drifts) >= DRIFT_MODELLED_M_S:
        drift = DriftModel(statistics.median(f.drift_rms_m_s for f in drifts), statistics.median(f.drift_time_constant_s for f in drifts), gain, lag, unseen)
    return ResponseModel(name, velocity, position, drift)
