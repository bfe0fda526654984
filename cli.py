"""`bmrl`, the command line: arguments, progress (Rich bars) and the error line; the ``bmrl``
package does the work, the tables and the figures."""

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
from rich.table import Table as RichTable

import envs
from bmrl import data, plots, report
from bmrl import play as bmrl_play
from bmrl.errors import BadInput, cannot_write, checked
from bmrl.evaluation import checked_episodes
from bmrl.interrupt import Interruptible, ctrl_c_stops_once
from bmrl.phases import PHASES, collect, diagnose, distill, evaluate_run, extract, oracle
from bmrl.progress import PrintProgress
from bmrl.run import CHECKPOINT_EVERY_S, START_OPTIONS, Run, how_to_run, release_locks, start

app = typer.Typer(help="Pre-train RL policies from existing data of many MDPs (tiMe).",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
# Piped output (logs, CI) gets a fixed width instead of Rich's 80 columns, so tables stay whole.
console = Console(width=None if sys.stdout.isatty() else 160)
error_console = Console(stderr=True, width=None if sys.stderr.isatty() else 200)
INTERRUPTED = ("[bold red]interrupted:[/] finished phases and each training's last checkpoint are kept; the same "
               "command goes on from there")


@contextmanager
def one_line_errors():
    """BadInput, or a file that cannot be written outside a phase (a plot), is one line on stderr and
    exit status 2; Ctrl-C one line and 130, however often it is pressed. The command's run folder
    locks are given back at its end, also to commands that follow in the same process (tests)."""
    try:
        with ctrl_c_stops_once():
            yield
    except (BadInput, OSError) as e:
        message = cannot_write(e) if isinstance(e, OSError) else str(e)
        error_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:  # Ctrl-C: no traceback, and the way on
        error_console.print(INTERRUPTED, highlight=False, soft_wrap=True)
        raise typer.Exit(130) from None
    finally:
        release_locks()


class RichProgress:
    """bmrl.progress.Progress as Rich bars, on a terminal."""

    def __init__(self, bars: RichBars):
        self.bars = bars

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
        yield Interruptible(PrintProgress(lambda line: console.print(escape(line), highlight=False)))
        return
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[status]}"), TimeElapsedColumn(), TimeRemainingColumn())
    with RichBars(*columns, console=console) as bars:
        yield Interruptible(RichProgress(bars))


def drawn(table: report.Table) -> RichTable:
    """One of report's tables as a Rich table; its text is shown as written, never read as markup."""
    out = RichTable(title=escape(table.title), caption=escape(table.caption) or None, box=box.SIMPLE_HEAD)
    for column in table.columns:
        out.add_column(escape(column.header), justify=column.justify)
    for cells, bold in zip(table.rows, table.bold):
        out.add_row(*map(escape, cells), style="bold" if bold else None)
    return out


def built_tables(run: Run, results: bool = True) -> list:
    """The results table (none with no env), what the distillation kept and the diagnosis, where there:
    built before anything is drawn or printed, so that a damaged record stops the command first."""
    tables = [checked(make, run.path) for make in (report.fidelity_table, report.diagnosis_table,
                                                   lambda path: report.diagnosis_table(path, "validation"),
                                                   report.visits_table)]
    if results and not run.offline:
        tables.insert(0, checked(report.results_table, run.path, run.config))
    return [table for table in tables if table is not None]


def print_tables(tables: list) -> None:
    for table in tables:
        console.print(drawn(table))


# --------------------------------------------------------------------------- options, declared once

