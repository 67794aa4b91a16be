"""The driver wire protocol: key expressions, ROS 2 message types (CDR), the attachment.

Everything a foreign client needs to talk to a teleop-rt driver is here and
in ``docs/drivers.md``; nothing else of the project is needed on the wire.

Keys are spelled as zenoh-bridge-ros2dds spells ROS topics (the topic name
without its leading ``/``), under a namespace ``<ns>`` (default ``robot``):

==========================================  =================================  ======================
key                                         message                            direction
==========================================  =================================  ======================
``<ns>/joint_states``                       ``sensor_msgs/msg/JointState``     driver -> runtime
``<ns>/<group>_controller/commands``        ``std_msgs/msg/Float64MultiArray`` runtime -> driver
``<ns>/<camera>/image_raw/compressed``      ``sensor_msgs/msg/CompressedImage`` driver -> runtime
``<ns>/<camera>/image_raw``                 ``sensor_msgs/msg/Image`` (rgb8)   sim driver -> video process
``<ns>/<camera>/camera_info``               ``sensor_msgs/msg/CameraInfo``     driver -> runtime
``<ns>/eye_display/commands``               ``std_msgs/msg/Float64MultiArray`` runtime -> driver
``<ns>/target_pose``                        ``geometry_msgs/msg/PoseStamped``  sim driver -> runtime
``teleop/mood`` (no namespace)              ``std_msgs/msg/String``            anyone -> runtime (autonomous mode)
``<ns>/drivers/<name>``                     liveliness token                   driver
``<ns>/drivers/<name>/status``              queryable, JSON counters           driver
``<ns>/drivers/<name>/clock``               queryable, clock exchange (binary) driver
==========================================  =================================  ======================

Commands (the ros2_control ``forward_command_controller`` interface): the
``data`` of a group's Float64MultiArray holds the group's joint positions
[rad] in the group's order (``RobotDescription.groups[group]``, documented
per group in ``docs/drivers.md``). teleop-rt drivers also accept ``2 n``
values: the positions followed by velocity feed-forward [rad/s] (an
extension a plain forward_position_controller would reject by size; the
runtime sends it only when configured to).

Eye display: ``data`` holds 12 values, the left eye's six
:class:`~kinematics.targets.EyeParams` fields in ``EyeParams.RANGES`` order
(upper_lid, lower_lid, rotation, scale, gaze_x, gaze_y), then the right
eye's; ``layout.dim`` = ``[("eye", 2, 12), ("param", 6, 6)]``.

Attachment (optional on receive; bridges carry none): little-endian
``uint64 seq, int64 send_time_ns`` (realtime clock) and, on joint states,
``uint64 ack``: the highest command ``seq`` the driver had applied when it
read that state (0: none); on commands optionally ``int64
effective_time_ns`` (realtime clock): when the joints should be at the
commanded positions. 16 or 24 bytes on commands, 24 on states.

Time on the wire is the realtime clock (``header.stamp`` as ROS has it);
inside a process the monotonic clock. :class:`kinematics.support.clock.WireClock`
converts with one offset measured at start-up (machines on one robot are
expected to be time synchronised, e.g. chrony/PTP, when drivers run on several).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

DEFAULT_NAMESPACE = "robot"

JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
STRING = "std_msgs/msg/String"

EYE_PARAM_COUNT = 6  # EyeParams fields, RANGES order
EYE_VALUES = 2 * EYE_PARAM_COUNT

_ATTACH_CMD = struct.Struct("<Qq")
_ATTACH_STATE = struct.Struct("<QqQ")


class ProtocolError(ValueError):
    """A message that does not decode or does not have the documented shape."""


# --- keys ---------------------------------------------------------------------------------


def check_plain_key(name: str, value: str, example: str) -> str:
    """``value`` if it is a plain Zenoh key expression (no wildcards, no leading or trailing ``/``), else ValueError."""
    if not isinstance(value, str) or not value or value.startswith("/") or value.endswith("/") or any(c in value for c in "*$?#@ "):
        raise ValueError(f"{name} must be a plain key expression like {example}, got {value!r}")
    return value


@dataclass(frozen=True)
class Keys:
    """The key expressions of one robot namespace."""

    namespace: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        check_plain_key("namespace", self.namespace, "'robot' or 'lab/robot1'")

    def _k(self, rest: str) -> str:
        return f"{self.namespace}/{rest}"

    @property
    def joint_states(self) -> str:
        return self._k("joint_states")

    def commands(self, group: str) -> str:
        """The forward-position-controller command key of ``group``."""
        return self._k(f"{group}_controller/commands")

    @property
    def all_commands(self) -> str:
        return self._k("*/commands")

    def image(self, camera: str) -> str:
        return self._k(f"{camera}/image_raw/compressed")

    def raw_image(self, camera: str) -> str:
        """Uncompressed ``sensor_msgs/Image`` frames (the stand-in's, for a video process on the same machine)."""
        return self._k(f"{camera}/image_raw")

    @property
    def all_images(self) -> str:
        return self._k("*/image_raw/compressed")

    def camera_info(self, camera: str) -> str:
        return self._k(f"{camera}/camera_info")

    @property
    def all_camera_infos(self) -> str:
        return self._k("*/camera_info")

    @property
    def eye_display(self) -> str:
        return self._k("eye_display/commands")

    @property
    def target_pose(self) -> str:
        return self._k("target_pose")

    def liveliness(self, driver: str) -> str:
        return self._k(f"drivers/{driver}")

    @property
    def all_liveliness(self) -> str:
        return self._k("drivers/*")

    def status(self, driver: str) -> str:
        return self._k(f"drivers/{driver}/status")

    def clock(self, driver: str) -> str:
        """The clock-exchange queryable of ``driver`` (layout in :mod:`drivers.clock_sync`)."""
        return self._k(f"drivers/{driver}/clock")

    def camera_of_image_key(self, key: str) -> str:
        """``<ns>/<camera>/image_raw/compressed`` -> ``<camera>``."""
        prefix, suffix = self.namespace + "/", "/image_raw/compressed"
        if not (key.startswith(prefix) and key.endswith(suffix)):
            raise ProtocolError(f"not an image key of {self.namespace!r}: {key!r}")
        return key[len(prefix) : -len(suffix)]

    def driver_of_liveliness_key(self, key: str) -> str:
        prefix = self.namespace + "/drivers/"
        if not key.startswith(prefix):
            raise ProtocolError(f"not a liveliness key of {self.namespace!r}: {key!r}")
        return key[len(prefix) :]


# --- attachment ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Attachment:
    """Sequence number and send time of a message; ``ack`` on joint states."""

    seq: int
    send_time_ns: int  # realtime clock
    ack: int | None = None  # joint states only
    effective_time_ns: int | None = None  # commands only: realtime clock; None: take effect on arrival
    ready_time_ns: int | None = None  # images only: realtime clock, when the image was ready (rendered, read out)

    def encode(self) -> bytes:
        if self.ready_time_ns is not None:
            return _ATTACH_STATE.pack(self.seq, self.send_time_ns, self.ready_time_ns)  # the same three 8-byte fields
        if self.ack is not None:
            return _ATTACH_STATE.pack(self.seq, self.send_time_ns, self.ack)
        if self.effective_time_ns is not None:
            return _ATTACH_STATE.pack(self.seq, self.send_time_ns, self.effective_time_ns)  # the same three 8-byte fields
        return _ATTACH_CMD.pack(self.seq, self.send_time_ns)

    @classmethod
    def decode(cls, raw: bytes | None, command: bool = False, image: bool = False) -> Attachment | None:
        """None for no attachment or one of another shape (foreign publishers).

        ``command``: the third field of 24 bytes is a command's effective time, not a state's ack;
        ``image``: it is an image's ready time.
        """
        if raw is None:
            return None
        if len(raw) == _ATTACH_CMD.size:
            seq, t = _ATTACH_CMD.unpack(raw)
            return cls(seq, t)
        if len(raw) == _ATTACH_STATE.size:
            seq, t, third = _ATTACH_STATE.unpack(raw)
            if image:
                return cls(seq, t, ready_time_ns=third)
            return cls(seq, t, effective_time_ns=third) if command else cls(seq, t, third)
        return None


def sample_attachment(sample: Any, command: bool = False, image: bool = False) -> Attachment | None:
    """The :class:`Attachment` of a zenoh sample, if it has one of the documented shape (``command``: on a command key,
    ``image``: on an image key)."""
    att = sample.attachment
    return None if att is None else Attachment.decode(att.to_bytes(), command, image)


# --- CDR ----------------------------------------------------------------------------------


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS 2 Humble type store of ``rosbags`` (CDR encoding of the standard messages)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


@lru_cache(maxsize=1)
def _types() -> dict[str, Any]:
    t = typestore().types
    names = [
        JOINT_STATE,
        FLOAT64_MULTI_ARRAY,
        COMPRESSED_IMAGE,
        IMAGE,
        CAMERA_INFO,
        POSE_STAMPED,
        STRING,
        "std_msgs/msg/Header",
        "builtin_interfaces/msg/Time",
        "std_msgs/msg/MultiArrayLayout",
        "std_msgs/msg/MultiArrayDimension",
        "sensor_msgs/msg/RegionOfInterest",
        "geometry_msgs/msg/Pose",
        "geometry_msgs/msg/Point",
        "geometry_msgs/msg/Quaternion",
    ]
    return {n: t[n] for n in names}


def _header(stamp_ns: int, frame_id: str = "") -> Any:
    T = _types()
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id)


