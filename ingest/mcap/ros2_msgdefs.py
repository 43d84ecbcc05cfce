"""ROS 2 message definitions (``ros2msg`` text) for the types the camera-log writer emits.

Each entry is the full concatenated definition ``mcap_ros2`` needs without a ROS install: the
top-level type's fields, then each dependent type after a line of 80 ``=`` and ``MSG: pkg/Type``.
Field lists match ROS 2 Humble and later (comments stripped).
"""

_SEP = "=" * 80

_DEPS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "sensor_msgs/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    ),
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance\n",
}

_HEADER_DEPS = ["std_msgs/Header", "builtin_interfaces/Time"]
_POSE_DEPS = ["geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion"]

_TOP = {
    "sensor_msgs/msg/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
        "uint8 is_bigendian\nuint32 step\nuint8[] data\n",
        _HEADER_DEPS,
    ),
    "sensor_msgs/msg/CompressedImage": (
        "std_msgs/Header header\nstring format\nuint8[] data\n",
        _HEADER_DEPS,
    ),
    "sensor_msgs/msg/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n"
        "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n"
        "uint32 binning_y\nsensor_msgs/RegionOfInterest roi\n",
        [*_HEADER_DEPS, "sensor_msgs/RegionOfInterest"],
    ),
    "geometry_msgs/msg/PoseStamped": (
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
        [*_HEADER_DEPS, *_POSE_DEPS],
    ),
    "nav_msgs/msg/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist\n",
        [
            *_HEADER_DEPS,
            "geometry_msgs/PoseWithCovariance",
            *_POSE_DEPS,
            "geometry_msgs/TwistWithCovariance",
            "geometry_msgs/Twist",
            "geometry_msgs/Vector3",
        ],
    ),
}


def _full_text(top: str, deps: list[str]) -> str:
    parts = [top]
    for dep in deps:
        parts.append(f"{_SEP}\nMSG: {dep}\n{_DEPS[dep]}")
    return "\n".join(parts)


#: Full definition text per ROS 2 type name (``pkg/msg/Type``), ready for ``register_msgdef``.
MSGDEFS: dict[str, str] = {name: _full_text(top, deps) for name, (top, deps) in _TOP.items()}
