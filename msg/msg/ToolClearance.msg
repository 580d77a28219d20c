# Where the tool tip is against the plan, at the kinematics rate once a margin exists
# (~/tool_clearance). Distances in mm, signed: negative inside.
std_msgs/Header header            # the kinematics sample's stamp and frame
float64 to_cut_surface_mm         # to the planned cut surface (tumor ∪ margin as displayed); < 0 inside the resection
float64 to_tumor_mm               # to the tumor surface; < 0 inside the tumor
