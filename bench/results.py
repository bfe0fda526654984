"""RESULTS.md from run folders: today's default presets, per family, over the seeds given.

    python bench/results.py runs/point-s0 runs/point-s1 runs/point-s2 runs/hopper-s0 ... [--out RESULTS.md]

Every figure comes from the runs' own files (eval/results.json scored as ``bmrl report`` scores it,
phases.json's wall times and processors, config.json's settings and versions); none is typed. A run
of another preset than ``default``, or whose settings are not today's defaults, is refused: RESULTS.md
holds today's defaults only.

Each run given is recorded in bench/records/<its folder's name>/: those three files and the diagnosis, a few hundred KB
where the run folder holds GBs, so that RESULTS.md can be written again from the records
(``python bench/results.py bench/records/*``) once the run folders are gone. ``--keep FAMILY`` keeps a
family's section of the existing RESULTS.md as it stands, for runs that have neither folder nor record.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import asdict
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402
import sac  # noqa: E402
import tiMe  # noqa: E402
from bmrl import report  # noqa: E402
from bmrl.errors import BadInput  # noqa: E402
from bmrl.presets import at_equal_compute, phase_settings  # noqa: E402
from bmrl.run import ACTING, Run  # noqa: E402

METHODS = ("tiMe", "context_bcq", "teacher", "batch_sac", "bcq_merged")
SPLITS = ("train", "validation", "sweep")
PHASE_ORDER = ("collect", "extract", "distill", "oracle", "evaluate", "diagnose")
RECORDED = ("config.json", "phases.json", "eval/results.json")
# Not read here, but what docs/known-limits.md reads a run's losses from once its folder is gone.
ALSO_RECORDED = ("eval/diagnosis.json",)
NOT_GIVEN = "No run folder of the current code was given for"


def record(run: Run, into: Path) -> None:
    """Copy the files RESULTS.md is written from into ``into/<the run folder's name>/``. A record
    under that name of another run (its first phase finished at another time) is refused."""
    target = into / run.path.name
    if target.resolve() == run.path.resolve():
        return
    if (target / "phases.json").exists() and started(Run.open(target, "cpu", lock=False)) != started(run):
        raise BadInput(f"{target} records another run named {run.path.name}; rename one of the two")
    for name in RECORDED + tuple(name for name in ALSO_RECORDED if (run.path / name).exists()):
        (target / name).parent.mkdir(parents=True, exist_ok=True)
        sac.write_atomic(target / name, (run.path / name).read_bytes())


def started(run: Run) -> str:
    return min(mark.get("finished", "") for mark in run.done().values())


def kept_sections(text: str, families: list[str]) -> dict[str, list[str]]:
    """The sections of ``families`` in an existing RESULTS.md, each from its heading to the next."""
    sections: dict[str, list[str]] = {}
    keeping = None
    for line in text.splitlines():
        if line.startswith("## ") or line.startswith(NOT_GIVEN):
            family = line[3:].split(",")[0] if line.startswith("## ") else None
            keeping = sections.setdefault(family, []) if family in families else None
        if keeping is not None:
            keeping.append(line)
    return {family: "\n".join(lines).rstrip().splitlines() for family, lines in sections.items()}


def kept_dates(old: str, keep: list[str]) -> str:
    """The clause "the sections of A, B are kept from the RESULTS.md it wrote on D[; the section of C
    is kept ...]":
    a section kept the time before keeps the date it was written then, the others take the date the
    old file was written."""
    written = re.search(r"on (\d{4}-\d{2}-\d{2})", old)
    clause = re.search(r"(the sections? of .*?), whose run folders are gone", old)
    kept_on = {}
    for part in clause.group(1).split("; ") if clause else []:
        if kept := re.fullmatch(r"the sections? of (.+) (?:is|are) kept from the RESULTS.md it wrote on "
                                r"(\d{4}-\d{2}-\d{2})", part):
            kept_on.update(dict.fromkeys(kept.group(1).split(", "), kept.group(2)))
    dates: dict[str, list[str]] = {}
    for family in keep:
        day = kept_on.get(family) or (written.group(1) if written else "an unrecorded date")
        dates.setdefault(day, []).append(family)
    return "; ".join(f"the section{'s' if len(families) > 1 else ''} of {', '.join(families)} "
                     f"{'are' if len(families) > 1 else 'is'} kept from the RESULTS.md it wrote on {day}"
                     for day, families in sorted(dates.items()))


def not_todays_defaults(run: Run) -> list[str]:
    """The phase settings in which ``run`` differs from today's default preset for its family."""
    config = run.config
    today = at_equal_compute(phase_settings("default", config["family"], config["precision"]),
                             config["mdps"] - len(config.get("validation_tasks", [])))
    flat = [(f"{phase}.{key}", value) for phase, settings in today.items() for key, value in flatten(settings)]
    # a distill setting added since the run was made takes its default, as the run's model does
    phases = {**config["phases"], "distill": asdict(tiMe.TiMeConfig(**config["phases"]["distill"]))}
    held = dict((f"{phase}.{key}", value) for phase, settings in phases.items() for key, value in flatten(settings))
    return [key for key, value in flat if held.get(key) != value]


