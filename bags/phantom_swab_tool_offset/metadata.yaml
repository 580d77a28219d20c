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
      offered_qos_profiles: |
        - history: 1
          depth: 5
          reliability: 1
          durability: 2
          deadline:
            sec: 9223372036
            nsec: 854775807
          lifespan:
            sec: 9223372036
            nsec: 854775807
          liveliness: 1
          liveliness_lease_duration:
            sec: 9223372036
            nsec: 854775807
          avoid_ros_namespace_conventions: false
      type_description_hash: ''
    message_count: 703
  - topic_metadata:
      name: /console/coag
      type: sensor_msgs/msg/Joy
      serialization_format: cdr
      offered_qos_profiles: |
        - history: 1
          depth: 100
          reliability: 1
          durability: 1
          deadline:
            sec: 9223372036
            nsec: 854775807
          lifespan:
            sec: 9223372036
            nsec: 854775807
          liveliness: 1
          liveliness_lease_duration:
            sec: 9223372036
            nsec: 854775807
          avoid_ros_namespace_conventions: false
      type_description_hash: ''
    message_count: 3
  compression_format: ''
  compression_mode: ''
  relative_file_paths:
  - phantom_swab_tool_offset_0.mcap
  files:
  - path: phantom_swab_tool_offset_0.mcap
    starting_time:
      nanoseconds_since_epoch: 1765000000000000000
    duration:
      nanoseconds: 7020000000
    message_count: 706
  custom_data: null
  ros_distro: jazzy
