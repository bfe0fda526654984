"""The scores and tables of a run, from its files alone; imports nothing from the project.

Reads ``eval/results.json``, ``eval/*.npz``, ``eval/diagnosis.json`` and ``model/fidelity.json``;
the tables are plain data (``Table``) for ``cli.py`` to draw with Rich, the figures are ``plots.py``'s.
Nothing here trains or acts. A damaged file raises ValueError.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

METHOD_ORDER = ["tiMe", "teacher", "oracle", "batch_sac", "bcq_merged", "context_bcq", "random"]
# The comparisons a run may train beside tiMe (``--baselines``); the last two need BCQ teachers.
BASELINES = ("batch_sac", "bcq_merged", "context_bcq")


@dataclass
class Column:
    header: str
    justify: str = "left"


@dataclass
class Table:
    """A table as data: column heads, rows of cells (a bold one is a total), a caption. ``cli.py``
    draws it with Rich; a script or a notebook reads ``rows`` or ``cells(header)``."""
    title: str
    caption: str = ""
    columns: list[Column] = field(default_factory=list)
    rows: list[list[str]] = field(default_factory=list)
    bold: list[bool] = field(default_factory=list)

    def add_column(self, header: str, justify: str = "left") -> None:
        self.columns.append(Column(header, justify))

    def add_row(self, *cells: str, bold: bool = False) -> None:
        self.rows.append(list(cells))
        self.bold.append(bold)

    def cells(self, header: str) -> list[str]:
        at = [column.header for column in self.columns].index(header)
        return [row[at] for row in self.rows]


def usable_baselines(teacher_kind: str) -> list[str]:
    return [name for name in BASELINES if teacher_kind == "bcq" or name == "batch_sac"]


def missing_comparisons(rows: list[dict], config: dict) -> list[str]:
    """The baselines the run's teachers allow that it has no results of (left out by ``--baselines``,
    or a run from before they existed)."""
    have = {row["method"] for row in rows}
    return [name for name in usable_baselines(config["phases"]["extract"]["teacher"]["kind"]) if name not in have]


def families_table(families) -> Table:
    """The task families (``envs.Family``): env id, task parameter, interval, default N, test tasks."""
    table = Table(title="bmrl task families")
    for column in ("family", "env id", "parameter", "interval", "train N", "steps", "test tasks"):
        table.add_column(column)
    for fam in families:
        table.add_row(fam.name, fam.env_id, fam.parameter, f"[{fam.low:g}, {fam.high:.4g}]", str(fam.default_mdps),
                      str(fam.episode_length), ", ".join(f"{t:.4g}" for t in fam.test_tasks))
    return table


def load_results(run: Path) -> list[dict]:
    """The records of eval/results.json ([] before any evaluation); ValueError if it is damaged."""
    path = run / "eval" / "results.json"
    if not path.exists():
        return []
    try:
        records = json.loads(path.read_text())
        for r in records:
            float(r["task"]), float(r["return_mean"]), float(r["return_std"]), str(r["method"]), str(r["split"])
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{path}: not a bmrl results file ({e})") from None
    return records


def load_eval_arrays(run: Path, name: str, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """eval/<name>.npz as a dict ({} if absent; only ``keys`` if given); ValueError if it is damaged."""
    path = run / "eval" / f"{name}.npz"
    if not path.exists():
        return {}
    try:
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in (keys or data.files)}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path}: not a readable {name} file ({e})") from None


def normalized_score(value: float, random: float, reference: float) -> float | None:
    """(R - R_random) / (R_reference - R_random); None when the reference is no better than random."""
    if reference - random <= 1e-9:
        return None
    return (value - random) / (reference - random)


# A task whose teachers beat random by less than this share of their median margin over the train
# tasks gets no score against them: there a ratio divides by noise (docs/diagnosis.md).
TEACHER_FLOOR = 0.1


def score_rows(run: Path) -> list[dict]:
    """One row per (method, task) with its normalized score. The reference is the oracle (SAC
    from scratch on that task) where the run has one, else the task's own teacher;
    sweep tasks have neither and get no score. ``vs_teachers`` is the score against the teachers'
    return at that task (``teacher_references``), on every task inside the train tasks' span where
    the teachers beat random by at least ``TEACHER_FLOOR`` of their median margin; ``unscored``
    says why a task inside a split has none. Each row keeps the returns its scores divide
    (``random_return``, ``reference_return``, ``teachers_return``) for the ratio of sums.
    Where an oracle task has no teacher of its own, a "teacher" row marked ``interpolated`` holds
    that interpolated return, scored against the oracle: the ceiling that a distillation which
    kept everything of its teachers would reach there."""
    records = load_results(run)
    by_key = {(r["method"], round(r["task"], 9)): r for r in records}
    teachers = teacher_references(records)
    margins = [teachers[key] - by_key[("random", key)]["return_mean"] for key in teachers
               if ("random", key) in by_key and ("teacher", key) in by_key]
    floor = TEACHER_FLOOR * float(np.median(margins)) if margins else 0.0
    rows = []
    for record in records:
        key = round(record["task"], 9)
        random = by_key.get(("random", key))
        reference = by_key.get(("oracle", key)) or by_key.get(("teacher", key))
        score = vs_teachers = unscored = None
        if random and reference:
            score = normalized_score(record["return_mean"], random["return_mean"], reference["return_mean"])
        if not random:
            unscored = "no random return"
        elif key not in teachers:
            unscored = "outside the train tasks' span"
        elif teachers[key] - random["return_mean"] < floor:
            unscored = f"teachers within {TEACHER_FLOOR:g} of their median margin over random"
        else:
            vs_teachers = normalized_score(record["return_mean"], random["return_mean"], teachers[key])
        rows.append({**record, "normalized": score, "reference": reference["method"] if reference else None,
                     "vs_teachers": vs_teachers, "unscored": unscored,
                     "random_return": random["return_mean"] if random else None,
                     "reference_return": reference["return_mean"] if reference else None,
                     "teachers_return": teachers.get(key)})
        if record["method"] == "oracle" and ("teacher", key) not in by_key and key in teachers and random:
            rows.append({"method": "teacher", "task": record["task"], "split": record["split"], "interpolated": True,
                         "return_mean": teachers[key], "return_std": 0.0, "reference": "oracle", "vs_teachers": 1.0,
                         "normalized": normalized_score(teachers[key], random["return_mean"], record["return_mean"]),
                         "unscored": None, "random_return": random["return_mean"],
                         "reference_return": record["return_mean"], "teachers_return": teachers[key]})
    rank = {m: i for i, m in enumerate(METHOD_ORDER)}
    return sorted(rows, key=lambda r: (rank.get(r["method"], len(rank)), r["task"]))


def teacher_references(records: list[dict]) -> dict[float, float]:
    """Teacher return at every evaluated task: its own on a train task, linear between the
    neighbouring train tasks' elsewhere (so a sweep task has a reference, and a weak oracle cannot
    hide a weak tiMe); none outside the train tasks' span."""
    train = sorted((r["task"], r["return_mean"]) for r in records if r["method"] == "teacher")
    if not train:
        return {}
    xs, ys = np.array([t for t, _ in train]), np.array([v for _, v in train])
    return {round(r["task"], 9): float(np.interp(r["task"], xs, ys)) for r in records
            if xs[0] - 1e-9 <= r["task"] <= xs[-1] + 1e-9}


