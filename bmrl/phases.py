"""The phases that train: collect (SAC online per MDP), extract (the teachers and the merged
baselines), distill (tiMe) and the oracle; evaluate and diagnose come from ``evaluation`` and
``diagnostics``. ``PHASES`` runs in that order over a run folder.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path

import numpy as np

import bcq
import sac
import tiMe
from bmrl import cluster, context_bcq
from bmrl.batched import merge_agents, select_agents
from bmrl.config import read_json
from bmrl.diagnostics import diagnose, fidelity, split_holdout
from bmrl.errors import BadInput, checked
from bmrl.evaluation import NO_ENV, MemorylessPolicy, checked_episodes, evaluate, evaluate_tasks, run_episodes
from bmrl.progress import Progress
from bmrl.run import (
    Checkpoints,
    Run,
    json_bytes,
    phase,
    refuse_diverged,
    refuse_diverged_losses,
    report_every,
    save,
    timed,
)


def rate(progress: Progress, bar, description: str) -> Callable[[int, dict], None]:
    """An algorithm file's progress callback that moves ``bar``, shows the updates/s and stops the
    training at the first loss that is not finite."""
    def on_progress(step: int, info: dict) -> None:
        refuse_diverged_losses(description, step, info)
        progress.update(bar, step, f"{info['ups']:.0f} updates/s")
    return on_progress


# --------------------------------------------------------------------------- groups of MDPs
#
# Collect, the teachers and the oracle train one model per MDP. ``--groups G`` splits the MDPs into G
# contiguous groups, each one batched model with a seed of its own, run by ``--engine`` (cluster.py).
# A group's work reads no file of the run folder and returns the files it made, which ``run_groups``
# writes with the group's mark (RUN/groups/<phase>_gXX.json) as it finishes: a run killed halfway
# redoes only the groups that are missing. Several groups' weights are then merged into the one
# batched file of all K that the later phases read.


# The collect phase's SAC agents, all K in one batched file.
COLLECTED_SAC = "collect/sac.safetensors"
# The oracle's SAC agents, one per test task.
ORACLE = "oracle/oracle.safetensors"


def group_indices(n: int, groups: int) -> list[list[int]]:
    """``n`` MDPs (or test tasks) in ``groups`` contiguous groups whose sizes differ by at most one;
    fewer groups where ``n`` is smaller."""
    return [part.tolist() for part in np.array_split(np.arange(n), min(groups, n))]


def group_jobs(run: Run, progress: Progress, key: str, description: str, parts: list[list[int]], total: int,
               make_args: Callable[[int, list[int], str], tuple], work) -> list[cluster.Job]:
    """One job per group: ``work(progress, *make_args(g, indices, shown))``, where ``shown`` is the
    group's description. In-process, a group also keeps checkpoints of its training (``total``
    steps) in the run folder, named ``key`` (one group) or ``key-gXX``."""
    jobs = []
    for g, indices in enumerate(parts):
        one = len(parts) == 1
        shown = description if one else f"{description} group {g + 1}/{len(parts)}"
        checkpoints = Checkpoints(run, progress, key if one else f"{key}-g{g:02d}", total)
        jobs.append(cluster.Job(shown, work, make_args(g, indices, shown), key=f"{key}_g{g:02d}",
                                local=lambda c=checkpoints: {"checkpoint": c, "resume": c.resume()}))
    return jobs


def run_groups(run: Run, progress: Progress, jobs: list[cluster.Job]) -> None:
    """Run the jobs that have no mark yet on the run's engine, writing each one's files as it ends."""
    todo = []
    for job in jobs:
        mark = read_json(run.path / "groups" / f"{job.key}.json", "it marks a finished group of MDPs",
                         "delete it to redo that group")
        if mark is None:
            todo.append(job)
        else:
            progress.note(f"{job.name}: already done")
            run.earlier_s += float(mark.get("spent_s", 0.0))  # a mark from before it was kept: unknown
    last_end, resumed_by_then = time.monotonic(), run.earlier_s

    def on_done(job: cluster.Job, files: dict[str, bytes]) -> None:
        nonlocal last_end, resumed_by_then
        for name, data in files.items():  # an OSError here is the phase's one line (``phase``)
            run.folder(str(Path(name).parent))
            sac.write_atomic(run.path / name, data)
        # the group's share of the phase's wall time, with what its checkpoint held from before
        now = time.monotonic()
        spent_s = now - last_end + run.earlier_s - resumed_by_then
        last_end, resumed_by_then = now, run.earlier_s
        run.folder("groups")
        run.write(f"groups/{job.key}.json", {"files": sorted(files), "spent_s": round(spent_s, 2),
                                             "finished": datetime.now().isoformat(timespec="seconds")})

    try:
        cluster.run_jobs(todo, run.engine, progress, on_done, run.ray)
    except cluster.ClusterError as e:
        raise BadInput(str(e)) from None


def group_seed(run: Run, name: str, group: int) -> int:
    """Group g's seed: its phase's plus g strides. Group 0's is the phase's own, so one group is the
    run without groups, seed for seed."""
    return run.seed(name) + run.config["group_seed_stride"] * group


def in_groups(run: Run, progress: Progress, key: str, description: str, n: int, total: int, work,
              make_args: Callable[[int, list[int], str, str], tuple], out: str, load, save_file) -> list[str]:
    """A per-MDP training in the run's groups of its ``n`` MDPs (or test tasks): group g runs
    ``work(progress, *make_args(g, indices, shown, weights))``, which returns the group's files, its
    agents' ``weights`` among them: ``out`` where one group holds all ``n``, else the group's own
    file, merged into ``out`` once every group is done. Returns the groups' weights files."""
    parts = group_indices(n, run.config["groups"])
    names = [out] if len(parts) == 1 else [f"groups/{key}_g{g:02d}.safetensors" for g in range(len(parts))]
    jobs = group_jobs(run, progress, key, description, parts, total,
                      lambda g, indices, shown: make_args(g, indices, shown, names[g]), work)
    run_groups(run, progress, jobs)
    if len(parts) > 1:
        merged = merge_agents([checked(load, run.path / name) for name in names])
        save_file(merged, run.folder(str(Path(out).parent)) / Path(out).name)
    return names


