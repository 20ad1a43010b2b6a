"""The one small Device interface every back end implements (sim, model, can).

Like python-can's ``BusABC``: the public methods are written once here, with
the behaviour every back end shares (valve clamping, NaN guard, centring on
close, idempotent close); a back end fills in the narrow ``_hooks``.

Conventions: the valve command is absolute volts (0..10 V, centre 5 V by
default); position in metres; pressures in pascal (absolute), NaN where not
measured; time in seconds on the device's clock.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

from pservo.store.rigfile import ValveRange  # the rig file's [valve]: a value of the store layer, used here


@dataclass(frozen=True)
class Sample:
    """One reading of the sensors."""

    t: float  #: device time of the reading (s)
    position: float  #: piston position (m)
    p1: float = math.nan  #: chamber 1 pressure (Pa), NaN if not measured
    p2: float = math.nan  #: chamber 2 pressure (Pa), NaN if not measured
    age: float = 0.0  #: time since the sensor last sent a new value (s); the watchdog reads it


class Device(ABC):
    """Read the sensors, command the valve, go to the safe state, close.

    ``virtual_clock`` devices (sim, model) move only when :meth:`advance` is
    called; real devices move with the wall clock and ignore ``advance``.
    """

    kind: str = "device"
    virtual_clock: bool = False

    def __init__(self, valve: ValveRange | None = None):
        self.valve = valve or ValveRange()
        self.last_command_v = self.valve.centre_v
        self._closed = False

    # public API, shared behaviour -----------------------------------------
    def read(self) -> Sample:
        """The latest sensor values."""
        return self._read()

    def read_values(self) -> tuple[float, float, float, float]:
        """The latest sensor values as (position, p1, p2, age): :meth:`read`
        without a Sample object (the runner's loop calls this every sample)."""
        s = self._read()
        return s.position, s.p1, s.p2, s.age

    def command(self, valve_v: float) -> float:
        """Command the valve (absolute V); clamped to the valve range, NaN -> centre.
        Returns the command actually sent."""
        volts = float(valve_v)
        valve = self.valve
        if not valve.min_v <= volts <= valve.max_v:  # outside, or NaN: the clamp decides (the runner calls this every sample)
            volts = valve.clamp(volts)
        self._write(volts)
        self.last_command_v = volts
        return volts

    def centre(self) -> None:
        """The safe state: valve at centre (both ports held at equal pressure)."""
        self._write(self.valve.centre_v)
        self.last_command_v = self.valve.centre_v

    def advance(self, dt_s: float) -> None:
        """Let dt_s seconds pass with the command held (virtual clock only)."""
        if self.virtual_clock:
            self._advance(dt_s)

    def close(self) -> None:
        """Centre the valve, then release the back end. Safe to call twice."""
        if self._closed:
            return
        try:
            self.centre()
        finally:
            self._closed = True
            self._close()

    def describe(self) -> dict:
        """JSON-able description for the run file's ``device`` attribute."""
        return {"kind": self.kind, "valve": vars(self.valve)}

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # back-end hooks ---------------------------------------------------------
    @abstractmethod
    def _read(self) -> Sample: ...

    @abstractmethod
    def _write(self, valve_v: float) -> None: ...

    def _advance(self, dt_s: float) -> None:
        raise NotImplementedError(f"{self.kind} has no virtual clock")

    def _close(self) -> None:
        pass
