"""The topic names the bag layer reads (plain data, ROS-free).

``ros/interfaces.py`` (the contract) imports ``ARMS`` and the packed topics from here, so the
bag layer, which may not import ``ros/``, and the contract share one definition.
"""

ARMS = ("needle_arm", "light_guide_arm")

#: the full-rate streams of the composed host (JointTrajectory batches: ``io.joint_points``)
PACKED_JOINT_TOPIC = "/controller/measured_js"
PACKED_COMMAND_TOPIC = "/controller/servo_jp"

#: the topic whose (receive time, header stamp) pairs map a header-less message's receive time
#: onto the header-stamp clock (the needle arm's joint states: recorded all run long)
REFERENCE_TOPIC = "/needle_arm/measured_js"
JOINT_TOPICS = tuple(f"/{a}/measured_js" for a in ARMS)
COMMAND_TOPICS = tuple(f"/{a}/servo_jp" for a in ARMS)     # one stamp per coordinated step
MODE_TOPIC = "/controller/mode"
REGISTRATION_TOPIC = "/controller/registration"   # where (and when) the controller registered the RCMs
STATUS_TOPIC = "/controller/status"
MARGINS_TOPIC = "/controller/margins"
MARGIN_NAMES_TOPIC = "/controller/margin_names"
DIAGNOSTICS_TOPIC = "/diagnostics"
DEVICE_TOPIC = "/touch/measured_cp"               # the device samples (stamped when sampled)
TARGET_TOPIC = "/needle_arm/servo_cp"             # the needle target (stamped with its device sample)
TIP_TOPICS = tuple(f"/{a}/measured_cp" for a in ARMS)   # the tip poses the arms report
EYE_TOPIC = "/eye/measured_cp"
EYE_ANGLE_TOPIC, EYE_TILT_TOPIC = "/eye/angle", "/eye/tilt"
