"""Motion capture: ASF/AMC parsing and forward kinematics (hand-built and CMU), BVH, errors."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from tvirl.data.contract import DataValidationError
from tvirl.data.readers.asf_amc import amc_positions, parse_amc, parse_asf
from tvirl.data.readers.mocap import CMU_BODY_JOINTS
from tvirl.data.sources import read_source

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CMU = DATA / "cmu_subject01"

# `length 0.0254`: file lengths are inches x 0.0254, i.e. metres, so expected values are plain.
TWO_BONE_ASF = """# two bones: upper along +x (rotates about z), lower along +z with its frame turned 90 deg about z
:version 1.10
:name test
:units
  mass 1.0
  length 0.0254
  angle deg
:documentation
  hand-built
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name upper
     direction 1 0 0
     length 2
     axis 0 0 0  XYZ
    dof rz
    limits (-180.0 180.0)
  end
  begin
     id 2
     name lower
     direction 0 0 1
     length 1
     axis 0 0 90  XYZ
    dof rx
    limits (-180.0 180.0)
  end
:hierarchy
  begin
    root upper
    upper lower
  end
"""
# frame: root (tx ty tz rx ry rz), upper rz, lower rx -> expected end points relative to the root
FRAMES = [
    ((0, 0, 0, 0, 0, 0), 0, 0, [(2, 0, 0), (2, 0, 1)]),
    ((5, 6, 7, 0, 0, 0), 90, 90, [(0, 2, 0), (0, 3, 0)]),
    ((0, 0, 0, 0, 0, 0), 0, 90, [(2, 0, 0), (3, 0, 0)]),
    ((1, 1, 1, 0, 0, 90), 0, 0, [(0, 2, 0), (0, 2, 1)]),
]


def _amc(frames=FRAMES) -> str:
    lines = [":FULLY-SPECIFIED", ":DEGREES"]
    for i, (root, up, low, _) in enumerate(frames, start=1):
        lines += [str(i), "root " + " ".join(map(str, root)), f"upper {up}", f"lower {low}"]
    return "\n".join(lines) + "\n"


def _write(tmp_path: Path, asf: str = TWO_BONE_ASF, amc: str | None = None) -> Path:
    (tmp_path / "07.asf").write_text(asf)
    (tmp_path / "07_01.amc").write_text(_amc() if amc is None else amc)
    return tmp_path


def test_two_bone_forward_kinematics(tmp_path):
    _write(tmp_path)
    out = read_source("mocap", path=str(tmp_path / "07_01.amc"), all_joints=True)
    expected = np.array([np.ravel(f[3]) for f in FRAMES], dtype=float)
    np.testing.assert_allclose(out.trajectories[0].observation, expected, atol=1e-6)
    assert out.info["observation_names"] == ["upper.x", "upper.y", "upper.z", "lower.x", "lower.y", "lower.z"]
    assert out.info["frame_rate_hz"] == 120.0
    sk = parse_asf(tmp_path / "07.asf")
    assert sk.bone("upper").limits == [(-180.0, 180.0)] and sk.bone("lower").axis_order == "xyz"
    _, values, unit = parse_amc(tmp_path / "07_01.amc", sk)
    pos, root, _ = amc_positions(sk, values, unit)
    np.testing.assert_allclose(root[1], [5, 6, 7], atol=1e-12)  # metres: 5 units x 0.0254 / 0.0254
    # frame 4's root yaw turns the whole skeleton: expressed in the root frame it is the rest pose
    local = read_source("mocap", path=str(tmp_path), all_joints=True, remove_root_rotation=True)
    np.testing.assert_allclose(local.trajectories[0].observation[3], [2, 0, 0, 2, 0, 1], atol=1e-6)


def _cmu_lengths(text: str) -> dict[str, float]:
    blocks = re.findall(r"begin(.*?)end", text.split(":bonedata")[1].split(":hierarchy")[0], re.S)
    return {
        re.search(r"name\s+(\S+)", b).group(1): float(re.search(r"length\s+(\S+)", b).group(1))
        for b in blocks
    }


@pytest.mark.skipif(not CMU.is_dir(), reason="shared CMU data absent")
def test_cmu_bone_lengths_in_metres():
    text = (CMU / "01.asf").read_text()
    lengths = _cmu_lengths(text)
    assert len(lengths) == 30 and "length 0.45" in text
    sk = parse_asf(CMU / "01.asf")
    _, values, unit = parse_amc(CMU / "01_09_trimmed.amc", sk)
    pos, root, _ = amc_positions(sk, values, unit)
    names = [b.name for b in sk.bones]
    for j, (bone, parent) in enumerate(zip(sk.bones, sk.parents)):
        start = root if parent < 0 else pos[:, parent]
        measured = np.linalg.norm(pos[:, j] - start, axis=1)
        np.testing.assert_allclose(measured, lengths[bone.name] / 0.45 * 0.0254, rtol=1e-6, err_msg=bone.name)
    out = read_source("mocap", path=str(CMU))
    obs = out.trajectories[0].observation
    assert obs.shape == (200, 66) and out.info["frame_rate_hz"] == 120.0
    assert out.info["observation_names"][::3] == [f"{n}.x" for n in CMU_BODY_JOINTS]
    # upright subject, y up: feet about 0.9 m below the root, head above it
    assert obs[0, 3 * CMU_BODY_JOINTS.index("lfoot") + 1] < -0.8
    assert obs[0, 3 * CMU_BODY_JOINTS.index("head") + 1] > 0.5
    assert names.index("lfoot") >= 0
    clips = read_source("mocap", path=str(CMU), clip_frames=60).trajectories
    assert [c.num_states for c in clips] == [60, 60, 80]
    np.testing.assert_array_equal(np.concatenate([c.observation for c in clips]), obs)
    assert clips[2].source.endswith("01_09_trimmed.amc [frames 120-199]")


BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
  JOINT Leg
  {
    OFFSET 3 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -8 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.04
0 0 0 0 0 0 0 0 0 0 0 0
10 20 30 90 0 0 0 90 0 0 0 90
0 0 0 0 0 0 90 90 0 0 0 0
"""


