import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from helpers import ROOT, run_alone

import envs


def rollout(env, seed, steps, actions=None):
    """Random rollout with a fixed action sequence; yields (action, obs, reward, term, trunc, info)."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    out = []
    for t in range(steps):
        a = actions[t] if actions is not None else rng.uniform(-1, 1, env.action_space.shape)
        obs, r, term, trunc, info = env.step(a)
        out.append((a, obs, r, term, trunc, info))
        if term or trunc:
            break
    return out


def test_ids_resolve_to_this_file():
    for fam in envs.FAMILIES.values():
        env = gym.make(fam.env_id)
        assert Path(sys.modules[type(env.unwrapped).__module__].__file__).resolve() == ROOT / "envs.py"
        assert env.spec.max_episode_steps == fam.episode_length
        # the spec must rebuild the same task
        again = gym.make(fam.make(fam.low).spec)
        assert getattr(again.unwrapped, fam.parameter) == fam.low


def test_point_reward_is_minus_distance_after_the_move():
    for angle in (0.0, 1.0, np.pi):
        env = envs.FAMILIES["point"].make(angle)
        goal = 10 * np.array([np.cos(angle), np.sin(angle)])
        position = np.zeros(2)
        steps = rollout(env, seed=3, steps=100, actions=np.random.default_rng(1).uniform(-2, 2, (100, 2)))
        assert len(steps) == 30 and steps[-1][4] and not any(s[3] for s in steps)
        for action, obs, reward, *_ in steps:
            position = position + np.clip(action, -1, 1)
            np.testing.assert_allclose(obs, position, rtol=1e-6)
            assert reward == pytest.approx(-np.linalg.norm(position - goal), rel=1e-9)


@pytest.mark.parametrize("family, alive, ctrl_weight", [("hopper", 1.0, 1e-3), ("halfcheetah", 0.0, 0.05)])
def test_velocity_reward_matches_the_paper(family, alive, ctrl_weight):
    fam = envs.FAMILIES[family]
    for target in (0.0, 0.9, fam.high):
        env = fam.make(target)
        dt = env.unwrapped.dt
        x_before = None
        for action, _, reward, _, _, info in rollout(env, seed=0, steps=150):
            velocity = info["x_velocity"]
            if x_before is not None:  # the reported velocity is the forward displacement over dt
                assert velocity == pytest.approx((info["x_position"] - x_before) / dt, abs=1e-6)
            x_before = info["x_position"]
            expected = alive - abs(velocity - target) - ctrl_weight * np.square(action).sum()
            assert reward == pytest.approx(expected, abs=1e-9)
            assert info["target_velocity"] == target


def test_hopper_terminates_when_unhealthy_and_halfcheetah_runs_200_steps():
    hopper = envs.FAMILIES["hopper"].make(1.0)
    steps = rollout(hopper, seed=0, steps=1000)
    assert steps[-1][3] and not hopper.unwrapped.is_healthy  # random hopper falls
    assert all(hopper_step[3] is False for hopper_step in steps[:-1])
    cheetah = envs.FAMILIES["halfcheetah"].make(1.0)
    steps = rollout(cheetah, seed=0, steps=500)
    assert len(steps) == 200 and steps[-1][4] and not any(s[3] for s in steps)


@pytest.mark.parametrize("family", ["point", "hopper", "halfcheetah"])
def test_task_parameter_changes_the_reward_and_nothing_else(family):
    fam = envs.FAMILIES[family]
    actions = np.random.default_rng(0).uniform(-1, 1, (200, gym.make(fam.env_id).action_space.shape[0]))
    a = rollout(fam.make(fam.low), seed=5, steps=200, actions=actions)
    b = rollout(fam.make(fam.high), seed=5, steps=200, actions=actions)
    assert len(a) == len(b)
    for sa, sb in zip(a, b):
        np.testing.assert_array_equal(sa[1], sb[1])
        assert sa[3:5] == sb[3:5]
    assert not np.allclose([s[2] for s in a], [s[2] for s in b])


def test_train_tasks_are_evenly_spaced_with_ends():
    np.testing.assert_allclose(envs.FAMILIES["point"].train_tasks(), [0, np.pi / 2, np.pi])
    hopper = envs.FAMILIES["hopper"].train_tasks()
    assert len(hopper) == 16 and hopper[0] == 0.0 and hopper[-1] == pytest.approx(2.35)
    assert np.allclose(np.diff(hopper), 2.35 / 15)
    assert len(envs.FAMILIES["halfcheetah"].train_tasks(4)) == 4
    with pytest.raises(ValueError):
        envs.FAMILIES["hopper"].train_tasks(0)
    assert envs.FAMILIES["hopper"].contains(1.3) and not envs.FAMILIES["hopper"].contains(2.5)


def test_envs_runs_copied_alone(tmp_path):
    result = run_alone(tmp_path, ("envs.py",), "envs.py", "point", "--task", "1.0")
    assert result.returncode == 0, result.stderr
    assert "return" in result.stdout
    result = run_alone(tmp_path, ("envs.py",), "-c", "import envs, gymnasium as g; "
                       "print(type(g.make('bmrl/HalfCheetahVel-v0').unwrapped).__name__)")
    assert result.stdout.strip() == "HalfCheetahVel", result.stderr