def _stamp_of(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _serialize(msg: Any, msgtype: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, msgtype))


def _deserialize(raw: bytes, msgtype: str) -> Any:
    try:
        return typestore().deserialize_cdr(raw, msgtype)
    except Exception as exc:  # rosbags raises SerdeError, struct/Index errors on garbage
        raise ProtocolError(f"cannot decode {msgtype}: {exc}") from None


@dataclass(frozen=True)
class JointStateMsg:
    """A decoded ``sensor_msgs/JointState`` (stamp on the realtime clock)."""

    stamp_ns: int
    names: tuple[str, ...]
    position: FloatArray
    velocity: FloatArray


def encode_joint_state(stamp_ns: int, names: Sequence[str], position: FloatArray, velocity: FloatArray, frame_id: str = "") -> bytes:
    """CDR of a JointState (``effort`` empty)."""
    T = _types()
    msg = T[JOINT_STATE](
        header=_header(stamp_ns, frame_id),
        name=list(names),
        position=np.asarray(position, dtype=np.float64),
        velocity=np.asarray(velocity, dtype=np.float64),
        effort=np.zeros(0, dtype=np.float64),
    )
    return _serialize(msg, JOINT_STATE)


def decode_joint_state(raw: bytes) -> JointStateMsg:
    """Decode and check a JointState: names unique, positions per name, velocities per name or none.

    Raises:
        ProtocolError: not a JointState, or sizes that do not match.
    """
    msg = _deserialize(raw, JOINT_STATE)
    names = tuple(msg.name)
    n = len(names)
    pos = np.asarray(msg.position, dtype=np.float64)
    vel = np.asarray(msg.velocity, dtype=np.float64)
    if pos.shape != (n,) or len(set(names)) != n:
        raise ProtocolError(f"JointState: {n} names (unique: {len(set(names))}) but {pos.size} positions")
    if vel.size == 0:
        vel = np.zeros(n)
    elif vel.shape != (n,):
        raise ProtocolError(f"JointState: {n} names but {vel.size} velocities")
    return JointStateMsg(_stamp_of(msg.header), names, pos, vel)