def stale_acting(run: Run) -> list[str]:
    """The acting settings in which tiMe's evaluation or diagnosis differ from how the run's model
    acts today (config.json's, a setting added since at its default)."""
    today = asdict(tiMe.TiMeConfig(**run.config["phases"]["distill"]))
    diagnosis = run.path / "eval" / "diagnosis.json"
    acted_in = [record.get("acting", {}) for record in report.load_results(run.path) if record["method"] == "tiMe"]
    if diagnosis.exists():
        acted_in.append(json.loads(diagnosis.read_text()).get("acting", {}))
    stale = set()
    for acting in acted_in:
        acted = {"act_nearest": 0, "act_nearest_after": 0, **acting}  # before they existed: 0
        if not acted["act_nearest"]:
            acted["act_nearest_after"] = today["act_nearest_after"]  # no proposals to hold back
        stale |= {key for key in ACTING if acted.get(key) != today[key]}
    return sorted(stale)


def flatten(settings: dict, prefix: str = "") -> list[tuple[str, object]]:
    return [pair for key, value in settings.items() for pair in
            (flatten(value, f"{prefix}{key}.") if isinstance(value, dict) else [(f"{prefix}{key}", value)])]


def run_figures(run: Run) -> dict:
    """One run's scores per method, each split's ratio of sums as ``bmrl report`` computes it: the
    test tasks against the oracle (and the lowest test cell), the train tasks and the sweep against
    the teachers; and what the per-task means leave out."""
    rows = report.score_rows(run.path)
    figures = {}
    for method in METHODS:
        mine = [r for r in rows if r["method"] == method]
        test = report.split_score(mine, "test", "reference", run.config["test_tasks"])
        cells = [r["normalized"] for r in mine if r["normalized"] is not None  # the toy's test tasks are train tasks
                 and np.isclose(r["task"], run.config["test_tasks"]).any()]
        figures[method] = {"test": test.ratio, "lowest": min(cells) if cells else None,
                           **{split: report.split_score(mine, split).ratio for split in SPLITS}}
    tiMe_rows = [r for r in rows if r["method"] == "tiMe"]
    figures["left_out"] = report.left_out_note({split: report.split_score(tiMe_rows, split) for split in SPLITS})
    # a phase resumed by code from before 7f9b221 holds its last attempt's time only: no measure
    untimed = run.config.get("untimed", {}).get("phases", [])
    done = {phase: mark for phase, mark in run.done().items() if phase not in untimed}
    whole = not untimed and all(phase in done for phase in PHASE_ORDER)  # every phase done, each timed
    figures["wall_min"] = sum(mark["wall_s"] for mark in done.values()) / 60 if whole else None
    figures["phase_min"] = {phase: mark["wall_s"] / 60 for phase, mark in done.items()}
    figures["baselines_min"] = {phase: sum(s for part, s in mark.get("parts_s", {}).items()
                                           if part in report.BASELINES) / 60 for phase, mark in done.items()}
    figures["missing"] = report.missing_comparisons(rows, run.config)
    figures["baselines"] = run.baselines
    figures["machines"] = sorted({mark.get("machine", "?") for mark in done.values()})
    figures["seed"] = run.config["seed"]
    figures["finished"] = max(mark.get("finished", "") for mark in done.values())[:10]
    return figures


