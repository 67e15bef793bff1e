"""The 3D scene: ground grid, robot, start/target gizmos, trail, horizon ghosts, preview path.

Node names (browser tests rely on them): ``/robot`` (the differential-drive body),
``/start`` and ``/target`` (planar transform gizmos; further targets of a sequence are
``/target_2``, ``/target_3``, ...), ``/ghosts`` and ``/ghosts_path`` (the N-step
prediction, drawn just above the chassis), ``/trail/<i>``
(the travelled path, in chunks), ``/preview`` (the last complete closed-loop preview) and
``/preview_partial`` (a preview still being computed); ``/map`` is the convergence-map
overlay (drawn by :class:`app.map_overlay.MapOverlay`, just below the grid at z < 0). z is
up; the robot drives on z = 0.

Only the simulation loop calls the ``set_*`` methods (inside ``server.atomic()``); the
gizmo callbacks are forwarded to the control panel, which turns them into requests.
"""

from __future__ import annotations

import math
from typing import Callable, Literal, Sequence

import numpy as np
import viser

from .geometry import Pose, path_segments, yaw_to_wxyz

__all__ = ["SceneView", "GizmoKey", "GizmoCallback", "target_node_name"]

GizmoKey = tuple[Literal["start", "target"], int]
GizmoCallback = Callable[[GizmoKey, viser.TransformControlsHandle, viser.TransformControlsEvent], None]

_ROBOT_BLUE = (55, 100, 185)
_TARGET_GREEN = (40, 170, 80)
_START_GREY = (120, 130, 150)
_GHOST_ORANGE = (255, 150, 30)
_PREVIEW_PURPLE = (150, 60, 200)
_PARTIAL_PINK = (230, 140, 230)
_TRAIL_BLUE = (30, 60, 140)
_PATH_Z = 0.004  # lines slightly above the grid so they do not z-fight with it
_TRAIL_Z = 0.014  # the trail above the preview it retraces
_GHOST_Z = 0.118


def target_node_name(index: int) -> str:
    """Scene name of target ``index`` (0-based): ``/target``, ``/target_2``, ..."""
    return "/target" if index == 0 else f"/target_{index + 1}"