def encode_float64_array(values: FloatArray, dims: Sequence[tuple[str, int, int]] = ()) -> bytes:
    """CDR of a Float64MultiArray with ``layout.dim`` = ``dims`` of (label, size, stride)."""
    T = _types()
    Dim = T["std_msgs/msg/MultiArrayDimension"]
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[Dim(label=label, size=s, stride=st) for label, s, st in dims], data_offset=0)
    return _serialize(T[FLOAT64_MULTI_ARRAY](layout=layout, data=np.asarray(values, dtype=np.float64)), FLOAT64_MULTI_ARRAY)


def decode_float64_array(raw: bytes) -> FloatArray:
    """The ``data`` of a Float64MultiArray (layout ignored, as ros2_control ignores it).

    Raises:
        ProtocolError: not a Float64MultiArray, or a nonzero ``data_offset``.
    """
    msg = _deserialize(raw, FLOAT64_MULTI_ARRAY)
    if msg.layout.data_offset != 0:
        raise ProtocolError("Float64MultiArray: data_offset must be 0")
    return np.asarray(msg.data, dtype=np.float64)


#: ``layout.dim[0].label`` of a command that carries positions then velocities (``size`` 2, ``stride`` 2 n).
INTERFACE_DIM = "interface"


def encode_command(group: str, position: FloatArray, velocity: FloatArray | None = None) -> bytes:
    """A group's command: positions, or positions then velocity feed-forward (``layout.dim[0] = interface, 2, 2 n``)."""
    n = len(position)
    if velocity is None:
        return encode_float64_array(position, [(group, n, n)])
    return encode_float64_array(np.concatenate([position, velocity]), [(INTERFACE_DIM, 2, 2 * n), (group, n, n)])


