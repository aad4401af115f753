"""Message definitions the log writers record as MCAP schemas: ROS 2 and ROS 1 .msg texts, Foxglove JSON Schemas.

Hand copies, each with where it came from. The installed packages do not carry these texts byte for byte, so none is
derived from them at write time: rosbags' typestores regenerate a definition with fully qualified type names and no
comments or default values, and foxglove-sdk and foxglove-schemas-protobuf ship protobuf descriptors only. Any change
here changes the logs written, whose sha256 tests/test_golden_outputs.py holds.
"""

from __future__ import annotations

from typing import Any

# ---------------------------------------------------------------------------------------------------------------------
# ROS message definitions in the concatenated form rosbag2 / rosbag record store as the MCAP schema (main type first,
# then each dependency after a line of 80 '=' and "MSG: pkg/Type"), with the short in-package type names and the default
# values the .msg files use. Each text is copied from the upstream .msg file named beside it: its field lines as they
# are, some trailing comments kept, comment-only lines left out. The field lines (comments stripped) equal the
# definitions in rosbags 0.11.9's typestores, ROS2_HUMBLE for the ROS 2 texts and ROS1_NOETIC for the ROS 1 ones
# (checked when this module was split from logwriters.py; ROS1_NOETIC has no tf2_msgs to check ROS1_TF_MESSAGE by).

_SEP = "=" * 80 + "\n"


def _concat(main: str, *deps: tuple[str, str]) -> str:
    """Join a main definition and its (name, text) dependencies the way rosbag2 / rosbag record store them."""
    return main + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps)


# ROS 2 Humble. builtin_interfaces/msg/Time.msg (ros2/rcl_interfaces)
_ROS2_TIME = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n")
# std_msgs/msg/Header.msg (ros2/common_interfaces), its two one-line comments kept
_ROS2_HEADER = (
    "std_msgs/Header",
    (
        "# Standard metadata for higher-level stamped data types.\n"
        "builtin_interfaces/Time stamp\n"
        "# Transform frame with which this data is associated.\n"
        "string frame_id\n"
    ),
)
# sensor_msgs/msg/RegionOfInterest.msg (ros2/common_interfaces; the same fields in ROS 1's ros/common_msgs)
_ROI = (
    "sensor_msgs/RegionOfInterest",
    (
        "uint32 x_offset  # Leftmost pixel of the ROI\n"
        "uint32 y_offset  # Topmost pixel of the ROI\n"
        "uint32 height    # Height of ROI\n"
        "uint32 width     # Width of ROI\n"
        "bool do_rectify\n"
    ),
)
# geometry_msgs/msg/{TransformStamped,Transform,Vector3,Quaternion}.msg (ros2/common_interfaces); ROS 2's Quaternion
# declares the defaults 0 0 0 1
_GEOM_DEPS_ROS2 = (
    ("geometry_msgs/TransformStamped", "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"),
    _ROS2_HEADER,
    _ROS2_TIME,
    ("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n"),
    ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
    ("geometry_msgs/Quaternion", "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"),
)
# sensor_msgs/msg/Image.msg (ros2/common_interfaces; ROS 1's ros/common_msgs has the same lines with "Header header")
_IMAGE_FIELDS = (
    "std_msgs/Header header # Header timestamp should be acquisition time of image\n"
    "uint32 height                # image height, that is, number of rows\n"
    "uint32 width                 # image width, that is, number of columns\n"
    "string encoding       # Encoding of pixels -- channel meaning, ordering, size\n"
    "uint8 is_bigendian    # is this data bigendian?\n"
    "uint32 step           # Full row length in bytes\n"
    "uint8[] data          # actual matrix data, size is (step * rows)\n"
)
# sensor_msgs/msg/CompressedImage.msg (ros2/common_interfaces, ros/common_msgs)
_COMPRESSED_FIELDS = "std_msgs/Header header\nstring format\nuint8[] data\n"

