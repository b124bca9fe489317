"""The agent's body: a ball with a nose, a first-person camera and velocity actuators.

The body slides on the floor (joints x, y) and turns about the vertical (joint yaw); it has
no vertical freedom, so falling off the cliff is decided geometrically by the task (the
episode ends at once anyway). Its geoms are in group 3, which the first-person camera does
not draw and the overview camera does.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

RADIUS = 0.3  #: metres; the ball's radius and the collision shape.
MASS = 20.0  #: kilograms.
EYE_HEIGHT = 0.55  #: metres above the floor.
CAMERA_PITCH_DEG = -10.0  #: the camera looks this much below the horizon.
FOVY_DEG = 60.0  #: vertical field of view; 96x72 makes the horizontal one about 75 degrees.
IMAGE_WIDTH, IMAGE_HEIGHT = 96, 72  #: the first-person frame, pixels.
MAX_SPEED = 2.5  #: m/s forward or backward at |action[0]| = 1.
MAX_TURN_RATE = 2.5  #: rad/s (about 143 degrees/s) at |action[1]| = 1.
BODY_GROUP = 3  #: MuJoCo geom group of the body (hidden from the first-person camera).

# Velocity-actuator gains: with the implicit integrator the body reaches about 97% of the
# commanded velocity within one 60 Hz control step. No force limits: implicitfast integrates
# a clamped velocity actuator wrongly (the body settles off the commanded speed).
_KV_LINEAR = 12000.0
_KV_YAW = 600.0


def _camera_axes() -> str:
    pitch = math.radians(CAMERA_PITCH_DEG)
    up = (-math.sin(pitch), 0.0, math.cos(pitch))
    return f"0 -1 0 {up[0]:.6f} 0 {up[2]:.6f}"


class Walker:
    """The agent's body. Read it through :meth:`xy` and :meth:`yaw`; drive it with
    :meth:`apply_action`."""

    name = "agent"
    camera = "first_person"

    def worldbody_xml(self) -> str:
        return f"""
    <body name="agent" pos="0 0 0">
      <joint name="agent_x" type="slide" axis="1 0 0"/>
      <joint name="agent_y" type="slide" axis="0 1 0"/>
      <joint name="agent_yaw" type="hinge" axis="0 0 1"/>
      <geom name="agent_body" type="sphere" size="{RADIUS}" pos="0 0 {RADIUS}" mass="{MASS}"
            rgba="0.95 0.95 0.95 1" group="{BODY_GROUP}" contype="1" conaffinity="2"/>
      <geom name="agent_nose" type="box" size="0.12 0.06 0.06" pos="{RADIUS} 0 {RADIUS + 0.1}"
            rgba="0.1 0.1 0.1 1" group="{BODY_GROUP}" contype="0" conaffinity="0" mass="0"/>
      <camera name="{self.camera}" pos="0.05 0 {EYE_HEIGHT}" xyaxes="{_camera_axes()}"
              fovy="{FOVY_DEG}"/>
    </body>"""

    def actuator_xml(self) -> str:
        return f"""
    <velocity name="agent_vx" joint="agent_x" kv="{_KV_LINEAR}"/>
    <velocity name="agent_vy" joint="agent_y" kv="{_KV_LINEAR}"/>
    <velocity name="agent_wz" joint="agent_yaw" kv="{_KV_YAW}"/>"""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._data = data
        joint = model.joint
        self._qx = int(joint("agent_x").qposadr[0])
        self._qy = int(joint("agent_y").qposadr[0])
        self._qyaw = int(joint("agent_yaw").qposadr[0])
        self.body_id = int(model.body("agent").id)
        self.geom_id = int(model.geom("agent_body").id)
        self.camera_id = int(model.camera(self.camera).id)
        self._act_ids = np.array(
            [model.actuator(n).id for n in ("agent_vx", "agent_vy", "agent_wz")], dtype=np.intp
        )

    # --- named accessors ------------------------------------------------------------------

    def xy(self) -> np.ndarray:
        """The body's centre on the floor, metres (a copy)."""
        q = self._data.qpos
        return np.array((q[self._qx], q[self._qy]))

    def yaw(self) -> float:
        """Heading in radians, wrapped to [-pi, pi); 0 faces +x, pi/2 faces the gate (+y)."""
        return float((self._data.qpos[self._qyaw] + math.pi) % (2 * math.pi) - math.pi)

    def camera_position(self) -> np.ndarray:
        return self._data.cam_xpos[self.camera_id]

    def camera_forward(self) -> np.ndarray:
        """Unit vector the first-person camera looks along (its -z axis)."""
        return -self._data.cam_xmat[self.camera_id].reshape(3, 3)[:, 2]

    # --- actions --------------------------------------------------------------------------

    def set_pose(self, xy: tuple[float, float], yaw: float) -> None:
        q = self._data.qpos
        q[self._qx], q[self._qy], q[self._qyaw] = xy[0], xy[1], yaw

    def apply_action(self, action: np.ndarray) -> None:
        """Command velocities for ``action`` = [forward, turn left] in [-1, 1]."""
        speed = float(action[0]) * MAX_SPEED
        heading = float(self._data.qpos[self._qyaw])
        ctrl = self._data.ctrl
        ids = self._act_ids
        ctrl[ids[0]] = speed * math.cos(heading)
        ctrl[ids[1]] = speed * math.sin(heading)
        ctrl[ids[2]] = float(action[1]) * MAX_TURN_RATE
