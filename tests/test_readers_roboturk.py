"""The roboturk reader: robosuite v0.1 (models/ file) and >= 1.4 (XML string) demo files."""

from __future__ import annotations

from pathlib import Path

import h5py
import mujoco
import numpy as np
import pytest

from tvirl.data.contract import DataValidationError
from tvirl.data.readers.mjcf import parse_mjcf
from tvirl.data.readers.tasks import TASK_IDS
from tvirl.data.sources import read_source

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SAWYER_V01 = DATA / "robosuite_v0.1_SawyerLift"

# A robosuite >= 1.4 style scene: prefixed names, a head joint on a side branch between the
# first and second arm joints (like the Sawyer), finger joints typed by a default class,
# a free-joint cube and a ball-jointed pendulum (4 qpos / 3 qvel).
LINK = '<geom type="capsule" size="0.03 0.05" mass="0.5"/>'


def _chain(i: int) -> str:
    if i == 7:
        return (
            '<body name="gripper0_right_right_gripper" pos="0 0 0.1">'
            + LINK
            + '<body name="gripper0_right_r_gripper_l_finger" pos="0 0.01 0.02">'
            '<joint name="gripper0_right_r_gripper_l_finger_joint" class="finger" range="-0.0115 0.020833"/>'
            + LINK
            + "</body>"
            '<body name="gripper0_right_r_gripper_r_finger" pos="0 -0.01 0.02">'
            '<joint name="gripper0_right_r_gripper_r_finger_joint" class="finger" range="-0.020833 0.0115"/>'
            + LINK
            + "</body></body>"
        )
    head = (
        '<body name="robot0_head" pos="0 0 0.3"><joint name="robot0_head_pan" axis="0 0 1" '
        'range="-5 1"/>' + LINK + "</body>"
        if i == 0
        else ""
    )
    return (
        f'<body name="robot0_right_l{i}" pos="0 0 0.1"><joint name="robot0_right_j{i}" axis="0 0 1" '
        f'range="-3 3"/>{LINK}{head}{_chain(i + 1)}</body>'
    )


SCENE_XML = (
    '<mujoco model="base"><compiler angle="radian"/>'
    '<default><default class="finger"><joint type="slide" axis="0 1 0" limited="true"/></default></default>'
    '<worldbody><body name="robot0_base" pos="0 0 0.9">' + LINK + _chain(0) + "</body>"
    '<body name="cube_main" pos="0.5 0 0.8"><freejoint name="cube_joint0"/>'
    '<geom type="box" size="0.02 0.02 0.02" mass="0.1"/></body>'
    '<body name="pendulum" pos="0 1 1"><joint name="pend_ball" type="ball"/>'
    '<geom type="sphere" size="0.05" mass="0.1" pos="0 0 -0.2"/></body>'
    "</worldbody></mujoco>"
)
ARM = [f"robot0_right_j{i}" for i in range(7)]


def _states(model: mujoco.MjModel, n: int, rng: np.random.Generator) -> np.ndarray:
    qpos = rng.uniform(-0.5, 0.5, (n, model.nq))
    qpos[:, 8] = rng.uniform(-0.0115, 0.020833, n)  # l finger (after 7 arm joints + head)
    qpos[:, 9] = rng.uniform(-0.020833, 0.0115, n)
    time = np.arange(n)[:, None] * 0.05
    return np.concatenate([time, qpos, rng.normal(size=(n, model.nv))], axis=1)


def write_v14(
    path: Path, env: str = "Lift", demos=(1, 2, 10), n: int = 6, overrides: dict | None = None
) -> Path:
    """A robosuite >= 1.4 demo.hdf5: model_file holds the XML itself, states + actions."""
    model = mujoco.MjModel.from_xml_string(SCENE_XML)
    rng = np.random.default_rng(0)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs.update(date="1-2-2025", time="3:4:5", repository_version="1.5.2", env=env, env_info="{}")
        for k in demos:
            g = data.create_group(f"demo_{k}")
            g.attrs["model_file"] = SCENE_XML
            g.create_dataset("states", data=(overrides or {}).get(k, _states(model, n + k, rng)))
            g.create_dataset("actions", data=rng.normal(size=(len(g["states"]), 7)))
    return path


