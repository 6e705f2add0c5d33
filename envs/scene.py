"""MJCF for the shared tabletop: table, light, cameras, the gripper, a task's objects.

Rendering is tuned for software OpenGL (Mesa llvmpipe through EGL): no shadow map, no
multisampling, no textures and coarse tessellation make a 64x64 frame cost ~0.2 ms
(~0.8 ms with MuJoCo's defaults); ``LP_NUM_THREADS=0`` (set by ``envs``) rasterises
in the calling thread, which is faster for frames this small and for one env per core.

Every per-episode change lives in ``MjData`` (joint positions and mocap poses), never
in the model, so one compiled model (and one renderer) can serve many scenes.
"""

from __future__ import annotations

import functools
import os

import mujoco
import numpy as np

from envs.robot import ACTUATOR_XML, GRIPPER_XML

MAX_IMAGE_SIZE = 224
MIN_IMAGE_SIZE = 16
TIMESTEP = 0.005
SUBSTEPS = 20  # 20 x 5 ms = one 10 Hz control step
HIDDEN = (2.5, 2.5, -1.0)  # where things out of view wait: beyond the camera frustum
CAMERA_POS = np.array([0.0, 0.5, 0.5])
CAMERA_TARGET = np.array([0.0, -0.01, 0.0])

COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.9, 0.1, 0.1),
    "green": (0.1, 0.75, 0.15),
    "blue": (0.1, 0.25, 0.95),
    "yellow": (0.95, 0.85, 0.1),
    "cyan": (0.1, 0.85, 0.9),
    "magenta": (0.9, 0.15, 0.8),
    "orange": (1.0, 0.5, 0.0),
    "purple": (0.45, 0.15, 0.65),
    "white": (0.97, 0.97, 0.97),
}


def rgba(name: str, alpha: float = 1.0) -> str:
    r, g, b = COLORS[name]
    return f"{r} {g} {b} {alpha}"


def _camera_axes(pos: np.ndarray, target: np.ndarray) -> str:
    forward = target - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.5f}" for v in (*right, *up))


def scene_xml(objects_xml: str) -> str:
    """The full model: fixed scene + gripper + the task's ``<body>`` elements."""
    axes = _camera_axes(CAMERA_POS, CAMERA_TARGET)
    cam = " ".join(f"{v:.4f}" for v in CAMERA_POS)
    return f"""
<mujoco model="mvla_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6" numquads="1"/>
    <global offwidth="{MAX_IMAGE_SIZE}" offheight="{MAX_IMAGE_SIZE}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
  </visual>
  <worldbody>
    <light directional="true" pos="0 0 2" dir="0 0 -1" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="table" type="plane" size="1.5 1.5 0.05" rgba="0.6 0.49 0.37 1" friction="1 0.005 0.0001"/>
    <camera name="front" pos="{cam}" xyaxes="{axes}" fovy="50"/>
    {GRIPPER_XML}
    {objects_xml}
  </worldbody>
  {ACTUATOR_XML}
</mujoco>
"""


@functools.cache
def _compiled(xml: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(xml)


def build_model(objects_xml: str) -> mujoco.MjModel:
    """Compile (once per distinct task XML per process) the scene model."""
    return _compiled(scene_xml(objects_xml))


def check_image_size(image_size: int) -> int:
    if not isinstance(image_size, (int, np.integer)) or isinstance(image_size, bool):
        raise TypeError(f"image_size must be an int, got {type(image_size).__name__}")
    if not MIN_IMAGE_SIZE <= image_size <= MAX_IMAGE_SIZE:
        raise ValueError(
            f"image_size={image_size} cannot be rendered: the cameras give square images "
            f"from {MIN_IMAGE_SIZE} to {MAX_IMAGE_SIZE} pixels"
        )
    return int(image_size)


def make_renderer(model: mujoco.MjModel, image_size: int) -> mujoco.Renderer:
    """An offscreen renderer, or an error that says how to get headless rendering."""
    try:
        return mujoco.Renderer(model, image_size, image_size)
    except mujoco.FatalError as e:
        raise RuntimeError(
            "MuJoCo cannot render offscreen: mujoco was probably imported before MUJOCO_GL was "
            f"set (it is now {os.environ.get('MUJOCO_GL')!r}; `import torchrl.envs` imports "
            "mujoco). Set MUJOCO_GL=egl in the environment, or import `envs` (or `mvla_rl`) "
            "before torchrl."
        ) from e
