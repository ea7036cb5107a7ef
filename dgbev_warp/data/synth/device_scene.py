"""A :class:`~dgbev_warp.data.synth.world.Scene` uploaded to a device as two Warp meshes.

Convention:
    The static mesh (road, sidewalks, markings, buildings, furniture) is built once per scene; the dynamic mesh (all
    annotated objects) keeps its topology for the whole scene and is re-posed per time step by a Warp kernel
    (``kernels.raycast.pose_vertices``) followed by a BVH refit. Everything is in the scene's global frame.
    A dummy triangle far below the ground (instance -1) keeps the dynamic mesh valid for scenes with no objects.
"""
from __future__ import annotations

import contextlib

import numpy as np
import torch
import warp as wp

from dgbev_warp.kernels import raycast
from dgbev_warp.warp_runtime import init, launch, to_warp, warp_device, warp_stream

from . import meshes as M
from .world import Scene


def as_torch_device(device) -> torch.device:
    try:
        dev = torch.device(device)
    except (TypeError, RuntimeError) as e:
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N' (or a torch.device), got {device!r}") from e
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be a cpu or cuda device, got {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    return dev


def torch_stream_scope(device: torch.device):
    if device.type == "cuda":
        return wp.ScopedStream(warp_stream(device))
    return contextlib.nullcontext()


class DeviceScene:
    """Warp meshes + per-face attribute arrays of a scene on ``device``; :meth:`set_time` poses the objects."""

    def __init__(self, scene: Scene, device="cpu"):
        if not isinstance(scene, Scene):
            raise TypeError(f"DeviceScene: scene must be a dgbev_warp.data.synth.world.Scene, got {type(scene).__name__}")
        init()
        self.scene = scene
        self.device = as_torch_device(device)
        self.wdevice = warp_device(self.device)
        dev = self.device
        f32 = dict(dtype=torch.float32, device=dev)
        i32 = dict(dtype=torch.int32, device=dev)
        # static mesh
        self.s_points = torch.as_tensor(scene.s_vertices, **f32).contiguous()
        self.s_indices = torch.as_tensor(scene.s_faces.reshape(-1), **i32).contiguous()
        self.s_color = torch.as_tensor(scene.s_colors, **f32).contiguous()
        self.s_mat = torch.as_tensor(scene.s_materials, **i32).contiguous()
        # dynamic mesh + one dummy far-away triangle (object index M, instance -1)
        Mn = scene.num_objects
        dv = np.concatenate([scene.d_vertices, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
        dvo = np.concatenate([scene.d_vertex_object, [Mn, Mn, Mn]]).astype(np.int32)
        df = np.concatenate([scene.d_faces, [[len(scene.d_vertices), len(scene.d_vertices) + 1, len(scene.d_vertices) + 2]]]).astype(np.int32)
        self.d_local = torch.as_tensor(dv, **f32).contiguous()
        self.d_vobj = torch.as_tensor(dvo, **i32).contiguous()
        self.d_indices = torch.as_tensor(df.reshape(-1), **i32).contiguous()
        self.d_color = torch.as_tensor(np.concatenate([scene.d_colors, [[0.0, 0.0, 0.0]]]), **f32).contiguous()
        self.d_mat = torch.as_tensor(np.concatenate([scene.d_materials, [0]]), **i32).contiguous()
        self.d_inst = torch.as_tensor(np.concatenate([scene.d_face_object, [-1]]), **i32).contiguous()
        self.d_points = torch.empty_like(self.d_local)
        self.reflectivity = torch.as_tensor(M.MATERIAL_REFLECTIVITY, **f32)
        self._centers = torch.zeros((Mn + 1, 3), **f32)
        self._yaws = torch.zeros((Mn + 1,), **f32)
        with torch_stream_scope(dev):
            self.static_mesh = wp.Mesh(points=to_warp(self.s_points, dtype=wp.vec3), indices=to_warp(self.s_indices))
            self._pose(0.0)
            self.dyn_mesh = wp.Mesh(points=to_warp(self.d_points, dtype=wp.vec3), indices=to_warp(self.d_indices))
        self.time = 0.0

    def _pose(self, t: float) -> None:
        c, yaw = self.scene.object_poses(t)
        cen = np.concatenate([c, [[0.0, 0.0, -1.0e4]]]).astype(np.float32)
        yw = np.concatenate([yaw, [0.0]]).astype(np.float32)
        self._centers.copy_(torch.from_numpy(cen))
        self._yaws.copy_(torch.from_numpy(yw))
        launch(
            raycast.pose_vertices,
            dim=self.d_local.shape[0],
            inputs=[to_warp(self.d_local, dtype=wp.vec3), to_warp(self.d_vobj), to_warp(self._centers, dtype=wp.vec3), to_warp(self._yaws), to_warp(self.d_points, dtype=wp.vec3)],
            device=self.device,
        )

    def set_time(self, t: float) -> "DeviceScene":
        """Pose every object at ``t`` seconds after the scene start and refit the dynamic BVH."""
        t = float(t)
        if not np.isfinite(t):
            raise ValueError(f"DeviceScene.set_time: t must be finite, got {t}")
        with torch_stream_scope(self.device):
            self._pose(t)
            self.dyn_mesh.refit()
        self.time = t
        return self
