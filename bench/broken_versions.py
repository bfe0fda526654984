"""Each test of tests/test_core_maths.py against a deliberately broken version of the code it checks:
the line is replaced, the test run, the file restored. Every line printed should say FAILS.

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
]
for name, right, wrong, test in BROKEN:
    path = ROOT / name
    source = path.read_text()
    assert right in source, f"{name} no longer holds: {right}"
    path.write_text(source.replace(right, wrong))
    try:
        result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "tests/test_core_maths.py", "-k", test],
                                cwd=ROOT, capture_output=True, text=True)
        print("FAILS" if result.returncode else "PASSES (the test misses it)", f"{test}: {wrong[:80]}")
    finally:
        path.write_text(source)