def test_mjcf_addresses_match_mujoco():
    layout = parse_mjcf(SCENE_XML, "scene")
    model = mujoco.MjModel.from_xml_string(SCENE_XML)
    assert (layout.nq, layout.nv) == (model.nq, model.nv)
    for j in layout.joints:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j.name)
        assert j.qpos_adr == model.jnt_qposadr[jid], j.name
        assert j.qvel_adr == model.jnt_dofadr[jid], j.name
    assert layout.joint("gripper0_right_r_gripper_l_finger_joint").type == "slide"  # from the default class
    assert layout.joint("pend_ball").qpos_size == 4


def test_xml_string_variant(tmp_path):
    file = write_v14(tmp_path / "demo.hdf5")
    out = read_source("roboturk", path=str(file))
    assert out.info["observation_names"][:7] == ARM
    assert [t.source.rsplit("/", 1)[1] for t in out.trajectories] == ["demo_1", "demo_2", "demo_10"]
    model = mujoco.MjModel.from_xml_string(SCENE_XML)
    with h5py.File(file) as f:
        states = f["data/demo_10/states"][()]
    traj = out.trajectories[2]
    cols = [1 + model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in ARM]
    np.testing.assert_allclose(traj.observation[:, :7], states[:, cols], rtol=1e-6)
    width = states[:, 10] - states[:, 9]
    lo, hi = -0.020833 - 0.020833, 0.0115 + 0.0115
    np.testing.assert_allclose(traj.observation[:, 7], 2 * (width - lo) / (hi - lo) - 1, atol=1e-6)
    assert traj.action is None and traj.task == TASK_IDS["Lift"]
    assert out.info["frame_rate_hz"] == pytest.approx(20.0)
    # The scene compiles, so the gripper pose comes from MuJoCo kinematics of the recorded qpos.
    data = mujoco.MjData(model)
    data.qpos[:] = states[3, 1 : 1 + model.nq]
    mujoco.mj_kinematics(model, data)
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "gripper0_right_right_gripper")
    np.testing.assert_allclose(traj.context[3, :3], data.xpos[bid], atol=1e-5)
    np.testing.assert_allclose(traj.context[3, 7:14], states[3, 11:18], atol=1e-6)  # cube pose
    assert "robot state: pose of" in out.info["context"]


@pytest.mark.skipif(not SAWYER_V01.is_dir(), reason="shared robosuite v0.1 data absent")
def test_real_sawyer_v01_file():
    out = read_source("roboturk", path=str(SAWYER_V01))
    assert len(out.trajectories) == 2 and out.skipped == []
    assert out.info["observation_names"][:7] == [f"right_j{i}" for i in range(7)]
    assert out.info["files"][0]["env"] == "SawyerLift" and out.info["files"][0]["version"] == "0.1.0"
    with h5py.File(SAWYER_V01 / "demo.hdf5") as f:
        states = f["data/demo_1/states"][()]
        jv, ga = f["data/demo_1/joint_velocities"][()], f["data/demo_1/gripper_actuations"][()]
        times = [f[f"data/demo_{k}/states"][()][:, 0] for k in (1, 2)]
    rate = sum(len(t) - 1 for t in times) / sum(t[-1] - t[0] for t in times)  # about 91 Hz
    # qpos = [right_j0, head_pan, right_j1..j6, l_finger, r_finger, cube(7)] (shared data README)
    traj = out.trajectories[0]
    np.testing.assert_allclose(traj.observation[:, :7], states[:, [1, 3, 4, 5, 6, 7, 8]], rtol=1e-6)
    lo, hi = -0.020833 - 0.020833, 0.0115 + 0.0115  # finger ranges of models/model_1.xml
    expected = 2 * (states[:, 10] - states[:, 9] - lo) / (hi - lo) - 1
    np.testing.assert_allclose(traj.observation[:, 7], expected, atol=1e-6)
    np.testing.assert_allclose(traj.action, np.concatenate([jv, ga], 1)[:-1], rtol=1e-6)
    assert traj.task == TASK_IDS["Lift"] and out.info["frame_rate_hz"] == pytest.approx(rate, rel=1e-5)
    np.testing.assert_allclose(traj.context[:, 7:], states[:, 11:18], atol=1e-6)  # cube pose


def test_multi_task_folder(tmp_path):
    write_v14(tmp_path / "bins-Can" / "demo.hdf5", env="SawyerPickPlaceCan", demos=(1,))
    write_v14(tmp_path / "pegs-Round" / "demo.hdf5", env="SawyerNutAssemblyRound", demos=(1, 2))
    out = read_source("roboturk", path=str(tmp_path))
    assert [t.task for t in out.trajectories] == [TASK_IDS["PickPlaceCan"]] + [
        TASK_IDS["NutAssemblyRound"]
    ] * 2
    assert out.info["tasks"] == sorted({2, 6})


