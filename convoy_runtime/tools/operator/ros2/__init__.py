"""ROS 2 for the fleet: rosbag2 export (``convoy export ros2``, ``convoy record --ros2``) and a
live bridge onto rmw_zenoh's key space (``convoy ros2-bridge``). See ``docs/ros2.md``.

- :mod:`.convert`  — fleet payloads → ROS 2 messages (topics, frames, stamps).
- :mod:`.bag`      — a recording → a rosbag2 folder (MCAP storage, CDR, ``ros2msg`` schemas).
- :mod:`.typehash` — REP-2016 ``RIHS01`` type hashes from type descriptions.
- :mod:`.rmw_zenoh` — rmw_zenoh's key expressions, liveliness tokens and attachments.
- :mod:`.bridge`   — the live bridge.

Needs the ``ros2`` extra (``pip install 'convoy-runtime[ros2]'``: rosbags, numpy, xxhash).
"""