FAMILY = "task family (bmrl families lists them)"
MDPS = typer.Option(None, "--mdps", help="train MDPs (default: the family's)")
PRESET = typer.Option("default", help="budget: smoke, default or paper")
SEED = typer.Option(0, help="random seed of every phase")
DEVICE = typer.Option("auto", help="auto, cpu or cuda")
PRECISION = typer.Option("auto", help="fp32, bf16 or auto (the preset's, where the hardware has bf16 units)")
CHECKPOINT_EVERY = typer.Option(CHECKPOINT_EVERY_S, "--checkpoint-every", min=0, help="seconds between checkpoints")
OUT = typer.Option(None, help="run folder (default: runs/<family>-n<N>-s<seed>-<time>); an unfinished run is resumed")
ENV_ID = typer.Option(None, "--env-id", help="instead of a family: a gymnasium id, or module:Id")
TASK_KWARG = typer.Option(None, "--task-kwarg", help="with --env-id: the keyword the MDPs differ in")
TASKS = typer.Option(None, "--tasks", help="with --env-id: its train values, 8,9.5,11")
TEST_TASKS = typer.Option(None, "--test-tasks", help="with --env-id: its test values (default: between train values)")
GROUPS = typer.Option(1, "--groups", help="per-MDP phases in G groups of MDPs, a seed each")
VALIDATION = typer.Option(0, "--validation-mdps", help="K train MDPs (evenly spaced, not the ends) held out of the "
                          "distillation and the baselines; their teachers score tiMe there")
ENGINE = typer.Option("serial", "--engine", help="serial or ray (BMRL_RAY_CPUS, _GPUS, _RETRIES: what a task reserves)")
RAY_ADDRESS = typer.Option(None, "--ray-address", help="a Ray cluster (default: RAY_ADDRESS, else a local Ray)")
EPISODES = typer.Option(None, help="episodes per task, every method's (default: the preset's)")
BASELINES = typer.Option("all", "--baselines", help="beside tiMe: all, none, or some of batch_sac,bcq_merged,"
                         "context_bcq")
MINARI_ROOT = "Minari root (default: MINARI_DATASETS_PATH or ~/.minari/datasets)"


def given(ctx: typer.Context, *names: str) -> dict:
    """The options among ``names`` that the command line set (by the source's name: typer may bring
    its own copy of click's ParameterSource)."""
    return {name: ctx.params[name] for name in names
            if getattr(ctx.get_parameter_source(name), "name", None) == "COMMANDLINE"
            and not (name == "precision" and ctx.params[name] == "auto")}


# --------------------------------------------------------------------------- commands


@app.command()
def families() -> None:
    """List the task families: env id, task parameter, interval, default N, test tasks."""
    console.print(drawn(report.families_table(envs.FAMILIES.values())))


def pipeline(ctx: typer.Context, phases, asked: dict | None = None) -> Run:
    """Start or resume the run that the command's options describe and take it through ``phases``."""
    options = ctx.params
    how = how_to_run(options["checkpoint_every"], options["engine"], options["ray_address"])
    folder = how(start(**{key: options[key] for key in START_OPTIONS}, asked=asked))
    console.print(escape(folder.summary()), highlight=False)
    with progress_display() as progress:
        for phase in phases:
            phase(folder, progress)
    return folder


@app.command("collect")
def collect_command(ctx: typer.Context, family: str = typer.Argument(None, help=FAMILY), mdps: int = MDPS,
                    preset: str = PRESET, seed: int = SEED, device: str = DEVICE, precision: str = PRECISION,
                    out: Path = OUT, checkpoint_every: float = CHECKPOINT_EVERY, env_id: str = ENV_ID,
                    task_kwarg: str = TASK_KWARG, tasks: str = TASKS, test_tasks: str = TEST_TASKS,
                    groups: int = GROUPS, validation_mdps: int = VALIDATION, baselines: str = BASELINES,
                    engine: str = ENGINE, ray_address: str = RAY_ADDRESS) -> None:
    """Phase 0: train SAC online on each train MDP and keep its replay buffer as the data."""
    with one_line_errors():
        if family is None and env_id is None:
            raise BadInput("name a family (bmrl families lists them) or give --env-id")
        folder = pipeline(ctx, [collect])
    console.print(f"buffers in {folder.path / 'buffers'}")


