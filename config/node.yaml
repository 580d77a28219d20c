# safemargin node parameters (ROS 2 params-file format). The defaults run the built-in
# phantom that the bags in bags/ were recorded on. See node_advanced.yaml for every key.
safemargin:
  ros__parameters:
    risk_tolerance: 0.01
    n_registrations: 25000
    measured_cp_topic: /PSM1/measured_cp
    gate_topic: ""            # e.g. /console/coag (dVRK 2.4+) or /footpedals/coag (2.2/2.3)
