"""The controller interface the runner uses.

A controller maps (reference, measurement) to a valve command in volts
*relative to the valve centre*, once per sample time ``ts``. Implementations
must run at a bounded, constant cost per call (no growing history).
"""

from __future__ import annotations

from abc import ABC, abstractmethod


class Controller(ABC):
    ts: float  #: sample time (s)
    u_min: float  #: lowest output (V relative to centre)
    u_max: float  #: highest output (V relative to centre)

    @abstractmethod
    def reset(self, measurement: float | None = None, output: float = 0.0) -> None:
        """Clear the state; with ``measurement``/``output`` start bumplessly from them."""

    @abstractmethod
    def update(self, reference: float, measurement: float) -> float:
        """One sample: the saturated command (V relative to centre)."""

    @abstractmethod
    def describe(self) -> dict:
        """JSON-able description for the run file's ``controller`` attribute."""
