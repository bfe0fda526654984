"""Where the groups of a per-MDP phase run: one after another in this process (``serial``), or as Ray
tasks (``ray``) on a local Ray or on an existing cluster.

The paper calls the per-MDP phases trivially parallel. A phase splits its MDPs into groups (each one
batched model with a seed of its own), and each group becomes a ``Job``: a function of its arguments
alone, which reads no file of the run folder and returns the files it made, ``{path in the run
folder: bytes}``. The driver writes them, so a cluster needs no shared file system, and both engines
give the same bytes: a job runs at the driver's torch thread count wherever it runs.

Ray is an optional extra (``pip install -e ".[ray]"``), imported only by the ``ray`` engine. Every
process that runs a phase's work, driver or Ray worker, first has glibc keep freed memory
(``keep_freed_memory``), which spares each update its page faults.
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

ENGINES = ("serial", "ray")


class ClusterError(Exception):
    """A group that failed, or an engine that cannot start: one line for the user."""


class FinalError(Exception):
    """An error that running the job again would only repeat (bad input, a training that diverged
    from its seed): Ray does not retry it."""


@dataclass
class Failed:
    """What a Ray task returns instead of raising a ``FinalError``: Ray retries whatever a task raises."""

    reason: str


@dataclass
class Job:
    """One group's share of a phase. ``work(progress, *args, **local())`` returns the files it made;
    ``local()`` gives the keywords that only an in-process run can use (checkpoints in the run folder)."""

    name: str
    work: Callable[..., dict[str, bytes]]
    args: tuple
    key: str  # names the job's mark in the run folder
    local: Callable[[], dict] = field(default=dict)


@dataclass
class RayOptions:
    """``address``: an existing cluster's (else ``RAY_ADDRESS``, else a local Ray started here); what
    each group's task reserves and how often it is retried; ``threads``: each task's torch threads
    (else the driver's, which gives the serial engine's bytes)."""

    address: str | None = None
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    max_retries: int = 2
    threads: int | None = None

    @classmethod
    def from_env(cls, address: str | None) -> RayOptions:
        """The options, with a task's resources and retries from ``BMRL_RAY_CPUS``, ``BMRL_RAY_GPUS`` and
        ``BMRL_RAY_RETRIES`` where they are set."""
        found = {}
        for name, key, kind in (("BMRL_RAY_CPUS", "num_cpus", float), ("BMRL_RAY_GPUS", "num_gpus", float),
                                ("BMRL_RAY_RETRIES", "max_retries", int)):
            if name in os.environ:
                try:
                    found[key] = kind(os.environ[name])
                except ValueError:
                    found[key] = -1
                if found[key] < 0:
                    raise ClusterError(f"{name} must be a number of at least 0, got {os.environ[name]!r}")
        return cls(address, **found)


def run_jobs(jobs: list[Job], engine: str, progress, on_done: Callable[[Job, dict[str, bytes]], None],
             options: RayOptions | None = None) -> None:
    """Run ``jobs``; ``on_done(job, files)`` as each finishes, in the driver's process."""
    if engine == "serial":
        for job in jobs:
            on_done(job, job.work(progress, *job.args, **job.local()))
    elif engine == "ray":
        run_on_ray(jobs, progress, on_done, options or RayOptions())
    else:
        raise ClusterError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")


# --------------------------------------------------------------------------- the process

# glibc's malloc hands a large freed block back to the kernel, and the next update's tensors of the
# same size then fault every page in again, zeroed by the kernel. Blocks up to MMAP_THRESHOLD come
# from the heap instead, and the heap keeps up to TRIM_THRESHOLD of freed memory, more than one
# update's tensors; then an update faults no page in (docs/precision.md#freed-memory-kept-in-the-heap).
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt's parameter numbers (malloc.h)
MMAP_THRESHOLD = 32 << 20  # the ceiling of glibc's own sliding threshold on 64-bit Linux
TRIM_THRESHOLD = 256 << 20


def keep_freed_memory() -> bool:
    """Have glibc keep freed memory for the next update; it changes where memory comes from, not one
    byte of what is computed. Not on other C libraries, and not where the user set glibc's own
    ``MALLOC_*`` or ``GLIBC_TUNABLES`` variables. Returns whether it took effect."""
    user_set = any(name.startswith("MALLOC_") or name == "GLIBC_TUNABLES" for name in os.environ)
    if user_set or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # musl and other C libraries
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))


# --------------------------------------------------------------------------- Ray