def seed_scores(runs: list[Path], tasks: list[float]) -> dict[str, dict[float, list[float]]]:
    """Normalized score per method and task, one value per run (seed) that has it."""
    scores: dict[str, dict[float, list[float]]] = {}
    for run in runs:
        for row in score_rows(run):
            task = next((t for t in tasks if np.isclose(t, row["task"])), None)
            if task is not None and row["normalized"] is not None:
                scores.setdefault(row["method"], {}).setdefault(task, []).append(row["normalized"])
    rank = {m: i for i, m in enumerate(METHOD_ORDER)}
    return dict(sorted(scores.items(), key=lambda item: rank.get(item[0], len(rank))))


NORMALIZED = ("normalized = (R - R_random) / (R_reference - R_random); a split's score: the ratio of sums "
              "Σ(R - R_random) / Σ(R_ref - R_random) over its tasks / the mean of the per-task ratios; vs "
              "teachers: the reference is the teachers' return, interpolated between neighbouring train tasks "
              f"(no per-task ratio where the teachers beat random by less than {TEACHER_FLOOR:g} of their median "
              "margin: such a task is left out of the mean, not of the ratio of sums, and counted)")


@dataclass
class SplitScore:
    """A split's score for one method: the ratio of sums over every task with a reference (``n`` of
    them), the mean of the per-task ratios over those with one, and the tasks left out with why."""

    ratio: float | None
    mean: float | None
    n: int
    left_out: list[tuple[float, str]]

    def cell(self) -> str:
        if self.ratio is None:
            return ""
        return f"{self.ratio:.2f} / {self.mean:.2f}" if self.mean is not None else f"{self.ratio:.2f} / -"