def online_sac(progress: Progress, description: str, env_id: str, parameter: str, tasks: list[float],
               settings: dict, seed: int, device: str, show_eval: bool = False, checkpoint=None, resume=None):
    """SAC from scratch on each of ``tasks`` with the collect phase's settings: (agent, buffer, curve)."""
    sac_cfg = sac.SACConfig(**settings)
    bar = progress.bar(description, sac_cfg.total_steps)
    last_eval = ""

    def on_progress(step: int, info: dict) -> None:
        nonlocal last_eval
        refuse_diverged_losses(description, info["updates"], info)
        if "eval_return" in info:
            last_eval = f"eval return {np.mean(info['eval_return']):.1f}"
        status = f"{info['sps'] * len(tasks):.0f} env steps/s"
        progress.update(bar, step, f"{status}  {last_eval}" if show_eval else status)

    env_kwargs = [{parameter: task} for task in tasks]
    return sac.train_online(env_id, env_kwargs, sac_cfg, seed, device, on_progress, checkpoint, resume)


def collect_work(progress: Progress, description: str, env_id: str, parameter: str, tasks: list[float],
                 indices: list[int], settings: dict, seed: int, device: str, run_seed: int, out: str,
                 checkpoint=None, resume=None) -> dict[str, bytes]:
    """One group of the collect phase: its MDPs' batches, their records, SAC's eval curves and its
    agents' weights (``out``)."""
    agent, buffer, curve = online_sac(progress, description, env_id, parameter, tasks, settings, seed, device,
                                      True, checkpoint, resume)
    # NaN weights would also have acted NaN into the buffers, so neither is written
    refuse_diverged("collect SAC", agent)
    files = {out: sac.agent_bytes(agent)}
    for j, (k, task) in enumerate(zip(indices, tasks)):
        batch = buffer.to_numpy(j)
        files[f"buffers/task_{k:02d}.npz"] = sac.batch_bytes(batch)
        files[f"buffers/task_{k:02d}.json"] = json_bytes({
            "env_id": env_id, "parameter": parameter, "task": task, "steps": int(len(batch["rewards"])),
            "seed": run_seed, "source": "sac online"})
        rows = "".join(f"{int(row[0])},{row[1 + j]:.6g}\n" for row in curve)
        files[f"curves/task_{k:02d}.csv"] = ("env_steps,eval_return\n" + rows).encode()
    return files


@phase("collect", note="collect: already done in {run}")
def collect(run: Run, progress: Progress) -> None:
    """Phase 0: online SAC on every train MDP; each replay buffer becomes that MDP's batch. The SAC
    agents are kept too (collect/sac.safetensors): where a test task is a train task, they are its
    oracle."""
    config = run.config
    tasks = config["train_tasks"]
    in_groups(run, progress, "collect", "collect (SAC)", len(tasks), config["phases"]["collect"]["total_steps"],
              collect_work,
              lambda g, indices, shown, out: (shown, config["env_id"], config["parameter"], [tasks[k] for k in indices],
                                              indices, config["phases"]["collect"], group_seed(run, "collect", g),
                                              config["device"], config["seed"], out),
              COLLECTED_SAC, sac.load_agent, sac.save_agent)


