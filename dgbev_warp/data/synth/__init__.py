"""Synthetic multi-rig driving world: procedural scenes rendered by Warp ray casting (pinhole cameras, spinning LiDAR).

The only domain shift between datasets generated for ``nuscenes`` / ``lyft`` / ``waymo`` is the camera rig: for a
given ``(seed, scene index)`` the world (layout, objects, trajectories, appearance) is identical whatever the rig.

The rigs themselves live in :mod:`dgbev_warp.rigs` (``rigs``, ``rig_file``, ``rig_settings`` and ``rig_report`` here
re-export it). Modules: :mod:`.meshes` (trimesh templates), :mod:`.world` (scene + trajectories), :mod:`.device_scene` (Warp meshes
of a scene at a time), :mod:`.camera_render`, :mod:`.lidar`, :mod:`.generate`, :mod:`.bench_render`.
"""
