"""Zero-shot evaluation: the task sets and their splits, each method's policy, and the rollouts
whose returns go to eval/results.json.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

import bcq
import sac
import tiMe
from bmrl import context_bcq, report
from bmrl.config import MAX_EPISODES
from bmrl.errors import BadInput, checked
from bmrl.families import MAX_TASKS, family_of
from bmrl.progress import Progress
from bmrl.run import Run, acting, phase, timed

NO_ENV = ("{phase}: the data came with no env to roll out in, so nothing to do; what can be measured offline, "
          "what the distillation kept of its teachers on held-out transitions and the embedding probe, is in "
          "model/fidelity.json (bmrl report)")


def checked_episodes(episodes: int | None, config: dict) -> int:
    """Episodes per task: the preset's unless given, within [1, MAX_EPISODES]."""
    if episodes is None:
        return config["phases"]["evaluate"]["episodes"]
    if not 1 <= episodes <= MAX_EPISODES:
        raise BadInput(f"--episodes must be in [1, {MAX_EPISODES}], got {episodes}")
    return episodes


# The policies a score is measured against: rolled out more often where the preset says so, since
# every cell of a method's score divides by them.
REFERENCES = ("teacher", "oracle", "random")


def method_episodes(method: str, episodes: int | None, config: dict) -> int:
    """Episodes per task for ``method``: ``episodes`` where given, else the preset's (its reference
    episodes for the references)."""
    if episodes is not None:
        return checked_episodes(episodes, config)
    settings = config["phases"]["evaluate"]
    return settings.get("reference_episodes", settings["episodes"]) if method in REFERENCES else settings["episodes"]


def sweep_tasks(config: dict) -> list[float]:
    """Unseen tasks across the whole interval: the midpoints between neighbouring train tasks."""
    train = np.sort(np.asarray(config["train_tasks"], dtype=np.float64))
    return ((train[:-1] + train[1:]) / 2).tolist()


def evaluation_tasks(config: dict, tasks: list[float] | None = None) -> list[float]:
    """``tasks``, checked against the family's interval (default: train, test and sweep tasks), sorted
    and without repeats."""
    fam = family_of(config)
    if tasks:
        if len(tasks) > MAX_TASKS:
            raise BadInput(f"at most {MAX_TASKS} tasks per evaluation, got {len(tasks)}")
        outside = [t for t in tasks if not fam.contains(t)]
        if outside:
            raise BadInput(f"task {outside[0]:g} is outside {fam.name}'s interval [{fam.low:g}, {fam.high:g}]")
    else:
        tasks = config["train_tasks"] + config["test_tasks"] + sweep_tasks(config)
    unique: list[float] = []
    for task in sorted(tasks):
        if not unique or not np.isclose(task, unique[-1]):
            unique.append(float(task))
    return unique


class EmbeddingLog:
    """tiMe's zero-shot agent, keeping every embedding it acts on (not the zero vector that opens
    an episode) and the episode's step it acted at, for the embedding and identification figures."""

    def __init__(self, agent: tiMe.ZeroShotAgent):
        self.agent, self.env_index, self.embeddings, self.step = agent, [], [], []
        self.steps = np.zeros(agent.n, dtype=np.int64)  # transitions seen in each env's episode

    def act(self, obs: np.ndarray) -> np.ndarray:
        informed = self.agent.informed().cpu().numpy()
        actions = self.agent.act(obs)
        self.env_index.append(np.flatnonzero(informed))
        self.embeddings.append(self.agent.last_embedding.cpu().numpy()[informed])
        self.step.append(self.steps[informed])
        return actions

    def observe(self, obs, actions, rewards, next_obs, episode_over) -> None:
        self.agent.observe(obs, actions, rewards, next_obs, episode_over)
        self.steps = np.where(episode_over, 0, self.steps + 1)


def split_of(task: float, config: dict) -> str:
    if any(np.isclose(task, config.get("validation_tasks", []))):
        return "validation"  # a train MDP with data and a teacher, held out of the distillation
    if any(np.isclose(task, config["train_tasks"])):
        return "train"
    return "test" if any(np.isclose(task, config["test_tasks"])) else "sweep"


def rows_of(tasks: list[float], among: list[float]) -> list[int]:
    """For each task, the index of the same task in ``among`` (one agent per task there)."""
    return [int(np.argmin(np.abs(np.asarray(among) - t))) for t in tasks]


class MemorylessPolicy:
    """A policy with no context (teachers, baselines, random) in the same interface."""

    def __init__(self, act: Callable[[np.ndarray], np.ndarray]):
        self.act = act

    def observe(self, *args) -> None:
        pass


