"""`bmrl`: the command line that chains the phases of tiMe over a run folder.

A thin front-end: it parses arguments, shows progress (Rich bars) and the error line, and calls
the ``bmrl`` package for the work, the tables and the figures.
"""

from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

import typer
from rich import box
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.progress import Progress as RichBars
from rich.table import Table

import envs
from bmrl import data, report
from bmrl.errors import BadInput, cannot_write, checked
from bmrl.evaluation import checked_episodes, evaluate_tasks
from bmrl.phases import PHASES, collect, diagnose, distill, evaluate, extract, oracle
from bmrl.progress import PrintProgress
from bmrl.run import CHECKPOINT_EVERY_S, Run, bf16_matrix_units, how_to_run, release_locks, start

app = typer.Typer(help="Pre-train RL policies from existing data of many MDPs (tiMe).",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
# Piped output (logs, CI) gets a fixed width instead of Rich's 80 columns, so tables stay whole.
console = Console(width=None if sys.stdout.isatty() else 160)
error_console = Console(stderr=True, width=None if sys.stderr.isatty() else 200)
INTERRUPTED = ("[bold red]interrupted:[/] finished phases and each training's last checkpoint are kept; the same "
               "command goes on from there")


def interrupt_once(signum, frame) -> None:
    """Ctrl-C stops the command, and every later press is ignored: a second Ctrl-C while it shuts
    down cannot end it by signal halfway through closing its files."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise KeyboardInterrupt


@contextmanager
def one_line_errors():
    """BadInput, or a file that cannot be written outside a phase (a plot), is one line on stderr and
    exit status 2; Ctrl-C one line and 130, however often it is pressed. The command's run folder
    locks are given back at its end, also to commands that follow in the same process (tests)."""
    # A process that inherited SIGINT ignored (a background job of a shell script) keeps ignoring it.
    ours = (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler)
    if ours:
        signal.signal(signal.SIGINT, interrupt_once)
    try:
        yield
    except (BadInput, OSError) as e:
        message = cannot_write(e) if isinstance(e, OSError) else str(e)
        error_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:  # Ctrl-C: no traceback, and the way on
        if ours:  # also when the first press came before our handler ran
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        error_console.print(INTERRUPTED, highlight=False, soft_wrap=True)
        raise typer.Exit(130) from None
    finally:
        release_locks()
        if ours and signal.getsignal(signal.SIGINT) is interrupt_once:  # no Ctrl-C came: as it was
            signal.signal(signal.SIGINT, signal.default_int_handler)


class RichProgress:
    """bmrl.progress.Progress as Rich bars, on a terminal."""

    def __init__(self):
        self.bars = RichBars(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                             TextColumn("{task.fields[status]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                             console=console)

    def bar(self, description: str, total: float):
        return self.bars.add_task(description, total=total, status="")

    def update(self, bar, completed: float | None = None, status: str | None = None) -> None:
        self.bars.update(bar, completed=completed, **({} if status is None else {"status": status}))

    def advance(self, bar) -> None:
        self.bars.advance(bar)

    def note(self, text: str) -> None:
        console.print(escape(text))


@contextmanager
def progress_display():
    """Rich bars on a terminal; elsewhere (a log file, CI), where Rich would show nothing until the
    end, PrintProgress's plain line at every tenth of a bar."""
    if not console.is_terminal:
        yield PrintProgress(lambda line: console.print(escape(line), highlight=False))
        return
    shown = RichProgress()
    with shown.bars:
        yield shown


def announce(run: Run) -> None:
    config = run.config
    console.print(f"run folder: [bold]{escape(str(run.path))}[/]  ({config['mdps']} MDPs, preset {config['preset']}, "
                  f"device {config['device']}, {config['precision']})")
    # A bf16 run asked for here, or begun on another machine and resumed here, would crawl unannounced.
    if config["precision"] == "bf16" and config["device"] == "cpu" and not bf16_matrix_units("cpu"):
        console.print("warning: this run is bf16, but this CPU has no bf16 units (AMX, AVX-512 BF16): its SAC and "
                      "BCQ updates are emulated here, many times slower than in fp32 (docs/precision.md)")


def print_tables(run: Run, results: bool = True) -> None:
    """The results table (none for a run with no env), then what the distillation kept of its teachers
    and the diagnosis, where the run has them."""
    tables = [checked(make, run.path) for make in (report.fidelity_table, report.diagnosis_table, report.visits_table)]
    if results and not run.offline:
        tables.insert(0, checked(report.results_table, run.path, run.config))
    for table in tables:  # built first: a damaged record stops the report before it prints half
        if table is not None:
            console.print(table)


# --------------------------------------------------------------------------- options, declared once

RUN, ANY_ENV, GROUPS_PANEL = "Run", "Any gymnasium env (instead of a family)", "Groups and Ray"


def option(default, *names: str, panel: str = RUN, **settings):
    return typer.Option(default, *names, rich_help_panel=panel, **settings)


FAMILY = "task family (bmrl families lists them)"
MDPS = option(None, "--mdps", help="train MDPs [default: the family's]")
PRESET = option("default", help="budget: smoke, default or paper")
SEED = option(0, help="random seed of every phase")
DEVICE = option("auto", help="auto, cpu or cuda")
PRECISION = option("auto", help="fp32, bf16 or auto (the preset's, where the hardware has bf16 units)")
CHECKPOINT_EVERY = option(CHECKPOINT_EVERY_S, "--checkpoint-every", min=0, help="seconds between checkpoints")
OUT = option(None, help="run folder [default: runs/<family>-n<N>-s<seed>-<time>]; an unfinished run is resumed")
ENV_ID = option(None, "--env-id", help="a gymnasium id, or module:Id", panel=ANY_ENV)
TASK_KWARG = option(None, "--task-kwarg", help="the constructor keyword the MDPs differ in", panel=ANY_ENV)
TASKS = option(None, "--tasks", help="its train values: 8,9.5,11", panel=ANY_ENV)
TEST_TASKS = option(None, "--test-tasks", help="its unseen test values [default: between train values]", panel=ANY_ENV)
GROUPS = option(1, "--groups", help="per-MDP phases in G groups of MDPs, a seed each", panel=GROUPS_PANEL)
ENGINE = option("serial", "--engine", help="serial or ray (BMRL_RAY_CPUS, _GPUS, _RETRIES: what a task reserves)",
                panel=GROUPS_PANEL)
RAY_ADDRESS = option(None, "--ray-address", help="a Ray cluster [default: RAY_ADDRESS, else a local Ray]",
                     panel=GROUPS_PANEL)
EPISODES = typer.Option(None, help="episodes per task [default: the preset's]")


def given(ctx: typer.Context, *names: str) -> dict:
    """The options among ``names`` that the command line set (not left at their defaults). By the
    source's name: typer may bring its own copy of click's ParameterSource."""
    return {name: ctx.params[name] for name in names
            if getattr(ctx.get_parameter_source(name), "name", None) == "COMMANDLINE"
            and not (name == "precision" and ctx.params[name] == "auto")}


# --------------------------------------------------------------------------- commands


@app.command()
def families() -> None:
    """List the task families: env id, task parameter, interval, default N, test tasks."""
    table = Table(title="bmrl task families", box=box.SIMPLE_HEAD)
    for column in ("family", "env id", "parameter", "interval", "train N", "steps", "test tasks"):
        table.add_column(column)
    for fam in envs.FAMILIES.values():
        table.add_row(fam.name, fam.env_id, fam.parameter, f"[{fam.low:g}, {fam.high:.4g}]",
                      str(fam.default_mdps), str(fam.episode_length), ", ".join(f"{t:.4g}" for t in fam.test_tasks))
    console.print(table)


def pipeline(phases, family, mdps, preset, seed, device, precision, out, checkpoint_every, env_id, task_kwarg, tasks,
             test_tasks, groups, engine, ray_address, asked: dict | None = None) -> Run:
    """Start or resume a run and take it through ``phases`` with one progress display."""
    how = how_to_run(checkpoint_every, engine, ray_address)
    folder = how(start(family, env_id, task_kwarg, tasks, test_tasks, mdps, preset, seed, device, out, precision,
                       groups, asked))
    announce(folder)
    with progress_display() as progress:
        for phase in phases:
            phase(folder, progress)
    return folder


@app.command("collect")
def collect_command(family: str = typer.Argument(None, help=FAMILY), mdps: int = MDPS, preset: str = PRESET,
                    seed: int = SEED, device: str = DEVICE, precision: str = PRECISION, out: Path = OUT,
                    checkpoint_every: float = CHECKPOINT_EVERY, env_id: str = ENV_ID, task_kwarg: str = TASK_KWARG,
                    tasks: str = TASKS, test_tasks: str = TEST_TASKS, groups: int = GROUPS, engine: str = ENGINE,
                    ray_address: str = RAY_ADDRESS) -> None:
    """Phase 0: train SAC online on each train MDP and keep its replay buffer as the data."""
    with one_line_errors():
        if family is None and env_id is None:
            raise BadInput("name a family (bmrl families lists them) or give --env-id")
        folder = pipeline([collect], family, mdps, preset, seed, device, precision, out, checkpoint_every, env_id,
                          task_kwarg, tasks, test_tasks, groups, engine, ray_address)
    console.print(f"buffers in {folder.path / 'buffers'}")


def one_phase(run: Path, phase, device: str, checkpoint_every: float, *where) -> None:
    """One phase on an existing run folder, as its own command."""
    with one_line_errors(), progress_display() as progress:
        phase(how_to_run(checkpoint_every, *where)(Run.open(run, device)), progress)


@app.command("extract")
def extract_command(run: Path = typer.Argument(..., help="a run folder with buffers"), device: str = DEVICE,
                    checkpoint_every: float = CHECKPOINT_EVERY, engine: str = ENGINE,
                    ray_address: str = RAY_ADDRESS) -> None:
    """Phase 1: teachers per MDP (BCQ, or Batch SAC for the toy) and the merged baselines."""
    one_phase(run, extract, device, checkpoint_every, engine, ray_address)
    console.print(f"teachers in {run / 'teachers'}")


@app.command("distill")
def distill_command(run: Path = typer.Argument(..., help="a run folder with teachers"), device: str = DEVICE,
                    checkpoint_every: float = CHECKPOINT_EVERY) -> None:
    """Phase 2: distil the teachers into one tiMe model conditioned on an inferred MDP embedding."""
    one_phase(run, distill, device, checkpoint_every)
    console.print(f"model in {run / 'model'}")


@app.command("evaluate")
def evaluate_command(
    run: Path = typer.Argument(..., help="a run folder with a distilled model"),
    task: list[float] = typer.Option(None, "--task", help="task value(s) to test [default: train, test, sweep]"),
    episodes: int = EPISODES,
    with_oracle: bool = typer.Option(False, "--oracle", help="first train the oracle, if the run has none"),
    device: str = DEVICE, checkpoint_every: float = CHECKPOINT_EVERY, engine: str = ENGINE,
    ray_address: str = RAY_ADDRESS,
) -> None:
    """Zero-shot evaluation: tiMe, each MDP's teacher, the oracle, the context-free baselines, random."""
    with one_line_errors():
        folder = how_to_run(checkpoint_every, engine, ray_address)(Run.open(run, device))
        checked_episodes(episodes, folder.config)
        if with_oracle and not folder.offline:  # the oracle's training is long: not for a run with nothing to test
            folder.require("distill")
        with progress_display() as progress:
            if with_oracle:
                oracle(folder, progress)
            if task:  # records for these tasks, which do not stand in for the evaluate phase
                evaluate_tasks(folder, progress, task, episodes)
            else:
                evaluate(folder, progress, again=True, episodes=episodes)
        print_tables(folder)


@app.command("diagnose")
def diagnose_command(run: Path = typer.Argument(..., help="a run folder with a distilled model"),
                     episodes: int = EPISODES,
                     device: str = DEVICE) -> None:
    """Which part of tiMe loses the return: its parts swapped for the teachers' on the train tasks."""
    with one_line_errors():
        folder = Run.open(run, device)
        checked_episodes(episodes, folder.config)
        with progress_display() as progress:
            diagnose(folder, progress, again=True, episodes=episodes)
        print_tables(folder, results=False)


@app.command("report")
def report_command(runs: list[Path] = typer.Argument(..., help="run folder(s); several of one family get a "
                                                      "table over seeds")) -> None:
    """Results table and figures (PNG in RUN/plots) from a run's files."""
    with one_line_errors():
        folders = [Run.open(run, "cpu") for run in runs]
        for folder in folders:
            folder.require("evaluate")
        if len(names := {folder.config["family"] for folder in folders}) > 1:
            raise BadInput(f"the runs mix families ({', '.join(sorted(names))}); report one family at a time")
        paths = [path for run in runs for path in checked(report.make_plots, run)]
        for folder in folders:
            print_tables(folder)
        if len(runs) > 1:
            console.print(checked(report.seed_table, runs, folders[0].config))
    for path in paths:
        console.print(f"wrote {path}")


@app.command()
def run(
    ctx: typer.Context, family: str = typer.Argument(None, help=FAMILY + " [default: point]"), mdps: int = MDPS,
    preset: str = PRESET, seed: int = SEED, device: str = DEVICE, precision: str = PRECISION, out: Path = OUT,
    checkpoint_every: float = CHECKPOINT_EVERY,
    with_oracle: bool = option(True, "--oracle/--no-oracle", help="train the oracle that scores are normalized by"),
    env_id: str = ENV_ID, task_kwarg: str = TASK_KWARG, tasks: str = TASKS, test_tasks: str = TEST_TASKS,
    groups: int = GROUPS, engine: str = ENGINE, ray_address: str = RAY_ADDRESS,
) -> None:
    """The whole pipeline: collect, extract, distill, oracle, evaluate, diagnose, report."""
    with one_line_errors():
        folder = pipeline([phase for phase in PHASES if with_oracle or phase is not oracle], family, mdps, preset,
                          seed, device, precision, out, checkpoint_every, env_id, task_kwarg, tasks, test_tasks, groups,
                          engine, ray_address, given(ctx, "mdps", "preset", "seed", "precision", "groups"))
        paths = checked(report.make_plots, folder.path)
        print_tables(folder)
    console.print("wall time: " + ", ".join(f"{p} {v['wall_s']:.0f} s" for p, v in folder.done().items()))
    for path in paths:
        console.print(f"wrote {path}")


@app.command("import")
def import_command(
    sources: list[str] = typer.Argument(..., help="Minari dataset ids or folders (one MDP each), or folders of "
                                        "buffer files with a tasks.json"),
    out: Path = typer.Option(..., "--out", help="the new run folder (must not hold files yet)"),
    preset: str = PRESET, seed: int = SEED, device: str = DEVICE, precision: str = PRECISION,
    root: Path = typer.Option(None, "--root", help="Minari root [default: MINARI_DATASETS_PATH or ~/.minari]"),
    env_id: str = typer.Option(None, "--env-id", help="the env to evaluate in, instead of the datasets' own"),
    task_kwarg: str = typer.Option(None, "--task-kwarg", help="the env spec's keyword the MDPs differ in"),
    no_env: bool = typer.Option(False, "--no-env", help="no env to roll out in: train and measure offline"),
    groups: int = GROUPS,
) -> None:
    """Phase 0 from existing data: a run folder whose batches are imported, not collected."""
    with one_line_errors():
        with progress_display() as progress:
            folder = data.import_run(sources, out, preset, seed, device, precision, root, progress, env_id,
                                     task_kwarg, no_env, groups)
        announce(folder)
    tasks = ", ".join(f"{t:.4g}" for t in folder.config["train_tasks"])
    console.print(f"imported {folder.config['mdps']} MDPs of {folder.config['family']} (tasks {tasks}); go on with: "
                  f"bmrl run --out {escape(str(out))}")


@app.command()
def export(run: Path = typer.Argument(..., help="a run folder with buffers"),
           minari: bool = typer.Option(False, "--minari", help="as Minari datasets bmrl/<family>/task_XX-v0"),
           root: Path = typer.Option(None, "--root", help="Minari root [default: MINARI_DATASETS_PATH or ~/.minari]"),
           ) -> None:
    """Write each MDP's batch of a run as a dataset of its episodes."""
    with one_line_errors():
        if not minari:
            raise BadInput("choose the format: --minari (the only one so far)")
        with progress_display() as progress:
            ids = data.export_minari(run, root, progress)
    for dataset_id in ids:
        console.print(f"wrote {dataset_id}")


if __name__ == "__main__":
    app()