def _corrupt(tmp_path: Path, name: str, states: np.ndarray) -> Path:
    return write_v14(tmp_path / name / "demo.hdf5", demos=(1, 2), overrides={2: states})


def test_bad_inputs(tmp_path):
    good = write_v14(tmp_path / "ok" / "demo.hdf5")
    truncated = tmp_path / "trunc.hdf5"
    truncated.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(DataValidationError, match="trunc.hdf5: cannot open as hdf5"):
        read_source("roboturk", path=str(truncated))
    nan = _states(mujoco.MjModel.from_xml_string(SCENE_XML), 8, np.random.default_rng(1))
    nan[4, 2] = np.nan
    with pytest.raises(
        DataValidationError,
        match=r"data/demo_2: dataset 'states' has a non-finite value \(NaN or inf\) at index \(4, 2\)",
    ):
        read_source("roboturk", path=str(_corrupt(tmp_path, "nan", nan)))
    narrow = _corrupt(tmp_path, "narrow", np.nan_to_num(nan)[:, :-1])
    with pytest.raises(
        DataValidationError, match=r"demo_2: dataset 'states' has 40 columns; expected 1 \+ nq \+ nv = 41"
    ):
        read_source("roboturk", path=str(narrow))
    with pytest.warns(UserWarning, match="skipping bad demonstration"):
        out = read_source("roboturk", path=str(narrow), strict=False)
    assert len(out.trajectories) == 1 and len(out.skipped) == 1 and "demo_2" in out.skipped[0]
    with h5py.File(good, "a") as f:
        del f["data/demo_2/states"]
    with pytest.raises(DataValidationError, match=r"data/demo_2: missing dataset 'states'"):
        read_source("roboturk", path=str(good))
    with pytest.raises(DataValidationError, match=r"x/demo.hdf5: no environment name in the file"):
        read_source("roboturk", path=str(write_v14(tmp_path / "x" / "demo.hdf5", env="")))


def test_unknown_environments_get_stable_ids(tmp_path):
    """Envs outside robosuite's table (a user's own) get ids from len(TASK_IDS) on, in sorted
    name order, kept in the metadata; one name has one id across the files of a folder."""
    write_v14(tmp_path / "a" / "demo.hdf5", env="SawyerJuggle", demos=(1,))
    write_v14(tmp_path / "b" / "demo.hdf5", env="SawyerLift", demos=(1,))
    write_v14(tmp_path / "c" / "demo.hdf5", env="Bake", demos=(1, 2))
    write_v14(tmp_path / "d" / "demo.hdf5", env="SawyerJuggle", demos=(1,))
    out = read_source("roboturk", path=str(tmp_path))
    base = len(TASK_IDS)
    assert out.info["task_ids"] == {"Bake": base, "SawyerJuggle": base + 1, "Lift": TASK_IDS["Lift"]}
    assert [t.task for t in out.trajectories] == [base + 1, TASK_IDS["Lift"], base, base, base + 1]
    again = read_source("roboturk", path=str(tmp_path))  # a rebuild reads the same ids
    assert [t.task for t in again.trajectories] == [t.task for t in out.trajectories]


@pytest.mark.skipif(not SAWYER_V01.is_dir(), reason="shared robosuite v0.1 data absent")
def test_v01_layout_errors(tmp_path):
    """A v0.1 file whose models/ file is missing, and mismatched action lengths."""
    file = tmp_path / "demo.hdf5"
    file.write_bytes((SAWYER_V01 / "demo.hdf5").read_bytes())
    with pytest.raises(DataValidationError, match=r"demo_1: model_file 'model_1.xml' not found"):
        read_source("roboturk", path=str(file))
    (tmp_path / "models").mkdir()
    for m in ("model_1.xml", "model_2.xml"):
        (tmp_path / "models" / m).write_text((SAWYER_V01 / "models" / m).read_text())
    with h5py.File(file, "a") as f:
        jv = f["data/demo_2/joint_velocities"][()]
        del f["data/demo_2/joint_velocities"]
        f["data/demo_2/joint_velocities"] = jv[:-3]
    with pytest.raises(
        DataValidationError, match=r"demo_2: dataset 'joint_velocities' has 834 rows; expected 837"
    ):
        read_source("roboturk", path=str(file))


