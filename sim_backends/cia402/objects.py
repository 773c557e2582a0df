"""The simulated drive's object dictionary: where it lives, and the indices and codes it uses.

The dictionary itself is ``gazeloop_sim_drive.eds`` beside this module, the file a real drive's
vendor would ship: a master (the host's driver, or any CANopen tool) loads the same file for its
``RemoteNode`` as the drive loads for its ``LocalNode``, and ``$NODEID`` in it is resolved by
``canopen.import_od(path, node_id)``.  Units: positions in encoder counts (INTEGER32), velocities in
counts/s, accelerations in counts/s^2.  The default limits in the file are sized for the default
``AxisPhysics`` (131072 counts per axis revolution, about 20861 counts/rad).
"""

from __future__ import annotations

from pathlib import Path

import canopen
from canopen.objectdictionary import ObjectDictionary

EDS_PATH = Path(__file__).with_name("gazeloop_sim_drive.eds")

# The objects the drive acts on (the EDS has more: 0x6083 profile acceleration, for instance, is
# stored for the master but has no use in CSP).
# CiA 301 communication objects
ERROR_REGISTER = 0x1001
PREDEFINED_ERROR_FIELD = 0x1003
COB_ID_SYNC = 0x1005
COB_ID_EMCY = 0x1014
IDENTITY = 0x1018
RPDO_COMMUNICATION = 0x1400
RPDO_MAPPING = 0x1600
TPDO_COMMUNICATION = 0x1800
TPDO_MAPPING = 0x1A00
PDO_CHANNELS = 4  # 0x1400-0x1403 / 0x1600-0x1603 and 0x1800-0x1803 / 0x1A00-0x1A03

# CiA 402 drive objects
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
HALT_OPTION = 0x605D
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_DEMAND = 0x6062
POSITION_ACTUAL = 0x6064
FOLLOWING_ERROR_WINDOW = 0x6065
FOLLOWING_ERROR_TIMEOUT = 0x6066
POSITION_WINDOW = 0x6067
VELOCITY_ACTUAL = 0x606C
TARGET_POSITION = 0x607A
SOFTWARE_POSITION_LIMIT = 0x607D
MAX_PROFILE_VELOCITY = 0x607F
PROFILE_DECELERATION = 0x6084
QUICK_STOP_DECELERATION = 0x6085
INTERPOLATION_TIME_PERIOD = 0x60C2
MAX_ACCELERATION = 0x60C5
MAX_DECELERATION = 0x60C6
FOLLOWING_ERROR_ACTUAL = 0x60F4
DIGITAL_INPUTS = 0x60FD

# Modes of operation (0x6060) this drive accepts; 0x6502 advertises CSP (bit 7) only.
MODE_NO_MODE = 0
MODE_CSP = 8
SUPPORTED_MODES = (MODE_NO_MODE, MODE_CSP)

# EMCY error codes (CiA 301 and CiA 402 / IEC 61800-7-201)
EMCY_ERROR_RESET = 0x0000
EMCY_BUS_OFF_RECOVERED = 0x8140
EMCY_PDO_LENGTH_ERROR = 0x8210  # RPDO shorter than its mapping: not processed
EMCY_PDO_LENGTH_EXCEEDED = 0x8220  # RPDO longer than its mapping: the mapped part is processed
EMCY_FOLLOWING_ERROR = 0x8611  # positioning controller: following error
# A limit switch is the "reference limit" of the positioning controller (0x8612).  0x7320 would be
# "position sensor", i.e. a broken encoder, which is not what happened.
EMCY_REFERENCE_LIMIT = 0x8612

# SDO abort codes (CiA 301) the drive answers with, besides those canopen's SdoServer sends itself
ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_INVALID_VALUE = 0x06090030
ABORT_VALUE_TOO_HIGH = 0x06090031
ABORT_VALUE_TOO_LOW = 0x06090032
ABORT_NO_DATA = 0x08000024


def load_object_dictionary(node_id: int) -> ObjectDictionary:
    """A fresh object dictionary of the drive for ``node_id`` (``$NODEID`` resolved)."""
    return canopen.import_od(str(EDS_PATH), node_id)
