# safemargin — estimate a tool-tip offset along the tool axis jointly with the pose (a
# tool-tip calibration error: the tip reported deeper or shallower than it touched), under a
# N(0, 1 mm²) prior. Needs a swab with the tool's orientations (the CSV's qx,qy,qz,qw columns).
# Each ensemble member re-estimates it from a prior centred on its own draw, so the prior's
# spread reaches the margin where the swab cannot tell the offset from a translation.
# Articulating the wrist while swabbing is what makes it estimable (docs/validation.md,
# "The tool-tip offset, estimated with the pose").
registration:
  icp:
    tool_offset_prior_mm: 1.0
