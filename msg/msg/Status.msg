# Node state, published latched on ~/status whenever it changes.
std_msgs/Header header
string state                   # idle | recording | computing | done | error
uint32 points                  # accepted swab points
uint32 dropped                 # samples rejected (stamp 0, NaN, wrong frame, outside workspace, swab full) or malformed
uint32 received                # kinematics samples received since start, valid or not
float32 progress               # 0..1 while computing
string message
bool preview_running           # a live preview is being computed (it yields to ~/compute_margin)
uint32 previews                # previews published since the swab began