ROS2_IMAGE = _concat(_IMAGE_FIELDS, _ROS2_HEADER, _ROS2_TIME)
ROS2_COMPRESSED_IMAGE = _concat(_COMPRESSED_FIELDS, _ROS2_HEADER, _ROS2_TIME)
# sensor_msgs/msg/CameraInfo.msg (ros2/common_interfaces): lower-case d, k, r, p
ROS2_CAMERA_INFO = _concat(
    "std_msgs/Header header\n"
    "uint32 height\n"
    "uint32 width\n"
    "string distortion_model\n"
    "float64[] d\n"
    "float64[9]  k # 3x3 row-major matrix\n"
    "float64[9]  r # 3x3 row-major matrix\n"
    "float64[12] p # 3x4 row-major matrix\n"
    "uint32 binning_x\n"
    "uint32 binning_y\n"
    "RegionOfInterest roi\n",
    _ROS2_HEADER,
    _ROS2_TIME,
    _ROI,
)
# tf2_msgs/msg/TFMessage.msg (ros2/geometry2)
ROS2_TF_MESSAGE = _concat("geometry_msgs/TransformStamped[] transforms\n", *_GEOM_DEPS_ROS2)
# rcl_interfaces/msg/Log.msg (ros2/rcl_interfaces): ROS 2's /rosout
ROS2_LOG = _concat(
    "byte DEBUG=10\nbyte INFO=20\nbyte WARN=30\nbyte ERROR=40\nbyte FATAL=50\n"
    "builtin_interfaces/Time stamp\n"
    "uint8 level\n"
    "string name # name of the node\n"
    "string msg # message\n"
    "string file # file the message came from\n"
    "string function # function the message came from\n"
    "uint32 line # line the message came from\n",
    _ROS2_TIME,
)

# ROS 1 Noetic. std_msgs/msg/Header.msg (ros/std_msgs); the ROS 1 .msg files name it plain "Header"
_ROS1_HEADER = ("std_msgs/Header", "uint32 seq\ntime stamp\nstring frame_id\n")
ROS1_IMAGE = _concat(_IMAGE_FIELDS.replace("std_msgs/Header", "Header"), _ROS1_HEADER)
ROS1_COMPRESSED_IMAGE = _concat(_COMPRESSED_FIELDS.replace("std_msgs/Header", "Header"), _ROS1_HEADER)
# sensor_msgs/msg/CameraInfo.msg (ros/common_msgs): upper-case D, K, R, P
ROS1_CAMERA_INFO = _concat(
    "Header header\n"
    "uint32 height\n"
    "uint32 width\n"
    "string distortion_model\n"
    "float64[] D\n"
    "float64[9]  K # 3x3 row-major matrix\n"
    "float64[9]  R # 3x3 row-major matrix\n"
    "float64[12] P # 3x4 row-major matrix\n"
    "uint32 binning_x\n"
    "uint32 binning_y\n"
    "RegionOfInterest roi\n",
    _ROS1_HEADER,
    _ROI,
)
# tf2_msgs/msg/TFMessage.msg (ros/geometry2) and geometry_msgs/msg/*.msg (ros/common_msgs): no defaults in ROS 1
ROS1_TF_MESSAGE = _concat(
    "geometry_msgs/TransformStamped[] transforms\n",
    ("geometry_msgs/TransformStamped", "Header header\nstring child_frame_id\nTransform transform\n"),
    _ROS1_HEADER,
    ("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n"),
    ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
    ("geometry_msgs/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"),
)
# rosgraph_msgs/msg/Log.msg (ros/ros_comm_msgs): ROS 1's /rosout, with a Header and the published topics
ROS1_LOG = _concat(
    "byte DEBUG=1 #debug level\nbyte INFO=2  #general level\nbyte WARN=4  #warning level\n"
    "byte ERROR=8 #error level\nbyte FATAL=16 #fatal/critical level\n"
    "Header header\n"
    "byte level\n"
    "string name # name of the node\n"
    "string msg # message\n"
    "string file # file the message came from\n"
    "string function # function the message came from\n"
    "uint32 line # line the message came from\n"
    "string[] topics # topic names that the node publishes\n",
    _ROS1_HEADER,
)

