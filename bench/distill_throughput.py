"""tiMe distillation updates/s at the toy and halfcheetah default sizes, this tree against a baseline
revision of ``tiMe.py``, side by side in one process; and a per-part profile of one update.

For each size: random batches of the family's shapes (point: K = 3 MDPs of 5 000 transitions, obs 2,
act 2; halfcheetah: K = 29 MDPs of 60 000 transitions, obs 17, act 6), random teachers of the
default preset's kind and widths (Batch SAC hidden 64 for the toy, BCQ 128/128 with a 128-wide VAE
for halfcheetah) and the default preset's ``distill`` settings. Each implementation runs
``tiMe.train`` for ``--updates`` updates from the same seed, alternating, ``--rounds`` times; the
figure is the median of the steady-state rate that ``train`` reports (updates / seconds since its
loop began) and, separately, the set-up time before the loop (normalization statistics and, where
the tree has them, precomputed teacher values). The loss terms averaged over the last 500 updates
are printed for both, so a speed-up that changed the arithmetic shows. The profile also gives the
matrix products' share of a whole update (torch.profiler's self CPU time): at a fixed precision
no change outside the products can speed an update up by more than 1 / that share.

The baseline is ``tiMe.py`` as of ``--baseline`` (a git revision), loaded as its own module next to
this tree's ``bcq.py`` and ``sac.py``.

Run from the repo root, on an idle machine:

    python bench/distill_throughput.py [--baseline 2dd00f0] [--precision fp32 bf16] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import random_data  # noqa: E402

import bcq  # noqa: E402
import sac  # noqa: E402
import tiMe  # noqa: E402
from bmrl.machine import machine  # noqa: E402
from bmrl.presets import phase_settings  # noqa: E402

MATMULS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")
SIZES = {"point": dict(k=3, n=5_000, obs=2, act=2), "halfcheetah": dict(k=29, n=60_000, obs=17, act=6)}


def baseline_module(revision: str):
    source = subprocess.run(["git", "show", f"{revision}:tiMe.py"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "tiMe_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("tiMe_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def random_batches(size: dict) -> list[dict[str, np.ndarray]]:
    return random_data.random_batches(size["k"], size["n"], size["obs"], size["act"])


def teachers_and_config(family: str, module, precision: str, comparable: bool = True):
    """Random teachers and the default preset's distillation settings; ``comparable`` turns off what
    the baseline revision cannot do (the ranking loss), so both sides do the same arithmetic."""
    settings = phase_settings("default", family)
    size = SIZES[family]
    torch.manual_seed(0)
    teacher = settings["extract"]["teacher"]
    if teacher["kind"] == "bcq":
        agent = bcq.BCQ(size["k"], size["obs"], size["act"], 1.0, bcq.BCQConfig(**teacher["bcq"]))
    else:
        agent = sac.SAC(size["k"], size["obs"], size["act"], -np.ones(size["act"]), np.ones(size["act"]),
                        sac.SACConfig(**teacher["sac"]))
    agent.requires_grad_(False)
    distill = dict(settings["distill"])
    if "precision" not in {f.name for f in module.TiMeConfig.__dataclass_fields__.values()}:
        distill.pop("precision", None)
    else:
        distill["precision"] = precision
    if comparable:
        distill["ranking_loss"] = False
    known = module.TiMeConfig.__dataclass_fields__
    return module.Teachers(agent), module.TiMeConfig(**{k: v for k, v in distill.items() if k in known})


def timed_train(module, batches, family: str, updates: int, precision: str) -> dict:
    teachers, config = teachers_and_config(family, module, precision)
    config = replace(config, updates=updates)
    logs = []
    start = time.perf_counter()
    module.train(batches, teachers, 1.0, config, seed=0, progress=lambda u, info: logs.append(info),
                 progress_every=500)
    wall = time.perf_counter() - start
    ups = logs[-1]["ups"]
    return {"ups": ups, "setup_s": wall - updates / ups,
            "last_terms": {k: v for k, v in logs[-1].items() if k not in ("ups", "lr")}}


def profile_update(family: str, precision: str, repeats: int = 50) -> dict[str, float]:
    """Milliseconds per part of one update of this tree's tiMe, each part timed on its own."""
    size = SIZES[family]
    batches = random_batches(size)
    teachers, config = teachers_and_config(family, tiMe, precision)
    sampler = tiMe.ContextSampler(batches)
    model = tiMe.TiMe(size["obs"], size["act"], 1.0, config, teachers.is_bcq,
                      teachers.agent.generator.latent_dim if teachers.is_bcq else 0)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, fused=True)

    def clock(fn) -> float:
        for _ in range(5):
            fn()
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        return 1e3 * (time.perf_counter() - start) / repeats

    batch = sampler.sample(config.batch_per_task, config.context_size)
    out = {"sampling": clock(lambda: sampler.sample(config.batch_per_task, config.context_size))}

    def teacher_calls():
        with torch.no_grad():
            teachers.q(batch["obs"], batch["actions"])
            if teachers.is_bcq:
                z = bcq.sample_latent((size["k"], config.batch_per_task, model.latent_dim), "cpu")
                action = teachers.generate(batch["obs"], z)
                teachers.perturbation(batch["obs"], action)

    out["teacher targets (on the fly)"] = clock(teacher_calls)
    kb = size["k"] * config.batch_per_task
    obs, actions = batch["obs"].reshape(kb, -1), batch["actions"].reshape(kb, -1)
    context = batch["context"].reshape(kb, config.context_size, -1)
    z = torch.randn(kb, model.latent_dim)
    heads = {"set encoder f": lambda m: model.embed(context),
             "E and P": lambda m: sum(t.sum() for t in model.predict_normalized(obs, actions, m)),
             "Q_S": lambda m: model.q_normalized(obs, actions, m).sum()}
    if teachers.is_bcq:
        heads["G_S"] = lambda m: model.generate(obs, z, m).sum()
        heads["xi_S"] = lambda m: model.perturbation(obs, actions, m).sum()
    embedding = model.embed(context).detach().requires_grad_(True)
    for name, head in heads.items():
        def forward(head=head):
            with model.autocast():
                return head(embedding).sum()
        out[f"{name} forward"] = clock(forward)
        out[f"{name} backward"] = clock(lambda forward=forward: forward().backward()) - out[f"{name} forward"]

    def whole_step():
        terms = tiMe.loss_terms(model, teachers, sampler.sample(config.batch_per_task, config.context_size))
        optimizer.zero_grad(set_to_none=True)
        sum(terms.values()).backward()
        optimizer.step()

    def adam():
        optimizer.step()

    out["Adam step"] = clock(adam)
    out["whole update"] = clock(whole_step)
    # The matrix products' share of the whole update bounds what removing everything else can win.
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as profiler:
        for _ in range(repeats):
            whole_step()
    operators = profiler.key_averages()
    matmul_us = sum(e.self_cpu_time_total for e in operators if e.key in MATMULS)
    out["matrix products per update"] = matmul_us / 1e3 / repeats
    out["matrix products' share of the update"] = matmul_us / sum(e.self_cpu_time_total for e in operators)
    return {k: round(v, 3) for k, v in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="2dd00f0", help="git revision of the tiMe.py to compare with")
    parser.add_argument("--families", nargs="+", default=list(SIZES))
    parser.add_argument("--precision", nargs="+", default=["fp32"])
    parser.add_argument("--updates", type=int, default=None, help="default: 3000 (point), 1000 (halfcheetah)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--profile-only", action="store_true", help="only the per-part profile of this tree")
    parser.add_argument("--out", default=None, help="JSON file for the figures")
    args = parser.parse_args()
    result = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes"),
              "machine": machine("cpu"), "threads": torch.get_num_threads(),
              "torch": torch.__version__, "baseline": args.baseline, "families": {}}
    baseline = None if args.profile_only else baseline_module(args.baseline)
    for family in args.families:
        entry = result["families"][family] = {}
        for precision in args.precision:
            entry[f"profile_{precision}_ms"] = profile = profile_update(family, precision)
            print(family, precision, "profile (ms):", json.dumps(profile, indent=1))
            if args.profile_only:
                continue
            updates = args.updates or (3000 if family == "point" else 1000)
            batches = random_batches(SIZES[family])
            runs = {"baseline": [], "this tree": []}
            for _ in range(args.rounds):
                for name, module in (("baseline", baseline), ("this tree", tiMe)):
                    if name == "baseline" and precision != "fp32":
                        continue  # the baseline has fp32 only
                    runs[name].append(timed_train(module, batches, family, updates, precision))
            for name, rounds in runs.items():
                if not rounds:
                    continue
                summary = {"ups_median": float(np.median([r["ups"] for r in rounds])),
                           "ups_all": [round(r["ups"], 1) for r in rounds],
                           "setup_s_median": float(np.median([r["setup_s"] for r in rounds])),
                           "last_terms": rounds[-1]["last_terms"]}
                entry[f"{name} {precision}"] = summary
                print(family, precision, name, json.dumps(summary))
            if runs["baseline"]:
                entry[f"speedup {precision}"] = (entry[f"this tree {precision}"]["ups_median"]
                                                 / entry[f"baseline {precision}"]["ups_median"])
                print(family, precision, f"speed-up {entry[f'speedup {precision}']:.2f}x")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
