"""The robot: a floating two-finger gripper driven in delta end-effector space.

The gripper hangs on six joints (three slides, then yaw, pitch and roll hinges), so
its joint vector *is* the end-effector pose. Position actuators track a target pose
that each action moves by a bounded delta; the fingers are two slide joints with
force-limited position actuators, so objects are held by contact and friction only.

Action (7-D, each in [-1, 1]): ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``;
``gripper = -1`` opens fully, ``+1`` closes.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

ACTION_DIM = 7
STATE_DIM = 10
POS_SCALE = 0.05  # metres per step at |a| = 1 (0.5 m/s at 10 Hz)
ROT_SCALE = 0.25  # radians per step at |a| = 1
LEASH = 0.08  # the target never runs further than this ahead of the hand
FINGER_MAX = 0.04  # each finger travels 0..4 cm: the gap is 0..8 cm
ARM_JOINTS = ("x", "y", "z", "yaw", "pitch", "roll")
ARM_LOW = np.array([-0.4, -0.4, 0.015, -np.pi, -0.5, -0.5])
ARM_HIGH = np.array([0.4, 0.45, 0.4, np.pi, 0.5, 0.5])
# Action dims [droll, dpitch, dyaw] map to joints [roll, pitch, yaw] = indices 5, 4, 3.
ACTION_TO_JOINT = np.array([0, 1, 2, 5, 4, 3])

GRIPPER_XML = """
<body name="gripper" pos="0 0 0" gravcomp="1">
  <joint name="x" type="slide" axis="1 0 0" range="-0.4 0.4" damping="2"/>
  <joint name="y" type="slide" axis="0 1 0" range="-0.4 0.45" damping="2"/>
  <joint name="z" type="slide" axis="0 0 1" range="0.015 0.4" damping="2"/>
  <joint name="yaw" type="hinge" axis="0 0 1" range="-3.1416 3.1416" armature="0.005" damping="0.05"/>
  <joint name="pitch" type="hinge" axis="0 1 0" range="-0.5 0.5" armature="0.005" damping="0.05"/>
  <joint name="roll" type="hinge" axis="1 0 0" range="-0.5 0.5" armature="0.005" damping="0.05"/>
  <inertial pos="0 0 0.08" mass="0.6" diaginertia="0.002 0.002 0.002"/>
  <geom name="palm" type="box" size="0.03 0.055 0.01" pos="0 0 0.065" rgba="0.25 0.25 0.3 1"/>
  <geom name="wrist" type="cylinder" size="0.018 0.05" pos="0 0 0.125" rgba="0.6 0.6 0.65 1"/>
  <site name="tool" pos="0 0 0" size="0.004" rgba="1 1 1 0"/>
  <camera name="wrist" pos="0 -0.09 0.14" xyaxes="1 0 0 0 0.6 0.8" fovy="70"/>
  <body name="finger_l" gravcomp="1">
    <joint name="finger_l" type="slide" axis="0 1 0" range="0 0.04" damping="1"/>
    <inertial pos="0 0.006 0.02" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
    <geom name="finger_l" type="box" size="0.02 0.006 0.035" pos="0 0.006 0.02" friction="1.5 0.02 0.001"
          condim="4" rgba="0.85 0.85 0.9 1"/>
  </body>
  <body name="finger_r" gravcomp="1">
    <joint name="finger_r" type="slide" axis="0 -1 0" range="0 0.04" damping="1"/>
    <inertial pos="0 -0.006 0.02" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
    <geom name="finger_r" type="box" size="0.02 0.006 0.035" pos="0 -0.006 0.02" friction="1.5 0.02 0.001"
          condim="4" rgba="0.85 0.85 0.9 1"/>
  </body>
</body>
"""

ACTUATOR_XML = """
<actuator>
  <position name="x" joint="x" kp="1000" kv="50" ctrlrange="-0.4 0.4"/>
  <position name="y" joint="y" kp="1000" kv="50" ctrlrange="-0.4 0.45"/>
  <position name="z" joint="z" kp="1000" kv="50" ctrlrange="0.015 0.4"/>
  <position name="yaw" joint="yaw" kp="8" kv="0.4" ctrlrange="-3.1416 3.1416"/>
  <position name="pitch" joint="pitch" kp="8" kv="0.4" ctrlrange="-0.5 0.5"/>
  <position name="roll" joint="roll" kp="8" kv="0.4" ctrlrange="-0.5 0.5"/>
  <position name="finger_l" joint="finger_l" kp="300" kv="6" ctrlrange="0 0.04" forcerange="-12 12"/>
  <position name="finger_r" joint="finger_r" kp="300" kv="6" ctrlrange="0 0.04" forcerange="-12 12"/>
</actuator>
<contact><exclude body1="finger_l" body2="finger_r"/></contact>
"""


@dataclass
class GripperController:
    """Turns a 7-D delta action into actuator targets for one scene.

    Holds the commanded pose between steps (it is simulator state, reset with the
    scene). Joint addresses are looked up once from the model.
    """

    model: mujoco.MjModel

    def __post_init__(self) -> None:
        m = self.model
        self.qpos_adr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self.qvel_adr = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self.finger_adr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ("finger_l", "finger_r")])
        self.target = np.zeros(6)

    def reset(self, data: mujoco.MjData, pose: np.ndarray, opening: float) -> None:
        """Place the hand at ``pose`` ([x, y, z, yaw, pitch, roll]) with a finger gap."""
        data.qpos[self.qpos_adr] = pose
        data.qvel[self.qvel_adr] = 0.0
        data.qpos[self.finger_adr] = opening / 2
        self.target = np.array(pose, dtype=np.float64)
        data.ctrl[:6] = self.target
        data.ctrl[6:8] = opening / 2

    def apply(self, data: mujoco.MjData, action: np.ndarray) -> None:
        """Move the target by the scaled delta and write the actuator controls."""
        delta = np.empty(6)
        delta[:3] = action[:3] * POS_SCALE
        delta[3:] = action[3:6] * ROT_SCALE
        target = self.target.copy()
        target[ACTION_TO_JOINT] += delta
        target = np.clip(target, ARM_LOW, ARM_HIGH)
        q = data.qpos[self.qpos_adr]
        target[:3] = q[:3] + np.clip(target[:3] - q[:3], -LEASH, LEASH)
        self.target = target
        data.ctrl[:6] = target
        data.ctrl[6:8] = FINGER_MAX * (1.0 - float(action[6])) / 2.0

    def state(self, data: mujoco.MjData) -> np.ndarray:
        """Proprioception ``[x, y, z, roll, pitch, yaw, gap, cmd_x, cmd_y, cmd_z]`` (metres,
        radians): the hand's pose, the finger gap and the commanded position. Actions move
        the command, which leads the hand by up to ``LEASH`` while it moves; without it a
        policy cannot tell how far the hand will still travel, and overshoots."""
        q = data.qpos[self.qpos_adr]
        gap = data.qpos[self.finger_adr].sum()
        cmd = self.target[:3]
        roll, pitch, yaw = (np.array([q[5], q[4], q[3]]) + np.pi) % (2 * np.pi) - np.pi  # in [-pi, pi)
        return np.array([q[0], q[1], q[2], roll, pitch, yaw, gap, *cmd], dtype=np.float32)