def split_score(rows: list[dict], split: str, against: str = "teachers", tasks: list[float] | None = None
                ) -> SplitScore:
    """One method's score over a split's tasks (or over ``tasks``): against the interpolated
    teachers (``vs_teachers``), or against each task's reference (``normalized``: the oracle on
    a test task)."""
    ratio_key, reference_key = ("vs_teachers", "teachers_return") if against == "teachers" else (
        "normalized", "reference_return")
    chosen = [r for r in rows if (r["split"] == split if tasks is None else np.isclose(r["task"], tasks).any())]
    summed = [r for r in chosen if r["random_return"] is not None and r[reference_key] is not None]
    left_out = [(r["task"], r["unscored"] if against == "teachers" else "no reference")
                for r in chosen if r[ratio_key] is None]
    gains = sum(r["return_mean"] - r["random_return"] for r in summed)
    margin = sum(r[reference_key] - r["random_return"] for r in summed)
    scores = [r[ratio_key] for r in chosen if r[ratio_key] is not None]
    return SplitScore(gains / margin if summed and margin > 1e-9 else None,
                      float(np.mean(scores)) if scores else None, len(summed), left_out)


def left_out_note(scores: dict[str, SplitScore]) -> str:
    """What the per-task means leave out, split by split: '' when nothing."""
    notes = []
    for split, score in scores.items():
        if score.left_out:
            whys = {why for _, why in score.left_out}
            notes.append(f"{split}: {len(score.left_out)} task(s) left out of the mean "
                         f"({', '.join(f'{t:.4g}' for t, _ in score.left_out)}; {'; '.join(sorted(whys))})")
    return "; ".join(notes)


def results_table(run: Path, config: dict) -> Table:
    """Per method: return (normalized) on each test task, the test split's score against the
    oracle, the mean return over the train tasks and over the unseen sweep, and their scores
    against the teachers (ratio of sums / mean of ratios); what a mean leaves out, in the caption."""
    rows = score_rows(run)
    references = {row["reference"] for row in rows if row["split"] != "sweep" and row["reference"]}
    tiMe_rows = [r for r in rows if r["method"] == "tiMe"]
    splits = held_out_splits(rows)
    left_out = left_out_note({"test": split_score(tiMe_rows, "test", "reference", config["test_tasks"]),
                              **{split: split_score(tiMe_rows, split) for split in splits}})
    table = Table(title=f"zero-shot returns: {run.name}",
                  caption=f"return (normalized); {NORMALIZED}; reference: "
                          f"{' or '.join(sorted(references)) or 'none yet'}"
                          + ("; teacher on a test task: interpolated, what a distillation that kept everything "
                             "would earn" if any(r.get("interpolated") for r in rows) else "")
                          + (f"; tiMe's {left_out}" if left_out else "; no task left out of a mean")
                          + (f"; no comparison with {', '.join(missing)}: the run has none"
                             if rows and (missing := missing_comparisons(rows, config)) else "")
                          + "; sp: a test task's distance to the nearest train task, in train-task spacings; "
                          "updates and samples: each trained method's gradient updates and the transitions they saw")
    table.add_column("method")
    for task in config["test_tasks"]:
        table.add_column(f"test {task:.4g}\n{spacings_from_train(task, config['train_tasks']):.2f} sp", justify="right")
    for column in ("test vs reference", "train return", "sweep return", *(f"{split} vs teachers" for split in splits),
                   "updates", "samples"):
        table.add_column(column, justify="right")
    budget = budgets(config)
    for method in dict.fromkeys(r["method"] for r in rows):  # score_rows gives the report's order
        mine = [r for r in rows if r["method"] == method]
        cells = []
        for task in config["test_tasks"]:
            row = next((r for r in mine if np.isclose(r["task"], task)), None)
            if row is None:
                cells.append("")
            elif row["normalized"] is None:
                cells.append(f"{row['return_mean']:.1f}")
            else:
                cells.append(f"{row['return_mean']:.1f} ({row['normalized']:.2f})")
        means = [np.mean([r["return_mean"] for r in mine if r["split"] == split]) if
                 any(r["split"] == split for r in mine) else None for split in ("train", "sweep")]
        table.add_row(method, *cells, split_score(mine, "test", "reference", config["test_tasks"]).cell(),
                      *("" if m is None else f"{m:.1f}" for m in means),
                      *(split_score(mine, split).cell() for split in splits),
                      *((count(budget[method][0]), count(budget[method][1]) + budget[method][2]) if method in budget
                        else ("", "")))
    return table


