"""Safety filter: NaN/Inf rejected (held, never clamped), velocity, workspace, gripper, stale commands."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from plug_vla.embodiments.kinematics import Kinematics
from plug_vla.serve.safety import SafetyConfig, SafetyError, SafetyFilter

HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def joint_filter(**kw) -> SafetyFilter:
    kin = Kinematics.panda()
    args = dict(
        dim=8,
        lower=[*kin.lower, 0.0],
        upper=[*kin.upper, 1.0],
        max_velocity=2.0,
        dt=0.1,
        gripper_dims=[7],
        gripper_range=(0.0, 1.0),
        joint_dims=list(range(7)),
        workspace_low=[0.2, -0.5, 0.05],
        workspace_high=[0.8, 0.5, 0.9],
    )
    cfg = SafetyConfig(**{**args, **kw})
    f = SafetyFilter(cfg, fk=kin.fk)
    f.reset(np.r_[HOME, 0.5], now=0.0)
    return f


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_nonfinite_is_rejected_and_the_last_safe_command_held(bad, caplog) -> None:
    f = joint_filter()
    ok = f.filter(np.r_[HOME + 0.01, 0.5], now=0.1)
    assert ok.accepted
    cmd = np.r_[HOME, 0.5]
    cmd[3] = bad
    with caplog.at_level(logging.WARNING, logger="plug_vla.serve.safety"):
        res = f.filter(cmd, now=0.2)
    assert res.rejected and np.isfinite(res.action).all()
    np.testing.assert_array_equal(res.action, ok.action)  # held, not clamped to a limit
    assert [i.kind for i in res.interventions] == ["nonfinite"] and res.interventions[0].dims == (3,)
    assert f.counts["nonfinite"] == 1 and "nonfinite" in caplog.text


def test_jump_beyond_the_velocity_limit_is_scaled() -> None:
    f = joint_filter(workspace_low=None, workspace_high=None)
    target = np.r_[HOME, 0.5]
    target[0] += 1.0  # 1 rad in one 0.1 s step; the limit is 2 rad/s -> 0.2 rad
    res = f.filter(target, now=0.1)
    assert res.accepted and res.interventions[0].kind == "velocity"
    np.testing.assert_allclose(res.action[0] - HOME[0], 0.2, atol=1e-9)
    np.testing.assert_allclose(res.action[1:7], HOME[1:])
    # a chunk is limited step after step
    chunk = np.tile(np.r_[HOME + 0.5, 0.5], (4, 1))
    steps = f.filter_chunk(chunk, now=0.2)
    assert all(s.accepted for s in steps)
    assert np.all(np.abs(np.diff([res.action[:7]] + [s.action[:7] for s in steps], axis=0)) <= 0.2 + 1e-9)


def test_joint_limits_and_gripper_are_clamped() -> None:
    f = joint_filter(max_velocity=None, workspace_low=None, workspace_high=None)
    cmd = np.r_[HOME, 1.7]
    cmd[3] = -0.01  # panda_joint4's upper limit is -0.0698
    res = f.filter(cmd, now=0.1)
    assert res.accepted and {i.kind for i in res.interventions} == {"limit"}
    assert res.action[3] == pytest.approx(-0.0698) and res.action[7] == 1.0


def test_target_outside_the_workspace() -> None:
    # joint command whose FK leaves the box: rejected and held
    f = joint_filter(max_velocity=None)
    reach_down = np.r_[0.0, 1.3, 0.0, -1.0, 0.0, 2.3, 0.785, 0.5]  # the hand below the table
    assert Kinematics.panda().fk(reach_down[:7])[0][2] < 0.05
    res = f.filter(reach_down, now=0.1)
    assert res.rejected and res.interventions[0].kind == "workspace"
    np.testing.assert_array_equal(res.action, np.r_[HOME, 0.5])
    # an EEF command is clamped into the box
    e = SafetyFilter(
        SafetyConfig(
            dim=4,
            command="eef",
            workspace_low=[0.2, -0.5, 0.05],
            workspace_high=[0.8, 0.5, 0.9],
            gripper_dims=[3],
            watchdog_s=None,
        )
    )
    e.reset(np.array([0.5, 0.0, 0.3, 1.0]))
    out = e.filter(np.array([1.2, 0.0, -0.1, 1.0]))
    assert out.accepted and out.action.tolist() == [0.8, 0.0, 0.05, 1.0]
    assert e.counts["workspace"] == 1


def test_stale_command_and_watchdog() -> None:
    f = joint_filter(watchdog_s=0.5)
    fresh = f.filter(np.r_[HOME + 0.01, 0.5], now=1.0, stamp=0.9)
    assert fresh.accepted
    stale = f.filter(np.r_[HOME + 0.02, 0.5], now=2.0, stamp=1.2)  # the observation is 0.8 s old
    assert stale.rejected and stale.interventions[0].kind == "stale"
    np.testing.assert_array_equal(stale.action, fresh.action)
    assert f.tick(now=1.4) is None  # fresh enough
    hold = f.tick(now=1.6)
    assert hold is not None and hold.rejected and hold.interventions[0].kind == "watchdog"
    assert f.tick(now=1.7).interventions == []  # logged once per stale period
    stop = joint_filter(watchdog_s=0.5, on_stale="stop")
    res = stop.tick(now=0.6)
    assert res.stop and res.action is None
    assert f.summary() == {"stale": 1, "watchdog": 1}
    assert [i.kind for i in f.interventions] == ["stale", "watchdog"]


def test_nothing_to_hold_without_reset() -> None:
    f = SafetyFilter(SafetyConfig(dim=2, watchdog_s=None))
    with pytest.raises(SafetyError, match="no safe command to hold"):
        f.filter(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="needs fk"):
        SafetyFilter(SafetyConfig(dim=7, workspace_low=[0, 0, 0], workspace_high=[1, 1, 1]))