# The ROS 1 types by the names mcap_ros1 records them under (pkg/Type, no "msg/"), for genpy to generate classes from.
ROS1_MSGDEFS = {
    "sensor_msgs/Image": ROS1_IMAGE,
    "sensor_msgs/CompressedImage": ROS1_COMPRESSED_IMAGE,
    "sensor_msgs/CameraInfo": ROS1_CAMERA_INFO,
    "tf2_msgs/TFMessage": ROS1_TF_MESSAGE,
    "rosgraph_msgs/Log": ROS1_LOG,
}

# ---------------------------------------------------------------------------------------------------------------------
# Foxglove's published JSON Schemas: github.com/foxglove/foxglove-sdk, schemas/jsonschema/*.json (RawImage.json at
# 41cc9108, the others at 40ea5ebe). Structure, titles, types, bounds and required lists are as published; the longest
# descriptions are cut to their first sentence. The installed foxglove-sdk (0.30.3) and foxglove-schemas-protobuf
# (0.4.0) carry these messages as protobuf descriptors only (foxglove.schemas.RawImage.get_schema() is "protobuf"), so
# there is no JSON text to derive from.


def _time(description: str) -> dict[str, Any]:
    """Return the schema of a {sec, nsec} timestamp field."""
    return {
        "type": "object",
        "title": "time",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
        "description": description,
    }


def _ref(title: str, description: str, referred: str) -> dict[str, Any]:
    """Return the schema of a reference to another message (topic and id), `referred` naming what it refers to."""
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": {
            "topic": {"type": "string", "description": f"Topic name of the {referred} message"},
            "message_id": {
                "type": "string",
                "description": f"Unique identifier of the {referred} message (e.g., UUID7, ULID, or custom format)",
            },
        },
        "required": ["topic", "message_id"],
    }


_MESSAGE_ID = {
    "type": "string",
    "description": "Unique identifier for this message (e.g., UUID7, ULID, or custom format)",
}
_INPUT_REF = _ref("foxglove.InputReference", "Reference to an input message used in lineage tracking", "input")
_STATE_REF = _ref("foxglove.StateReference", "Optional reference to the state of the processing node", "state")
_LINEAGE = {
    "title": "foxglove.LineageInfo",
    "description": "Lineage information for tracking data provenance",
    "type": "object",
    "properties": {
        "inputs": {
            "type": "array",
            "items": _INPUT_REF,
            "description": "References to input messages that contributed to this message",
        },
        "processing_node": {"type": "string", "description": "Name of the processing node that produced this message"},
        "state": _STATE_REF,
    },
    "required": ["inputs", "processing_node"],
}
_GENERATED = "Generated by https://github.com/foxglove/foxglove-sdk"
_FRAME_DESC = (
    "Frame of reference for the {}. The origin of the frame is the optical center of the camera. +x points to the "
    "right in the image, +y points down, and +z points into the plane of the image."
)

