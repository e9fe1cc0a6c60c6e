"""Acclaim ASF (skeleton) and AMC (motion) files, as used by the CMU motion capture database.

ASF sections: ``:units`` (``mass``, ``length`` = the file's length scale, ``angle`` deg/rad),
``:root`` (``order`` of the root's AMC channels, ``axis`` = its rotation order, ``position``,
``orientation``), ``:bonedata`` (``begin``/``end`` blocks with ``id``, ``name``, ``direction``
= unit vector in the world frame of the rest pose, ``length``, ``axis`` x y z + order = the
bone's local frame, ``dof`` among rx ry rz tx ty tz l, one ``limits`` pair per dof) and
``:hierarchy`` (lines ``parent child ...``). AMC: header keywords (``:FULLY-SPECIFIED``,
``:DEGREES``/``:RADIANS``), then per frame its number and one line ``bone v1 .. vn`` per bone
that has dofs, values in dof order (the root's in ``:root order``).

Forward kinematics (Acclaim convention): with C the bone's axis rotation and M its motion
rotation (dof angles applied in dof order about fixed axes), a bone's world rotation is
``R_parent @ C @ M @ C^T`` and its end point is ``p_parent + R @ (length * direction)``.
Lengths: CMU's ``length 0.45`` means file lengths are inches times 0.45, so metres =
value / 0.45 * 0.0254 (``metres_per_unit``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tvirl.data.contract import DataValidationError
from tvirl.data.readers.kinematics import euler_matrix, forward_kinematics

INCH = 0.0254
_DOFS = ("rx", "ry", "rz", "tx", "ty", "tz", "l")


@dataclass
class Bone:
    name: str
    direction: np.ndarray
    length: float
    axis: np.ndarray
    axis_order: str
    dof: tuple[str, ...] = ()
    limits: list[tuple[float, float]] = field(default_factory=list)


@dataclass
class Skeleton:
    """A parsed ASF file; ``bones`` are in parent-before-child order with ``parents`` indices."""

    source: str
    length_scale: float
    angle_unit: str
    root_order: tuple[str, ...]
    root_axis: str
    root_position: np.ndarray
    root_orientation: np.ndarray
    bones: list[Bone]
    parents: list[int]  # index into bones, -1 for a child of the root

    @property
    def metres_per_unit(self) -> float:
        return INCH / self.length_scale

    def bone(self, name: str) -> Bone:
        return next(b for b in self.bones if b.name == name)


def _floats(tokens: list[str], n: int | None, where: str, what: str) -> list[float]:
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        raise DataValidationError(f"{where}: field '{what}' has non-numeric values {tokens}") from None
    if n is not None and len(values) != n:
        raise DataValidationError(f"{where}: field '{what}' has {len(values)} values; expected {n}")
    return values


def _sections(path: Path) -> dict[str, list[tuple[int, list[str]]]]:
    sections: dict[str, list[tuple[int, list[str]]]] = {}
    current = None
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if tokens[0].startswith(":"):
            current = tokens[0][1:].lower()
            sections[current] = [(lineno, tokens[1:])] if len(tokens) > 1 else []
        elif current is not None:
            sections[current].append((lineno, tokens))
    return sections


def _parse_bone(lines: list[tuple[int, list[str]]], file: Path) -> Bone:
    fields: dict[str, tuple[int, list[str]]] = {}
    limits: list[tuple[int, list[str]]] = []
    in_limits = False
    for lineno, tokens in lines:
        key = tokens[0].lower()
        if key == "limits" or (in_limits and key.startswith("(")):
            in_limits = True
            limits.append((lineno, tokens[1:] if key == "limits" else tokens))
        else:
            in_limits = False
            fields[key] = (lineno, tokens[1:])
    first = lines[0][0] if lines else 0
    if "name" not in fields:
        raise DataValidationError(f"{file}: line {first}: bone block without 'name'")
    name = fields["name"][1][0]
    where = f"{file}: bone '{name}'"
    for key in ("direction", "length", "axis"):
        if key not in fields:
            raise DataValidationError(f"{where}: missing field '{key}'")
    lineno, ax = fields["axis"]
    if len(ax) != 4:
        raise DataValidationError(f"{where} (line {lineno}): field 'axis' is {ax}; expected 'x y z ORDER'")
    dof = tuple(t.lower() for t in fields.get("dof", (0, []))[1])
    bad = [d for d in dof if d not in _DOFS]
    if bad:
        raise DataValidationError(f"{where}: dof {bad} unknown; expected among {_DOFS}")
    pairs = []
    for lineno, tokens in limits:
        text = " ".join(tokens).replace("(", " ").replace(")", " ").split()
        pairs.append(tuple(_floats(text, 2, f"{where} (line {lineno})", "limits")))
    if dof and len(pairs) != len(dof):
        raise DataValidationError(
            f"{where}: {len(pairs)} limits for {len(dof)} dofs {dof}; expected one each"
        )
    direction = np.array(_floats(fields["direction"][1], 3, where, "direction"))
    return Bone(
        name=name,
        direction=direction,
        length=_floats(fields["length"][1], 1, where, "length")[0],
        axis=np.array(_floats(ax[:3], 3, where, "axis")),
        axis_order=ax[3].lower(),
        dof=dof,
        limits=pairs,
    )


def parse_asf(path: str | Path) -> Skeleton:
    """Parse an ASF skeleton; an undefined parent/child or a malformed field names its line."""
    file = Path(path)
    if not file.is_file():
        raise DataValidationError(f"{file}: no such ASF file")
    sec = _sections(file)
    for name in ("root", "bonedata", "hierarchy"):
        if name not in sec:
            raise DataValidationError(f"{file}: missing section ':{name}'")
    units = {t[0].lower(): t[1] for _, t in sec.get("units", []) if len(t) >= 2}
    length_scale = float(units.get("length", 1.0))
    angle_unit = units.get("angle", "deg").lower()
    if angle_unit not in ("deg", "rad"):
        raise DataValidationError(f"{file}: ':units angle' is '{angle_unit}'; expected deg or rad")
    root = {t[0].lower(): t[1:] for _, t in sec["root"]}
    order = tuple(t.lower() for t in root.get("order", ["tx", "ty", "tz", "rx", "ry", "rz"]))
    bones: dict[str, Bone] = {}
    block: list[tuple[int, list[str]]] | None = None
    for lineno, tokens in sec["bonedata"]:
        if tokens[0].lower() == "begin":
            block = []
        elif tokens[0].lower() == "end":
            if block is None:
                raise DataValidationError(f"{file}: line {lineno}: 'end' without 'begin' in :bonedata")
            bone = _parse_bone(block, file)
            bones[bone.name] = bone
            block = None
        elif block is not None:
            block.append((lineno, tokens))
    children: dict[str, list[str]] = {}
    for lineno, tokens in sec["hierarchy"]:
        if tokens[0].lower() in ("begin", "end"):
            continue
        parent, kids = tokens[0], tokens[1:]
        if parent != "root" and parent not in bones:
            raise DataValidationError(
                f"{file}: line {lineno}: hierarchy parent '{parent}' is not a defined bone"
            )
        for kid in kids:
            if kid not in bones:
                raise DataValidationError(
                    f"{file}: line {lineno}: hierarchy child '{kid}' is not a defined bone"
                )
        children.setdefault(parent, []).extend(kids)
    ordered: list[str] = []
    parents: list[int] = []
    stack = [(k, -1) for k in reversed(children.get("root", []))]
    while stack:
        name, parent = stack.pop()
        if name in ordered:
            raise DataValidationError(f"{file}: bone '{name}' appears twice in the hierarchy")
        ordered.append(name)
        parents.append(parent)
        stack += [(k, len(ordered) - 1) for k in reversed(children.get(name, []))]
    orphans = [b for b in bones if b not in ordered]
    if orphans:
        raise DataValidationError(f"{file}: bones {orphans} are not connected to the root in :hierarchy")
    rw = f"{file}: :root"
    return Skeleton(
        source=str(file),
        length_scale=length_scale,
        angle_unit=angle_unit,
        root_order=order,
        root_axis=root.get("axis", ["XYZ"])[0].lower(),
        root_position=np.array(_floats(root.get("position", ["0", "0", "0"]), 3, rw, "position")),
        root_orientation=np.array(_floats(root.get("orientation", ["0", "0", "0"]), 3, rw, "orientation")),
        bones=[bones[n] for n in ordered],
        parents=parents,
    )


def parse_amc(path: str | Path, skeleton: Skeleton) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
    """Frame numbers [F], per-bone values {name: [F, n_dof]} (root included) and the angle unit.

    Every frame must list every bone that has dofs, with one value per dof.
    """
    file = Path(path)
    if not file.is_file():
        raise DataValidationError(f"{file}: no such AMC file")
    expected = {"root": len(skeleton.root_order)} | {b.name: len(b.dof) for b in skeleton.bones if b.dof}
    unit = skeleton.angle_unit
    numbers: list[int] = []
    frames: list[dict[str, list[float]]] = []
    for lineno, raw in enumerate(file.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith(":"):
            key = line.upper()
            if key == ":DEGREES":
                unit = "deg"
            elif key == ":RADIANS":
                unit = "rad"
            continue
        tokens = line.split()
        if len(tokens) == 1 and tokens[0].isdigit():
            numbers.append(int(tokens[0]))
            frames.append({})
            continue
        if not frames:
            raise DataValidationError(f"{file}: line {lineno}: bone values before the first frame number")
        where = f"{file}: frame {numbers[-1]} (line {lineno})"
        name = tokens[0]
        if name not in expected:
            raise DataValidationError(f"{where}: bone '{name}' has no dofs in the skeleton {skeleton.source}")
        if len(tokens) - 1 != expected[name]:
            raise DataValidationError(
                f"{where}: bone '{name}' has {len(tokens) - 1} values; expected {expected[name]}"
            )
        frames[-1][name] = _floats(tokens[1:], None, where, name)
    if not frames:
        raise DataValidationError(f"{file}: no frames")
    for number, frame in zip(numbers, frames):
        missing = [n for n in expected if n not in frame]
        if missing:
            raise DataValidationError(f"{file}: frame {number}: missing bone(s) {missing}")
    values = {n: np.array([fr[n] for fr in frames]).reshape(len(frames), -1) for n in expected}
    return np.array(numbers), values, unit


def amc_positions(
    skeleton: Skeleton, values: dict[str, np.ndarray], unit: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World positions (metres) [F, J, 3] of every bone's end point, the root's [F, 3] and its rotation."""
    to_rad = np.pi / 180.0 if unit == "deg" else 1.0
    axis_rad = np.pi / 180.0 if skeleton.angle_unit == "deg" else 1.0
    scale = skeleton.metres_per_unit
    frames = len(values["root"])
    root = values["root"]
    ch = {c: root[:, i] for i, c in enumerate(skeleton.root_order)}
    trans = np.stack([ch.get(t, np.zeros(frames)) for t in ("tx", "ty", "tz")], axis=1)
    rot = np.stack([ch.get("r" + a, np.zeros(frames)) for a in skeleton.root_axis], axis=1) * to_rad
    c_root = euler_matrix(skeleton.root_axis, skeleton.root_orientation * axis_rad)
    root_rot = c_root @ euler_matrix(skeleton.root_axis, rot) @ c_root.T
    n = len(skeleton.bones)
    local = np.empty((frames, n + 1, 3, 3))
    offsets = np.zeros((frames, n + 1, 3))
    local[:, 0] = root_rot
    for j, bone in enumerate(skeleton.bones, start=1):
        c = euler_matrix(bone.axis_order, bone.axis * axis_rad)
        v = values.get(bone.name, np.zeros((frames, 0)))
        rdofs = [i for i, d in enumerate(bone.dof) if d.startswith("r")]
        m = euler_matrix("".join(bone.dof[i][1] for i in rdofs), v[:, rdofs] * to_rad)
        local[:, j] = c @ m @ c.T
        length = bone.length + sum(v[:, i] for i, d in enumerate(bone.dof) if d == "l")
        offsets[:, j] = np.asarray(length)[..., None] * bone.direction
        t = [(i, "xyz".index(d[1])) for i, d in enumerate(bone.dof) if d.startswith("t")]
        if t:
            local_t = np.zeros((frames, 3))
            for i, k in t:
                local_t[:, k] = v[:, i]
            offsets[:, j] += local_t @ c.T
    parents = [-1] + [p + 1 for p in skeleton.parents]
    pos, _ = forward_kinematics(
        parents, local, offsets * scale, (trans + skeleton.root_position) * scale, offset_after_rotation=True
    )
    return pos[:, 1:], pos[:, 0], root_rot