def train_batch_sac(progress: Progress, description: str, batches, settings: dict, max_action: float, seed: int,
                    device: str, on_chunk=None, chunks: int = 1, checkpoint=None, resume=None) -> sac.SAC:
    """Batch SAC (paper section 5.1) with a bar: one agent per given batch, trained with no env at all."""
    updates = settings["updates"]
    bar = progress.bar(description, updates)
    return sac.train_batch_agents(batches, -max_action, max_action, sac.SACConfig(**settings["sac"]), updates,
                                  seed, device, rate(progress, bar, description), on_chunk, chunks,
                                  report_every(updates), checkpoint, resume)


def train_bcq(progress: Progress, description: str, batches, settings: dict, max_action: float, seed: int,
              device: str, checkpoint=None, resume=None) -> bcq.BCQ:
    cfg = bcq.BCQConfig(**settings)
    bar = progress.bar(description, cfg.updates)
    return bcq.train(batches, max_action, cfg, seed, device, rate(progress, bar, description),
                     report_every(cfg.updates), checkpoint, resume)


def teachers_work(progress: Progress, description: str, teacher: dict, batches, max_action: float, seed: int,
                  device: str, out: str, checkpoint=None, resume=None) -> dict[str, bytes]:
    """One group of teachers (BCQ, or Batch SAC for the toy), one per MDP of the group: its weights file."""
    if teacher["kind"] == "bcq":
        agent = train_bcq(progress, description, batches, teacher["bcq"], max_action, seed, device, checkpoint,
                          resume)
        refuse_diverged("BCQ teachers", agent)
        return {out: bcq.agent_bytes(agent)}
    agent = train_batch_sac(progress, description, batches, teacher, max_action, seed, device,
                            checkpoint=checkpoint, resume=resume)
    refuse_diverged("Batch SAC teachers", agent)
    return {out: sac.agent_bytes(agent)}


@phase("extract")
def extract(run: Run, progress: Progress) -> dict:
    """Phase 1: a teacher per MDP (BCQ; Batch SAC for the toy) and the run's baselines, on the last
    ``recent_fraction`` of every batch (the teachers and the baselines alike; the baselines, as the
    distillation, without the validation MDPs). Returns each part's wall time, for phases.json."""
    config = run.config
    settings = config["phases"]["extract"]
    batches = run.teacher_batches(progress)
    _, _, max_action = run.spaces()
    teacher = settings["teacher"]
    description = f"extract: {'BCQ' if teacher['kind'] == 'bcq' else 'Batch SAC'} teachers"
    updates = teacher["bcq"]["updates"] if teacher["kind"] == "bcq" else teacher["updates"]
    agents = bcq if teacher["kind"] == "bcq" else sac
    parts_s: dict[str, float] = {}
    with timed(run, parts_s, "teachers"):
        in_groups(run, progress, "extract-teachers", description, len(batches), updates, teachers_work,
                  lambda g, indices, shown, out: (shown, teacher, [batches[k] for k in indices], max_action,
                                                  group_seed(run, "teachers", g), config["device"], out),
                  "teachers/teachers.safetensors", agents.load_agent, agents.save_agent)
    if {"batch_sac", "bcq_merged"} & set(run.baselines):
        merged = {key: np.concatenate([batches[k][key] for k in run.distilled_rows]) for key in sac.BUFFER_KEYS}
    if "batch_sac" in run.baselines:
        with timed(run, parts_s, "batch_sac"):
            merged_batch_sac(run, progress, merged, max_action)
    if "bcq_merged" in run.baselines:
        # The second context-free baseline: one BCQ with the teachers' settings, on all batches merged,
        # at the distillation's compute (a run from before equal compute: at a teacher's).
        cfg = settings.get("bcq_merged", teacher["bcq"])
        with timed(run, parts_s, "bcq_merged"):
            checkpoints = Checkpoints(run, progress, "extract-bcq_merged", cfg["updates"])
            merged_bcq = train_bcq(progress, "extract: BCQ (merged)", [merged], cfg, max_action,
                                   run.seed("bcq_merged"), config["device"], checkpoints, checkpoints.resume())
            save("merged BCQ baseline", merged_bcq, bcq.save_agent, run.folder("baselines") / "bcq_merged.safetensors")
    if "context_bcq" in run.baselines:
        with timed(run, parts_s, "context_bcq"):
            train_context_bcq(run, progress, [batches[k] for k in run.distilled_rows], max_action)
    return {"parts_s": parts_s}


