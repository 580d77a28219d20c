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
      structures: []          # structures the cut must not enter, "SEGMENT[:TOLERANCE]" each;
                              # empty: the engine config's, or the phantom's collecting system
      structures_file: ""     # the segmentation holding them; empty: segmentation
    engine_config: ""         # safemargin engine YAML (config/advanced.yaml format)
    risk_tolerance: 0.01      # default alpha of ~/compute_margin
    n_registrations: 25000    # default Nr (risk_tolerance * Nr >= 20)
    method: both              # default method: variable | uniform | both
    seed: 1                   # default ensemble seed
    dvrk_release: "2.4"       # 2.2 | 2.3 | 2.4 (and later): what the auto topics follow (docs/ros.md)
    measured_cp_topic: /PSM1/local/measured_cp   # geometry_msgs/msg/PoseStamped, metres
    gate_topic: auto          # sensor_msgs/msg/Joy recording gate; auto: /footpedals/bicoag on 2.2/2.3,
                              # none on 2.4 (services); empty: services only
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
    frame_watch:              # what moves the swab's frame, watched while recording
      topic: auto             # auto: /ECM/measured_cp for /<ARM>/measured_cp, /SUJ/<ARM>/local/measured_cp
                              # for /<ARM>/local/measured_cp; PoseStamped, or JointState for *measured_js
      tolerance_mm: 1.0       # largest motion within one swab
      tolerance_deg: 0.5
      on_motion: split        # split (keep the part before, go on in a new one) | refuse
    publish_base_tf: false    # /tf from base_tf_topic's frame to the swab's (when the dVRK does not)
    base_tf_topic: auto       # auto: /<ARM>/measured_cp for /<ARM>/local/measured_cp
    console_mesh_error_mm: 0.05   # simplification bound of the console meshes (they still enclose every scored voxel)
    preview:                  # the live preview while recording (~/preview/*)
      enabled: true
      n_registrations: 2000   # ensemble of a preview (alpha * n_registrations >= 20)
      alpha: 0.05             # its risk tolerance
      every_points: 100       # new swab points between previews
