"""Joint layout of a MuJoCo MJCF model: which qpos/qvel columns belong to which joint.

A robosuite demonstration stores the flattened MjSim state ``[time, qpos, qvel]``. To pick
the robot's arm joints and gripper fingers by name (instead of hard-coded indices, which
differ across robots and robosuite versions) we parse the model XML and replay MuJoCo's own
address assignment: bodies depth first in document order, and within a body its joints in
order; a free joint takes 7 qpos / 6 qvel, a ball joint 4 / 3, a hinge or slide joint 1 / 1.
Joint ``type``/``range`` may come from ``<default>`` classes (``class`` / ``childclass``).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

from tvirl.data.contract import DataValidationError

_SIZES = {"free": (7, 6), "ball": (4, 3), "hinge": (1, 1), "slide": (1, 1)}


@dataclass(frozen=True)
class MjcfJoint:
    """One joint: its name, type, state addresses, range and enclosing bodies (outermost first)."""

    name: str
    type: str
    qpos_adr: int
    qpos_size: int
    qvel_adr: int
    qvel_size: int
    range: tuple[float, float] | None
    bodies: tuple[str, ...]


@dataclass(frozen=True)
class MjcfLayout:
    """All joints of a model in qpos order, with the totals ``nq`` and ``nv``."""

    joints: tuple[MjcfJoint, ...]
    nq: int
    nv: int

    def joint(self, name: str) -> MjcfJoint:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(name)


def _collect_defaults(node: ET.Element | None, parent: dict, out: dict[str, dict]) -> None:
    """Flatten nested ``<default class=...>`` joint attributes (children inherit the parent's)."""
    if node is None:
        return
    attrs = dict(parent)
    joint = node.find("joint")
    if joint is not None:
        attrs.update(joint.attrib)
    out[node.get("class", "main")] = attrs
    for child in node.findall("default"):
        _collect_defaults(child, attrs, out)


def parse_mjcf(xml: str, where: str) -> MjcfLayout:
    """Parse an MJCF XML string into its joint layout; ``where`` names the file for errors."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as err:
        raise DataValidationError(f"{where}: the model XML does not parse: {err}") from err
    if root.tag != "mujoco":
        raise DataValidationError(f"{where}: root element is <{root.tag}>; expected <mujoco>")
    if root.find(".//include") is not None:
        raise DataValidationError(
            f"{where}: the model uses <include>; expected a self-contained MJCF (as robosuite saves it)"
        )
    defaults: dict[str, dict] = {}
    for top in root.findall("default"):
        _collect_defaults(top, {}, defaults)
    worldbody = root.find("worldbody")
    if worldbody is None:
        raise DataValidationError(f"{where}: the model has no <worldbody>")
    joints: list[MjcfJoint] = []
    counts = [0, 0]

    def add_joint(elem: ET.Element, cls: str, bodies: tuple[str, ...]) -> None:
        attrs = dict(defaults.get(elem.get("class", cls), defaults.get("main", {})))
        attrs.update(elem.attrib)
        jtype = "free" if elem.tag == "freejoint" else attrs.get("type", "hinge")
        if jtype not in _SIZES:
            raise DataValidationError(
                f"{where}: joint '{attrs.get('name', '?')}' has type '{jtype}'; expected one of {sorted(_SIZES)}"
            )
        nq, nv = _SIZES[jtype]
        rng = None
        if "range" in attrs and jtype in ("hinge", "slide"):
            lo, hi = (float(v) for v in attrs["range"].split())
            rng = (lo, hi)
        name = attrs.get("name", f"<unnamed joint {len(joints)}>")
        joints.append(MjcfJoint(name, jtype, counts[0], nq, counts[1], nv, rng, bodies))
        counts[0] += nq
        counts[1] += nv

    def walk(elem: ET.Element, cls: str, bodies: tuple[str, ...]) -> None:
        # MuJoCo numbers a body's own joints before any joint of its child bodies.
        for child in elem:
            if child.tag in ("joint", "freejoint"):
                add_joint(child, cls, bodies)
        for child in elem:
            if child.tag == "body":
                name = child.get("name", "<unnamed body>")
                walk(child, child.get("childclass", cls), bodies + (name,))
            elif child.tag == "frame":
                walk(child, child.get("childclass", cls), bodies)

    walk(worldbody, "main", ())
    return MjcfLayout(tuple(joints), counts[0], counts[1])
