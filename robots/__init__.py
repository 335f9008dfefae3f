"""rhinous.robots: motor-controller drivers, base / winch / rotation-unit / arm control, camera-side methods.

Modules
-------
epos2      Maxon EPOS2: MAXON SERIAL V2 codec, CiA 402 state machine, emulator, one driver API
           (``Epos2``) over any ``epos2.link.Link``: serial (``SerialV2Link``) or CANopen
           (``CanopenLink``). Drivers and emulators follow the rule of ``acquisition.devices``:
           the host side in ``<name>.py``, the device side speaking the same protocol beside
           it in ``<name>_emulator.py`` (see ``robots.epos2``)
base       RhinoUS-II differential-drive kinematics, odometry with covariance, teleop, watchdog
winch      winch depth control on the passive-roller encoder, slip detection, rotation unit,
           grating-lattice pass planner
arm        the BWD wire-driven arm: tendon transmission, kinematics, chapter-5 trajectories
sim        simulated rigs (base, winch, arm) speaking the real serial protocol
vision     camera-side methods (top-view VO, blur-filtered datasets, metrics); its names load
           on first use and the VO / blur / calibration ones need the ``vision`` extra (OpenCV);
           the metrics do not

Byte transports come from ``acquisition.transport``; pose, depth and angle streams are
published as ``acquisition`` records for ``fusion``.
"""

from .arm import BwdArm, BwdTransmission, SimpleTransmission, design_trajectory, load_arm_config, thesis_trajectory
from .base import BaseConfig, DiffDriveOdometry, RhinoBase, TeleopMapper, load_base_config
from .clock import SimClock, WallClock
from .epos2.canopen_link import CanopenLink
from .epos2.driver import Epos2
from .epos2.driver_emulator import Epos2Emulator
from .epos2.link import Link
from .epos2.serial_v2 import SerialV2Link
from .epos2.serial_v2_emulator import SerialGateway
from .epos2.objects import Cia402State, Mode
from .errors import DriveError, DriveFault, DriveStateError, LimitError, NoSafePassError, RobotError, SdoAbort, SlipError
from .winch import RotationUnit, Winch, load_winch_config, lower_through_lattice, plan_yaw, safe_yaw_intervals

__all__ = [
    "Epos2", "Link", "SerialV2Link", "CanopenLink", "Epos2Emulator", "SerialGateway", "Mode", "Cia402State",
    "RhinoBase", "BaseConfig", "load_base_config", "DiffDriveOdometry", "TeleopMapper",
    "Winch", "RotationUnit", "safe_yaw_intervals", "plan_yaw", "lower_through_lattice", "load_winch_config",
    "BwdArm", "BwdTransmission", "SimpleTransmission", "load_arm_config", "design_trajectory",
    "thesis_trajectory", "SimClock", "WallClock",
    "RobotError", "DriveError", "DriveFault", "DriveStateError", "SdoAbort", "LimitError", "SlipError",
    "NoSafePassError",
]