def budgets(config: dict) -> dict[str, tuple[int, int, str]]:
    """Each trained method's gradient updates and the transitions it saw (updates x minibatch), from
    the run's settings: (updates, samples, what the samples are of)."""
    extract, distill = config["phases"]["extract"], config["phases"]["distill"]
    teacher = extract["teacher"]["bcq"] if extract["teacher"]["kind"] == "bcq" else {
        "updates": extract["teacher"]["updates"], "batch_size": extract["teacher"]["sac"]["batch_size"]}
    distilled = config["mdps"] - len(config.get("validation_tasks", []))
    tiMe = (distill["updates"], distill["updates"] * distill["batch_per_task"] * distilled, "")
    merged_bcq = extract.get("bcq_merged", teacher)  # a run from before equal compute: a teacher's budget
    out = {"tiMe": tiMe, "teacher": (teacher["updates"], teacher["updates"] * teacher["batch_size"], " per MDP"),
           "batch_sac": (extract["batch_sac"]["updates"],
                         extract["batch_sac"]["updates"] * extract["batch_sac"]["sac"]["batch_size"], "")}
    if extract["teacher"]["kind"] == "bcq":
        out["bcq_merged"] = (merged_bcq["updates"], merged_bcq["updates"] * merged_bcq["batch_size"], "")
        out["context_bcq"] = tiMe
    return out


def count(n: float) -> str:
    return f"{n / 1e6:.3g}M" if n >= 1e6 else f"{n / 1e3:.3g}k" if n >= 1e3 else f"{n:g}"


def held_out_splits(rows: list[dict]) -> tuple[str, ...]:
    """The splits scored against the teachers: train, validation where the run has validation MDPs,
    and the sweep."""
    return ("train", "validation", "sweep") if any(r["split"] == "validation" for r in rows) else ("train", "sweep")


def spacings_from_train(task: float, train: list[float]) -> float:
    """How far ``task`` lies from the nearest train task, in train-task spacings (the median gap)."""
    gaps = np.diff(np.sort(train))
    spacing = float(np.median(gaps)) if len(gaps) else 1.0
    return float(np.abs(np.asarray(train) - task).min()) / spacing if spacing > 0 else float("nan")


def spread(values: list[float] | None) -> str:
    """mean ± sample std (n) over runs."""
    if not values:
        return ""
    std = f" ± {np.std(values, ddof=1):.2f}" if len(values) > 1 else ""
    return f"{np.mean(values):.2f}{std} ({len(values)})"


def seed_table(runs: list[Path], config: dict) -> Table:
    """Normalized score per method and test task, and each split's ratio of sums, mean ± sample
    std (n) over the given runs (seeds) of the family of ``config`` (one of theirs)."""
    tasks = config["test_tasks"]
    scores = seed_scores(runs, tasks)
    table = Table(title=f"normalized zero-shot score over {len(runs)} runs ({config['family']})",
                  caption=f"mean ± sample std (n runs) over runs; a split: its ratio of sums in each run; "
                          f"{NORMALIZED}")
    table.add_column("method")
    for task in tasks:
        table.add_column(f"test {task:.4g}", justify="right")
    every = [score_rows(run) for run in runs]
    splits = held_out_splits([r for rows in every for r in rows])
    for column in ("test vs reference", *(f"{split} vs teachers" for split in splits)):
        table.add_column(column, justify="right")
    versus: dict[tuple[str, str], list[float]] = {}
    for rows in every:
        for method in scores:
            mine = [r for r in rows if r["method"] == method]
            for split in ("test", *splits):
                score = split_score(mine, "test", "reference", tasks) if split == "test" else split_score(mine, split)
                if score.ratio is not None:
                    versus.setdefault((method, split), []).append(score.ratio)
    for method, per_task in scores.items():
        table.add_row(method, *(spread(per_task.get(t)) for t in tasks),
                      *(spread(versus.get((method, split))) for split in ("test", *splits)))
    return table


