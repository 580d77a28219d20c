<?xml version="1.0" encoding="UTF-8" ?>
<!--
  FastDDS profile for a surgeon console (rclpy / rviz2 on rmw_fastrtps_cpp) that receives
  safemargin's meshes. Load it with FASTRTPS_DEFAULT_PROFILES_FILE=config/fastdds_console.xml.

  Why: FastDDS's default UDP receive buffer (the kernel default, 212 kB here) overflows when
  a mesh of a few MB arrives in one burst; the lost fragments are then repaired by NACK at
  about 150 kB/s, and a late joiner waited 11-17 s for the margin mesh. A 4 MB receive
  buffer takes the burst: the same mesh arrives in tens of milliseconds (docs/ros.md,
  bench/delivery.sh). The kernel caps the size at net.core.rmem_max; raise that to 4 MB
  (sysctl -w net.core.rmem_max=4194304) where it is lower.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="safemargin_console" is_default_profile="true">
    <rtps>
      <listenSocketBufferSize>4194304</listenSocketBufferSize>
      <sendSocketBufferSize>4194304</sendSocketBufferSize>
    </rtps>
  </participant>
</profiles>