def one_phase(run: Path, phase, wrote: str, device: str, checkpoint_every: float, *where) -> None:
    """One phase on an existing run folder, as its own command, ending with where its output is."""
    with one_line_errors(), progress_display() as progress:
        phase(how_to_run(checkpoint_every, *where)(Run.open(run, device)), progress)
    console.print(f"{wrote} in {run / wrote}")


@app.command("extract")
def extract_command(run: Path = typer.Argument(..., help="a run folder with buffers"), device: str = DEVICE,
                    checkpoint_every: float = CHECKPOINT_EVERY, engine: str = ENGINE,
                    ray_address: str = RAY_ADDRESS) -> None:
    """Phase 1: teachers per MDP (BCQ, or Batch SAC for the toy), context_bcq and the merged baselines."""
    one_phase(run, extract, "teachers", device, checkpoint_every, engine, ray_address)


@app.command("distill")
def distill_command(run: Path = typer.Argument(..., help="a run folder with teachers"), device: str = DEVICE,
                    checkpoint_every: float = CHECKPOINT_EVERY) -> None:
    """Phase 2: distil the teachers into one tiMe model conditioned on an inferred MDP embedding."""
    one_phase(run, distill, "model", device, checkpoint_every)


@app.command("evaluate")
def evaluate_command(
    run: Path = typer.Argument(..., help="a run folder with a distilled model"),
    task: list[float] = typer.Option(None, "--task", help="task value(s) to test (default: train, test, sweep)"),
    episodes: int = EPISODES, device: str = DEVICE, checkpoint_every: float = CHECKPOINT_EVERY,
    with_oracle: bool = typer.Option(False, "--oracle", help="first train the oracle, if the run has none"),
    engine: str = ENGINE, ray_address: str = RAY_ADDRESS,
) -> None:
    """Zero-shot evaluation: tiMe, each MDP's teacher, the oracle, context_bcq, the context-free baselines, random."""
    with one_line_errors():
        folder = how_to_run(checkpoint_every, engine, ray_address)(Run.open(run, device))
        with progress_display() as progress:
            evaluate_run(folder, progress, task, episodes, with_oracle)
        print_tables(built_tables(folder))


@app.command("diagnose")
def diagnose_command(run: Path = typer.Argument(..., help="a run folder with a distilled model"),
                     episodes: int = EPISODES, device: str = DEVICE) -> None:
    """Which part of tiMe loses the return: its parts swapped for the teachers' on the train and validation MDPs."""
    with one_line_errors():
        folder = Run.open(run, device)
        with progress_display() as progress:
            diagnose(folder, progress, again=True, episodes=checked_episodes(episodes, folder.config))
        print_tables(built_tables(folder, results=False))


@app.command("report")
def report_command(runs: list[Path] = typer.Argument(..., help="run folder(s); several of one family get a "
                                                      "table over seeds")) -> None:
    """Results table and figures (PNG in RUN/plots) from a run's files."""
    with one_line_errors():
        folders = Run.open_evaluated(runs)
        tables = [table for folder in folders for table in built_tables(folder)]
        if len(runs) > 1:
            tables.append(checked(report.seed_table, runs, folders[0].config))
        paths = [path for run in runs for path in checked(plots.make_plots, run)]
        print_tables(tables)
    for path in paths:
        console.print(f"wrote {path}")


