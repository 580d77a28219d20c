# Every safemargin node parameter with its default. All are optional; unknown keys are
# errors. Override on the command line with --ros-args -p name:=value (dotted for nested).
safemargin:
  ros__parameters:
    plan:
      segmentation: ""        # .seg.nrrd / .nrrd / .nii(.gz); empty: built-in phantom
      kidney_segment: kidney  # name or label value
      tumor_segment: tumor
      tumor_file: ""          # tumor from a second file
      surface: ""             # kidney surface STL (image LPS mm); empty: extracted
      initial_guess: ""       # image_from_robot file; empty with the phantom: its guess
      phantom_seed: 1
    engine_config: ""         # safemargin engine YAML (config/advanced.yaml format)
    risk_tolerance: 0.01      # default alpha of ~/compute_margin
    n_registrations: 25000    # default Nr (risk_tolerance * Nr >= 20)
    method: both              # default method: variable | uniform | both
    seed: 1                   # default ensemble seed
    measured_cp_topic: /PSM1/measured_cp   # geometry_msgs/msg/PoseStamped, metres
    gate_topic: ""            # sensor_msgs/msg/Joy recording gate; empty: services only
    gate_button: 0            # index in buttons[]; 1 = pressed records, 0 = released stops
    frame_id: ""              # frame of the published meshes; empty: the kinematics' frame
    image_frame: ct           # child frame of ~/registration
    service_mapping: auto     # auto (RMW_IMPLEMENTATION) | cyclone | enhanced
    journal_dir: safemargin_journal   # swab journals (rosbag2 MCAP), one per swab
    swab:
      workspace_min_mm: [-1000.0, -1000.0, -1000.0]
      workspace_max_mm: [1000.0, 1000.0, 1000.0]
      min_spacing_mm: 0.5     # drop samples closer than this to the last accepted point
      max_points: 20000
      frame_id: ""            # accept only this frame; empty: the first sample's frame
    min_points: 20            # fewest points ~/compute_margin accepts
    use_sim_time: false       # stamp outputs from /clock (ROS simulated time)