def decode_command(raw: bytes, n: int, group: str = "group") -> tuple[FloatArray, FloatArray | None]:
    """A group command of ``n`` joints: (positions, velocities or None), by its layout, never by its length.

    ``data`` is ``n`` positions, unless ``layout.dim[0]`` is ``("interface", 2, 2 n)``: then ``n`` positions
    followed by ``n`` velocities. Any other size is an error (so ``[a, b]`` to a one-joint group is refused,
    not read as position + velocity).

    Raises:
        ProtocolError: does not decode, nonzero ``data_offset``, a size the layout does not say, non-finite values.
    """
    msg = _deserialize(raw, FLOAT64_MULTI_ARRAY)
    if msg.layout.data_offset != 0:
        raise ProtocolError("Float64MultiArray: data_offset must be 0")
    data = np.asarray(msg.data, dtype=np.float64)
    dims = list(msg.layout.dim)
    with_velocity = bool(dims) and dims[0].label == INTERFACE_DIM
    if with_velocity:
        if int(dims[0].size) != 2 or data.size != 2 * n:
            raise ProtocolError(
                f"{group}: layout dim 'interface' must be size 2 with {2 * n} values (positions then velocities), got size {int(dims[0].size)} and {data.size} values"
            )
    elif data.size != n:
        raise ProtocolError(
            f"{group}: expected {n} positions, got {data.size} values (velocities need layout.dim[0] = ('interface', 2, {2 * n}))"
        )
    if not np.all(np.isfinite(data)):
        raise ProtocolError(f"{group}: non-finite values")
    return (data[:n], data[n:]) if with_velocity else (data, None)


def encode_eye_params(left: FloatArray, right: FloatArray) -> bytes:
    """The eye-display message: left then right eye, six values each."""
    return encode_float64_array(np.concatenate([left, right]), [("eye", 2, EYE_VALUES), ("param", EYE_PARAM_COUNT, EYE_PARAM_COUNT)])


def decode_eye_params(raw: bytes) -> tuple[FloatArray, FloatArray]:
    """(left, right) six values each.

    Raises:
        ProtocolError: malformed, wrong size or non-finite.
    """
    data = decode_float64_array(raw)
    if data.shape != (EYE_VALUES,) or not np.all(np.isfinite(data)):
        raise ProtocolError(f"eye display: expected {EYE_VALUES} finite values, got {data.size}")
    return data[:EYE_PARAM_COUNT], data[EYE_PARAM_COUNT:]


@dataclass(frozen=True)
class CompressedImageMsg:
    stamp_ns: int  # realtime capture time
    frame_id: str
    format: str
    data: bytes


def encode_compressed_image(stamp_ns: int, frame_id: str, data: bytes, fmt: str = "jpeg") -> bytes:
    T = _types()
    msg = T[COMPRESSED_IMAGE](header=_header(stamp_ns, frame_id), format=fmt, data=np.frombuffer(data, dtype=np.uint8))
    return _serialize(msg, COMPRESSED_IMAGE)


def decode_compressed_image(raw: bytes) -> CompressedImageMsg:
    msg = _deserialize(raw, COMPRESSED_IMAGE)
    return CompressedImageMsg(_stamp_of(msg.header), msg.header.frame_id, msg.format, bytes(msg.data))


@dataclass(frozen=True)
class ImageMsg:
    stamp_ns: int  # realtime capture time
    frame_id: str
    image: NDArray[np.uint8]  # (height, width, 3) RGB, read-only (a view of the message's bytes)


MAX_IMAGE_SIDE = 8192


