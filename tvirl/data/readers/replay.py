"""Context (robot and object state) recovered from recorded MuJoCo states.

Object state needs no simulator: each free joint's qpos is that object's position and
quaternion. Robot state (the pose of each gripper's base body, i.e. the end effector) needs
forward kinematics, which only depends on the body tree, not on meshes. Recorded models
name mesh files by absolute paths on the recording machine (and robosuite moved its assets
between versions), so we compile a *kinematic copy* of the model: assets, geoms and anything
that refers to them are dropped, and tiny masses are allowed. MuJoCo's ``mj_kinematics`` on
that copy then gives the same body poses as the original scene.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np

_DROP_SECTIONS = ("asset", "contact", "sensor", "actuator", "tendon", "equality", "keyframe", "visual")
_DROP_ATTRS = ("material", "mesh", "hfield", "texture", "meshdir", "texturedir", "assetdir", "file")


def kinematic_model(xml: str) -> mujoco.MjModel:
    """Compile the body tree of ``xml`` without its assets; raises ValueError if MuJoCo refuses."""
    root = ET.fromstring(xml)
    for name in _DROP_SECTIONS:
        for section in root.findall(name):
            root.remove(section)
    for parent in root.iter():
        for child in list(parent):
            if child.tag == "geom":
                parent.remove(child)
        for attr in _DROP_ATTRS:
            parent.attrib.pop(attr, None)
    compiler = root.find("compiler")
    if compiler is None:
        compiler = ET.SubElement(root, "compiler")
    compiler.set("boundmass", "1e-6")
    compiler.set("boundinertia", "1e-9")
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


def body_poses(model: mujoco.MjModel, qpos: np.ndarray, bodies: list[str]) -> np.ndarray:
    """[T, 7 * len(bodies)]: world position and quaternion (w, x, y, z) of each body per state."""
    ids = []
    for name in bodies:
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if bid < 0:
            raise ValueError(f"body '{name}' is not in the compiled model")
        ids.append(bid)
    data = mujoco.MjData(model)
    out = np.empty((qpos.shape[0], 7 * len(ids)))
    for t in range(qpos.shape[0]):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        out[t] = np.concatenate([np.r_[data.xpos[i], data.xquat[i]] for i in ids])
    return out
