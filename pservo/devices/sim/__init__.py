"""``sim``: the physics simulator of the paper's rig (docs/physics.md).

- :mod:`.params`: the parameters with units, sets ``laski`` and ``datasheet``;
- :mod:`.reference`: the readable pure-Python integrator (the reference);
- :mod:`.kernel`: the same sub-steps compiled with numba (the fast path);
- :mod:`.device`: :class:`SimDevice`, the Device.
"""

from pservo.devices.sim.device import SimDevice
from pservo.devices.sim.params import PARAMETER_SETS, SimParams, params_from_section, sim_params
from pservo.devices.sim.reference import SimState

__all__ = ["SimDevice", "SimParams", "SimState", "PARAMETER_SETS", "sim_params", "params_from_section"]
