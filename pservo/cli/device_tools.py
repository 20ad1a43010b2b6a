"""Device tools: ``pservo check`` (read the sensors, move nothing) and
``pservo emulate`` (serve the simulated rig on a CAN bus, with faults)."""

from __future__ import annotations

import json
import math
import signal
import threading
from pathlib import Path

import click
from rich.table import Table

from pservo.cli.context import AppContext, plain


def _fmt(value: float, scale: float = 1.0, digits: int = 4) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value * scale:.{digits}f}"


@click.command("check")
@click.option("--duration", type=click.FloatRange(min=0.01, max=60.0), default=0.5, show_default=True, help="How long to read (s).")
@click.option("--format", "fmt", type=click.Choice(["table", "json"]), default="table", show_default=True)
@click.pass_obj
def check(app: AppContext, duration: float, fmt: str) -> None:
    """Talk to the device (--device, --rig), read its sensors, move nothing.

    Exits 1 with one line if the device does not answer."""
    from pservo.devices import open_device
    from pservo.devices.check import check_device

    with open_device(app.device, app.rig, app.seed, app.realtime) as device:
        app.err.print(f"checking {plain(app.device)} for {duration:g} s (valve held at centre)")
        report = check_device(device, duration_s=duration)
    if fmt == "json":
        app.out.print_json(json.dumps(report.as_dict(), default=str))
        return
    lo, mean, hi = report.position_m
    table = Table(title=f"pservo check: {report.device.get('kind')}", show_header=True)
    table.add_column("what")
    table.add_column("value", justify="right")
    table.add_column("unit")
    rows = [
        ("position (mean)", _fmt(mean, 1e3, 3), "mm"),
        ("position (min..max)", f"{_fmt(lo, 1e3, 3)} .. {_fmt(hi, 1e3, 3)}", "mm"),
        ("p1 (mean, absolute)", _fmt(report.p1_pa, 1e-3, 1), "kPa"),
        ("p2 (mean, absolute)", _fmt(report.p2_pa, 1e-3, 1), "kPa"),
        ("readings", str(report.samples), ""),
        ("fresh rate", _fmt(report.rate_hz, 1, 1), "Hz"),
        ("largest age", _fmt(report.age_max_s, 1e3, 2), "ms"),
        ("valve command", _fmt(report.valve_v, 1, 3), "V (centre)"),
    ]
    for key, value in report.link.items():
        rows.append((key.replace("_", " "), "-" if value is None else (f"{value:.3f}" if isinstance(value, float) else str(value)), ""))
    for row in rows:
        table.add_row(*row)
    app.out.print(table)


@click.command("emulate")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False, path_type=Path), help="CAN rig file (default: the global --rig, else the shipped DBC rig).")
@click.option("--duration", type=click.FloatRange(min=0.0, min_open=True), help="Stop after this many seconds (default: until Ctrl-C/SIGTERM).")
@click.option("--mode", type=click.Choice(["free", "lockstep"]), help="Override the rig file's [can] mode (the device's rig file must say the same).")
@click.option("--interface", help="Override the rig file's python-can interface.")
@click.option("--channel", help="Override the rig file's channel.")
@click.option("--drop", type=click.FloatRange(0.0, 1.0), default=0.0, show_default=True, help="Fraction of sensor frames dropped.")
@click.option("--delay", type=click.FloatRange(0.0, 10.0), default=0.0, show_default=True, help="Every sensor frame sent this late (s).")
@click.option("--stuck-after", type=click.FloatRange(min=0.0), help="Position sensor frozen from this time of the run on (s; the run starts at NMT start or the first command).")
@click.option("--silence-after", type=click.FloatRange(min=0.0), help="No sensor frames from this time of the run on (s).")
@click.option("--bus-off-after", type=click.FloatRange(min=0.0), help="Bus-off from this time of the run on (s).")
@click.option("--sensor-fail-after", type=click.FloatRange(min=0.0), help="A detected sensor failure (EMCY, no sensor frames) from this time of the run on (s).")
@click.pass_obj
def emulate(app: AppContext, rig_path, duration, mode, interface, channel, drop, delay, stuck_after, silence_after, bus_off_after, sensor_fail_after) -> None:
    """Serve the simulated rig on a CAN bus, frame for frame as the rig file
    describes the real one, until Ctrl-C/SIGTERM or --duration; exits 0."""
    from pservo.devices.can import Emulator, Faults
    from pservo.devices.can.emulator import rig_for_emulation

    rig = rig_for_emulation(rig_path or app.rig, mode=mode, interface=interface, channel=channel)
    faults = Faults(drop_fraction=drop, delay_s=delay, stuck_after_s=stuck_after, silence_after_s=silence_after,
                    bus_off_after_s=bus_off_after, sensor_fail_after_s=sensor_fail_after)
    emulator = Emulator(rig, faults=faults, seed=app.seed)
    # the sim's compiled kernel loaded now (seconds on a busy host), not at the first step a master waits for
    from pservo.devices.can.emulator import default_plant

    default_plant(rig, app.seed).advance(emulator.config.sample_time_s)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        c = emulator.config
        app.out.print(f"emulating {rig.name} on {c.interface} {c.channel} ({c.layout}, {c.mode}); Ctrl-C to stop")
        app.out.file.flush()
        emulator.run(duration_s=duration, stop=stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        emulator.stop()
    app.err.print("emulator stopped, valve centred: " + plain(", ".join(f"{k} {v}" for k, v in emulator.stats.items())))


COMMANDS: list = [check, emulate]
