"""Zenoh wire protocol, the driver-node framework, concrete drivers and the runtime-side backend.

- :mod:`drivers.protocol`: key expressions, ROS 2 messages (CDR via ``rosbags``), the attachment.
- :mod:`drivers.session`: Zenoh session configs (``config/zenoh/``).
- :mod:`drivers.node`: the framework every driver runs on (commands, state, watchdog, limits, liveliness).
- :mod:`drivers.sim_driver`: the MuJoCo stand-in as a driver process.
- :mod:`drivers.camera_driver`, :mod:`drivers.eye_display_driver`, :mod:`drivers.servo_driver` (dynamixel-sdk, optional): the hardware drivers; :mod:`drivers.dxl_sim`: a simulated Dynamixel bus.
- :mod:`drivers.backend`: :class:`ZenohBackend`, the runtime's :class:`~kinematics.robot_interface.RobotBackend` over Zenoh.

See ``docs/drivers.md``. Depends on ``kinematics`` (and ``sim_backend`` for the stand-in driver only).
"""

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.node import DriverNode, NodeConfig
from drivers.protocol import Attachment, Keys

__all__ = ["Attachment", "DriverNode", "Keys", "NodeConfig", "ZenohBackend", "ZenohBackendConfig"]
