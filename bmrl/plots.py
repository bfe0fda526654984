"""The figures of a run, drawn from its files alone into RUN/plots/ (PNG). Nothing here trains or
acts; a damaged file raises ValueError, and a figure is written whole or not at all.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from bmrl.report import (  # noqa: E402
    METHOD_ORDER,
    embedding_pc1,
    load_eval_arrays,
    load_json,
    load_results,
    score_rows,
    teacher_references,
)


def save(fig, path: Path) -> Path:
    """A figure drawn whole or not at all: a failed write (disk full) leaves the old PNG and no
    temp file behind."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path


def plot_returns(run: Path, out: Path) -> Path | None:
    """Mean return (± std over episodes) of every method against the task parameter; open markers
    are tasks unseen in training."""
    rows = score_rows(run)
    if not rows:
        return None
    methods = [m for m in METHOD_ORDER if any(r["method"] == m for r in rows)]
    fig, ax = plt.subplots(figsize=(7, 4))
    for method in methods:
        got = sorted((r for r in rows if r["method"] == method), key=lambda r: r["task"])
        line = ax.errorbar([r["task"] for r in got], [r["return_mean"] for r in got],
                           yerr=[r["return_std"] for r in got], marker="o", ms=4, capsize=2, label=method,
                           ls="none" if method == "oracle" else "-")  # the oracle exists at the test tasks only
        unseen = [r for r in got if r["split"] != "train"]
        ax.plot([r["task"] for r in unseen], [r["return_mean"] for r in unseen], "o", ms=9, mfc="none",
                color=line[0].get_color())
    ax.set_xlabel(json.loads((run / "config.json").read_text())["parameter"])
    ax.set_ylabel("episode return")
    ax.set_title(f"zero-shot returns ({run.name})")
    ax.legend(fontsize=8)
    return save(fig, out / "returns.png")


def plot_sac_curves(run: Path, out: Path) -> Path | None:
    """Phase 0's learning curves: the SAC that produced each MDP's batch."""
    files = sorted((run / "curves").glob("task_*.csv"))
    if not files:
        return None
    config = json.loads((run / "config.json").read_text())
    fig, ax = plt.subplots(figsize=(6, 4))
    for path, task in zip(files, config["train_tasks"]):
        curve = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        ax.plot(curve[:, 0], curve[:, 1], label=f"{task:.3g}")
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return")
    ax.set_title("SAC on each train MDP (phase 0)")
    if len(files) <= 10:
        ax.legend(fontsize=8, title=config["parameter"])
    return save(fig, out / "sac_curves.png")


def plot_trajectories(run: Path, out: Path) -> Path | None:
    """Figure 2 (middle, right): where Batch SAC and tiMe go in each toy MDP."""
    trajectories = load_eval_arrays(run, "trajectories")
    if not trajectories:
        return None
    methods = [m for m in ("batch_sac", "tiMe", "teacher") if any(k.startswith(m + "/") for k in trajectories)]
    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 4), squeeze=False)
    for ax, method in zip(axes[0], methods):
        for key, trajectory in trajectories.items():
            if not key.startswith(method + "/"):
                continue
            angle = float(key.split("/")[1])
            line, = ax.plot(trajectory[:, 0], trajectory[:, 1], "-", alpha=0.8)
            ax.plot(10 * np.cos(angle), 10 * np.sin(angle), "x", color=line.get_color(), ms=10, mew=2)
            ax.plot(trajectory[-1, 0], trajectory[-1, 1], "o", color=line.get_color(), mfc="none", ms=9)
        ax.plot(0, 0, "ko")
        circle = np.linspace(0, np.pi, 100)
        ax.plot(10 * np.cos(circle), 10 * np.sin(circle), ":", color="grey", lw=0.8)
        ax.set_aspect("equal")
        ax.set_title(f"{method}: x goal, o final position")
    return save(fig, out / "trajectories.png")


