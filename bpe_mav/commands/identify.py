"""`bpe-mav identify`: how vehicles follow their targets, fitted from a flight log."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from bpe_mav.commands.args import write_json
from bpe_mav.errors import ConfigError


def cmd_identify(args: argparse.Namespace) -> int:
    from bpe_mav.identify import KINDS, identify, read_tracks, response_model

    for path in args.logs:
        if not path.is_file():
            raise ConfigError(f"{path}: no such log")
    window = None
    if args.window:
        try:
            a, b = (float(x) for x in args.window.split(":"))
        except ValueError:
            raise ConfigError(f"--window {args.window!r}: give START:END in the vehicle's boot seconds, e.g. 58:112") from None
        if not (math.isfinite(a) and math.isfinite(b) and a < b):
            raise ConfigError(f"--window {args.window!r}: START and END must be finite seconds of the vehicle's clock, START before END")
        window = (a, b)
    tracks = read_tracks(args.logs)
    if not any(tr.cmd_t for tr in tracks.values()):
        raise ConfigError(f"{', '.join(map(str, args.logs))}: no SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED) in the log: "
                          "nothing to fit (a tlog recorded by the sender, or a controller's MCAP, has them)")
    fits = identify(tracks, window=window)
    if not fits:
        raise ConfigError("no segment of one kind of target lasted 5 s with positions reported: nothing to fit")
    print(f"{'sysid':>5}  {'targets':<36} {'from-to (s)':>15}  {'drift':>6}  {'delay':>6} {'lag':>6} {'resid':>7}   cascade: delay tau K gamma resid")
    for f in fits:
        v = f.velocity
        drift = "   n/a" if f.drift_rms_m_s is None else f"{f.drift_rms_m_s:6.3f}"
        line = (f"{f.sysid:>5}  {KINDS[f.kind]:<36} {f.start_s:>7.1f}-{f.end_s:<7.1f}  {drift}  {v.response.delay_s:6.3f} "
                f"{v.response.tau_s:6.3f} {v.residual:7.4f}")
        if f.cascade is not None:
            c = f.cascade.response
            line += f"   {c.delay_s:.3f} {c.tau_s:.3f} {c.position_gain_per_s:.3f} {c.accel_gain:.3f} {f.cascade.residual:.4f} m"
        print(line)
    model = response_model(tracks, fits, name=args.model.stem if args.model else "identified")
    vel, pos = model.velocity, model.position
    print("drift: RMS of the velocity estimate less its position's rate (m/s), taken out of the targets before fitting")
    print(f"model: velocity targets delay {vel.delay_s:.3f} s, lag {vel.tau_s:.3f} s; targets with a position "
          f"delay {pos.delay_s:.3f} s, tau {pos.tau_s:.3f} s, K {pos.position_gain_per_s:.3f} /s, gamma {pos.accel_gain:.3f}"
          + (f"; drift b {model.drift.rms_m_s:.3f} m/s RMS, T {model.drift.time_constant_s:.2f} s, the vehicle moving against {model.drift.gain:.3f} b of {model.drift.lag_s:.3f} s before" if model.drift.rms_m_s > 0 else ""))
    data = {"logs": [str(p) for p in args.logs], "segments": [f.to_dict() for f in fits], "model": model.to_dict()}
    if args.json:
        write_json(args.json, data)
    if args.model:
        write_json(args.model, {"model": model.to_dict()})
        print(f"wrote {args.model} (fly it: sim/run/simulate --response {args.model})")
    return 0


def add(sub) -> None:
    p = sub.add_parser("identify", help="fit how vehicles follow their targets (delay, lag, position loop) from a flight log",
                       description="Pairs every SET_POSITION_TARGET_LOCAL_NED a vehicle was sent with the positions it reported, "
                                   "on the vehicle's clock, and fits each stretch of one kind of target: the first-order velocity "
                                   "response (delay, lag), and for targets with a position the autopilot's cascade "
                                   "(delay, tau, K, gamma). Writes a response model that sim, run and simulate fly.")
    p.add_argument("logs", type=Path, nargs="+", metavar="LOG", help=".tlog (.tlog.gz) with the commands and the telemetry, or a controller's .mcap")
    p.add_argument("--window", metavar="START:END", help="fit only this stretch of the vehicle's clock (boot seconds)")
    p.add_argument("--json", type=Path, metavar="PATH", help="write every fit as JSON")
    p.add_argument("--model", type=Path, metavar="PATH", help="write the response model as JSON (for --response PATH)")
    p.set_defaults(func=cmd_identify)