def wall_line(figures: list[dict]) -> str:
    """Each phase's wall time (mean over runs), and what the baselines took of extract and evaluate."""
    parts = []
    for phase in PHASE_ORDER:
        minutes = [f["phase_min"][phase] for f in figures if phase in f["phase_min"]]
        if not minutes:
            continue
        extra = [f["baselines_min"][phase] for f in figures if phase in f["baselines_min"]]
        parts.append(f"{phase} {np.mean(minutes):.1f}" + (f" (baselines {np.mean(extra):.1f})" if any(extra) else ""))
    line = f"- wall time per run, minutes (mean over runs): {', '.join(parts)}"
    whole = [f for f in figures if f["wall_min"] is not None]
    if not whole:
        return f"{line}; no run timed whole, so no total"
    total = np.mean([f["wall_min"] for f in whole])
    added = np.mean([sum(f["baselines_min"].values()) for f in whole])
    names = sorted({name for f in figures for name in f["baselines"]})
    over = f" (over the {len(whole)} of {len(figures)} runs timed whole)" if len(whole) < len(figures) else ""
    return (f"{line}; all phases{over} {total:.1f}, of which the baselines ({', '.join(names) or 'none'}) "
            f"{added:.1f} (trained in extract, rolled out in evaluate)")


def wall_lines(figures: list[dict]) -> list[str]:
    """A wall-time line per CPU the runs' timed phases ran on: times on two CPUs are no mean of one speed."""
    by_cpu: dict[str, list[dict]] = {}
    for f in figures:
        by_cpu.setdefault("; ".join(f["machines"]), []).append(f)
    lines = []
    for cpu, group in sorted(by_cpu.items()):
        seeds = ", ".join(str(f["seed"]) for f in group)
        lines += [wall_line(group), f"  - CPU: {cpu} (seed{'s' if len(group) > 1 else ''} {seeds})"]
    return lines