def encode_image(stamp_ns: int, frame_id: str, rgb: NDArray[np.uint8]) -> bytes:
    """CDR of an uncompressed ``sensor_msgs/Image``, ``encoding: rgb8``, rows packed (``step = 3 width``).

    Raises:
        ProtocolError: not an (h, w, 3) uint8 image.
    """
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or not (0 < a.shape[0] <= MAX_IMAGE_SIDE and 0 < a.shape[1] <= MAX_IMAGE_SIDE):
        raise ProtocolError(f"an rgb8 image must be (h, w, 3) uint8 of at most {MAX_IMAGE_SIDE} px a side, got {a.shape} {a.dtype}")
    h, w = a.shape[:2]
    T = _types()
    msg = T[IMAGE](
        header=_header(stamp_ns, frame_id),
        height=h,
        width=w,
        encoding="rgb8",
        is_bigendian=0,
        step=3 * w,
        data=np.ascontiguousarray(a).reshape(-1),
    )
    return _serialize(msg, IMAGE)


def decode_image(raw: bytes) -> ImageMsg:
    """Decode and check an ``rgb8`` Image (packed or padded rows).

    Raises:
        ProtocolError: not an Image, another encoding, or sizes that do not match.
    """
    msg = _deserialize(raw, IMAGE)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if msg.encoding != "rgb8":
        raise ProtocolError(f"Image: encoding {msg.encoding!r}, only 'rgb8' is read")
    if not (0 < h <= MAX_IMAGE_SIDE and 0 < w <= MAX_IMAGE_SIDE) or step < 3 * w or msg.data.size != h * step:
        raise ProtocolError(f"Image: {w}x{h}, step {step}, but {msg.data.size} bytes")
    data = np.asarray(msg.data, dtype=np.uint8)
    image = data.reshape(h, step)[:, : 3 * w].reshape(h, w, 3)
    image.setflags(write=False)
    return ImageMsg(_stamp_of(msg.header), msg.header.frame_id, image)


def encode_camera_info(stamp_ns: int, frame_id: str, width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> bytes:
    T = _types()
    msg = T[CAMERA_INFO](
        header=_header(stamp_ns, frame_id),
        height=height,
        width=width,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64),
        r=np.eye(3).ravel(),
        p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64),
        binning_x=0,
        binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )
    return _serialize(msg, CAMERA_INFO)


def decode_camera_info(raw: bytes) -> tuple[int, int, float, float, float, float]:
    """(width, height, fx, fy, cx, cy)."""
    msg = _deserialize(raw, CAMERA_INFO)
    k = np.asarray(msg.k, dtype=np.float64)
    if k.shape != (9,):
        raise ProtocolError("CameraInfo: k must have 9 values")
    return int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]), float(k[5])


def encode_pose_stamped(stamp_ns: int, frame_id: str, position: FloatArray, quat_xyzw: FloatArray) -> bytes:
    T = _types()
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(position[0]), y=float(position[1]), z=float(position[2])),
        orientation=T["geometry_msgs/msg/Quaternion"](
            x=float(quat_xyzw[0]), y=float(quat_xyzw[1]), z=float(quat_xyzw[2]), w=float(quat_xyzw[3])
        ),
    )
    return _serialize(T[POSE_STAMPED](header=_header(stamp_ns, frame_id), pose=pose), POSE_STAMPED)


def decode_pose_stamped(raw: bytes) -> tuple[int, FloatArray, FloatArray]:
    """(stamp_ns, position (3,), quaternion xyzw (4,))."""
    msg = _deserialize(raw, POSE_STAMPED)
    p, q = msg.pose.position, msg.pose.orientation
    return _stamp_of(msg.header), np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w])


def encode_string(text: str) -> bytes:
    """CDR of a ``std_msgs/String``."""
    if not isinstance(text, str):
        raise TypeError(f"std_msgs/String carries text, got {type(text).__name__}")
    return _serialize(_types()[STRING](data=text), STRING)


def decode_string(raw: bytes) -> str:
    """The ``data`` of a ``std_msgs/String``.

    Raises:
        ProtocolError: not a CDR String (bad encapsulation, length, terminator, UTF-8), or bytes after it beyond
            alignment padding (up to 3 zero bytes, which some ROS 2 middlewares append).
    """
    text = str(_deserialize(raw, STRING).data)
    extra = raw[len(encode_string(text)) :]  # CDR is canonical for a String: re-encoding gives the used prefix
    if len(extra) > 3 or any(extra):
        raise ProtocolError(f"std_msgs/String: {len(extra)} unexpected byte(s) after the string")
    return text
