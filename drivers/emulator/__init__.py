"""Drive emulator: four CiA 402 drives (own object dictionary from drivers/eds/rtdrive.eds, own PDO
packing) and the robot's mechanism on any python-can bus. See `emulator.py` for the cycle."""

from rtcontrol.drivers.emulator.config import Deviation, EmulatorConfig
from rtcontrol.drivers.emulator.drive import EDS_PATH, Drive, DrivePhysics, Nmt, PowerState
from rtcontrol.drivers.emulator.emulator import Emulator, TruthWriter, make_virtual_bus_factory, read_truth
from rtcontrol.drivers.emulator.faults import (
    FaultScript,
    FaultSpec,
    load_fault_file,
    parse_cli_fault,
    parse_faults,
)

__all__ = [
    "EDS_PATH", "Deviation", "Drive", "DrivePhysics", "Emulator", "EmulatorConfig", "FaultScript",
    "FaultSpec", "Nmt", "PowerState", "TruthWriter", "load_fault_file", "make_virtual_bus_factory",
    "parse_cli_fault", "parse_faults", "read_truth",
]