def run_episodes(policy, env_id: str, env_kwargs: list[dict], episodes: int, seed: int,
                 gamma: float = 0.99) -> dict:
    """Roll ``policy`` out on N MDPs stepped together, ``episodes`` episodes each. Returns
    undiscounted and discounted returns [N, episodes], each env's first-episode trajectory of
    observations and, where the env reports it, the mean forward velocity [N, episodes]."""
    envs = sac.make_vector_env(env_id, env_kwargs)
    n = len(env_kwargs)
    obs, _ = envs.reset(seed=seed)
    # A policy that samples from torch's global generator (BCQ's candidates) acts the same whatever
    # ran before in this process: an evaluation is a function of its seed alone.
    torch.manual_seed(seed)
    returns, discounted, velocities = (np.zeros((n, episodes)) for _ in range(3))
    running, running_discounted, speed, steps = (np.zeros(n) for _ in range(4))
    finished = np.zeros(n, dtype=int)
    trajectories = [[obs[i].copy()] for i in range(n)]
    has_velocity = False
    while (finished < episodes).any():
        actions = policy.act(obs)
        next_obs, rewards, terminations, truncations, infos = envs.step(actions)
        over = terminations | truncations
        true_next = next_obs.copy()
        if "_final_obs" in infos:
            for i in np.flatnonzero(infos["_final_obs"]):
                true_next[i] = infos["final_obs"][i]
        policy.observe(obs, actions, rewards, true_next, over)
        running += rewards
        running_discounted += gamma ** steps * rewards
        steps += 1
        # An env that just ended reports its last step in final_info (SAME_STEP autoreset).
        velocity = np.asarray(infos.get("x_velocity", np.zeros(n)), dtype=np.float64)
        final = infos.get("final_info", {})
        if "x_velocity" in final:
            velocity = np.where(final["_x_velocity"], final["x_velocity"], velocity)
            has_velocity = True
        has_velocity = has_velocity or "x_velocity" in infos
        speed += velocity
        for i in range(n):
            if finished[i] == 0:
                trajectories[i].append(true_next[i].copy())
            if over[i]:
                if finished[i] < episodes:
                    e = finished[i]
                    returns[i, e], discounted[i, e] = running[i], running_discounted[i]
                    velocities[i, e] = speed[i] / steps[i]
                    finished[i] += 1
                running[i] = running_discounted[i] = speed[i] = steps[i] = 0.0
        obs = next_obs
    envs.close()
    out = {"returns": returns, "discounted_returns": discounted,
           "trajectories": [np.asarray(t) for t in trajectories]}
    if has_velocity:
        out["mean_velocity"] = velocities
    return out


def random_policy(rng: np.random.Generator, max_action: float, act_dim: int) -> MemorylessPolicy:
    """Uniform random actions: the floor every normalized score starts from."""
    return MemorylessPolicy(lambda o: rng.uniform(-max_action, max_action, (len(o), act_dim)))


def evaluation_methods(run: Run, tasks: list[float], seed: int) -> tuple[dict, sac.SAC | None]:
    """Each method's policy and the tasks it is evaluated on (the teachers and the oracle only on
    the tasks they were trained on; tiMe and the run's baselines everywhere), and the Batch SAC
    baseline itself where the run has it, whose value estimates are recorded too."""
    config = run.config
    _, act_dim, max_action = run.spaces()
    model = run.model()
    teachers = run.teachers()
    seen = [t for t in tasks if split_of(t, config) in ("train", "validation")]
    seen_rows = rows_of(seen, config["train_tasks"])
    rng = np.random.default_rng(seed)
    methods = {
        "tiMe": (EmbeddingLog(tiMe.ZeroShotAgent(model, len(tasks), seed)), tasks),
        "teacher": (MemorylessPolicy(lambda o: teachers.act(o, seen_rows)), seen),
    }
    batch_sac_agent = None
    if "batch_sac" in run.baselines:
        batch_sac_agent = run.weights("Batch SAC baseline", "baselines/batch_sac.safetensors", sac.load_agent, 1)
        methods["batch_sac"] = (MemorylessPolicy(lambda o: batch_sac_agent.act(o, deterministic=True)), tasks)
    if "bcq_merged" in run.baselines:
        bcq_merged = run.weights("merged BCQ baseline", "baselines/bcq_merged.safetensors", bcq.load_agent, 1)
        methods["bcq_merged"] = (MemorylessPolicy(bcq_merged.act), tasks)
    if "context_bcq" in run.baselines:
        alternative = run.model("context_bcq baseline", "baselines/context_bcq.safetensors", context_bcq.load_model)
        methods["context_bcq"] = (tiMe.ZeroShotAgent(alternative, len(tasks), seed), tasks)
    if "oracle" in run.done():
        oracle = run.weights("oracle", "oracle/oracle.safetensors", tiMe.load_teachers, len(config["test_tasks"]))
        tested = [t for t in tasks if any(np.isclose(t, config["test_tasks"]))]
        tested_rows = rows_of(tested, config["test_tasks"])
        methods["oracle"] = (MemorylessPolicy(lambda o: oracle.act(o, tested_rows)), tested)
    methods["random"] = (random_policy(rng, max_action, act_dim), tasks)
    return methods, batch_sac_agent


