"""`bmrl`: the command line that chains the phases of tiMe over a run directory.

A thin front-end: it parses arguments, shows progress (Rich bars) and the error line, and calls
``pipeline`` for the work and ``report`` for the tables and figures.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path

import typer
from rich import box
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.progress import Progress as RichBars
from rich.table import Table

import cluster
import data
import pipeline
import report

app = typer.Typer(help="Pre-train RL policies from existing data of many MDPs (tiMe).",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
# Piped output (logs, CI) gets a fixed width instead of Rich's 80 columns, so tables stay whole.
console = Console(width=None if sys.stdout.isatty() else 160)
error_console = Console(stderr=True, width=None if sys.stderr.isatty() else 200)


def fail(message: str) -> None:
    error_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(2)


@contextmanager
def one_line_errors():
    """A user mistake or a failure to act on (pipeline.BadInput), or a file that cannot be written
    outside a phase (a plot), becomes one line on stderr and exit status 2; Ctrl-C one line and 130.
    The command's run folder locks are given back at its end, also to commands that follow in the
    same process (tests)."""
    try:
        yield
    except pipeline.BadInput as e:
        fail(str(e))
    except OSError as e:
        fail(pipeline.cannot_write(e))
    except KeyboardInterrupt:  # Ctrl-C: no traceback, and the way on
        error_console.print("[bold red]interrupted:[/] finished phases and each training's last checkpoint are "
                            "kept; the same command goes on from there", highlight=False, soft_wrap=True)
        raise typer.Exit(130) from None
    finally:
        pipeline.release_locks()


class RichProgress:
    """pipeline.Progress as Rich bars; where the output is no terminal (a log file, CI), which Rich
    leaves blank until the end, it also prints pipeline.PrintProgress's plain line at every tenth."""

    def __init__(self):
        self.bars = RichBars(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                             TextColumn("{task.fields[status]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                             console=console)
        self.plain = pipeline.PrintProgress(self.log)

    def __enter__(self) -> RichProgress:
        self.bars.start()
        return self

    def __exit__(self, *exc) -> None:
        self.bars.stop()

    def log(self, line: str) -> None:
        if not console.is_terminal:
            console.print(line, highlight=False)

    def bar(self, description: str, total: float) -> tuple:
        return self.bars.add_task(description, total=total, status=""), self.plain.bar(description, total)

    def update(self, bar: tuple, completed: float | None = None, status: str | None = None) -> None:
        self.bars.update(bar[0], completed=completed, **({} if status is None else {"status": status}))
        self.plain.update(bar[1], completed, status)

    def advance(self, bar: tuple) -> None:
        self.bars.advance(bar[0])
        self.plain.advance(bar[1])

    def note(self, text: str) -> None:
        console.print(escape(text))


def announce(run: pipeline.Run) -> None:
    config = run.config
    console.print(f"run folder: [bold]{escape(str(run.path))}[/]  ({config['mdps']} MDPs, preset {config['preset']}, "
                  f"device {config['device']}, {config.get('precision', 'fp32')})")
    # A bf16 run asked for here, or begun on another machine and resumed here, would crawl unannounced.
    if config.get("precision") == "bf16" and config["device"] == "cpu" and not pipeline.bf16_matrix_units("cpu"):
        console.print("warning: this run is bf16, but this CPU has no bf16 units (AMX, AVX-512 BF16): its SAC and "
                      "BCQ updates are emulated here, 13-17x slower than in fp32 (BENCHMARKS.md)")


def results_table(run: pipeline.Run) -> Table:
    return pipeline.checked(report.results_table, run.path, run.config)


def print_tables(run: pipeline.Run) -> None:
    """The results table (none for a run with no env), then what the distillation kept of its teachers
    and the diagnosis, where the run has them."""
    tables = [] if run.offline else [results_table(run)]
    tables += [pipeline.checked(make, run.path) for make in (report.fidelity_table, report.diagnosis_table,
                                                              report.visits_table)]
    for table in tables:  # built first: a damaged record stops the report before it prints half
        if table is not None:
            console.print(table)


# --------------------------------------------------------------------------- options, declared once

FAMILY = "task family: point, hopper, halfcheetah, thermostat or halfcheetah-mass (or none, with --env-id)"
MDPS = typer.Option(None, "--mdps", help="number of train MDPs (default: the family's)")
PRESET = typer.Option("default", help="budget preset: smoke, default or paper")
SEED = typer.Option(0, help="random seed of every phase")
DEVICE = typer.Option("auto", help="auto, cpu or cuda (a run may move between machines)")
PRECISION = typer.Option("auto", help="fp32, or bf16: SAC and BCQ updates under bfloat16 autocast, critic "
                         "outputs in fp32, about 1.65x faster K = 29 updates on a CPU with AMX (BENCHMARKS.md); "
                         "auto: the preset's choice (bf16 for the default of halfcheetah and halfcheetah-mass) "
                         "where the hardware has bf16 units, else fp32")
CHECKPOINT_EVERY = typer.Option(pipeline.CHECKPOINT_EVERY_S, "--checkpoint-every", min=0,
                                help="seconds between checkpoints inside a phase's training: a kill loses at most "
                                "about this much, and the same command goes on from the last one")
OUT = typer.Option(None, help="run folder (default: runs/<family>-n<N>-s<seed>-<time>); an unfinished run "
                   "there is resumed")
GROUPS = typer.Option(1, "--groups", help="collect, the teachers and the oracle in G contiguous groups of MDPs, "
                      "each one batched model with a seed of its own (recorded in config.json)")
ENGINE = typer.Option("serial", "--engine", help="where the groups run: serial (one after another, here) or ray "
                      "(Ray tasks: a local Ray, or the cluster of --ray-address / RAY_ADDRESS); same results")
RAY_ADDRESS = typer.Option(None, "--ray-address", help="an existing Ray cluster's address (default: RAY_ADDRESS, "
                           "else a local Ray started here)")
RAY_CPUS = typer.Option(1.0, "--ray-cpus", min=0, help="CPUs Ray reserves for each group's task")
RAY_GPUS = typer.Option(0.0, "--ray-gpus", min=0, help="GPUs Ray reserves for each group's task")
RAY_RETRIES = typer.Option(2, "--ray-retries", min=0, help="times Ray retries a group's task that failed")
ENV_ID = typer.Option(None, "--env-id", help="instead of a family, any gymnasium env whose MDPs differ in one "
                      "keyword: a registered id, or module:Id whose module registers Id when imported")
TASK_KWARG = typer.Option(None, "--task-kwarg", help="with --env-id: the env's constructor keyword the MDPs differ in")
TASKS = typer.Option(None, "--tasks", help="with --env-id: the keyword's train values, comma-separated (8,9.5,11)")
TEST_TASKS = typer.Option(None, "--test-tasks", help="with --env-id: unseen test values, comma-separated (default: "
                          "a quarter of the way between train tasks near both ends and the middle)")


def how_to_run(checkpoint_every: float, engine: str = "serial", ray_address: str | None = None,
               ray_cpus: float = 1.0, ray_gpus: float = 0.0, ray_retries: int = 2):
    """The settings of a command that change how it runs, never what it computes, checked before
    anything is written; ``(run)`` applies them to a run."""
    if engine not in cluster.ENGINES:
        raise pipeline.BadInput(f"unknown engine {engine!r}; choose one of {', '.join(cluster.ENGINES)}")
    if engine == "ray":
        try:
            cluster.ray_module()
        except cluster.ClusterError as e:
            raise pipeline.BadInput(str(e)) from None

    def apply(run: pipeline.Run) -> pipeline.Run:
        run.checkpoint_every_s, run.engine = checkpoint_every, engine
        run.ray = cluster.RayOptions(ray_address, ray_cpus, ray_gpus, ray_retries)
        return run
    return apply


def given(ctx: typer.Context, *names: str) -> dict:
    """The options among ``names`` that the command line set (not left at their defaults). By the
    source's name: typer may bring its own copy of click's ParameterSource."""
    return {name: ctx.params[name] for name in names
            if getattr(ctx.get_parameter_source(name), "name", None) == "COMMANDLINE"
            and not (name == "precision" and ctx.params[name] == "auto")}


def start_run(family: str | None, env_id: str | None, task_kwarg: str | None, tasks: str | None,
              test_tasks: str | None, mdps: int | None, preset: str, seed: int, device: str, out: Path | None,
              precision: str, groups: int, asked: dict | None = None) -> pipeline.Run:
    """A run of a built-in family, or of the family from ``--env-id``; with neither, the run that
    ``out`` holds, on its own settings, or else a new run of ``point``. ``asked``: the settings the
    command line gave, which a resumed run must hold too (``given``)."""
    if env_id is None:
        if task_kwarg is not None or tasks is not None or test_tasks is not None:
            raise pipeline.BadInput("--task-kwarg, --tasks and --test-tasks go with --env-id")
        if family is None and out is not None and (out / "config.json").is_file():
            run = pipeline.Run.open(out, device)
            # a resume goes on with the run's own settings: one asked for on top would be ignored
            held_settings = {"precision": "fp32", "groups": 1, **run.config}  # as runs from before these were
            differ = {key: value for key, value in (asked or {}).items() if held_settings.get(key) != value}
            if differ:
                held = ", ".join(f"{key}={held_settings.get(key)}" for key in differ)
                options = " ".join(f"--{key}" for key in differ)
                raise pipeline.BadInput(f"--out {out} holds a run with {held}; leave out {options} to resume it, "
                                        "or choose another folder")
        else:
            run = pipeline.Run.prepare(family or "point", mdps, preset, seed, device, out, precision,
                                       groups=groups)
    else:
        if family is not None:
            raise pipeline.BadInput(f"give a family ({family}) or --env-id, not both")
        train = None if tasks is None else pipeline.parse_tasks(tasks, "--tasks")
        test = None if test_tasks is None else pipeline.parse_tasks(test_tasks, "--test-tasks")
        fam = pipeline.env_family(env_id, task_kwarg, train, test)
        run = pipeline.Run.prepare(fam, mdps, preset, seed, device, out, precision, train_tasks=train,
                                   groups=groups)
    announce(run)
    return run


# --------------------------------------------------------------------------- commands


@app.command()
def families() -> None:
    """List the task families: env id, task parameter, interval, default N, test tasks."""
    table = Table(title="bmrl task families", box=box.SIMPLE_HEAD)
    for column in ("family", "env id", "parameter", "interval", "train N", "steps", "test tasks"):
        table.add_column(column)
    for fam in pipeline.FAMILIES.values():
        table.add_row(fam.name, fam.env_id, fam.parameter, f"[{fam.low:g}, {fam.high:.4g}]",
                      str(fam.default_mdps), str(fam.episode_length),
                      ", ".join(f"{t:.4g}" for t in fam.test_tasks))
    console.print(table)


@app.command()
def collect(family: str = typer.Argument(None, help=FAMILY), mdps: int = MDPS, preset: str = PRESET,
            seed: int = SEED, device: str = DEVICE, precision: str = PRECISION, out: Path = OUT,
            checkpoint_every: float = CHECKPOINT_EVERY, env_id: str = ENV_ID, task_kwarg: str = TASK_KWARG,
            tasks: str = TASKS, test_tasks: str = TEST_TASKS, groups: int = GROUPS, engine: str = ENGINE,
            ray_address: str = RAY_ADDRESS, ray_cpus: float = RAY_CPUS, ray_gpus: float = RAY_GPUS,
            ray_retries: int = RAY_RETRIES) -> None:
    """Phase 0: train SAC online on each train MDP and keep its replay buffer as the data."""
    with one_line_errors():
        if family is None and env_id is None:
            raise pipeline.BadInput("name a family (bmrl families lists them) or give --env-id")
        how = how_to_run(checkpoint_every, engine, ray_address, ray_cpus, ray_gpus, ray_retries)
        run = how(start_run(family, env_id, task_kwarg, tasks, test_tasks, mdps, preset, seed, device, out,
                            precision, groups))
        with RichProgress() as progress:
            pipeline.collect(run, progress)
    console.print(f"buffers in {run.path / 'buffers'}")


def one_phase(run: Path, phase, device: str, checkpoint_every: float, *where) -> None:
    """One phase on an existing run folder, as its own command."""
    with one_line_errors(), RichProgress() as progress:
        how = how_to_run(checkpoint_every, *where)
        phase(how(pipeline.Run.open(run, device)), progress)


@app.command()
def extract(run: Path = typer.Argument(..., help="a run folder with buffers"), device: str = DEVICE,
            checkpoint_every: float = CHECKPOINT_EVERY, engine: str = ENGINE, ray_address: str = RAY_ADDRESS,
            ray_cpus: float = RAY_CPUS, ray_gpus: float = RAY_GPUS, ray_retries: int = RAY_RETRIES) -> None:
    """Phase 1: teachers per MDP (BCQ, or Batch SAC for the toy) and the Batch SAC baseline."""
    one_phase(run, pipeline.extract, device, checkpoint_every, engine, ray_address, ray_cpus, ray_gpus, ray_retries)
    console.print(f"teachers in {run / 'teachers'}")


@app.command()
def distill(run: Path = typer.Argument(..., help="a run folder with teachers"), device: str = DEVICE,
            checkpoint_every: float = CHECKPOINT_EVERY) -> None:
    """Phase 2: distil the teachers into one tiMe model conditioned on an inferred MDP embedding."""
    one_phase(run, pipeline.distill, device, checkpoint_every)
    console.print(f"model in {run / 'model'}")


@app.command()
def evaluate(
    run: Path = typer.Argument(..., help="a run folder with a distilled model"),
    task: list[float] = typer.Option(None, "--task",
                                     help="task value(s) to test (default: train, test and sweep tasks)"),
    episodes: int = typer.Option(None, help="episodes per task (default: the preset's)"),
    oracle: bool = typer.Option(False, "--oracle", help="first train the oracle (SAC from scratch on each "
                                "test task, the collect budget) if the run has none"),
    device: str = DEVICE, checkpoint_every: float = CHECKPOINT_EVERY, engine: str = ENGINE,
    ray_address: str = RAY_ADDRESS, ray_cpus: float = RAY_CPUS, ray_gpus: float = RAY_GPUS,
    ray_retries: int = RAY_RETRIES,
) -> None:
    """Zero-shot evaluation: tiMe, each MDP's teacher, the oracle, the context-free baselines, random."""
    with one_line_errors():
        how = how_to_run(checkpoint_every, engine, ray_address, ray_cpus, ray_gpus, ray_retries)
        folder = how(pipeline.Run.open(run, device))
        pipeline.checked_episodes(episodes, folder.config)
        if oracle and not folder.offline:  # the oracle's training is long: not for a run with nothing to test
            folder.require("distill")
        with RichProgress() as progress:
            if oracle:
                pipeline.oracle(folder, progress)
            if task:  # records for these tasks, which do not stand in for the evaluate phase
                pipeline.evaluate_tasks(folder, progress, task, episodes)
            else:
                pipeline.evaluate(folder, progress, again=True, episodes=episodes)
        print_tables(folder)


@app.command()
def diagnose(
    run: Path = typer.Argument(..., help="a run folder with a distilled model"),
    episodes: int = typer.Option(None, help="episodes per train task (default: the preset's)"),
    device: str = DEVICE,
) -> None:
    """Which part of tiMe loses the return: rollouts on the train tasks with its parts swapped for the
    teachers' (eval/diagnosis.json), and what the distillation kept of each teacher."""
    with one_line_errors():
        folder = pipeline.Run.open(run, device)
        pipeline.checked_episodes(episodes, folder.config)
        with RichProgress() as progress:
            pipeline.diagnose(folder, progress, again=True, episodes=episodes)
        for make in (report.diagnosis_table, report.visits_table, report.fidelity_table):
            table = pipeline.checked(make, folder.path)
            if table is not None:
                console.print(table)


@app.command("report")
def report_command(runs: list[Path] = typer.Argument(..., help="run folder(s) with eval/results.json; "
                                                      "several runs of one family get a table over seeds")) -> None:
    """Results table and figures (PNG in RUN/plots) from a run's files."""
    with one_line_errors():
        folders = []
        for run in runs:
            folders.append(pipeline.Run.open(run, "cpu"))
            folders[-1].require("evaluate")
        families = {folder.config["family"] for folder in folders}
        if len(families) > 1:
            raise pipeline.BadInput(f"the runs mix families ({', '.join(sorted(families))}); "
                                    "report one family at a time")
        paths = [path for run in runs for path in pipeline.checked(report.make_plots, run)]
        for folder in folders:
            print_tables(folder)
        if len(runs) > 1:
            console.print(pipeline.checked(report.seed_table, runs, folders[0].config))
    for path in paths:
        console.print(f"wrote {path}")


@app.command()
def run(
    ctx: typer.Context, family: str = typer.Argument(None, help=FAMILY + "; default point"), mdps: int = MDPS,
    preset: str = PRESET,
    seed: int = SEED, device: str = DEVICE, precision: str = PRECISION, out: Path = OUT,
    checkpoint_every: float = CHECKPOINT_EVERY,
    oracle: bool = typer.Option(True, help="train the oracle (SAC from scratch on each test task) that "
                                "normalized scores are measured against"),
    env_id: str = ENV_ID, task_kwarg: str = TASK_KWARG, tasks: str = TASKS, test_tasks: str = TEST_TASKS,
    groups: int = GROUPS, engine: str = ENGINE, ray_address: str = RAY_ADDRESS, ray_cpus: float = RAY_CPUS,
    ray_gpus: float = RAY_GPUS, ray_retries: int = RAY_RETRIES,
) -> None:
    """The whole pipeline: collect -> extract -> distill -> oracle -> evaluate -> diagnose -> report."""
    with one_line_errors():
        how = how_to_run(checkpoint_every, engine, ray_address, ray_cpus, ray_gpus, ray_retries)
        folder = how(start_run(family, env_id, task_kwarg, tasks, test_tasks, mdps, preset, seed, device, out,
                               precision, groups, given(ctx, "mdps", "preset", "seed", "precision", "groups")))
        with RichProgress() as progress:
            for phase in pipeline.PHASES:
                if oracle or phase is not pipeline.oracle:
                    phase(folder, progress)
        paths = pipeline.checked(report.make_plots, folder.path)
        print_tables(folder)
    walls = folder.done()
    console.print("wall time: " + ", ".join(f"{p} {v['wall_s']:.0f} s" for p, v in walls.items()))
    for path in paths:
        console.print(f"wrote {path}")


@app.command("import")
def import_data(
    sources: list[str] = typer.Argument(..., help="Minari dataset ids or folders (one MDP each), or folders of bmrl "
                                        "buffer files (task_XX.npz) with a tasks.json"),
    out: Path = typer.Option(..., "--out", help="the new run folder (must not hold files yet)"),
    preset: str = PRESET, seed: int = SEED, device: str = DEVICE, precision: str = PRECISION,
    root: Path = typer.Option(None, "--root", help="Minari root for dataset ids (default: MINARI_DATASETS_PATH, "
                              "else ~/.minari/datasets)"),
    env_id: str = typer.Option(None, "--env-id", help="Minari datasets: the env to evaluate in, instead of the one "
                               "their env spec names (a registered id, or module:Id)"),
    task_kwarg: str = typer.Option(None, "--task-kwarg", help="Minari datasets of an env that is no bmrl family's: "
                                   "the keyword of their env spec that the MDPs differ in"),
    no_env: bool = typer.Option(False, "--no-env", help="Minari datasets with no env to roll out in: train on them "
                                "and measure offline (fidelity to the teachers, embedding probe)"),
    groups: int = GROUPS,
) -> None:
    """Phase 0 from existing data: a run folder whose batches are imported, not collected."""
    with one_line_errors():
        with RichProgress() as progress:
            folder = data.import_run(sources, out, preset, seed, device, precision, root, progress, env_id,
                                     task_kwarg, no_env, groups)
        announce(folder)
    config = folder.config
    tasks = ", ".join(f"{t:.4g}" for t in config["train_tasks"])
    console.print(f"imported {config['mdps']} MDPs of {config['family']} (tasks {tasks}); go on with: bmrl run "
                  f"--out {escape(str(out))}")


@app.command()
def export(
    run: Path = typer.Argument(..., help="a run folder with buffers"),
    minari: bool = typer.Option(False, "--minari", help="as Minari datasets bmrl/<family>/task_XX-v0 (HDF5)"),
    root: Path = typer.Option(None, "--root", help="Minari root to write to (default: MINARI_DATASETS_PATH, "
                              "else ~/.minari/datasets)"),
) -> None:
    """Write each MDP's batch of a run as a dataset of its episodes."""
    with one_line_errors():
        if not minari:
            raise pipeline.BadInput("choose the format: --minari (the only one so far)")
        with RichProgress() as progress:
            ids = data.export_minari(run, root, progress)
    for dataset_id in ids:
        console.print(f"wrote {dataset_id}")


if __name__ == "__main__":
    app()
