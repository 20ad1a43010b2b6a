"""``can``: a real rig over python-can, its two frame layouts, and the emulator.

- :mod:`.config`: the rig file's ``[can]`` section (bus, layout, mode, timing, scaling);
- :mod:`.layout`: frames in physical units, shared by both ends; :mod:`.dbc`
  (a DBC file via cantools) and :mod:`.cia401` (CANopen CiA 401 via canopen);
- :mod:`.device`: :class:`CanDevice`, the master side (``--device can``);
- :mod:`.emulator`: :class:`Emulator`, the node side serving the ``sim`` physics,
  with :class:`Faults` (``pservo emulate``).
"""

from pservo.devices.can.config import CanConfig, parse_can_section
from pservo.devices.can.device import CanDevice, open_bus, open_can_device
from pservo.devices.can.emulator import Emulator, EmulatorProcess, Faults

__all__ = ["CanConfig", "parse_can_section", "CanDevice", "open_bus", "open_can_device", "Emulator", "EmulatorProcess", "Faults"]