def family_section(family: str, runs: list[Run]) -> list[str]:
    config = runs[0].config
    figures = [run_figures(run) for run in runs]
    seeds = sorted(run.config["seed"] for run in runs)
    held = [split for split in SPLITS if any(f[m][split] is not None for f in figures for m in METHODS)]
    validation = config.get("validation_tasks")
    title = f"## {family}, {config['mdps']} MDPs"
    title += f", {len(validation)} of them validation MDPs held out of training" if validation else ""
    header = ["test vs oracle", "lowest test cell", *(f"{split} vs teachers" for split in held), "updates",
              "samples"]
    lines = [title, "", "| method | " + " | ".join(header) + " |", "| --- " * (len(header) + 1) + "|"]
    budget = report.budgets(config)
    for method in METHODS:
        cells = [report.spread([f[method][key] for f in figures if f[method][key] is not None])
                 for key in ("test", "lowest", *held)]
        if any(cells):
            updates, samples, of = budget.get(method, (0, 0, ""))
            lines.append(f"| {method} | " + " | ".join(cells) + f" | {report.count(updates)} | "
                         f"{report.count(samples)}{of} |")
    versions = {run.config["versions"].get("bmrl", "unrecorded") for run in runs}
    validation_option = f" --validation-mdps {len(validation)}" if validation else ""
    lines += ["", f"- seeds {', '.join(map(str, seeds))}; each cell's (n) counts the seeds that have it",
              *wall_lines(figures),
              f"- commit: {', '.join(sorted(versions))}; precision {config['precision']}; "
              f"finished {', '.join(sorted({f['finished'] for f in figures}))}",
              f"- command: `bmrl run {family} --mdps {config['mdps']}{validation_option} --seed S` "
              f"(S = {', '.join(map(str, seeds))})"]
    lines += [f"- seed {run.config['seed']}: {', '.join(run.config['copied_from']['parts'])} copied from "
              f"{run.config['copied_from']['run']} (commit {run.config['copied_from']['commit']}; "
              f"{run.config['copied_from']['why']}): their wall times are that run's"
              for run in runs if "copied_from" in run.config]
    lines += [f"- seed {run.config['seed']}: {', '.join(run.config['reevaluated']['phases'])} re-run on commit "
              f"{run.config['reevaluated']['commit']} ({run.config['reevaluated']['why']})"
              for run in runs if "reevaluated" in run.config]
    lines += [f"- seed {run.config['seed']}: {', '.join(run.config['untimed']['phases'])} resumed "
              f"({run.config['untimed']['why']}): left out of the wall times"
              for run in runs if "untimed" in run.config]
    lines += [f"- seed {run.config['seed']} has no {', '.join(f['missing'])}" for run, f in zip(runs, figures)
              if f["missing"]]
    lines += [f"- seed {run.config['seed']}, tiMe's per-task means leave out: {f['left_out']}"
              for run, f in zip(runs, figures) if f["left_out"]] + [""]
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="*", type=Path, help="finished run folders of the default preset, or "
                        "their records in bench/records/")
    parser.add_argument("--out", type=Path, default=ROOT / "RESULTS.md")
    parser.add_argument("--records", type=Path, default=ROOT / "bench" / "records",
                        help="where each run given is recorded")
    parser.add_argument("--keep", default="", metavar="FAMILY,...",
                        help="families whose section of the existing --out stays as it stands")
    parser.add_argument("--beside-other-jobs", default="", metavar="FAMILY,...",
                        help="families whose runs shared the machine with other jobs: their wall times are no "
                             "measure of speed")
    args = parser.parse_args(argv)
    keep = [family for family in args.keep.split(",") if family]
    beside = [family for family in args.beside_other_jobs.split(",") if family]
    by_family: dict[str, list[Run]] = {}
    try:
        if unknown := [family for family in keep + beside if family not in envs.FAMILIES]:
            raise BadInput(f"no family {', '.join(unknown)} (families: {', '.join(envs.FAMILIES)})")
        old = args.out.read_text() if keep and args.out.exists() else ""
        kept = kept_sections(old, keep)
        if lacking := [family for family in keep if family not in kept]:
            raise BadInput(f"{args.out} has no section of {', '.join(lacking)} to keep")
        if not args.runs and not keep:
            raise BadInput("give the run folders (or records) to write RESULTS.md from")
        for path in args.runs:
            run = Run.open(path, "cpu", lock=False)
            run.require("evaluate")
            if run.config["preset"] != "default":
                raise BadInput(f"{path} is of preset {run.config['preset']}; RESULTS.md holds the defaults only")
            if differ := not_todays_defaults(run):
                raise BadInput(f"{path}'s settings are not today's defaults ({', '.join(differ[:4])}"
                               f"{', ...' if len(differ) > 4 else ''}); RESULTS.md holds today's defaults only")
            if stale := stale_acting(run):
                raise BadInput(f"{path} was evaluated acting otherwise than today ({', '.join(stale)}): "
                               "evaluate and diagnose its run folder again (bmrl evaluate, bmrl diagnose)")
            if run.config["family"] in keep:
                raise BadInput(f"{path} is of {run.config['family']}, whose section --keep keeps")
            others = by_family.setdefault(run.config["family"], [])
            if others and (others[0].config["mdps"], others[0].config.get("validation_tasks", [])) != (
                    run.config["mdps"], run.config.get("validation_tasks", [])):
                raise BadInput(f"{path} has other MDPs than {others[0].path}; give one setting per family")
            others.append(run)
        for runs in by_family.values():
            for run in runs:
                record(run, args.records)
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    written = f"on {date.today().isoformat()} from {len(args.runs)} run folder(s) or their records"
    if keep:
        written += f"; {kept_dates(old, keep)}, whose run folders are gone"
    lines = ["# Results of the default presets", "",
             f"Written by `python bench/results.py` {written}; nothing here is typed by hand. Each cell is the "
             "mean ± sample std over seeds (n). A split's score is its ratio of sums, Σ(R - R_random) / "
             "Σ(R_reference - R_random) over its tasks; the reference is the oracle (SAC from scratch on that "
             "task) for the test tasks, the teachers' return for train and validation (a validation MDP's own "
             "teacher, which is all of its that any method saw) and, interpolated between train tasks, for the "
             "sweep; the lowest test cell is one task's (R - R_random) / (R_oracle - R_random). updates and "
             "samples: each method's gradient updates and the transitions it saw (updates x minibatch); the "
             "merged baselines get at least the distillation's.", ""]
    if beside:
        lines += [f"The runs of {', '.join(beside)} shared the machine with other jobs (one torch thread each): "
                  "their wall times say where the time goes, not how fast a run is.", ""]
    for family in envs.FAMILIES:
        if family in by_family:
            lines += family_section(family, by_family[family])
        elif family in kept:
            lines += [*kept[family], ""]
    missing = [family for family in envs.FAMILIES if family not in by_family and family not in keep]
    if missing:
        lines += [f"{NOT_GIVEN} {', '.join(missing)}.", ""]
    sac.write_atomic(args.out, "\n".join(lines).encode())
    print(json.dumps({"wrote": str(args.out), "families": sorted(by_family), "kept": keep,
                      "recorded_in": str(args.records)}))


if __name__ == "__main__":
    main()