def _arm(side: str, prefix: str) -> str:
    inner = (
        f'<body name="{side}_gripper_base" pos="0 0 0.1">{LINK}'
        + "".join(
            f'<body name="{prefix}_gripper_{f}_finger" pos="0 0 0.02"><joint name="{prefix}_gripper_{f}_finger_joint" '
            f'type="slide" axis="0 1 0" range="{lo} {hi}"/>{LINK}</body>'
            for f, lo, hi in (("l", -0.01, 0.02), ("r", -0.02, 0.01))
        )
        + "</body>"
    )
    for i in reversed(range(7)):
        inner = f'<body name="{side}_l{i}" pos="0 0 0.1"><joint name="{side}_j{i}" range="-3 3"/>{LINK}{inner}</body>'
    return inner


def test_two_arm_robot_layout():
    """A Baxter-like model: a torso joint shared by both arms, two arms, two grippers."""
    from tvirl.data.readers.robot_layout import robot_layout

    xml = (
        '<mujoco><worldbody><body name="base"><joint name="torso_t0" range="-1 1"/>'
        + LINK
        + _arm("right", "r")
        + _arm("left", "l")
        + "</body></worldbody></mujoco>"
    )
    layout = parse_mjcf(xml, "baxter")
    robot = robot_layout(layout, "baxter")
    names = ["torso_t0"] + [f"right_j{i}" for i in range(7)] + [f"left_j{i}" for i in range(7)]
    assert [j.name for j in robot.arm_joints] == names
    assert [g.body for g in robot.grippers] == ["right_gripper_base", "left_gripper_base"]
    qpos = np.zeros((1, layout.nq))
    qpos[0, layout.joint("r_gripper_r_finger_joint").qpos_adr] = 0.01  # right finger fully out
    qpos[0, layout.joint("r_gripper_l_finger_joint").qpos_adr] = -0.01  # left finger fully in
    state = robot.state(qpos)
    assert state.shape == (1, 17) and state[0, -2] == pytest.approx(1.0)
    assert state[0, -1] == pytest.approx(2 * (0.0 - (-0.04)) / 0.06 - 1)
    chosen = robot_layout(
        layout,
        "baxter",
        arm_joints=["left_j0"],
        gripper_joints=["l_gripper_l_finger_joint", "l_gripper_r_finger_joint"],
    )
    assert chosen.names == ["left_j0", "gripper(l_gripper_r_finger_joint - l_gripper_l_finger_joint)"]
    with pytest.raises(DataValidationError, match="joint 'nope' is not in the model"):
        robot_layout(layout, "baxter", arm_joints=["nope"])


def test_file_recorded_by_installed_robosuite(tmp_path):
    """robosuite's own recorder (DataCollectionWrapper + gather_demonstrations_as_hdf5)."""
    suite = pytest.importorskip("robosuite")
    from robosuite.scripts.collect_human_demonstrations import gather_demonstrations_as_hdf5
    from robosuite.wrappers import DataCollectionWrapper

    env = suite.make(
        "Lift",
        robots="Sawyer",
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        ignore_done=True,
    )
    env = DataCollectionWrapper(env, str(tmp_path / "raw"))
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(12):
        env.step(rng.uniform(-0.3, 0.3, env.action_dim))
    env.successful = True
    env.close()
    gather_demonstrations_as_hdf5(str(tmp_path / "raw"), str(tmp_path), "{}")
    out = read_source("roboturk", path=str(tmp_path / "demo.hdf5"))
    with h5py.File(tmp_path / "demo.hdf5") as f:
        xml, states = f["data/demo_1"].attrs["model_file"], f["data/demo_1/states"][()]
    model = mujoco.MjModel.from_xml_string(xml)  # the recorded model, compiled by MuJoCo itself
    names = [f"robot0_right_j{i}" for i in range(7)]
    assert out.info["observation_names"][:7] == names
    cols = [1 + model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in names]
    np.testing.assert_allclose(out.trajectories[0].observation[:, :7], states[:, cols], rtol=1e-6)
    assert out.info["files"][0]["version"] == suite.__version__ and out.info[
        "frame_rate_hz"
    ] == pytest.approx(20.0)
    assert out.trajectories[0].action is None and out.trajectories[0].task == TASK_IDS["Lift"]
