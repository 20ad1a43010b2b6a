"""Device tools: ``pservo check`` (read the sensors, move nothing),
``pservo calibrate`` (valve null, sensor offset and scale, usable stroke) and
``pservo emulate`` (serve the simulated rig on a CAN bus, with faults)."""

from __future__ import annotations

import json
import math
import signal
import threading
from pathlib import Path

import click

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

    from pservo.runner.calibrate import needs_calibration

    with open_device(app.device, app.rig, app.seed, app.realtime) as device:
        app.err.print(f"checking {plain(app.device)} for {duration:g} s (valve held at centre)")
        rig = getattr(device, "rig", None)
        why = needs_calibration(rig) if rig is not None else None
        if why:
            app.err.print(
                f"pservo: warning: rig file {plain(rig.path)}: {why}; a valve null 0.1 V off makes a 4 V/m loop "
                "sit 25 mm off its reference: run `pservo calibrate -o NEW-RIG.toml` first", markup=False)
        report = check_device(device, duration_s=duration)
    if fmt == "json":
        app.out.print_json(json.dumps(report.as_dict(), default=str))
        return
    lo, mean, hi = report.position_m
    from rich.table import Table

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
    node = report.device.get("node") or {}
    if node:  # a CANopen node: who it said it is (SDO), as the run files record it
        rows.append(("node device type", f"{node.get('device_type', '-')} (CiA {node.get('profile', '-')})", ""))
        rows.append(("node identity", ", ".join(f"{k} {v}" for k, v in node.get("identity", {}).items()) or "-", ""))
        for key in ("device_name", "hardware_version", "software_version"):
            if key in node:
                rows.append((f"node {key.replace('_', ' ')}", plain(node[key]), ""))
    for key, value in report.link.items():
        rows.append((key.replace("_", " "), "-" if value is None else (f"{value:.3f}" if isinstance(value, float) else str(value)), ""))
    for row in rows:
        table.add_row(*row)
    app.out.print(table)


@click.command("calibrate")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True, help="The calibrated rig file to write.")
@click.option("--overwrite", is_flag=True, help="Replace OUTPUT if it exists (also when it is the input rig file).")
@click.option("--figure", type=click.Path(dir_okay=False, path_type=Path), help="The figure (default: OUTPUT's name with -calibration.png).")
@click.option("--friction", is_flag=True, help="Also map friction: steady moves both ways, a Stribeck fit and its figure (after a warm-up).")
@click.option("--format", "fmt", type=click.Choice(["table", "json"]), default="table", show_default=True)
@click.pass_obj
def calibrate_cmd(app: AppContext, output: Path, overwrite: bool, figure, friction: bool, fmt: str) -> None:
    """Find the valve's null and the position sensor's offset and scale on the
    device (--device, --rig) by slow moves, up to both end stops; write them into
    a new rig file (-o), print them with their uncertainties, draw a figure.

    \b
    The moves leave the soft limits on purpose (to the end stops), slowly;
    keep clear of the rig. The stroke comes from the rig file's
    [cylinder] stroke_m (the cylinder's data sheet)."""
    from pservo.analysis.calibration import calibration_figure, friction_figure
    from pservo.devices import open_device
    from pservo.errors import BadInput
    from pservo.runner.calibrate import CalibrationOptions, calibrate, calibrated_rig, piston_area_of, stroke_of
    from pservo.store.modelfile import write_toml
    from pservo.store.rigfile import resolve_rig

    kind = "model" if app.device.strip().startswith("model:") else app.device.strip()
    rig = resolve_rig(app.rig, kind if kind in ("sim", "model", "can") else "sim")
    if output.exists() and not overwrite:
        same = rig.path is not None and output.resolve() == Path(rig.path).resolve()
        raise BadInput(f"{output} {'is the input rig file' if same else 'exists'}: give another -o, or --overwrite")
    if not output.parent.is_dir():
        raise BadInput(f"cannot write {output}: no folder {output.parent}")
    stroke_of(rig)  # before anything moves
    if friction:
        piston_area_of(rig)
    figure = figure or output.with_name(output.stem + "-calibration.png")
    with open_device(app.device, app.rig, app.seed, app.realtime) as device:
        app.err.print(f"calibrating {plain(app.device)}: valve null, then both end stops (the piston will move to them)")
        result = calibrate(device, getattr(device, "rig", None) or rig, CalibrationOptions(friction=friction))
    raw = calibrated_rig(rig, result, str(rig.path))
    _paths_relative_to(raw, rig, output)
    write_toml(output, raw, "the rig file")
    calibration_figure(result.trace, result, figure)
    figures = [figure]
    if result.friction is not None:
        figures.append(friction_figure(result.friction["points"], result.friction, figure.with_name(figure.stem + "-friction.png")))
    if fmt == "json":
        app.out.print_json(json.dumps({"rig": str(output), "figures": [str(f) for f in figures],
                                       "figure": str(figure), "calibration": raw["calibration"]}))
        return
    table = Table(title=f"pservo calibrate: {plain(rig.name)}", show_header=True)
    for name, justify in (("quantity", "left"), ("value", "right"), ("u (k=1)", "right"), ("unit", "left")):
        table.add_column(name, justify=justify)
    for row in result.rows():
        table.add_row(*row)
    app.out.print(table)
    app.out.print(str(output))
    for path in figures:
        app.out.print(str(path))


def _paths_relative_to(raw: dict, rig, output: Path) -> None:
    """A CAN rig's DBC/EDS paths, written relative to the new rig file's folder."""
    import os

    can = raw.get("can")
    if not isinstance(can, dict) or rig.path is None:
        return
    for table, key in (("dbc", "file"), ("canopen", "eds")):
        entry = can.get(table)
        if isinstance(entry, dict) and isinstance(entry.get(key), str):
            source = (Path(rig.path).parent / entry[key]).resolve()
            try:
                entry[key] = Path(os.path.relpath(source, output.resolve().parent)).as_posix()
            except ValueError:  # another drive
                entry[key] = str(source)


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


COMMANDS: list = [check, calibrate_cmd, emulate]
