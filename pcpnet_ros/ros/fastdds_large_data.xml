<?xml version="1.0" encoding="UTF-8"?>
<!--
  pcpnet_ros: Fast DDS profile for large point clouds (2 MB KITTI scans and bigger) between processes
  on one machine.

  Fast DDS's default shared-memory segment is 512 KB: a 2 MB PointCloud2 does not fit, so it goes
  over UDP in ~30 fragments, and a best-effort (sensor-data QoS) sample is lost whenever one
  fragment is; across processes only 8-30 % of KITTI scans arrived. With a 32 MB segment every
  scan travels through shared memory in one piece (100 % measured, see README "Large clouds across
  processes"). UDPv4 stays enabled for discovery and for peers on other machines.

  The PUBLISHING side decides: the writer copies each sample into its own segment. Load this file in
  the LiDAR driver or `ros2 bag play` as well as in the predictor:
      export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>
  The segment lives in /dev/shm (one per participant): containers need shm-size above 32 MB.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>pcpnet_shm_32mb</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>pcpnet_udpv4</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="pcpnet_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>pcpnet_shm_32mb</transport_id>
        <transport_id>pcpnet_udpv4</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
