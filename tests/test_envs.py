import hashlib
import operator
import sys
from pathlib import Path

import gymnasium as gym
import gymnasium.envs.mujoco.half_cheetah_v5 as half_cheetah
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
        again = gym.make(fam.make(fam.high).spec)  # high: no family's default task
        assert getattr(again.unwrapped, fam.parameter) == fam.high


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


# --------------------------------------------------------------------------- families whose dynamics vary


def test_thermostat_follows_its_equations_on_known_numbers():
    env = envs.FAMILIES["thermostat"].make(0.1)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.shape == (4,) and env.action_space.shape == (1,)
    assert env.action_space.low[0] == -1 and env.action_space.high[0] == 1
    assert 12 <= obs[0] <= 22 and -5 - 4 <= obs[1] <= 8 + 4
    np.testing.assert_allclose(obs[2:], [0.0, 1.0], atol=1e-7)  # midnight
    thermostat = env.unwrapped
    thermostat.indoor, thermostat.outdoor_mean = 15.0, 5.0 + 4 * np.sqrt(0.5)  # T_out(0 h) = mean - 4 cos(pi/4)
    # UA 0.1 kW/K, C 0.01 kWh/K, dt 0.25 h: rho = exp(-2.5) = 0.0820850; heater off (a = -1)
    obs, reward, terminated, truncated, info = env.step(np.array([-1.0]))
    assert info["outdoor_c"] == pytest.approx(5.0)
    assert obs[0] == pytest.approx(5.0 + 10 * 0.0820850, abs=1e-5)
    assert reward == pytest.approx(-(20 - 5.820850), abs=1e-5) and not terminated and not truncated
    # a = 0 is half power, 6 kW: T' = T_out + (T - T_out) rho + (P / UA)(1 - rho)
    rho, t_out = np.exp(-2.5), thermostat.outdoor(0.25)
    obs, reward, *_, info = env.step(np.array([0.0]))
    expected = t_out + (5.820850 - t_out) * rho + 60 * (1 - rho)
    assert info["power_kw"] == 6.0 and obs[0] == pytest.approx(expected, abs=1e-4)
    assert reward == pytest.approx(-abs(expected - 20) - 0.05 * 6.0, abs=1e-4)
    np.testing.assert_allclose(obs[2:], [np.sin(2 * np.pi * 0.5 / 24), np.cos(2 * np.pi * 0.5 / 24)], atol=1e-6)
    # full power beyond the bound is clipped to 12 kW; the outdoor cycle is coldest at 03:00, warmest at 15:00
    assert envs.Thermostat.power([3.0]) == 12.0 and envs.Thermostat.power([-2.0]) == 0.0
    assert thermostat.outdoor(3.0) == pytest.approx(thermostat.outdoor_mean - 4)
    assert thermostat.outdoor(15.0) == pytest.approx(thermostat.outdoor_mean + 4)
    steps = rollout(env, seed=1, steps=500)
    assert len(steps) == 96 and steps[-1][4] and not any(s[3] for s in steps)  # one day of 15-minute steps


def test_thermostat_heat_loss_changes_the_transitions_not_the_reward_function():
    actions = np.random.default_rng(0).uniform(-1, 1, (96, 1))
    leaky, tight = (rollout(envs.FAMILIES["thermostat"].make(ua), seed=4, steps=96, actions=actions)
                    for ua in (0.4, 0.1))
    assert not np.allclose([s[1][0] for s in leaky], [s[1][0] for s in tight])
    for a, b in zip(leaky, tight):
        np.testing.assert_array_equal(a[1][1:], b[1][1:])  # the same day outdoors
        for action, obs, reward, *_ in (a, b):  # one reward function of (T', P) in both buildings
            assert reward == pytest.approx(-abs(obs[0] - 20) - 0.05 * envs.Thermostat.power(action), abs=1e-4)


def thermostat_returns(gains, heat_losses, episodes=32):
    """Mean return of clipped controllers a = g0 + g1 (20 - T) + g2 (20 - T_out), gains [G, 3], in each
    building [G, len(heat_losses)], over the same days (drawn by the env's own resets), stepped with
    the env's own equation: the memoryless-controller check of the family's docstring."""
    env = envs.FAMILIES["thermostat"].make(0.25).unwrapped
    t0, means = np.zeros(episodes), np.zeros(episodes)
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        t0[seed], means[seed] = obs[0], env.outdoor_mean
    gains, ua = np.asarray(gains, dtype=np.float64)[:, None, None, :], np.asarray(heat_losses)[None, :, None]
    indoor, total = np.broadcast_to(t0, (len(gains), len(heat_losses), episodes)).copy(), 0.0
    for step in range(96):
        hour = step * envs.Thermostat.dt
        outdoor = means + 4 * np.cos(2 * np.pi * (hour - 15) / 24)
        action = gains[..., 0] + gains[..., 1] * (20 - indoor) + gains[..., 2] * (20 - outdoor)
        power = 12 * (np.clip(action, -1, 1) + 1) / 2
        indoor = envs.Thermostat.next_indoor(indoor, outdoor, power, ua)
        total = total - np.abs(indoor - 20) - 0.05 * power
    return total.mean(-1)


