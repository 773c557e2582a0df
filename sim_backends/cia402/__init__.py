"""Simulated CANopen CiA 402 servo drives (one axis per node, cyclic synchronous position mode).

A real CANopen master should not tell them from drives: SDO, NMT with boot-up and heartbeat, EMCY,
PDOs as mapped, the power state machine, CSP motion on SYNC over a physical axis model, and
injectable faults.  Start with ``DriveRack``; the object dictionary is ``EDS_PATH``.

    with DriveRack({1: AxisPhysics(), 2: AxisPhysics()}, interface="virtual", channel="gz") as rack:
        ...  # a master on its own virtual bus "gz" sees nodes 1 and 2
"""

from sim_backends.cia402.drive import SimDrive, SyncSample
from sim_backends.cia402.faults import FaultSettings
from sim_backends.cia402.objects import EDS_PATH, load_object_dictionary
from sim_backends.cia402.physics import Axis
from sim_backends.cia402.rack import DriveRack
from sim_backends.cia402.state_machine import PowerState
from sim_backends.settings import AxisPhysics

__all__ = [
    "EDS_PATH",
    "Axis",
    "AxisPhysics",
    "DriveRack",
    "FaultSettings",
    "PowerState",
    "SimDrive",
    "SyncSample",
    "load_object_dictionary",
]
