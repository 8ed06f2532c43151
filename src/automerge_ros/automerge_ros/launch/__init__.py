"""Starting the ROS 2 processes: scenario files, the launcher, and the end-to-end demo.

``launcher`` starts and stops node processes (no rclpy in this process: each node
is a process of its own); ``command`` is `automerge launch`; ``demo`` is
`automerge demo` (simulate a city, run agents, players, server and recorder,
evaluate against the ground truth).
"""