@app.command()
def run(
    ctx: typer.Context, family: str = typer.Argument(None, help=FAMILY + " (default: point)"), mdps: int = MDPS,
    preset: str = PRESET, seed: int = SEED, device: str = DEVICE, precision: str = PRECISION, out: Path = OUT,
    checkpoint_every: float = CHECKPOINT_EVERY,
    with_oracle: bool = typer.Option(True, "--oracle/--no-oracle", help="train the oracle that normalizes scores"),
    env_id: str = ENV_ID, task_kwarg: str = TASK_KWARG, tasks: str = TASKS, test_tasks: str = TEST_TASKS,
    groups: int = GROUPS, validation_mdps: int = VALIDATION, baselines: str = BASELINES, engine: str = ENGINE,
    ray_address: str = RAY_ADDRESS,
) -> None:
    """The whole pipeline: collect, extract, distill, oracle, evaluate, diagnose, report."""
    with one_line_errors():
        folder = pipeline(ctx, [phase for phase in PHASES if with_oracle or phase is not oracle],
                          given(ctx, "mdps", "preset", "seed", "precision", "groups", "validation_mdps",
                                "baselines"))
        tables = built_tables(folder)
        paths = checked(plots.make_plots, folder.path)
        print_tables(tables)
    console.print("wall time: " + ", ".join(f"{p} {v['wall_s']:.0f} s" for p, v in folder.done().items()))
    for path in paths:
        console.print(f"wrote {path}")


@app.command()
def play(run: Path = typer.Argument(..., help="a run folder with a distilled model"),
         task: float = typer.Option(..., "--task", help="the task value to play at (any in the interval)"),
         episodes: int = typer.Option(1, help="episodes to play"),
         seed: int = typer.Option(None, help="seed of the env and of tiMe's candidates (default: evaluate's)"),
         video: Path = typer.Option(None, "--video", help="write the rollout to this .gif or .mp4"),
         compare: str = typer.Option(None, "--compare", help="beside tiMe: teacher (the nearest train task's), "
                                     "context_bcq, bcq_merged, batch_sac, oracle or random"),
         every: int = typer.Option(1, "--every", help="with --video, a frame at every N-th step"),
         device: str = DEVICE) -> None:
    """Roll tiMe out zero-shot at any task value: a line per episode, and the rollout as a video."""
    with one_line_errors():
        played = bmrl_play.play(run, task, episodes, seed, video, compare, every, device)
    for line in bmrl_play.summary(played, task):
        console.print(escape(line), highlight=False)
    if video is not None:
        console.print(f"wrote {escape(str(video))}", highlight=False)


@app.command("import")
def import_command(
    sources: list[str] = typer.Argument(..., help="Minari dataset ids or folders (one MDP each), or folders of "
                                        "buffer files with a tasks.json"),
    out: Path = typer.Option(..., "--out", help="the new run folder (must not hold files yet)"),
    preset: str = PRESET, seed: int = SEED, device: str = DEVICE, precision: str = PRECISION,
    root: Path = typer.Option(None, "--root", help=MINARI_ROOT),
    env_id: str = typer.Option(None, "--env-id", help="the env to evaluate in, instead of the datasets' own"),
    task_kwarg: str = typer.Option(None, "--task-kwarg", help="the env spec's keyword the MDPs differ in"),
    no_env: bool = typer.Option(False, "--no-env", help="no env to roll out in: train and measure offline"),
    groups: int = GROUPS, baselines: str = BASELINES,
) -> None:
    """Phase 0 from existing data: a run folder whose batches are imported, not collected."""
    with one_line_errors():
        with progress_display() as progress:
            folder = data.import_run(sources, out, preset, seed, device, precision, root, progress, env_id,
                                     task_kwarg, no_env, groups, baselines)
        console.print(escape(folder.summary()), highlight=False)
    tasks = ", ".join(f"{t:.4g}" for t in folder.config["train_tasks"])
    console.print(f"imported {len(folder.config['train_tasks'])} MDPs of {folder.config['family']} (tasks {tasks}); "
                  f"go on with: bmrl run --out {escape(str(out))}")


@app.command()
def export(run: Path = typer.Argument(..., help="a run folder with buffers"),
           minari: bool = typer.Option(False, "--minari", help="as Minari datasets bmrl/<family>/task_XX-v0"),
           root: Path = typer.Option(None, "--root", help=MINARI_ROOT),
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