def embedding_pc1(run: Path) -> dict | None:
    """The inferred MDP embedding's first principal component over tiMe's evaluation steps, per
    evaluated task in order of the task value: its mean and std, whether the task is a train task,
    the share of variance it explains, whether its mean is strictly monotone in the task value (the
    sign of PC1 is arbitrary; unseen tasks included), how many steps between neighbouring tasks go
    against its overall trend, and the rank correlation between the two."""
    data = load_eval_arrays(run, "embeddings", ("tasks", "task_index", "embeddings"))
    if not data or len(data["embeddings"]) < 2:
        return None
    centred = data["embeddings"] - data["embeddings"].mean(0)
    _, singular, directions = np.linalg.svd(centred, full_matrices=False)
    pc1 = centred @ directions[0]
    train = json.loads((run / "config.json").read_text())["train_tasks"]
    index = sorted((i for i in range(len(data["tasks"])) if (data["task_index"] == i).any()),
                   key=lambda i: data["tasks"][i])
    means = np.array([pc1[data["task_index"] == i].mean() for i in index])
    steps = np.diff(means)
    ranks = np.argsort(np.argsort(means))  # the tasks are in order already: their ranks are 0, 1, ...
    rank_correlation = float(np.corrcoef(np.arange(len(means)), ranks)[0, 1]) if len(means) > 1 else float("nan")
    # a rank correlation of +1.00 to two places can hide a handful of small reversals
    against_trend = int((np.sign(steps) != np.sign(rank_correlation)).sum())
    return {"tasks": data["tasks"][index], "means": means,
            "stds": np.array([pc1[data["task_index"] == i].std() for i in index]),
            "seen": np.array([bool(np.isclose(data["tasks"][i], train).any()) for i in index]),
            "explained": float(singular[0] ** 2 / max((singular**2).sum(), 1e-12)),
            "monotone": len(means) > 1 and against_trend == 0, "against_trend": against_trend,
            "rank_correlation": rank_correlation}


# What the report reads of each record a phase writes: a file without them is damaged.
RECORD_KEYS = {"model/fidelity.json": ("states_per_task", "candidates", "mean", "per_task", "probe"),
               "eval/diagnosis.json": ("tasks", "rows")}


def load_json(run: Path, name: str) -> dict | None:
    """One of the run's records (None if absent); ValueError if it is damaged."""
    path = run / name
    if not path.exists():
        return None
    try:
        found = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({e})") from None
    if not isinstance(found, dict):
        raise ValueError(f"{path} is damaged (not a JSON object): re-run the phase that wrote it")
    if why := record_problem(name, found):
        raise ValueError(f"{path} is damaged ({why}): re-run the phase that wrote it")
    return found


DIAGNOSIS_ROW_KEYS = ("policy", "proposer", "ranker", "embedding", "return_mean", "vs_teacher", "returns")


def record_problem(name: str, found: dict) -> str | None:
    """What a record lacks of what the report reads in it, or None."""
    if missing := [key for key in RECORD_KEYS[name] if key not in found]:
        return f"it lacks {', '.join(missing)}"
    if name == "model/fidelity.json":
        if not isinstance(found["mean"], dict) or not isinstance(found["per_task"], list):
            return "its mean or per_task is not a record"
        if not isinstance(found["probe"], dict) or "r2_buffer" not in found["probe"]:
            return "its probe lacks r2_buffer"
    if name == "eval/diagnosis.json":
        validation = found.get("validation", {"tasks": [], "rows": []})
        if not isinstance(validation, dict) or not {"tasks", "rows"} <= set(validation):
            return "its validation part lacks tasks or rows"
        return diagnosis_rows_problem(found["rows"]) or diagnosis_rows_problem(validation["rows"])
    return None


def diagnosis_rows_problem(rows) -> str | None:
    """What the diagnosis's rows of one split lack, or None."""
    if not isinstance(rows, list) or not all(isinstance(row, dict) for row in rows):
        return "its rows are not records"
    if missing := sorted({key for row in rows for key in DIAGNOSIS_ROW_KEYS if key not in row}):
        return f"a row lacks {', '.join(missing)}"
    # each row is scored against these two
    if rows and (missing := [p for p in ("teacher", "random") if p not in {row["policy"] for row in rows}]):
        return f"it has no {' or '.join(missing)} row"
    return None


