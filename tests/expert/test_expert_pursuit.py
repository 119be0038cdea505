"""Features from the privileged state, and the analytic pursuit expert driving the real MuJoCo env."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlnav.common import task as task_mod
from vlnav.common.pursuit import PursuitExpert, PursuitGains, _clips_other
from vlnav.services.experiments import expert_eval as evaluate
from vlnav.services.expert import features
from vlnav.services.expert.config import ExpertEvalConfig


def _state(robot_xy: tuple[float, float], yaw: float, goal_xy: tuple[float, float]) -> np.ndarray:
    s = np.zeros((1, task_mod.state_dim), dtype=np.float32)
    i = task_mod.STATE_INDEX
    fwd, left = task_mod.goal_in_robot_frame(robot_xy, yaw, goal_xy)
    s[0, i["robot_x_m"]], s[0, i["robot_y_m"]] = robot_xy
    s[0, i["goal_x_m"]], s[0, i["goal_y_m"]] = goal_xy
    s[0, i["yaw_cos"]], s[0, i["yaw_sin"]] = math.cos(yaw), math.sin(yaw)
    s[0, i["goal_forward_m"]], s[0, i["goal_left_m"]] = fwd, left
    s[0, i["goal_distance_m"]] = math.hypot(fwd, left)
    return s


def test_features_give_goal_bearing_in_robot_frame() -> None:
    task = task_mod.get_profile("paper")
    names = features.FEATURE_NAMES
    # Robot at (0.35, 0.5) facing +y; goal red (1.35, 0.0) is ahead-right; nearest other sphere green (1.35, 0.5).
    f = features.features(_state((0.35, 0.5), math.pi / 2, (1.35, 0.0)), task)
    assert f.shape == (1, features.feature_dim) and f.dtype == np.float32
    bearing = math.atan2(f[0, names.index("bearing_sin")], f[0, names.index("bearing_cos")])
    assert bearing == pytest.approx(-math.atan2(1.0, -0.5), abs=1e-5)  # goal right and behind
    assert f[0, names.index("other_bearing_cos")] == pytest.approx(0.0, abs=1e-6)  # green exactly to the right
    assert f[0, names.index("other_bearing_sin")] == pytest.approx(-1.0, abs=1e-6)
    assert f[0, names.index("other_clearance_scaled")] == pytest.approx(1.0 - task.success_radius_m, abs=1e-5)
    f = features.features(_state((0.0, 0.0), 0.0, (1.0, 0.0)), task)  # goal straight ahead
    assert f[0, names.index("bearing_cos")] == pytest.approx(1.0, abs=1e-6)
    assert f[0, names.index("goal_forward_near")] == 1.0 and f[0, names.index("goal_left_near")] == 0.0


@pytest.mark.parametrize(
    "bad", [np.zeros((3, 5)), np.zeros(task_mod.state_dim), np.full((1, task_mod.state_dim), np.nan)]
)
def test_features_reject_bad_state(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="state must"):
        features.features(bad, task_mod.get_profile("paper"))


def test_pursuit_turns_toward_goal_then_drives() -> None:
    expert = PursuitExpert()
    left_goal = expert.act(_state((0.0, 0.0), 0.0, (0.0, 1.0)))[0]  # 90 deg left: spin left
    assert left_goal[0] < 0 < left_goal[1]
    ahead = expert.act(_state((0.0, 0.0), 0.0, (1.0, 0.05)))[0]  # nearly ahead: forward, slightly left
    assert ahead.min() > 0 and ahead[1] >= ahead[0]
    assert np.all(np.abs(expert.act(_state((0.0, 0.0), 2.0, (1.0, -1.0)))) <= 1.0)


def test_pursuit_detours_around_a_wrong_sphere() -> None:
    task = task_mod.get_profile("reference")
    spheres = np.asarray(task.sphere_xy_m)
    # Episode 182 of seed 0 (training spawn) clipped the pink-side neighbour with a straight line.
    robot, goal = np.array([[0.35, 0.45]]), spheres[[4]]
    assert _clips_other(robot, goal, spheres, task.success_radius_m + PursuitGains().clearance_m)[0]
    facing_goal = math.atan2(goal[0, 1] - 0.45, goal[0, 0] - 0.35)
    state = _state((0.35, 0.45), facing_goal, tuple(goal[0]))
    straight = PursuitExpert().act(state)[0]
    avoiding = PursuitExpert(task).act(state)[0]
    assert straight[0] == pytest.approx(straight[1], abs=1e-5)  # facing the goal: straight on
    assert avoiding[0] > avoiding[1]  # the waypoint lies to the right of the straight line: veer right


@pytest.mark.parametrize("profile", ["paper", "reference"])
def test_pursuit_reaches_every_target(profile: str) -> None:
    results = evaluate.run_in_process(ExpertEvalConfig(profile=profile, policy="pursuit", episodes=40, spawn="train"))
    summary = evaluate.summarise(results)
    assert summary["outcomes"] == {"success": 40}
    assert [r["episode"] for r in results] == list(range(40))
    assert 40 < summary["mean_steps"] < 200
