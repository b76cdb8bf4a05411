<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of the lockstep rig (run_rig.py --lockstep sets
     FASTRTPS_DEFAULT_PROFILES_FILE to this file for its processes).

     A lockstep node waits every LOCKSTEP_ACK_INTERVAL samples until its reliable readers
     have acknowledged what it sent (rollservo_msgs_util.ros.topics): a reader acknowledges when
     a writer's heartbeat asks, and the default heartbeat period is 3 s. 10 ms makes that
     wait a few ms. Nothing else is changed. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="rollservo_lockstep_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>10000000</nanosec>
        </heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