def evaluation_probe_r2(run: Path, fidelity: dict) -> dict[str, float]:
    """The fidelity file's linear probe (embedding -> task value, fitted on buffer contexts) applied
    to the embeddings tiMe acted on during evaluation: R² on the train tasks and on the unseen ones."""
    logged = load_eval_arrays(run, "embeddings", ("tasks", "task_index", "embeddings"))
    if not logged or "probe" not in fidelity:
        return {}
    config = json.loads((run / "config.json").read_text())
    probe = fidelity["probe"]
    truth = logged["tasks"][logged["task_index"]]
    predicted = logged["embeddings"] @ np.asarray(probe["weights"]) + probe["bias"]
    seen = np.isclose(truth[:, None], np.asarray(config["train_tasks"])[None]).any(1)
    return {name: r_squared(predicted[mask], truth[mask]) for name, mask in (("train", seen), ("unseen", ~seen))
            if mask.sum() > 1}


def r_squared(predicted: np.ndarray, targets: np.ndarray) -> float:
    total = ((targets - targets.mean()) ** 2).sum()
    return float(1 - ((targets - predicted) ** 2).sum() / total) if total > 0 else float("nan")


FIDELITY_COLUMNS = [
    ("q_agreement", "Q_S picks Q_j's action", "{:.2f}"),
    ("q_regret", "Q_j lost by Q_S's pick (spreads)", "{:.2f}"),
    ("q_ranking_error", "Q_S ranking error (spreads)", "{:.2f}"),
    ("q_agreement_empty_context", "same pick, zero embedding", "{:.2f}"),
    ("generator_error", "|G_S - G_j|²", "{:.3g}"),
    ("generator_teacher_to_average", "|G_j - mean G|²", "{:.3g}"),
    ("generator_spread", "G_S spread over z", "{:.3g}"),
    ("generator_teacher_spread", "G_j spread over z", "{:.3g}"),
    ("perturbation_error", "|xi_S - xi_j|²", "{:.3g}"),
    ("perturbation_size", "|xi_j|²", "{:.3g}"),
]


