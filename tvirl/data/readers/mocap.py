"""The ``mocap`` source: joint positions from CMU ASF/AMC or BVH motion capture files.

The state of a frame is the 3-D position, in metres, of each selected joint relative to the
root (the paper's "local" joint positions); ``remove_root_rotation=True`` also expresses them
in the root's frame (removing the heading). For ASF/AMC the default is the 22 body points
of :data:`CMU_BODY_JOINTS` (66 dims, matching the paper's 66-dim state), ``all_joints=True``
takes all 30 bones; for BVH every joint except the root (End Sites with ``all_joints``).
Each AMC or BVH file is one trajectory, or, with ``clip_frames=N``, consecutive clips of N
frames (the remainder joins the last clip), for long trials or a held-out split of one file.
Without ``clip_frames``, files that yield fewer than ``min_trajectories`` trials (one long take)
are cut automatically, with a warning, into clips of ``total frames // min_trajectories``
frames but never shorter than ``min_clip_frames`` (2 s at 120 Hz by default, 12 states after the
recipes' x20 downsampling); ``info["clip_frames"]`` and ``info["clip_frames_auto"]`` record it.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from tvirl.data.contract import DataValidationError, SourceData, Trajectory
from tvirl.data.readers.asf_amc import Skeleton, amc_positions, parse_amc, parse_asf
from tvirl.data.readers.bvh import parse_bvh
from tvirl.data.readers.common import natural_key, read_items, sorted_names
from tvirl.data.readers.kinematics import euler_matrix
from tvirl.data.sources import register_source

# End points of these CMU bones stand in for the 22 SMPL body joints of the paper's AMASS-CMU
# data (pelvis = root, constant zero in root-relative coordinates, is left out): hips
# (hipjoint), knees (femur), ankles (tibia), feet (foot), spine 1-3 (lowerback, upperback,
# thorax), neck (lowerneck), head base and top (upperneck, head), shoulders (clavicle),
# elbows (humerus), wrists (radius) and hands (hand). SMPL's collars have no separate point
# in the CMU skeleton (they coincide with the thorax end), so the hands take their place.
CMU_BODY_JOINTS = (
    "lhipjoint",
    "lfemur",
    "ltibia",
    "lfoot",
    "rhipjoint",
    "rfemur",
    "rtibia",
    "rfoot",
    "lowerback",
    "upperback",
    "thorax",
    "lowerneck",
    "upperneck",
    "head",
    "lclavicle",
    "lhumerus",
    "lradius",
    "lhand",
    "rclavicle",
    "rhumerus",
    "rradius",
    "rhand",
)
CMU_FRAME_RATE_HZ = 120.0


def _to_state(pos: np.ndarray, root: np.ndarray, root_rot: np.ndarray | None) -> np.ndarray:
    rel = pos - root[:, None, :]
    if root_rot is not None:
        rel = np.einsum("fba,fjb->fja", root_rot, rel)  # R^T @ p: into the root frame
    return rel.reshape(rel.shape[0], -1)


def _select(names: list[str], wanted: list[str], where: str) -> list[int]:
    missing = [w for w in wanted if w not in names]
    if missing:
        raise DataValidationError(
            f"{where}: joint(s) {missing} not in the skeleton {names}; pass joints=[...] or all_joints=true"
        )
    return [names.index(w) for w in wanted]


def _clips(traj: Trajectory, frames: int) -> list[Trajectory]:
    """Consecutive clips of ``frames`` states; a shorter remainder joins the last clip."""
    if frames < 2:
        raise DataValidationError(f"clip_frames is {frames}; expected at least 2")
    n = max(traj.num_states // frames, 1)
    bounds = [i * frames for i in range(n)] + [traj.num_states]
    return [
        traj.replace(observation=traj.observation[a:b], source=f"{traj.source} [frames {a}-{b - 1}]")
        for a, b in zip(bounds[:-1], bounds[1:])
    ]


def _asf_for(amc: Path, asf: str | None) -> Path:
    if asf is not None:
        return Path(asf)
    candidates = sorted(amc.parent.glob("*.asf"))
    subject = amc.stem.split("_", 1)[0]
    named = [c for c in candidates if c.stem == subject]
    if named or len(candidates) == 1:
        return (named or candidates)[0]
    raise DataValidationError(
        f"{amc}: cannot tell which ASF skeleton it uses (found {[c.name for c in candidates]}); pass asf=<file>"
    )


def _files(path: Path, asf: str | None) -> list[Path]:
    if path.is_dir():
        files = [p for p in path.rglob("*") if p.suffix.lower() in (".amc", ".bvh")]
        if not files:
            raise DataValidationError(f"{path}: folder holds no .amc or .bvh files")
        return [path / n for n in sorted_names(str(p.relative_to(path)) for p in files)]
    if path.suffix.lower() == ".asf":
        amcs = sorted(path.parent.glob("*.amc"), key=lambda p: natural_key(p.name))
        same_subject = [p for p in amcs if p.stem.split("_", 1)[0] == path.stem]
        if not amcs:
            raise DataValidationError(f"{path}: no .amc motion files next to this skeleton")
        return same_subject or amcs
    if path.suffix.lower() in (".amc", ".bvh"):
        return [path]
    raise DataValidationError(f"{path}: expected a folder, an .asf/.amc file or a .bvh file")


@register_source("mocap")
def read_mocap(
    path: str,
    strict: bool = True,
    all_joints: bool = False,
    joints: list[str] | None = None,
    asf: str | None = None,
    remove_root_rotation: bool = False,
    amc_frame_rate_hz: float = CMU_FRAME_RATE_HZ,
    bvh_metres_per_unit: float = 0.01,
    clip_frames: int | None = None,
    min_trajectories: int = 10,
    min_clip_frames: int = 240,
) -> SourceData:
    """Read CMU ASF/AMC or BVH motion into root-relative joint-position trajectories.

    ``clip_frames=N`` cuts every trial into clips of N frames; left ``None``, trials are cut
    only when there are fewer than ``min_trajectories`` of them (0: never), into clips of at
    least ``min_clip_frames`` frames, so that one long take still gives a train and a held-out split.
    """
    if Path(path).suffix.lower() == ".asf":
        asf = asf or str(path)  # the given skeleton drives the motion files next to it
    skeletons: dict[Path, Skeleton] = {}
    meta: dict[str, object] = {}

    def read_one(file: Path) -> Trajectory:
        if file.suffix.lower() == ".amc":
            asf_file = _asf_for(file, asf)
            if asf_file not in skeletons:
                skeletons[asf_file] = parse_asf(asf_file)
            sk = skeletons[asf_file]
            _, values, unit = parse_amc(file, sk)
            pos, root, root_rot = amc_positions(sk, values, unit)
            names = [b.name for b in sk.bones]
            wanted = names if all_joints else list(joints or CMU_BODY_JOINTS)
            rate, units = (
                amc_frame_rate_hz,
                f"metres (ASF length {sk.length_scale}: inches x {sk.length_scale})",
            )
        else:
            motion = parse_bvh(file)
            pos = motion.positions() * bvh_metres_per_unit
            root = pos[:, 0]
            names = motion.names
            default = [n for i, n in enumerate(names) if i > 0 and not n.endswith("_end")]
            wanted = names[1:] if all_joints else list(joints or default)
            rate, units = 1.0 / motion.frame_time, f"metres (BVH units x {bvh_metres_per_unit})"
            chans = motion.channels[0]
            rot = [i for i, c in enumerate(chans) if c.endswith("rotation")]
            root_rot = euler_matrix(
                "".join(chans[i][0] for i in rot), np.deg2rad(motion.values[:, rot]), applied_first=False
            )
        idx = _select(names, wanted, str(file))
        state = _to_state(pos[:, idx], root, root_rot if remove_root_rotation else None)
        obs_names = [f"{names[i]}.{c}" for i in idx for c in "xyz"]
        if meta.setdefault("observation_names", obs_names) != obs_names:
            raise DataValidationError(f"{file}: joints {wanted} differ from the first file's")
        meta.setdefault("frame_rate_hz", rate)
        meta.setdefault("units", units)
        return Trajectory(
            observation=state.astype(np.float32), source=str(file), extras={"frame_rate_hz": rate}
        )

    skipped: list[str] = []
    trajs = read_items(_files(Path(path), asf), read_one, strict, skipped, desc="motion files")
    if not trajs:
        raise DataValidationError(f"{path}: no readable motion files (skipped: {skipped})")
    auto = clip_frames is None and 0 < len(trajs) < min_trajectories
    if auto:
        frames = max(sum(t.num_states for t in trajs) // min_trajectories, min_clip_frames, 2)
        auto = sum(t.num_states // frames for t in trajs) > len(trajs)  # clipping adds trajectories
        if auto:
            clip_frames = frames
            warnings.warn(
                f"{path}: {len(trajs)} trial(s), fewer than min_trajectories={min_trajectories}; cut into "
                f"clips of {frames} frames (set data.params.clip_frames=N to choose the clip length, or "
                "data.params.min_trajectories=0 to keep whole trials)",
                stacklevel=2,
            )
    if clip_frames is not None:
        trajs = [clip for t in trajs for clip in _clips(t, int(clip_frames))]
    rates = sorted({t.extras["frame_rate_hz"] for t in trajs})
    info = {
        "source": "mocap",
        "path": str(path),
        "observation_names": meta["observation_names"],
        "joints": "all"
        if all_joints
        else ("custom" if joints else "default 22 body joints (CMU) / all (BVH)"),
        "units": meta["units"],
        "relative_to": "root position and rotation" if remove_root_rotation else "root position",
        "frame_rate_hz": rates[0] if len(rates) == 1 else rates,
        "clip_frames": clip_frames,
        "clip_frames_auto": bool(auto),  # True: chosen by the reader (fewer trials than min_trajectories)
        "actions": "none recorded (use state differences)",
        "context": "unavailable: motion capture has no robot or object state",
    }
    return SourceData(trajectories=trajs, info=info, skipped=skipped)