FOXGLOVE_RAW_IMAGE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.RawImage",
    "description": "A raw image",
    "$comment": _GENERATED,
    "type": "object",
    "properties": {
        "timestamp": _time("Timestamp of image"),
        "frame_id": {"type": "string", "description": _FRAME_DESC.format("image")},
        "width": {"type": "integer", "minimum": 0, "description": "Image width in pixels"},
        "height": {"type": "integer", "minimum": 0, "description": "Image height in pixels"},
        "encoding": {
            "type": "string",
            "description": "Encoding of the raw image data. See the `data` field description for supported values.",
        },
        "step": {
            "type": "integer",
            "minimum": 0,
            "description": "Byte length of a single row. This is usually some multiple of `width` depending on the "
            "encoding, but can be greater to incorporate padding.",
        },
        "data": {"type": "string", "contentEncoding": "base64", "description": "Raw image data."},
    },
}
FOXGLOVE_COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "$comment": _GENERATED,
    "type": "object",
    "properties": {
        "timestamp": _time("Timestamp of image"),
        "frame_id": {"type": "string", "description": _FRAME_DESC.format("image")},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
        "format": {"type": "string", "description": "Image format\n\nSupported values: `jpeg`, `png`, `webp`, `avif`"},
        "message_id": _MESSAGE_ID,
        "lineage": _LINEAGE,
    },
    "required": ["timestamp", "frame_id", "data", "format"],
}
_NUMBERS = {"type": "array", "items": {"type": "number"}}
FOXGLOVE_CAMERA_CALIBRATION_SCHEMA: dict[str, Any] = {
    "title": "foxglove.CameraCalibration",
    "description": "Camera calibration parameters",
    "$comment": _GENERATED,
    "type": "object",
    "properties": {
        "timestamp": _time("Timestamp of calibration data"),
        "frame_id": {"type": "string", "description": _FRAME_DESC.format("camera")},
        "width": {"type": "integer", "minimum": 0, "description": "Image width"},
        "height": {"type": "integer", "minimum": 0, "description": "Image height"},
        "distortion_model": {"type": "string", "description": "Name of distortion model"},
        "D": {**_NUMBERS, "description": "Distortion parameters"},
        "K": {
            **_NUMBERS,
            "minItems": 9,
            "maxItems": 9,
            "description": "Intrinsic camera matrix (3x3 row-major matrix)",
        },
        "R": {
            **_NUMBERS,
            "minItems": 9,
            "maxItems": 9,
            "description": "Rectification matrix (stereo cameras only, 3x3 row-major matrix)",
        },
        "P": {
            **_NUMBERS,
            "minItems": 12,
            "maxItems": 12,
            "description": "Projection/camera matrix (3x4 row-major matrix)",
        },
        "message_id": _MESSAGE_ID,
        "lineage": _LINEAGE,
    },
    "required": ["timestamp", "frame_id", "width", "height", "distortion_model", "D", "K", "R", "P"],
}


def _xyz(title: str, description: str, comps: dict[str, str]) -> dict[str, Any]:
    """Return the schema of an object of required number components (Vector3, Quaternion)."""
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": {k: {"type": "number", "description": v} for k, v in comps.items()},
        "required": list(comps),
    }


FOXGLOVE_FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space. The transform defines the position and "
    "orientation of a child frame within a parent frame.",
    "$comment": _GENERATED,
    "type": "object",
    "properties": {
        "timestamp": _time("Timestamp of transform"),
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": _xyz(
            "foxglove.Vector3",
            "Translation component of the transform, representing the position of the child frame's origin in the "
            "parent frame.",
            {"x": "x coordinate length", "y": "y coordinate length", "z": "z coordinate length"},
        ),
        "rotation": _xyz(
            "foxglove.Quaternion",
            "Rotation component of the transform, representing the orientation of the child frame in the parent frame",
            {"x": "x value", "y": "y value", "z": "z value", "w": "w value"},
        ),
        "message_id": _MESSAGE_ID,
        "lineage": _LINEAGE,
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}
_LEVELS = ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")
FOXGLOVE_LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "$comment": _GENERATED,
    "type": "object",
    "properties": {
        "timestamp": _time("Timestamp of log message"),
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": name, "const": i, "description": f"{name.capitalize()} log level"}
                for i, name in enumerate(_LEVELS)
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
        "message_id": _MESSAGE_ID,
        "lineage": _LINEAGE,
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}
FOXGLOVE_JSON_SCHEMAS = {
    s["title"]: s
    for s in (
        FOXGLOVE_RAW_IMAGE_SCHEMA,
        FOXGLOVE_COMPRESSED_IMAGE_SCHEMA,
        FOXGLOVE_CAMERA_CALIBRATION_SCHEMA,
        FOXGLOVE_FRAME_TRANSFORM_SCHEMA,
        FOXGLOVE_LOG_SCHEMA,
    )
}
