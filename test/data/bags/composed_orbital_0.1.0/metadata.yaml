rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 28266415877
  files:
  - duration:
      nanoseconds: 28266415877
    message_count: 2609
    path: composed_orbital_0.1.0.mcap
    starting_time:
      nanoseconds_since_epoch: 1798123025181096064
  message_count: 2609
  relative_file_paths:
  - composed_orbital_0.1.0.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1798123025181096064
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 245
    topic_metadata:
      name: /touch/measured_cp
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  - message_count: 24
    topic_metadata:
      name: /touch/buttons
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/Joy
      type_description_hash: 
        RIHS01_0d356c79cad3401e35ffeb75a96a96e08be3ef896b8b83841d73e890989372c5
  - message_count: 224
    topic_metadata:
      name: /needle_arm/servo_cp
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  - message_count: 2
    topic_metadata:
      name: /haptic/status
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 1
        durability: transient_local
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  - message_count: 217
    topic_metadata:
      name: /needle_arm/measured_js
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 217
    topic_metadata:
      name: /light_guide_arm/measured_js
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 217
    topic_metadata:
      name: /needle_arm/servo_jp
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 217
    topic_metadata:
      name: /light_guide_arm/servo_jp
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 217
    topic_metadata:
      name: /needle_arm/measured_cp
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  - message_count: 217
    topic_metadata:
      name: /light_guide_arm/measured_cp
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  - message_count: 2
    topic_metadata:
      name: /needle_arm/status
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 1
        durability: transient_local
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  - message_count: 2
    topic_metadata:
      name: /light_guide_arm/status
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 1
        durability: transient_local
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  - message_count: 19
    topic_metadata:
      name: /eye/measured_cp
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  - message_count: 19
    topic_metadata:
      name: /eye/angle
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  - message_count: 19
    topic_metadata:
      name: /eye/tilt
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  - message_count: 206
    topic_metadata:
      name: /controller/status
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  - message_count: 206
    topic_metadata:
      name: /controller/margins
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/Float64MultiArray
      type_description_hash: 
        RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
  - message_count: 1
    topic_metadata:
      name: /controller/margin_names
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 1
        durability: transient_local
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  - message_count: 1
    topic_metadata:
      name: /controller/mode
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 1
        durability: transient_local
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  - message_count: 1
    topic_metadata:
      name: /controller/registration
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 1
        durability: transient_local
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 120
    topic_metadata:
      name: /controller/servo_jp
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: trajectory_msgs/msg/JointTrajectory
      type_description_hash: 
        RIHS01_179b33eba59d676f6d967ac71fe35e7ca2f64b2f3928f4a018cec115e213796e
  - message_count: 120
    topic_metadata:
      name: /controller/measured_js
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: trajectory_msgs/msg/JointTrajectory
      type_description_hash: 
        RIHS01_179b33eba59d676f6d967ac71fe35e7ca2f64b2f3928f4a018cec115e213796e
  - message_count: 96
    topic_metadata:
      name: /diagnostics
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: diagnostic_msgs/msg/DiagnosticArray
      type_description_hash: 
        RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e
  version: 9
