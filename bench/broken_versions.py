"""The core-maths tests (tests/test_core_maths.py, the scores of tests/test_report.py, the budgets
and baselines of tests/test_baselines.py, a resumed phase's wall time in tests/test_faults.py)
against a deliberately broken version of the code each checks: the line is replaced, the test run,
the file restored. Every line printed should say FAILS.

    python bench/broken_versions.py
"""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BROKEN = [  # (file, the right line, a broken one, the test that must catch it)
    ("tiMe.py", 'teacher_q = batch["teacher_q"] if',
     'teacher_q = batch["teacher_q"].roll(1, 0) if', "own_teacher"),  # another MDP's teacher
    ("tiMe.py", 'terms["generator"] = (model.generate(obs, flat(z), embedding)',
     'terms["generator"] = (model.generate(obs, flat(bcq.sample_latent(z.shape, obs.device)), embedding)',
     "own_teacher"),  # G_S and G_j on different z
    ("tiMe.py", 'terms["perturbation"] = (model.perturbation(obs, flat(teacher_action), embedding)',
     'terms["perturbation"] = (model.perturbation(obs, actions, embedding)', "own_teacher"),  # xi_S at the data's a
    ("tiMe.py", "gaps = centred(teachers.q(repeated, candidates).view(k * b, n)) / model.q_std",
     "gaps = teachers.q(repeated, candidates).view(k * b, n) / model.q_std", "own_teacher"),  # gaps not centred
    ("tiMe.py", "ctx = ctx + (ctx >= idx[..., None]).long()", "ctx = ctx", "own_transition"),
    ("tiMe.py", 'model.fit_normalization(transitions.flatten(0, 1), stats["teacher_q"].flatten())',
     'model.fit_normalization(transitions[0], stats["teacher_q"].flatten())', "standardises"),  # one MDP's data
    ("bcq.py", "soft_clipped = cfg.lmbda * q.min(0).values + (1 - cfg.lmbda) * q.max(0).values",
     "soft_clipped = cfg.lmbda * q.max(0).values + (1 - cfg.lmbda) * q.min(0).values", "closed_form"),
    ("bcq.py", 'cfg.gamma * (1 - batch["terminations"]) * next_value', "cfg.gamma * next_value", "closed_form"),
    ("sac.py", "torch.log(self.action_scale * (1 - squashed.pow(2)) + 1e-6)",
     "torch.log(1 - squashed.pow(2) + 1e-6)", "tanh_squashed"),  # the action scale's Jacobian left out
    ("bmrl/report.py", "float(np.interp(r[\"task\"], xs, ys))",
     "float(ys[np.abs(xs - r[\"task\"]).argmin()])", "differ_by_task"),  # the nearest teacher, not interpolated
    ("bmrl/report.py", "return SplitScore(gains / margin if summed and margin > 1e-9 else None,",
     "return SplitScore(float(np.mean(scores)) if scores else None,", "no_better_than_random"),  # mean, not ratio
    ("bmrl/report.py", "for r in chosen if r[ratio_key] is None]", "for r in chosen if False]",
     "no_better_than_random"),  # a left-out task not counted
    ("bmrl/run.py", 'config["phases"] = at_equal_compute(config["phases"], n - len(config["validation_tasks"]))',
     'config["phases"] = config["phases"]', "teachers_widths"),  # the merged baselines at their own budgets
    ("bmrl/phases.py", 'if "batch_sac" in run.baselines:', "if True:", "only_the_baselines"),  # --baselines ignored
    ("bmrl/evaluation.py", 'return settings.get("reference_episodes", settings["episodes"]) if method in REFERENCES',
     'return settings["episodes"] if method in REFERENCES', "only_the_baselines"),  # references on fewer episodes
    ("bmrl/run.py", "run.mark_done(name, time.perf_counter() - start + run.earlier_s - earlier_s,",
     "run.mark_done(name, time.perf_counter() - start,", "wall_time"),  # the last attempt's time only
    ("bmrl/phases.py", 'run.earlier_s += float(mark.get("spent_s", 0.0))', "pass", "wall_time"),  # done groups: 0 s
    ("bmrl/phases.py", "spent_s = now - last_end + run.earlier_s - resumed_by_then", "spent_s = now - last_end",
     "wall_time"),  # a group's mark without what its checkpoint held
]
TEST_FILES = {"differ_by_task": "tests/test_report.py", "no_better_than_random": "tests/test_report.py",
              "teachers_widths": "tests/test_baselines.py", "only_the_baselines": "tests/test_baselines.py",
              "wall_time": "tests/test_faults.py"}
for name, right, wrong, test in BROKEN:
    path = ROOT / name
    source = path.read_text()
    assert right in source, f"{name} no longer holds: {right}"
    path.write_text(source.replace(right, wrong))
    try:
        result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x",
                                 TEST_FILES.get(test, "tests/test_core_maths.py"), "-k", test],
                                cwd=ROOT, capture_output=True, text=True)
        print("FAILS" if result.returncode else "PASSES (the test misses it)", f"{test}: {wrong[:80]}")
    finally:
        path.write_text(source)
