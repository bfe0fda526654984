"""A run's family: a built-in one of ``envs.py`` by name, or a family from any gymnasium env whose
MDPs differ in one constructor keyword (``bmrl run --env-id``)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import envs
from bmrl.errors import BadInput

# The most train MDPs and evaluation tasks a run may have: a typo fails at once instead of hanging.
MAX_MDPS = 1024
MAX_TASKS = 1024


def parse_tasks(text: str, option: str) -> list[float]:
    """Task values as given on the command line, comma- or space-separated: ``--tasks 8,9.5,11``."""
    values = [v for v in text.replace(",", " ").split()]
    try:
        tasks = [float(v) for v in values]
    except ValueError:
        raise BadInput(f"{option} takes numbers separated by commas, got {text!r}") from None
    if not tasks or not np.isfinite(tasks).all():
        raise BadInput(f"{option} takes finite numbers separated by commas, got {text!r}")
    return tasks


def quarter_points(train: list[float]) -> tuple[float, ...]:
    """Unseen tasks near both ends and the middle of the train tasks, a quarter of the way from one
    train task to the next: neither train tasks nor the sweep's midpoints."""
    train = sorted(train)
    if len(train) == 1:
        return (train[0],)
    gaps = sorted({0, (len(train) - 1) // 2, len(train) - 2})
    return tuple(train[i] + (train[i + 1] - train[i]) / 4 for i in gaps)


def env_family(env_id: str, parameter: str | None, train: list[float] | None,
               test: list[float] | None) -> envs.Family:
    """A family from any gymnasium env whose MDPs differ in one constructor keyword ``parameter``:
    ``env_id`` is a registered id, or ``module:Id`` whose module registers ``Id`` when imported
    (gymnasium's rule). The env is built at every task value now, so that a bad spec fails in one line
    here rather than inside a phase, and must have what bmrl's networks assume: flat Box spaces, the
    same at every task, actions in [-b, b] with one bound b, and a time limit."""
    if parameter is None or not train:
        raise BadInput("--env-id needs --task-kwarg NAME (the keyword the MDPs differ in) and --tasks V1,V2,... "
                       "(its train values)")
    test = list(quarter_points(train)) if not test else test
    if len(train) > MAX_MDPS or len(test) > MAX_TASKS:
        raise BadInput(f"at most {MAX_MDPS} train tasks and {MAX_TASKS} test tasks, got {len(train)} and {len(test)}")
    twins = [t for i, t in enumerate(train) if any(np.isclose(t, u) for u in train[:i])]
    if twins:
        raise BadInput(f"--tasks gives {twins[0]:g} twice; each MDP needs its own value")
    spaces, length = None, None
    for task in sorted(set(train) | set(test)):
        try:
            env = gym.make(env_id, **{parameter: task})
        except Exception as e:  # noqa: BLE001 (anything a user's env raises is this spec's fault)
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise BadInput(f"--env-id {env_id} with {parameter}={task:g} cannot be made: {reason}") from None
        env.close()
        here = (env.observation_space, env.action_space)
        if spaces is None:
            spaces, length = here, env.spec.max_episode_steps if env.spec is not None else None
        elif here != spaces:
            raise BadInput(f"--env-id {env_id}: its spaces at {parameter}={task:g} ({here[0]}, {here[1]}) differ from "
                           f"those at {parameter}={min(train + test):g} ({spaces[0]}, {spaces[1]})")
    obs_space, act_space = spaces
    if not all(isinstance(s, gym.spaces.Box) and len(s.shape) == 1 for s in spaces):
        raise BadInput(f"--env-id {env_id}: bmrl needs flat Box observation and action spaces, got {obs_space} and "
                       f"{act_space} (gymnasium.wrappers.FlattenObservation flattens observations)")
    bound = act_space.high[0]
    if not (np.isfinite(bound) and bound > 0 and (act_space.high == bound).all() and (act_space.low == -bound).all()):
        raise BadInput(f"--env-id {env_id}: bmrl needs actions in [-b, b] with one bound b for every dimension, got "
                       f"{act_space} (gymnasium.wrappers.RescaleAction rescales them to [-1, 1])")
    if length is None:
        raise BadInput(f"--env-id {env_id} has no time limit, so an evaluation episode might never end: register it "
                       "with max_episode_steps")
    every = train + test
    return envs.Family(env_id, env_id, parameter, min(every), max(every), len(train), int(length), tuple(test))


# The paper's toy tests on its three train goals (identification, not generalization): the one family
# whose test tasks are its train tasks by design.
TESTS_ON_TRAIN = {"point"}


def refuse_test_on_train(fam: envs.Family, train: list[float], test: list[float]) -> None:
    """A test task is an MDP held out of training: one within 1e-6 of the interval's width of a train
    task is BadInput (the toy excepted)."""
    if fam.name in TESTS_ON_TRAIN or not train:
        return
    width = max(fam.high - fam.low, 1e-12)
    for task in test:
        nearest = min(train, key=lambda t: abs(t - task))
        if abs(nearest - task) <= 1e-6 * width:
            raise BadInput(f"test task {task:g} is also a train task (MDP {train.index(nearest)} of {len(train)}): a "
                           "test MDP must be held out of training; choose other train or test tasks (--mdps, "
                           "--tasks, --test-tasks, or the datasets imported)")


def file_name(family: str) -> str:
    """A family's name as part of a file or dataset name: an env id may hold ``/`` and ``:``."""
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in family)


def family_of(config: dict) -> envs.Family:
    """A run's family: a built-in one by name, or the one from any env that its config describes."""
    spec = config.get("family_spec")
    if spec is None:
        if config["family"] not in envs.FAMILIES:
            raise BadInput(f"unknown family {config['family']!r} in config.json")
        return envs.FAMILIES[config["family"]]
    try:
        return envs.Family(**{**spec, "test_tasks": tuple(spec["test_tasks"])})
    except (TypeError, KeyError):
        raise BadInput("config.json's family_spec is damaged: restore it, or start the run again") from None