def merged_batch_sac(run: Run, progress: Progress, merged: dict, max_action: float) -> None:
    """The baseline that shows MDP mis-identification: Batch SAC on all batches merged, no task
    information. Every tenth of training, its value estimate at each train task's first state is
    set against the discounted return it actually gets there (curves/batch_sac_value.csv)."""
    config = run.config
    settings = config["phases"]["extract"]["batch_sac"]
    env_kwargs = [{config["parameter"]: task} for task in config["train_tasks"]]
    rows: list[str] = []

    def value_check(updates: int, agent: sac.SAC) -> None:
        result = run_episodes(MemorylessPolicy(lambda o: agent.act(o, deterministic=True)),
                              config["env_id"], env_kwargs, 1, run.seed("value_check"), agent.config.gamma)
        first_states = np.stack([t[0] for t in result["trajectories"]])
        for task, value, disc, ret in zip(config["train_tasks"], agent.value(first_states),
                                          result["discounted_returns"][:, 0], result["returns"][:, 0]):
            rows.append(f"{updates},{task:.6g},{value:.6g},{disc:.6g},{ret:.6g}")

    checkpoints = Checkpoints(run, progress, "extract-batch_sac", settings["updates"], {"rows": rows})
    baseline = train_batch_sac(progress, "extract: Batch SAC (merged)", [merged], settings, max_action,
                               run.seed("batch_sac"), config["device"], None if run.offline else value_check, 10,
                               checkpoints, checkpoints.resume())
    save("Batch SAC baseline", baseline, sac.save_agent, run.folder("baselines") / "batch_sac.safetensors")
    if rows:  # none where the data came with no env
        run.folder("curves")
        run.write("curves/batch_sac_value.csv", "\n".join(["updates,task,value_estimate,discounted_return,return",
                                                           *rows]) + "\n")


def train_context_bcq(run: Run, progress: Progress, batches: list[dict], max_action: float) -> None:
    """The direct alternative to the distillation: tiMe's network trained by BCQ's losses end to end,
    at the distillation's settings and budget, with the teachers' BCQ settings."""
    config = run.config
    cfg = tiMe.TiMeConfig(**config["phases"]["distill"])
    checkpoints = Checkpoints(run, progress, "extract-context_bcq", cfg.updates)
    bar = progress.bar("extract: context_bcq", cfg.updates)

    def on_progress(update: int, info: dict) -> None:
        refuse_diverged_losses("context_bcq", update, info)
        progress.update(bar, update, f"critic loss {info['critic']:.3g}")

    model = context_bcq.train(batches, max_action, cfg, bcq.BCQConfig(**config["phases"]["extract"]["teacher"]["bcq"]),
                              run.seed("context_bcq"), config["device"], on_progress, report_every(cfg.updates),
                              checkpoints, checkpoints.resume())
    save("context_bcq baseline", model, context_bcq.save_model, run.folder("baselines") / "context_bcq.safetensors")


@phase("distill", needs="extract")
def distill(run: Run, progress: Progress) -> None:
    """Phase 2: tiMe distils the teachers into Q_S (G_S, xi_S) with the set encoder f and E, P, on all
    but a held-out share of each MDP's batch (of every MDP but the validation ones). Each loss
    term's curve goes to curves/distill.csv, and what the model kept of its teachers on the held-out
    share to model/fidelity.json."""
    rows = run.distilled_rows  # not the validation MDPs
    every = run.teacher_batches(progress)
    batches = [every[k] for k in rows]
    _, _, max_action = run.spaces()
    teachers = run.teachers(rows)
    cfg = tiMe.TiMeConfig(**run.config["phases"]["distill"])
    seed = run.seed("distill")
    train, held_out = split_holdout(batches, cfg.holdout_fraction, seed)
    bar = progress.bar("distill: tiMe", cfg.updates)
    curve: list[dict] = []

    def on_progress(update: int, info: dict) -> None:
        refuse_diverged_losses("distill", update, info)
        curve.append({"update": update, **info})
        progress.update(bar, update, f"{info['ups']:.0f} updates/s, Q_S loss {info['q']:.3g}")

    checkpoints = Checkpoints(run, progress, "distill", cfg.updates, {"curve": curve})
    model = tiMe.train(train, teachers, max_action, cfg, seed, run.config["device"], on_progress,
                       report_every(cfg.updates), checkpoints, checkpoints.resume())
    save("tiMe model", model, tiMe.save_model, run.folder("model") / "time.safetensors")
    columns = list(curve[0])
    run.folder("curves")
    run.write("curves/distill.csv", ",".join(columns) + "\n" + "".join(
        ",".join(f"{row[c]:.6g}" for c in columns) + "\n" for row in curve))
    kept = fidelity(model, teachers, held_out, train, [run.config["train_tasks"][k] for k in rows], seed)
    # which part of each batch it was distilled on: what diagnose must split the same way
    kept["recent_fraction"] = run.recent_fraction
    run.write("model/fidelity.json", kept)
    mean = kept["mean"]
    progress.note(f"distill: on held-out transitions Q_S picks Q_j's action at {mean['q_agreement']:.0%} of states "
                  f"(regret {mean['q_regret']:.2f} spreads); embedding -> task R² {kept['probe']['r2_buffer']:.2f}")


