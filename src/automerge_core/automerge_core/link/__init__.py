"""What crosses the network between an agent and the server, as plain classes.

    driver  ->  sync         scans and IMU samples merged in stamp order (as a bag is read)
    agent   ->  outbox       keyframes sent, acknowledged, re-sent; segments renamed
            ->  segment_ids  one grammar for agent and segment ids ("robot1", "robot1#2")
    server  <-  validate     one check of every keyframe that arrives (counted by reason)
            <-  auth         per-agent HMAC of the descriptors (secure profile)

The ROS nodes feed these with messages and publish what they return; the tests
drive them with a simulated clock.
"""
