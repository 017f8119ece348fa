<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS (rmw_fastrtps_cpp, ROS 2 Jazzy's default) for full-size camera images between processes on one
  machine: a shared-memory transport with 32 MB segments, UDP beside it for other hosts and discovery.

  Why: with the built-in transports a 1280x720 rgb8 frame (2.7 MB) goes as UDP fragments, and under
  best-effort QoS (sensor data) most frames lose a fragment and never arrive: `gabl bench ros` got 51 and 73 of
  300 HD frames through in two runs. With this profile it got 300 of 300, and the latency fell by about a half
  (README, "Node over real DDS").

  Use: set it in the environment of the camera driver AND of the localizer (in Fast DDS's shared memory the
  sender's segment carries the data, so the driver's setting matters most):
      export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix gabl_ros)/share/gabl_ros/config/fastdds_large_images.xml
  Each process then maps one 32 MB segment in /dev/shm. Enough for a writer's history of about ten HD frames.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>gabl_shm_large</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
      <maxMessageSize>16777216</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>gabl_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="gabl_large_images" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>gabl_shm_large</transport_id>
        <transport_id>gabl_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
