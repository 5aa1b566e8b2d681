<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for zipmvs_ros (Fast DDS 2.14, ROS 2 Jazzy rmw_fastrtps_cpp).

  Why: Fast DDS' built-in shared-memory transport uses a 512 KiB segment per participant. A
  640x480 32FC1 depth image is 1.2 MB and a PointCloud2 of the same view is ~4.9 MB, so with
  best-effort QoS about half of such messages are dropped while the segment is still full of
  earlier ones. This profile replaces the built-in transports with a shared-memory transport
  whose segment is 16 MiB (room for a few large messages in flight) plus a plain UDPv4
  transport for traffic to other hosts.

  Use:  export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix zipmvs_ros)/share/zipmvs_ros/config/fastdds.xml
        (test/conftest.py sets it for the test suite).

  Discovery is left alone: ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_DOMAIN_ID still apply on top
  of this profile (rmw_fastrtps only changes discovery locators and initial peers for them).
  Each participant maps one segment under /dev/shm: in Docker give the container room, e.g.
  `docker run --shm-size=512m`, or Fast DDS falls back to UDP for that participant.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>zipmvs_shm</transport_id>
        <type>SHM</type>
        <!-- 16 MiB: three 4.9 MB point clouds or a dozen 1.2 MB depth images in flight. -->
        <segment_size>16777216</segment_size>
        <!-- Messages (descriptors) each listening port can queue before the oldest is dropped. -->
        <port_queue_capacity>512</port_queue_capacity>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>zipmvs_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="zipmvs_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>zipmvs_shm</transport_id>
          <transport_id>zipmvs_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