def test_bvh_known_answer(tmp_path):
    (tmp_path / "walk.bvh").write_text(BVH)
    out = read_source("mocap", path=str(tmp_path / "walk.bvh"), all_joints=True)
    assert out.info["observation_names"][::3] == ["Chest.x", "Chest_end.x", "Leg.x", "Leg_end.x"]
    assert out.info["frame_rate_hz"] == pytest.approx(25.0)
    cm = np.array(
        [
            [(0, 10, 0), (0, 15, 0), (3, 0, 0), (3, -8, 0)],
            # root yaw 90 (Rz), chest Rx 90, leg Ry 90
            [(-10, 0, 0), (-10, 0, 5), (0, 3, 0), (8, 3, 0)],
            # chest Z 90 then X 90 in channel order: Rz @ Rx maps (0,5,0) to (0,0,5)
            [(0, 10, 0), (0, 10, 5), (3, 0, 0), (3, -8, 0)],
        ],
        dtype=float,
    )
    np.testing.assert_allclose(out.trajectories[0].observation, cm.reshape(3, -1) * 0.01, atol=1e-9)
    default = read_source("mocap", path=str(tmp_path))
    assert default.info["observation_names"][::3] == ["Chest.x", "Leg.x"]


def test_bvh_bad_frames(tmp_path):
    (tmp_path / "a.bvh").write_text(BVH.replace("0 0 0 0 0 0 90 90 0 0 0 0", "0 0 0 0 0 0 90 90 0 0 0"))
    with pytest.raises(DataValidationError, match=r"a.bvh: line 30 \(frame 2\): 11 values; expected 12"):
        read_source("mocap", path=str(tmp_path / "a.bvh"))
    (tmp_path / "b.bvh").write_text(BVH.replace("Frames: 3", "Frames: 4"))
    with pytest.raises(DataValidationError, match=r"b.bvh: 'Frames: 4' but 3 frame lines"):
        read_source("mocap", path=str(tmp_path / "b.bvh"))


@pytest.mark.parametrize(
    "amc_edit, message",
    [
        (lambda s: s.replace("upper 90\n", "", 1), r"07_01.amc: frame 2: missing bone\(s\) \['upper'\]"),
        (
            lambda s: s.replace("lower 90\n", "lower 90 4\n", 1),
            r"frame 2 \(line 10\): bone 'lower' has 2 values; expected 1",
        ),
        (lambda s: s.replace("upper 0\n", "elbow 0\n", 1), r"frame 1 \(line 5\): bone 'elbow' has no dofs"),
        (
            lambda s: s.replace("lower 0\n", "lower zero\n", 1),
            r"frame 1 \(line 6\): field 'lower' has non-numeric",
        ),
        (
            lambda s: s.replace("lower 0\n", "lower nan\n", 1),
            r"07_01.amc: field 'observation' has a non-finite value",
        ),
    ],
)
def test_amc_bad_frames(tmp_path, amc_edit, message):
    _write(tmp_path, amc=amc_edit(_amc()))
    with pytest.raises(DataValidationError, match=message):
        read_source("mocap", path=str(tmp_path), all_joints=True)


def test_asf_errors_and_skip(tmp_path):
    bad = TWO_BONE_ASF.replace("upper lower", "uper lower")
    _write(tmp_path, asf=bad)
    with pytest.raises(
        DataValidationError, match=r"07.asf: line 37: hierarchy parent 'uper' is not a defined bone"
    ):
        read_source("mocap", path=str(tmp_path), all_joints=True)
    _write(
        tmp_path,
        asf=TWO_BONE_ASF.replace(
            "    limits (-180.0 180.0)\n  end\n  begin\n     id 2", "  end\n  begin\n     id 2"
        ),
    )
    with pytest.raises(DataValidationError, match=r"bone 'upper': 0 limits for 1 dofs"):
        read_source("mocap", path=str(tmp_path), all_joints=True)
    _write(tmp_path)
    (tmp_path / "07_02.amc").write_text(_amc().replace("upper 90\n", "", 1))
    with pytest.warns(UserWarning, match="skipping bad demonstration"):
        out = read_source("mocap", path=str(tmp_path), all_joints=True, strict=False)
    assert len(out.trajectories) == 1 and "07_02.amc" in out.skipped[0]
    with pytest.raises(DataValidationError, match=r"joint\(s\) \['lhipjoint'"):
        read_source("mocap", path=str(tmp_path / "07_01.amc"))
