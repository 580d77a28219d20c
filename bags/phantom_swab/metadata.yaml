rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 7020000000
  starting_time:
    nanoseconds_since_epoch: 1765000000000000000
  message_count: 706
  topics_with_message_count:
    - topic_metadata:
        name: /PSM1/measured_cp
        type: geometry_msgs/msg/PoseStamped
        serialization_format: cdr
        offered_qos_profiles: "- history: 1\n  depth: 5\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 9223372036\n    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n  avoid_ros_namespace_conventions: false\n"
        type_description_hash: ""
      message_count: 703
    - topic_metadata:
        name: /console/coag
        type: sensor_msgs/msg/Joy
        serialization_format: cdr
        offered_qos_profiles: "- history: 1\n  depth: 100\n  reliability: 1\n  durability: 1\n  deadline:\n    sec: 9223372036\n    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n  avoid_ros_namespace_conventions: false\n"
        type_description_hash: ""
      message_count: 3
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - phantom_swab_0.mcap
  files:
    - path: phantom_swab_0.mcap
      starting_time:
        nanoseconds_since_epoch: 1765000000000000000
      duration:
        nanoseconds: 7020000000
      message_count: 706
  custom_data: ~
  ros_distro: jazzy