def fidelity_table(run: Path) -> Table | None:
    """What the distillation kept of its teachers, on held-out transitions of the train MDPs."""
    fidelity = load_json(run, "model/fidelity.json")
    if fidelity is None:
        return None
    columns = [c for c in FIDELITY_COLUMNS if c[0] in fidelity["mean"]]
    probe = evaluation_probe_r2(run, fidelity)
    caption = (f"held-out transitions, {fidelity['states_per_task']} states per MDP, {fidelity['candidates']} "
               f"candidates; embedding -> task linear probe R²: buffer contexts "
               f"{fidelity['probe']['r2_buffer']:.3f}"
               + "".join(f", evaluation {name} {value:.3f}" for name, value in probe.items()))
    pc1 = embedding_pc1(run)
    if pc1 is not None:
        caption += (f"; the embedding's first principal component is {'' if pc1['monotone'] else 'not '}monotone "
                    f"in the task over the {len(pc1['tasks'])} evaluated tasks"
                    + ("" if pc1["monotone"] else f", {pc1['against_trend']} of {len(pc1['tasks']) - 1} steps "
                       "between neighbouring tasks against its trend")
                    + f" (rank correlation {pc1['rank_correlation']:+.2f})")
    table = Table(title=f"what tiMe kept of its teachers: {run.name}", caption=caption)
    table.add_column("train task", justify="right")
    for _, title, _ in columns:
        table.add_column(title, justify="right")
    rows = fidelity["per_task"]
    if len(rows) > 8:  # 29 MDPs: every few, and the mean
        rows = rows[:: max(1, len(rows) // 6)]
    for row in rows:
        table.add_row(f"{row['task']:.4g}", *(fmt.format(row[key]) for key, _, fmt in columns))
    table.add_row("mean", *(fmt.format(fidelity["mean"][key]) for key, _, fmt in columns), bold=True)
    return table


def failure_split(returns: list[float], random: list[float], teacher: list[float]) -> tuple[float, float | None]:
    """(share of returns below halfway from the random policy's to the teacher's, mean
    teacher-normalized score of the others). On halfcheetah an episode either runs or stalls near
    velocity 0, and a mean over tasks does not say which of the two a loss is made of."""
    failed, kept = 0, []
    for r, low, high in zip(returns, random, teacher):
        if r < (low + high) / 2:
            failed += 1
        elif (score := normalized_score(r, low, high)) is not None:
            kept.append(score)
    return failed / len(returns), float(np.mean(kept)) if kept else None


def diagnosis_table(run: Path, split: str = "train") -> Table | None:
    """Which part of tiMe loses the return: rollouts on the train tasks (or the validation MDPs)
    with parts swapped, each scored against the teachers as the results table scores a split."""
    diagnosis = load_json(run, "eval/diagnosis.json")
    if diagnosis is not None and split == "validation":
        diagnosis = diagnosis.get("validation")
    if diagnosis is None:
        return None
    by_policy = {row["policy"]: np.asarray(row["returns"]) for row in diagnosis["rows"]}
    random, margin = by_policy["random"], by_policy["teacher"] - by_policy["random"]
    kept = margin >= TEACHER_FLOOR * np.median(margin)
    left_out = [f"{task:.4g}" for task, keep in zip(diagnosis["tasks"], kept) if not keep]
    table = Table(title=f"diagnosis on the {len(diagnosis['tasks'])} {split} tasks: {run.name}",
                  caption="vs teacher: Σ(R - R_random) / Σ(R_teacher - R_random) over the tasks / the mean of the "
                          "per-task ratios"
                          + (f" ({len(left_out)} task(s) left out of the mean, {', '.join(left_out)}: teachers within "
                             f"{TEACHER_FLOOR:g} of their median margin over random)" if left_out else "")
                          + "; failed: share of tasks below halfway from R_random to R_teacher; the rest: the mean "
                          "vs teacher on the others")
    for column in ("policy", "candidates from", "ranked by", "embedding", f"{split} return", "vs teacher",
                   "failed", "the rest", "velocity"):
        table.add_column(column, justify="left" if column in ("policy", "candidates from", "ranked by",
                                                              "embedding") else "right")
    for row in diagnosis["rows"]:
        returns = np.asarray(row["returns"])
        ratio = (returns - random).sum() / margin.sum() if margin.sum() > 1e-9 else None
        mean = float(((returns - random)[kept] / margin[kept]).mean()) if kept.any() else None
        versus = SplitScore(ratio, mean, len(returns), []).cell()
        failed, rest = failure_split(row["returns"], by_policy["random"], by_policy["teacher"])
        table.add_row(row["policy"], row["proposer"], row["ranker"], row["embedding"], f"{row['return_mean']:.1f}",
                      versus, f"{failed:.2f}", "" if rest is None else f"{rest:.2f}",
                      f"{row['mean_velocity']:.2f}" if "mean_velocity" in row else "")
    return table


# The measures of the fidelity file that the diagnosis repeats where the policies go
# (diagnostics.fidelity_at_visits), besides each source's distance to the data.
VISIT_MEASURES = ("generator_error", "generator_teacher_to_average", "generator_spread", "generator_teacher_spread",
                  "perturbation_error", "perturbation_size", "q_agreement", "q_regret")
VISIT_COLUMNS = [("tasks", "tasks", "{:d}"), ("distance_to_data", "distance to data (stds)", "{:.2f}")] + [
    column for column in FIDELITY_COLUMNS if column[0] in VISIT_MEASURES]


def visits_table(run: Path) -> Table | None:
    """What tiMe kept of its teachers where the teacher and tiMe go, against the held-out data."""
    diagnosis = load_json(run, "eval/diagnosis.json")
    if diagnosis is None or not diagnosis.get("fidelity_at_visits"):
        return None
    table = Table(title=f"what tiMe kept of its teachers where the policies go: {run.name}",
                  caption="the states of each policy's first episode on every train task (tiMe as tested), "
                          "against the held-out transitions; distance to data: to the nearest train state of "
                          "the MDP, in the data's standard deviations per dimension")
    rows = diagnosis["fidelity_at_visits"]
    table.add_column("states")
    for _, title, _ in VISIT_COLUMNS:
        table.add_column(title, justify="right")
    for row in rows:
        table.add_row(row["states"], *(fmt.format(row[key]) for key, _, fmt in VISIT_COLUMNS))
    return table