def plot_batch_sac_value(run: Path, out: Path) -> Path | None:
    """Figure 2 (left): Batch SAC's value estimate at the first state against what it earns."""
    path = run / "curves" / "batch_sac_value.csv"
    if not path.exists():
        return None
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    tasks = sorted(set(data[:, 1]))
    tiMe = {r["task"]: r["discounted_return_mean"] for r in load_results(run) if r["method"] == "tiMe"}
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3.6), squeeze=False, sharey=True)
    for ax, task in zip(axes[0], tasks):
        rows = data[np.isclose(data[:, 1], task)]
        ax.plot(rows[:, 0], rows[:, 2], "--", label="Batch SAC estimate Q(s0, π(s0))")
        ax.plot(rows[:, 0], rows[:, 3], "-", label="Batch SAC actual discounted return")
        near = [v for t, v in tiMe.items() if np.isclose(t, task, atol=1e-4)]
        if near:
            ax.axhline(near[0], color="green", ls=":", label="tiMe actual discounted return")
        ax.set_title(f"task {task:.3g}")
        ax.set_xlabel("Batch SAC updates")
    axes[0, 0].set_ylabel("discounted return from s0")
    axes[0, 0].legend(fontsize=7)
    return save(fig, out / "batch_sac_value.png")


def plot_oracle_curves(run: Path, out: Path) -> Path | None:
    """Figure 3: the oracle's return against its env steps on each test task, the zero-shot
    returns of tiMe and the baselines as horizontal lines (they spend no steps on that task)."""
    path = run / "curves" / "oracle.csv"
    if not path.exists():
        return None
    curve = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    records = load_results(run)
    tasks = sorted(set(curve[:, 1]))
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        rows = curve[np.isclose(curve[:, 1], task)]
        ax.plot(rows[:, 0], rows[:, 2], "k-", label="SAC from scratch (oracle)")
        for method, style in (("tiMe", "-"), ("context_bcq", (0, (5, 1, 1, 1))), ("batch_sac", "--"),
                              ("bcq_merged", "-."), ("random", ":")):
            got = [r for r in records if r["method"] == method and np.isclose(r["task"], task, atol=1e-4)]
            if got:
                ax.axhline(got[0]["return_mean"], ls=style, lw=1.5, color=f"C{METHOD_ORDER.index(method)}",
                           label=f"{method} (zero-shot)")
        ax.set_title(f"test task {task:.4g}")
        ax.set_xlabel("oracle's env steps on this task")
    axes[0, 0].set_ylabel("episode return")
    axes[0, 0].legend(fontsize=7)
    return save(fig, out / "oracle_curves.png")


def plot_velocity_sweep(run: Path, out: Path) -> Path | None:
    """Achieved mean forward velocity against the target, over train, test and sweep tasks (families
    whose task is a target velocity; halfcheetah-mass reports a velocity but has no target)."""
    config = json.loads((run / "config.json").read_text())
    records = [r for r in load_results(run) if "mean_velocity" in r]
    if not records or config["parameter"] != "target_velocity":
        return None
    fig, ax = plt.subplots(figsize=(5.5, 5))
    low, high = min(config["train_tasks"]), max(config["train_tasks"])
    ax.plot([low, high], [low, high], color="grey", lw=1, label="target")
    for method in METHOD_ORDER:
        got = sorted((r for r in records if r["method"] == method), key=lambda r: r["task"])
        if got and method != "random":
            ax.plot([r["task"] for r in got], [r["mean_velocity"] for r in got], "o-" if len(got) > 3 else "o",
                    ms=3.5, lw=1, color=f"C{METHOD_ORDER.index(method)}", label=method)
    ax.plot(config["train_tasks"], np.full(len(config["train_tasks"]), low), "|", color="k", ms=12,
            label="train tasks")
    ax.set_xlabel(f"target {config['parameter']}")
    ax.set_ylabel("achieved mean velocity")
    ax.set_title("velocity sweep (unseen tasks between the ticks)")
    ax.legend(fontsize=8)
    return save(fig, out / "velocity_sweep.png")