def evaluate_tasks(run: Run, progress: Progress, tasks: list[float] | None = None, episodes: int | None = None,
                   parts_s: dict[str, float] | None = None) -> list[dict]:
    """Zero-shot evaluation of tiMe and the baselines on ``tasks`` (default: train, test and sweep
    tasks, with tiMe's embeddings logged too); merges its records into eval/results.json. Each
    method's rollout time goes to ``parts_s``."""
    if run.offline:
        raise BadInput(NO_ENV.format(phase="evaluate").replace("so nothing to do", "so no task to roll out in"))
    run.require("distill")
    config = run.config
    default_tasks = not tasks
    tasks = evaluation_tasks(config, tasks)
    if episodes is not None:
        checked_episodes(episodes, config)
    parts_s = {} if parts_s is None else parts_s
    seed = run.seed("evaluate")
    methods, batch_sac_agent = evaluation_methods(run, tasks, seed)
    # the files this merges into, read before anything is rolled out: a damaged one stops it here
    old = checked(report.load_results, run.path)
    # the toy's trajectories are positions on its plane, worth a picture
    positions = config["family"] == "point"
    old_trajectories = checked(report.load_eval_arrays, run.path, "trajectories") if positions else {}
    bar = progress.bar("evaluate", len(methods))
    records, trajectories = [], {}
    # how tiMe acted, in each of its records: config.json's acting settings may change between evaluations
    acted = acting(methods["tiMe"][0].agent.model)
    for method, (policy, method_tasks) in methods.items():
        progress.update(bar, status=method)
        if not method_tasks:
            progress.advance(bar)
            continue
        env_kwargs = [{config["parameter"]: t} for t in method_tasks]
        with timed(run, parts_s, method):
            result = run_episodes(policy, config["env_id"], env_kwargs, method_episodes(method, episodes, config), seed)
        for i, task in enumerate(method_tasks):
            returns = result["returns"][i]
            record = {"method": method, "task": float(task), "split": split_of(task, config),
                      "episodes": len(returns), "return_mean": float(returns.mean()),
                      "return_std": float(returns.std()), "returns": returns.tolist(),
                      "discounted_return_mean": float(result["discounted_returns"][i].mean())}
            if "mean_velocity" in result:
                record["mean_velocity"] = float(result["mean_velocity"][i].mean())
            if method == "tiMe":
                record["acting"] = acted
            if method == "batch_sac":
                record["value_estimate"] = float(batch_sac_agent.value(result["trajectories"][i][:1])[0])
            records.append(record)
            if positions:
                trajectories[f"{method}/{task:.6g}"] = result["trajectories"][i]
        progress.advance(bar)
    run.folder("eval")
    fresh = {(r["method"], round(r["task"], 9)) for r in records}
    merged = [r for r in old if (r["method"], round(r["task"], 9)) not in fresh] + records
    run.write("eval/results.json", sorted(merged, key=lambda r: (r["method"], r["task"])))
    if trajectories:
        run.write("eval/trajectories.npz", {**old_trajectories, **trajectories})
    log = methods["tiMe"][0]
    if default_tasks and log.embeddings:
        run.write("eval/embeddings.npz", {"tasks": np.asarray(tasks), "task_index": np.concatenate(log.env_index),
                                          "embeddings": np.concatenate(log.embeddings),
                                          "step": np.concatenate(log.step)})
    return merged


@phase("evaluate", needs="distill")
def evaluate(run: Run, progress: Progress, episodes: int | None = None) -> dict | None:
    """The evaluate phase: ``evaluate_tasks`` on the default tasks (records for other tasks, from
    ``evaluate_tasks`` alone, do not stand in for it). Returns each method's rollout time."""
    if run.offline:
        progress.note(NO_ENV.format(phase="evaluate"))
        return None
    parts_s: dict[str, float] = {}
    evaluate_tasks(run, progress, None, episodes, parts_s)
    return {"parts_s": parts_s}
