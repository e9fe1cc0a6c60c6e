"""Each preprocessing transform, with numbers, and their fitting on the training split only."""

from __future__ import annotations

import numpy as np
import pytest

from tvirl.data.contract import DataValidationError, Trajectory
from tvirl.data.storage import trajectories_to_tensordict
from tvirl.data.transforms import (
    CommandEvents,
    Downsample,
    Normalize,
    RescaleGripper,
    StateDifferenceActions,
    actions_are_state_differences,
    apply_preprocessing,
    make_transform,
    observation_affine,
)


def ramp(n: int = 41, d: int = 2) -> Trajectory:
    obs = np.stack([np.arange(n, dtype=float) * (k + 1) for k in range(d)], 1)
    return Trajectory(observation=obs, action=np.ones((n - 1, d)), reward=np.ones(n - 1),
                      skill_id=np.arange(n) // 10, context=obs + 100)


def test_downsample_keeps_every_kth_state() -> None:
    out = Downsample(20)(ramp())
    np.testing.assert_array_equal(out.observation[:, 0], [0, 20, 40])
    np.testing.assert_array_equal(out.skill_id, [0, 2, 4])
    np.testing.assert_array_equal(out.context[:, 1], [100, 140, 180])
    np.testing.assert_array_equal(out.action, np.ones((2, 2)))  # mean of the window's velocities
    np.testing.assert_array_equal(out.reward, [20, 20])  # summed over each window
    summed = Downsample(20, actions="sum")(ramp())
    np.testing.assert_array_equal(summed.action, np.full((2, 2), 20.0))
    assert Downsample(3)(ramp(n=10)).observation.shape == (4, 2)
    with pytest.raises(ValueError, match="factor"):
        Downsample(0)


def test_rescale_gripper_maps_range_to_unit_interval() -> None:
    traj = Trajectory(observation=np.array([[0.5, 0.0], [0.5, 0.02], [0.5, 0.04]]))
    fixed = RescaleGripper(dims=[1], low=0.0, high=0.04)
    np.testing.assert_allclose(fixed(traj).observation[:, 1], [-1, 0, 1])
    np.testing.assert_allclose(fixed(traj).observation[:, 0], 0.5)
    fitted = RescaleGripper(dims=[-1])
    fitted.fit([traj])
    assert fitted.config()["low"] == [0.0] and fitted.config()["high"] == [0.04]
    np.testing.assert_allclose(fitted(traj).observation[:, 1], [-1, 0, 1])


def test_normalize_uses_training_statistics_only() -> None:
    train = [ramp(n=11), ramp(n=21)]
    test = Trajectory(observation=np.full((3, 2), 1000.0))
    out, fitted = apply_preprocessing([{"name": "normalize"}], train + [test], train_indices=[0, 1])
    stacked = np.concatenate([t.observation for t in out[:2]])
    np.testing.assert_allclose(stacked.mean(0), 0, atol=1e-9)
    np.testing.assert_allclose(stacked.std(0), 1, atol=1e-9)
    mean = np.concatenate([train[0].observation, train[1].observation]).mean(0)
    np.testing.assert_allclose(fitted[0]["stats"]["observation"]["mean"], mean)
    assert out[2].observation[0, 0] > 10  # the held-out outlier did not enter the statistics


def test_state_difference_actions_and_composition() -> None:
    traj = Trajectory(observation=np.array([[0.0, 1.0], [2.0, 1.5], [3.0, -1.0]]))
    np.testing.assert_allclose(StateDifferenceActions()(traj).action, [[2.0, 0.5], [1.0, -2.5]])
    out, fitted = apply_preprocessing(
        [{"name": "normalize"}, {"name": "state_difference_actions"}], [traj, traj], [0]
    )
    rollout = out[0].observation[0] + np.cumsum(out[0].action, 0)
    np.testing.assert_allclose(rollout, out[0].observation[1:], atol=1e-12)
    assert [f["name"] for f in fitted] == ["normalize", "state_difference_actions"]


def test_make_transform_rejects_bad_specs() -> None:
    with pytest.raises(ValueError, match="unknown preprocessing transform 'blur'"):
        make_transform({"name": "blur"})
    with pytest.raises(ValueError, match="'downsample': bad parameters"):
        make_transform({"name": "downsample", "factr": 2})
    assert isinstance(make_transform({"name": "normalize", "fields": ["observation"]}), Normalize)


def test_each_step_owns_its_affine_map_and_a_fitted_list_composes_them() -> None:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(30, 3)) * [1.0, 2.0, 0.3] + [0.0, 5.0, 0.2]
    traj = Trajectory(observation=obs, action=None)
    specs = [{"name": "rescale_gripper", "dims": [-1]}, {"name": "normalize"}, {"name": "state_difference_actions"}]
    (out,), fitted = apply_preprocessing(specs, [traj], [0])
    for spec, step_in in zip(fitted[:2], (obs, RescaleGripper(dims=[-1], low=fitted[0]["low"],
                                                              high=fitted[0]["high"])(traj).observation)):
        step = make_transform(spec)  # rebuilt from the fitted config, statistics included
        np.testing.assert_allclose(step.affine(3).apply(step_in), step(Trajectory(observation=step_in)).observation)
    composed = observation_affine(fitted, 3)
    np.testing.assert_allclose(composed.apply(obs), out.observation, atol=1e-12)
    np.testing.assert_allclose(composed.inverse(out.observation), obs, atol=1e-12)
    np.testing.assert_allclose(out.action, np.diff(out.observation, axis=0))
    assert actions_are_state_differences(fitted)
    assert not actions_are_state_differences([{"name": "state_difference_actions"}, *fitted[:2]])  # states moved after
    assert not actions_are_state_differences([])  # recorded actions are not assumed to be state differences
    with pytest.raises(ValueError, match="'downsample' changes the dataset's time base"):
        observation_affine([{"name": "downsample", "factor": 20}], 3)


def test_command_events_mark_each_switch_of_the_recorded_command_and_survive_the_other_steps() -> None:
    traj = ramp(n=11)
    command = np.array([-1, -1, 1, 1, 1, 1, 1, -1, -1, -1], dtype=float)  # close at 2, open at 7
    traj = traj.replace(action=np.concatenate([np.ones((10, 1)), command[:, None]], 1), observation=ramp(n=11).observation)
    out = CommandEvents()(traj)
    np.testing.assert_array_equal(out.command_event.nonzero()[0], [2, 7])
    done, _ = apply_preprocessing([{"name": "command_events"}, {"name": "normalize"},
                                   {"name": "state_difference_actions"}], [traj], [0])
    np.testing.assert_array_equal(done[0].command_event, out.command_event)  # states/actions replaced, events kept
    assert actions_are_state_differences([{"name": "command_events"}, {"name": "state_difference_actions"}])
    assert CommandEvents().affine(2).scale.tolist() == [1.0, 1.0]  # no change of units
    np.testing.assert_array_equal(Downsample(3)(out).command_event, [True, False, True])  # a switch in a window marks it
    stored = trajectories_to_tensordict([done[0], done[0]])
    assert stored.get(("command", "event")).nonzero().flatten().tolist() == [2, 7, 12, 17]


def test_command_events_need_recorded_actions_unless_optional() -> None:
    states = Trajectory(observation=np.zeros((5, 2)), source="demo_3")
    with pytest.raises(DataValidationError, match="demo_3.*recorded actions.*before state_difference_actions"):
        CommandEvents()(states)
    assert CommandEvents(required=False)(states).command_event is None
    with pytest.raises(DataValidationError, match="dims \\[5\\]"):
        CommandEvents(dims=[5])(ramp(n=5))