def deadbeat_gains(heat_loss):
    """The controller that lands on the setpoint in one step in this building (clipped to the heater)."""
    rho = np.exp(-heat_loss * envs.Thermostat.dt / envs.Thermostat.thermal_mass)
    return [-1.0, 2 * heat_loss * rho / (1 - rho) / 12, 2 * heat_loss / 12]


def test_thermostat_a_memoryless_controller_loses_against_each_building_s_own():
    fam = envs.FAMILIES["thermostat"]
    buildings = fam.train_tasks()
    # the check's simulation is the env: the deadbeat controller's return, rolled out in the env itself
    env = fam.make(buildings[0])
    gains = deadbeat_gains(buildings[0])
    obs, _ = env.reset(seed=0)
    total, done = 0.0, False
    while not done:
        action = gains[0] + gains[1] * (20 - obs[0]) + gains[2] * (20 - obs[1])
        obs, reward, terminated, truncated, _ = env.step([action])
        total, done = total + reward, terminated or truncated
    assert thermostat_returns([gains], buildings[:1], episodes=1)[0, 0] == pytest.approx(total, rel=1e-4)

    own = np.array([thermostat_returns([deadbeat_gains(ua)], [ua])[0, 0] for ua in buildings])
    grid = np.array([[g0, g1, g2] for g0 in (-1.05, -1.0, -0.95) for g1 in np.linspace(0, 0.1, 26)
                     for g2 in np.linspace(0, 0.08, 33)])
    common = thermostat_returns(grid, buildings)
    best = common[common.mean(1).argmax()]
    random_policy = np.random.default_rng(0)
    random = np.array([thermostat_returns(random_policy.uniform(-1, 1, (64, 1)) * [[1, 0, 0]], [ua]).mean()
                       for ua in buildings])
    normalized = (best - random) / (own - random)
    print(f"best common controller: normalized {np.round(normalized, 2)}, mean {normalized.mean():.2f}; returns "
          f"{best.mean():.0f}, own {own.mean():.0f}, random {random.mean():.0f}")
    assert (own > -40).all()  # each building's own controller keeps within about 0.3 K of 20 °C
    # the figures envs.py and the README quote
    assert normalized.mean() == pytest.approx(0.63, abs=0.01) and normalized.min() == pytest.approx(0.08, abs=0.01)


def test_halfcheetah_mass_scales_every_body_mass_and_nothing_else():
    xml = Path(half_cheetah.__file__).parent / "assets" / "half_cheetah.xml"
    digest = hashlib.sha256(xml.read_bytes()).hexdigest()
    plain = gym.make("HalfCheetah-v5", max_episode_steps=200)
    fam = envs.FAMILIES["halfcheetah-mass"]
    heavy, same = fam.make(2.0), fam.make(1.0)
    assert hashlib.sha256(xml.read_bytes()).hexdigest() == digest  # the XML on disk is untouched
    default = plain.unwrapped.model
    np.testing.assert_allclose(heavy.unwrapped.model.body_mass, 2.0 * default.body_mass)
    assert default.body_mass[1:].min() > 0  # every body but the world has mass to scale
    for field in ("body_inertia", "geom_size", "dof_damping", "actuator_gear", "opt.timestep"):
        read = operator.attrgetter(field)
        np.testing.assert_array_equal(read(heavy.unwrapped.model), read(default), field)
    assert heavy.observation_space == plain.observation_space and heavy.action_space == plain.action_space
    assert heavy.spec.max_episode_steps == 200
    actions = np.random.default_rng(0).uniform(-1, 1, (200, 6))
    reference = rollout(plain, seed=7, steps=200, actions=actions)
    for a, b in zip(rollout(same, seed=7, steps=200, actions=actions), reference):  # scale 1 is HalfCheetah-v5
        np.testing.assert_array_equal(a[1], b[1])
        assert a[2] == b[2]
    scaled = rollout(heavy, seed=7, steps=200, actions=actions)
    assert len(scaled) == 200 and scaled[-1][4] and not any(s[3] for s in scaled)
    assert not np.allclose(scaled[-1][1], reference[-1][1])  # other transitions...
    for action, _, reward, _, _, info in scaled:  # ...under HalfCheetah-v5's own reward function
        assert reward == pytest.approx(info["x_velocity"] - 0.1 * np.square(action).sum(), abs=1e-9)
