"""Protocols: protocol files (``protocols/*.toml``) -> plans (phases and the
reference of every sample). Pure: nothing here touches a device.

- :func:`load_protocol` reads and checks a protocol file (a shipped name or a path);
- :func:`warmup_plan`, :func:`step_plan`, :func:`dft_plan`, :func:`track_plan`
  turn it, with the command's options, into a :class:`Plan`;
- :meth:`Plan.with_approach` prepends the move from where the piston is.
"""

from pservo.protocols.files import DEFAULT_PROTOCOLS, ProtocolFile, load_protocol, shipped_protocols
from pservo.protocols.plans import TRACK_REFS, Phase, Plan, dft_plan, step_plan, track_plan, warmup_plan

__all__ = [
    "DEFAULT_PROTOCOLS",
    "TRACK_REFS",
    "Phase",
    "Plan",
    "ProtocolFile",
    "dft_plan",
    "load_protocol",
    "shipped_protocols",
    "step_plan",
    "track_plan",
    "warmup_plan",
]
