<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for a fleet on several hosts: UDPv4 only, no shared memory.
     Use it on every robot and on the server when they are separate computers:
       export FASTRTPS_DEFAULT_PROFILES_FILE=$PWD/config/fastdds_udp.xml
     On one host use config/fastdds_large_data.xml (shared memory) instead.
     Larger socket buffers keep a burst of sub-maps (a verification's dozen, 25 kB each
     compressed, 100 kB as PointCloud2, in 64 kB UDP fragments) from overflowing the
     kernel's default 212 kB receive buffer; reliable QoS would re-send what overflows,
     but only after a heartbeat period. The kernel caps the buffers at
     net.core.rmem_max / wmem_max: raise those to 4 MB as well.
     Discovery is what the environment says: multicast by default; with
       ROS_DISCOVERY_SERVER=<server address>:11811
     every participant is a client of a Fast DDS discovery server (see the README,
     Deployment on several machines). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>automerge_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="automerge_participant_udp" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>automerge_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
