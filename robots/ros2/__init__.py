"""ROS 2 robots (Nav2 over rmw_zenoh) in the fleet.  What the ROS side of the wire is, in
modules that are pure (no session, no I/O, no clock):

- ``distros``: :data:`Distro`, the message typestore per distro, ROS → DDS type names and the
  type hash a distro puts in keys (``type_hash``).
- ``keys``: rmw_zenoh's data keys (``topic_key``, ``topic_key_any_hash``,
  ``parse_topic_key``) and liveliness tokens (``node_token``, ``endpoint_token``,
  ``parse_token``, ``qos_string``, ``liveliness_prefix``).
- ``attachment``: the metadata every rmw_zenoh sample carries (``encode_attachment``,
  ``decode_attachment``, ``gid_of``).
- ``messages``: CDR payloads of Nav2's plan and pose (``decode_path``, ``encode_path``,
  ``decode_pose``, ``encode_pose``) as plain dataclasses.
- ``progress``: the plan step a ROS robot has reached, from its pose estimates
  (``Progress``), since such a robot does not publish our step index.
"""
