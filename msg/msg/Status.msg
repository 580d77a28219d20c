# Node state, published latched on ~/status whenever it changes.
std_msgs/Header header
string state                   # idle | recording | computing | done | error
uint32 points                  # accepted swab points
uint32 dropped                 # samples dropped (stamp 0, NaN, outside workspace, too close)
float32 progress               # 0..1 while computing
string message
