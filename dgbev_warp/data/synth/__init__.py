"""Synthetic multi-rig driving world: procedural scenes rendered by Warp ray casting (pinhole cameras, spinning LiDAR).

The only domain shift between datasets generated for ``nuscenes`` / ``lyft`` / ``waymo`` is the camera rig: for a
given ``(seed, scene index)`` the world (layout, objects, trajectories, appearance) is identical whatever the rig.

Modules: :mod:`.rigs` (camera rigs; the built-in ones are the rig files in ``rig_files/``), :mod:`.rig_file`
(the rig-file schema and loader), :mod:`.rig_settings` (a rig's training settings), :mod:`.rig_report` (the rig
report), :mod:`.meshes` (trimesh templates), :mod:`.world` (scene + trajectories), :mod:`.device_scene` (Warp meshes
of a scene at a time), :mod:`.camera_render`, :mod:`.lidar`, :mod:`.generate`, :mod:`.bench_render`.
"""