def _arrow_mesh(length: float, width: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A flat arrow pointing along +x (a footprint triangle with a notch), for markers."""
    v = np.array(
        [
            [0.6 * length, 0.0, z],
            [-0.4 * length, 0.5 * width, z],
            [-0.2 * length, 0.0, z],
            [-0.4 * length, -0.5 * width, z],
        ],
        dtype=np.float32,
    )
    f = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
    return v, f


class _Trail:
    """The travelled path as chunks of line segments, so an update sends one short chunk.

    Args:
        scene: The scene API.
        chunk: Points per chunk.
        max_chunks: Older chunks are removed (bounds the scene).
    """

    def __init__(self, scene: viser.SceneApi, chunk: int = 200, max_chunks: int = 30) -> None:
        self._scene = scene
        self._chunk = chunk
        self._max_chunks = max_chunks
        self._frozen: list[viser.SceneNodeHandle] = []
        self._current: viser.SceneNodeHandle | None = None
        self._points: list[Pose] = []
        self._dirty = False
        self._serial = 0

    def reset(self, pose: Pose) -> None:
        """Start a new trail at ``pose``."""
        for h in self._frozen:
            h.remove()
        self._frozen.clear()
        if self._current is not None:
            self._current.remove()
            self._current = None
        self._points = [pose]
        self._dirty = True

    def append(self, pose: Pose) -> None:
        """Add a point (rendered at the next :meth:`render`)."""
        self._points.append(pose)
        self._dirty = True

    def render(self) -> None:
        """Send the current chunk; freeze it when full."""
        if not self._dirty:
            return
        self._dirty = False
        while True:
            pts = self._points[: self._chunk + 1]
            # Names from a ring: viser keeps a removed node's tombstone for late-joining tabs
            # until the name is used again, so ever-new names would pile up without bound.
            # max_chunks frozen + the open chunk + 1 spare: a name is free when reused.
            name = f"/trail/{self._serial % (self._max_chunks + 2)}"
            self._current = self._scene.add_line_segments(
                name, path_segments(np.array(pts), _TRAIL_Z), _TRAIL_BLUE, thickness=0.02
            )
            if len(self._points) <= self._chunk:
                break
            # Chunk full: keep its node as is and continue from its last point.
            self._frozen.append(self._current)
            self._current = None
            self._serial += 1
            self._points = self._points[self._chunk :]
            while len(self._frozen) > self._max_chunks:
                self._frozen.pop(0).remove()


class SceneView:
    """Builds the scene and renders the app state into it.

    Args:
        server: The viser server.
        on_gizmo: Called for every gizmo update (the panel validates and requests).
        start: Initial start pose.
        targets: Initial targets.
    """

    def __init__(
        self, server: viser.ViserServer, on_gizmo: GizmoCallback, start: Pose, targets: Sequence[Pose]
    ) -> None:
        self._server = server
        self._on_gizmo = on_gizmo
        s = server.scene
        s.set_up_direction("+z")
        server.initial_camera.position = (-0.1, -2.9, 2.1)
        server.initial_camera.look_at = (0.45, -0.2, 0.0)
        server.initial_camera.up = (0.0, 0.0, 1.0)
        s.add_grid("/grid", width=10.0, height=10.0, plane="xy", cell_size=0.25, section_size=1.0)
        self._build_robot(s)
        self.start_gizmo = self._make_gizmo("/start", ("start", 0), start, _START_GREY, "start")
        self.target_gizmos: list[viser.TransformControlsHandle] = []
        self._target_labels: list[viser.LabelHandle] = []
        for i, tg in enumerate(targets):
            self._add_target(i, tg)
        # Small arrows just above the chassis top (z = 0.11): the horizon of N T is often
        # shorter than the robot, so ghosts on the ground would hide under it.
        self._ghost_mesh = _arrow_mesh(0.09, 0.07, _GHOST_Z)
        self._ghost_path: viser.LineSegmentsHandle | None = None
        self._ghosts: viser.BatchedMeshHandle | None = None
        self._ghost_count = -1
        self.trail = _Trail(s)
        self.trail.reset(start)
        self._preview: viser.SceneNodeHandle | None = None
        self._partial: viser.SceneNodeHandle | None = None

    # -- construction ---------------------------------------------------------------------
    def _build_robot(self, s: viser.SceneApi) -> None:
        # A differential-drive robot from primitives, heading +x: chassis, two wheels on the
        # y axis, a rear caster and a red heading arrow on top.
        self.robot = s.add_frame("/robot", show_axes=False)
        s.add_box("/robot/chassis", color=_ROBOT_BLUE, dimensions=(0.28, 0.20, 0.08), position=(0.0, 0.0, 0.07))
        wheel_q = (math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)  # cylinder axis z -> y
        for side, y in (("left", 0.118), ("right", -0.118)):
            s.add_cylinder(f"/robot/wheel_{side}", radius=0.05, height=0.03, color=(35, 35, 35),
                           wxyz=wheel_q, position=(0.0, y, 0.05))
        s.add_icosphere("/robot/caster", radius=0.02, color=(90, 90, 90), position=(-0.1, 0.0, 0.02))
        v, f = _arrow_mesh(0.2, 0.14, 0.112)
        s.add_mesh_simple("/robot/heading", v, f, color=(225, 55, 40), side="double")

    def _make_gizmo(
        self, name: str, key: GizmoKey, pose: Pose, color: tuple[int, int, int], label: str
    ) -> viser.TransformControlsHandle:
        s = self._server.scene
        # Planar gizmo: x/y translation and the xy-plane slider; of the rotation rings only
        # the one about z remains when z is inactive (drei's PivotControls).
        g = s.add_transform_controls(
            name, scale=0.45, line_width=3.0, active_axes=(True, True, False), depth_test=False,
            position=(pose[0], pose[1], 0.0), wxyz=yaw_to_wxyz(pose[2]),
        )
        v, f = _arrow_mesh(0.28, 0.2, 0.006)
        s.add_mesh_simple(f"{name}/marker", v, f, color=color, opacity=0.7, side="double")
        s.add_box(f"{name}/footprint", color=color, dimensions=(0.28, 0.20, 0.004), opacity=0.25,
                  position=(0.0, 0.0, 0.002))
        callback = self._on_gizmo

        @g.on_update
        def _(event: viser.TransformControlsEvent) -> None:
            callback(key, g, event)

        s.add_label(f"{name}/label", label, position=(0.0, 0.0, 0.12), anchor="bottom-center")
        return g

    def _add_target(self, index: int, pose: Pose) -> None:
        g = self._make_gizmo(target_node_name(index), ("target", index), pose, _TARGET_GREEN, self._target_text(index))
        self.target_gizmos.append(g)

    @staticmethod
    def _target_text(index: int) -> str:
        return "target" if index == 0 else f"target {index + 1}"

    # -- rendering (loop thread, inside server.atomic()) -----------------------------------
    def set_robot_pose(self, pose: Pose) -> None:
        """Place the robot."""
        self.robot.position = (pose[0], pose[1], 0.0)
        self.robot.wxyz = yaw_to_wxyz(pose[2])

    def set_ghosts(self, poses: np.ndarray | None) -> None:
        """Draw the horizon prediction (row 0 is the robot itself and is skipped)."""
        if poses is None or len(poses) < 2:
            if self._ghosts is not None:
                self._ghosts.visible = False
            if self._ghost_path is not None:
                self._ghost_path.visible = False
            return
        segments = path_segments(np.asarray(poses), _GHOST_Z - 0.002)
        if self._ghost_path is None or self._ghost_path.points.shape != segments.shape:
            # The segment count changed (N was tuned): re-create the node with matching colours.
            self._ghost_path = self._server.scene.add_line_segments(
                "/ghosts_path", segments, _GHOST_ORANGE, thickness=0.01
            )
        else:
            # Updated in place every frame: re-adding it cost a full node (and its type
            # hints) per frame.
            self._ghost_path.points = segments
            self._ghost_path.visible = True
        p = np.asarray(poses, dtype=float)[1:]
        pos = np.zeros((p.shape[0], 3), dtype=np.float32)
        pos[:, :2] = p[:, :2]
        wxyz = np.array([yaw_to_wxyz(th) for th in p[:, 2]], dtype=np.float32)
        if self._ghosts is None or self._ghost_count != p.shape[0]:
            # The instance count changed (N was tuned): re-create the node.
            v, f = self._ghost_mesh
            self._ghosts = self._server.scene.add_batched_meshes_simple(
                "/ghosts", v, f, batched_wxyzs=wxyz, batched_positions=pos,
                batched_colors=np.array(_GHOST_ORANGE, dtype=np.uint8), opacity=0.85, side="double",
                cast_shadow=False, receive_shadow=False,
            )
            self._ghost_count = p.shape[0]
        else:
            self._ghosts.batched_positions = pos
            self._ghosts.batched_wxyzs = wxyz
            self._ghosts.visible = True

    def set_preview(self, poses: np.ndarray, complete: bool) -> None:
        """Draw a preview path; a complete one replaces the previous and hides the partial one."""
        segs = path_segments(poses, 2.5 * _PATH_Z)
        s = self._server.scene
        if complete:
            self._preview = s.add_line_segments("/preview", segs, _PREVIEW_PURPLE, thickness=0.014)
            if self._partial is not None:
                self._partial.visible = False
        else:
            self._partial = s.add_line_segments("/preview_partial", segs, _PARTIAL_PINK, thickness=0.02)

    def set_target_count(self, targets: Sequence[Pose]) -> None:
        """Add or remove target gizmos to match ``targets`` (new ones placed at their pose)."""
        while len(self.target_gizmos) > len(targets):
            self.target_gizmos.pop().remove()
        for i in range(len(self.target_gizmos), len(targets)):
            self._add_target(i, targets[i])

    def place_gizmo(self, key: GizmoKey, pose: Pose) -> None:
        """Move a gizmo server-side (reset, clamped values); broadcast to every tab."""
        kind, index = key
        g = self.start_gizmo if kind == "start" else self.target_gizmos[index]
        place_gizmo(g, pose)


def place_gizmo(g: viser.TransformControlsHandle, pose: Pose) -> None:
    """Write a planar pose to a gizmo, repairing state a malformed client update left behind."""
    pos = (float(pose[0]), float(pose[1]), 0.0)
    q = yaw_to_wxyz(float(pose[2]))
    # viser stores a client's pose as sent; a wrong-length one would break the setters'
    # in-place copy, so reset the stored arrays first (NaN so that the setter sends).
    if np.shape(g.position) != (3,):
        g._impl.position = np.full(3, np.nan)  # noqa: SLF001 - repairing viser's stored copy
    if np.shape(g.wxyz) != (4,):
        g._impl.wxyz = np.full(4, np.nan)  # noqa: SLF001
    g.position = pos
    g.wxyz = q