def plot_parameter_sweep(run: Path, out: Path) -> Path | None:
    """The velocity sweep's analogue for families whose task is not a target velocity (the
    thermostat's building, halfcheetah-mass's scale), across the whole interval (train, test and
    sweep tasks): left, each method's return against the task parameter, the teachers' return
    interpolated between train tasks as the reference line; right, the task parameter that tiMe
    identified (the fidelity file's linear probe from embedding to task, fitted on buffer contexts,
    applied to the embeddings tiMe acted on) against the true one. Where the task changes the
    dynamics, the right panel is the encoder reading the MDP from (s, a, s') alone."""
    config = json.loads((run / "config.json").read_text())
    records = load_results(run)
    if not records or config["parameter"] == "target_velocity":
        return None
    fig, (returns_ax, identified_ax) = plt.subplots(1, 2, figsize=(11, 4.2))
    teachers = teacher_references(records)
    if teachers:
        tasks = sorted(teachers)
        returns_ax.plot(tasks, [teachers[t] for t in tasks], color="grey", lw=1, label="teachers (interpolated)")
    for method in METHOD_ORDER:
        got = sorted((r for r in records if r["method"] == method and method != "teacher"), key=lambda r: r["task"])
        if got:
            returns_ax.plot([r["task"] for r in got], [r["return_mean"] for r in got], "o-" if len(got) > 3 else "o",
                            ms=3.5, lw=1, color=f"C{METHOD_ORDER.index(method)}", label=method)
    returns_ax.plot(config["train_tasks"], np.full(len(config["train_tasks"]), min(r["return_mean"] for r in records)),
                    "|", color="k", ms=12, label="train tasks")
    returns_ax.set_xlabel(config["parameter"])
    returns_ax.set_ylabel("episode return")
    returns_ax.set_title("return (unseen tasks between the ticks)")
    returns_ax.legend(fontsize=7)
    fidelity = load_json(run, "model/fidelity.json") or {}
    logged = load_eval_arrays(run, "embeddings", ("tasks", "task_index", "embeddings"))
    low, high = min(config["train_tasks"]), max(config["train_tasks"])
    identified_ax.plot([low, high], [low, high], color="grey", lw=1, label="true")
    if logged and "probe" in fidelity:
        probe = fidelity["probe"]
        identified = logged["embeddings"] @ np.asarray(probe["weights"]) + probe["bias"]
        for seen, marker, label in ((True, "o", "train task"), (False, "s", "unseen task")):
            index = [i for i, t in enumerate(logged["tasks"]) if (logged["task_index"] == i).any()
                     and bool(np.isclose(t, config["train_tasks"]).any()) == seen]
            if index:
                identified_ax.errorbar(logged["tasks"][index],
                                       [identified[logged["task_index"] == i].mean() for i in index],
                                       yerr=[identified[logged["task_index"] == i].std() for i in index],
                                       fmt=marker, ms=4, capsize=2, label=label, mfc=None if seen else "none")
    identified_ax.set_xlabel(f"true {config['parameter']}")
    identified_ax.set_ylabel(f"identified {config['parameter']}")
    identified_ax.set_title("embedding's linear probe, mean ± std over steps")
    identified_ax.legend(fontsize=7)
    return save(fig, out / "parameter_sweep.png")


def plot_embedding(run: Path, out: Path) -> Path | None:
    """The inferred MDP embedding's first principal component against the true task parameter:
    mean and std over the steps of tiMe's evaluation episodes."""
    pc1 = embedding_pc1(run)
    if pc1 is None:
        return None
    config = json.loads((run / "config.json").read_text())
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for seen, marker, label in ((True, "o", "train task"), (False, "s", "unseen task")):
        at = pc1["seen"] == seen
        if at.any():
            ax.errorbar(pc1["tasks"][at], pc1["means"][at], yerr=pc1["stds"][at], fmt=marker, ms=4, capsize=2,
                        label=label, mfc="none" if not seen else None)
    ax.set_xlabel(config["parameter"])
    ax.set_ylabel(f"embedding PC1 ({pc1['explained']:.0%} of variance)")
    ax.set_title("tiMe's inferred MDP embedding")
    ax.legend(fontsize=8)
    return save(fig, out / "embedding.png")