def ray_module():
    try:
        import ray
    except ImportError:
        raise ClusterError('--engine ray needs the optional extra: pip install -e ".[ray]"') from None
    return ray


def run_job(work: Callable[..., dict[str, bytes]], args: tuple, threads: int, progress) -> dict[str, bytes]:
    """A job inside a Ray worker, at the driver's thread count (Ray sets a worker's to its CPUs)."""
    torch.set_num_threads(threads)
    keep_freed_memory()
    try:
        return work(progress, *args)
    except FinalError as e:
        return Failed(str(e))


class QueueProgress:
    """``bmrl.progress.Progress`` inside a Ray task: every call goes to the driver through a Ray queue, where
    ``relay`` replays it on the real display."""

    def __init__(self, queue, job: int):
        self.queue, self.job, self.bars = queue, job, 0

    def bar(self, description: str, total: float) -> int:
        self.bars += 1
        self.queue.put_nowait(("bar", self.job, self.bars, description, total))
        return self.bars

    def update(self, bar: int, completed: float | None = None, status: str | None = None) -> None:
        self.queue.put_nowait(("update", self.job, bar, completed, status))

    def advance(self, bar: int) -> None:
        self.queue.put_nowait(("advance", self.job, bar))

    def note(self, text: str) -> None:
        self.queue.put_nowait(("note", self.job, text))


def relay(queue, progress, bars: dict[tuple[int, int], Any]) -> None:
    """Replay the workers' progress calls queued so far on the driver's ``progress``."""
    while not queue.empty():
        kind, job, *rest = queue.get_nowait()
        if kind == "bar":
            bars[job, rest[0]] = progress.bar(*rest[1:])
        elif kind == "update":
            progress.update(bars[job, rest[0]], *rest[1:])
        elif kind == "advance":
            progress.advance(bars[job, rest[0]])
        else:
            progress.note(rest[0])


def warn_if_oversubscribed(jobs: int, ray_cpus: float, cpus_per_job: float, threads: int, cores: int,
                           progress) -> None:
    """On a local Ray, tasks that run at once with the driver's torch threads each can ask for more
    threads than the machine has cores, which slows them all down (docs/cluster.md#threads-on-one-machine)."""
    at_once = min(jobs, int(ray_cpus // cpus_per_job) if cpus_per_job > 0 else jobs)
    if at_once > 1 and at_once * threads > cores:
        fit = max(1, cores // at_once)
        progress.note(f"warning: {at_once} Ray tasks at once with {threads} torch threads each on {cores} cores "
                      f"slow each other down; run with OMP_NUM_THREADS={fit}, or BMRL_RAY_CPUS={threads:g} to run "
                      "fewer at once")


def run_on_ray(jobs: list[Job], progress, on_done, options: RayOptions) -> None:
    ray = ray_module()
    from ray.util.queue import Queue

    if not ray.is_initialized():
        try:
            ray.init(address=options.address, logging_level=logging.ERROR, log_to_driver=False,
                     include_dashboard=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise ClusterError(f"Ray did not start ({str(e).splitlines()[0]})") from None
    threads = options.threads or torch.get_num_threads()
    if options.address is None and not os.environ.get("RAY_ADDRESS"):
        warn_if_oversubscribed(len(jobs), ray.cluster_resources().get("CPU", 1.0), options.num_cpus, threads,
                               os.cpu_count() or 1, progress)
    queue = Queue()
    task = ray.remote(run_job).options(num_cpus=options.num_cpus, num_gpus=options.num_gpus,
                                       max_retries=options.max_retries, retry_exceptions=True)
    pending = {task.remote(job.work, job.args, threads, QueueProgress(queue, i)): job for i, job in enumerate(jobs)}
    bars: dict[tuple[int, int], Any] = {}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.25)
            relay(queue, progress, bars)
            for ref in ready:
                job = pending.pop(ref)
                try:
                    files = ray.get(ref)
                except ray.exceptions.RayError as e:
                    cause = getattr(e, "cause", None) or e
                    reason = str(cause).strip().splitlines()[-1] if str(cause).strip() else type(cause).__name__
                    raise ClusterError(f"{job.name} failed on Ray after {options.max_retries} retries: "
                                       f"{reason}") from None
                if isinstance(files, Failed):
                    raise ClusterError(f"{job.name} failed on Ray, not retried: {files.reason}")
                relay(queue, progress, bars)
                on_done(job, files)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        ray.kill(queue.actor)