def oracle_work(progress: Progress, description: str, env_id: str, parameter: str, tasks: list[float],
                settings: dict, seed: int, device: str, out: str, curve_out: str, checkpoint=None,
                resume=None) -> dict[str, bytes]:
    """One group of the oracle: its SAC agents' weights and eval curves."""
    agent, _, curve = online_sac(progress, description, env_id, parameter, tasks, settings, seed, device,
                                 checkpoint=checkpoint, resume=resume)
    refuse_diverged("oracle", agent)
    rows = "".join(f"{int(row[0])},{task:.6g},{row[1 + k]:.6g}\n" for k, task in enumerate(tasks) for row in curve)
    return {out: sac.agent_bytes(agent), curve_out: ("env_steps,task,eval_return\n" + rows).encode()}


@phase("oracle")
def oracle(run: Run, progress: Progress) -> None:
    """The paper's comparison: SAC trained online from scratch on each test task, with the per-MDP
    budget of the collect phase. It is the normalized score's reference and never trains tiMe. Where
    every test task is a train task (the toy), the collect phase already did exactly that training:
    its agents are the oracle."""
    if run.offline:
        progress.note(NO_ENV.format(phase="oracle"))
        return
    config = run.config
    tasks = config["test_tasks"]
    rows = [next((j for j, train in enumerate(config["train_tasks"]) if np.isclose(task, train)), None)
            for task in tasks]
    if None not in rows and (run.path / COLLECTED_SAC).exists():
        save("oracle", select_agents(checked(sac.load_agent, run.path / COLLECTED_SAC), rows), sac.save_agent,
             run.folder("oracle") / "oracle.safetensors")
        curve = lambda j: np.loadtxt(run.path / f"curves/task_{j:02d}.csv", delimiter=",", skiprows=1, ndmin=2)  # noqa: E731
        run.write("curves/oracle.csv", "env_steps,task,eval_return\n" + "".join(
            f"{int(step)},{task:.6g},{value:.6g}\n" for task, j in zip(tasks, rows)
            for step, value in checked(curve, j)))
        progress.note("oracle: every test task is a train task, so the oracle is the collect phase's SAC on it")
        return
    curves = lambda weights: ("curves/oracle.csv" if weights == ORACLE  # noqa: E731
                              else weights.replace(".safetensors", ".csv"))
    names = in_groups(run, progress, "oracle", "oracle: SAC on the test tasks", len(tasks),
                      config["phases"]["collect"]["total_steps"], oracle_work,
                      lambda g, indices, shown, out: (shown, config["env_id"], config["parameter"],
                                                      [tasks[k] for k in indices], config["phases"]["collect"],
                                                      group_seed(run, "oracle", g), config["device"], out, curves(out)),
                      ORACLE, sac.load_agent, sac.save_agent)
    if len(names) > 1:
        rows = [row for name in names for row in (run.path / curves(name)).read_text().splitlines()[1:]]
        run.write("curves/oracle.csv", "env_steps,task,eval_return\n" + "".join(f"{row}\n" for row in rows))


PHASES = (collect, extract, distill, oracle, evaluate, diagnose)


def evaluate_run(run: Run, progress: Progress, tasks: list[float] | None = None, episodes: int | None = None,
                 with_oracle: bool = False) -> None:
    """``bmrl evaluate``: the oracle first if asked for, then records for ``tasks`` (which do not stand
    in for the evaluate phase), or else the evaluate phase again."""
    checked_episodes(episodes, run.config)
    if with_oracle and not run.offline:  # the oracle's training is long: not for a run with nothing to test
        run.require("distill")
    if with_oracle:
        oracle(run, progress)
    if tasks:
        evaluate_tasks(run, progress, tasks, episodes)
    else:
        evaluate(run, progress, again=True, episodes=episodes)