def plot_identification(run: Path, out: Path, shown: int = 4) -> Path | None:
    """tiMe naming its MDP as it acts: on up to ``shown`` unseen tasks (the test tasks, else the
    sweep's), the task value that the embedding names (the fidelity file's linear probe) against the
    step of the episode, the mean over the evaluation's episodes, the true value as a dashed line."""
    config = json.loads((run / "config.json").read_text())
    fidelity = load_json(run, "model/fidelity.json") or {}
    logged = load_eval_arrays(run, "embeddings")
    if "step" not in logged or "probe" not in fidelity:
        return None
    tasks = logged["tasks"]
    unseen = [i for i, t in enumerate(tasks) if not np.isclose(t, config["train_tasks"]).any()]
    tested = [i for i in unseen if np.isclose(tasks[i], config["test_tasks"]).any()] or unseen
    if not tested:
        return None
    spread = np.linspace(0, len(tested) - 1, min(shown, len(tested))).round().astype(int)
    tested = [tested[j] for j in np.unique(spread)]
    named = logged["embeddings"] @ np.asarray(fidelity["probe"]["weights"]) + fidelity["probe"]["bias"]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for colour, i in enumerate(tested):
        at = logged["task_index"] == i
        steps = np.unique(logged["step"][at])
        means = [named[at & (logged["step"] == step)].mean() for step in steps]
        ax.plot(steps, means, color=f"C{colour}", lw=1.2, label=f"{config['parameter']} {tasks[i]:.4g}")
        ax.axhline(tasks[i], color=f"C{colour}", ls="--", lw=0.8)
    if logged["step"].max() > 100:
        ax.set_xscale("log")
    ax.set_xlabel("step of the episode (transitions in the context)")
    ax.set_ylabel(f"{config['parameter']} named by the embedding")
    ax.set_title("tiMe identifying unseen MDPs (dashed: the true value)")
    ax.legend(fontsize=8)
    return save(fig, out / "identification.png")


def plot_distill_losses(run: Path, out: Path) -> Path | None:
    """Each loss term of Algorithm 1 over the distillation's updates (log scale), from
    curves/distill.csv, with the learning rate on a second axis."""
    path = run / "curves" / "distill.csv"
    if not path.exists():
        return None
    header = path.read_text().splitlines()[0].split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, name in enumerate(header):
        if name not in ("update", "lr", "ups"):
            ax.plot(data[:, 0], data[:, i], label=name)
    ax.set_yscale("log")
    ax.set_xlabel("distillation update")
    ax.set_ylabel("loss term (standardised units), mean since the last point")
    if "lr" in header:
        twin = ax.twinx()
        twin.plot(data[:, 0], data[:, header.index("lr")], "k:", lw=1)
        twin.set_ylim(0, 1.1 * data[:, header.index("lr")].max())
        twin.set_ylabel("learning rate (dotted)")
    ax.legend(fontsize=8)
    ax.set_title(f"tiMe distillation ({run.name})")
    return save(fig, out / "distill_losses.png")


def make_plots(run: Path) -> list[Path]:
    out = run / "plots"
    out.mkdir(exist_ok=True)
    drawn = [plot(run, out) for plot in (plot_returns, plot_oracle_curves, plot_velocity_sweep, plot_parameter_sweep,
                                         plot_embedding, plot_identification, plot_sac_curves, plot_trajectories,
                                         plot_batch_sac_value, plot_distill_losses)]
    return [p for p in drawn if p is not None]
