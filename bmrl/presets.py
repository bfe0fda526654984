"""The presets as data: every phase's settings per preset and family, as overrides of each
algorithm file's config. `smoke` runs in seconds (tests); `default` is sized for a 2-core CPU;
`paper` keeps the paper's budgets and network sizes (appendix B, rlkit SAC, Fujimoto's BCQ) and is
meant for a GPU. Each departure from the paper is one comment at its setting; docs/presets.md has
the reasons and the measurements behind them.
"""

from __future__ import annotations

from dataclasses import asdict, replace

import bcq
import envs
import sac
import tiMe

SMALL_TIME = dict(embedding_dim=8, encoder_width=32, state_action_width=32, state_action_dim=16,
                  model_width=8, q_width=32, generator_layers=2, generator_width=32,
                  perturbation_layers=2, perturbation_width=32, batch_per_task=16)
SMALL_BCQ = dict(hidden1=32, hidden2=32, vae_hidden=32, batch_size=64)
SMOKE_MUJOCO = dict(teacher=dict(SMALL_BCQ, updates=200), batch_sac=dict(hidden=32, batch_size=64),
                    batch_sac_updates=200, distill=dict(SMALL_TIME, updates=200), episodes=1)
PAPER_TIME = {
    "hopper": dict(embedding_dim=8, encoder_layers=3, encoder_width=256, state_action_layers=4,
                   state_action_width=16, state_action_dim=8, model_layers=2, model_width=4,
                   q_layers=8, q_width=128, batch_per_task=2),
    "halfcheetah": dict(embedding_dim=64, encoder_layers=7, encoder_width=512, state_action_layers=7,
                        state_action_width=512, state_action_dim=64, model_layers=1, model_width=64,
                        q_layers=8, q_width=512, generator_layers=7, generator_width=750,
                        perturbation_layers=7, perturbation_width=400, batch_per_task=2),
}
TOY_DISTILL = dict(lr=1e-3, cosine_decay=True, batch_per_task=128,  # paper: constant 3e-4; docs/presets.md#toy-recipe
                   empty_context_fraction=0.1)  # not in the paper; docs/presets.md#empty-contexts
HALFCHEETAH_DISTILL = dict(
    ranking_loss=True,  # not in the paper; docs/presets.md#ranking-loss
    updates=20_000, batch_per_task=16, lr=1e-3, cosine_decay=True,  # docs/presets.md#distillation-budget
    generator_layers=4, generator_width=768,  # paper: 7x750; docs/presets.md#generator-size
    act_candidates=100,  # BCQ: 10; docs/presets.md#proposals-when-acting
    act_nearest=4)  # not in the paper; docs/presets.md#proposals-at-the-nearest-train-mdps
HOPPER_DISTILL = dict(
    # halfcheetah's optimisation on hopper; docs/presets.md#hopper-distillation
    ranking_loss=True, updates=20_000, batch_per_task=16, lr=1e-3, cosine_decay=True,
    empty_context_fraction=0.1,  # not in the paper; docs/presets.md#empty-contexts
    test_context="episode",  # paper: the last transition; docs/presets.md#whole-episode-context
    act_nearest=1)  # not in the paper; docs/presets.md#proposals-at-the-nearest-train-mdps
THERMOSTAT_DEFAULT = dict(  # no paper budget; docs/presets.md#thermostat
    collect=dict(total_steps=8_000, learning_starts=1_000, hidden=64, update_ratio=0.5, batch_size=128,
                 eval_every=1_000),
    teacher=dict(hidden1=64, hidden2=64, vae_hidden=64, updates=6_000),
    batch_sac=dict(hidden=64, batch_size=128), batch_sac_updates=6_000,
    distill=dict(embedding_dim=8, encoder_layers=2, encoder_width=64, state_action_width=64, state_action_dim=16,
                 model_width=16, q_width=64, generator_layers=2, generator_width=64, perturbation_layers=2,
                 perturbation_width=64, batch_per_task=32, updates=8_000, lr=1e-3, cosine_decay=True),
    episodes=5)
# Every method 5 episodes per task, the references a score divides by (teacher, oracle, random) 10:
# at 2, single cells moved too much between evaluations (docs/presets.md#evaluation-episodes).
MUJOCO_EPISODES = dict(episodes=5, reference_episodes=10)
# The oracle always gets the collect phase's budget (docs/presets.md#oracle-budget).
PRESETS: dict[str, dict[str, dict]] = {
    "smoke": {
        "point": dict(
            collect=dict(total_steps=600, learning_starts=200, hidden=32, batch_size=64, eval_every=300),
            teacher_kind="batch_sac", teacher=dict(hidden=32, batch_size=64), teacher_updates=300,
            batch_sac=dict(hidden=32, batch_size=64), batch_sac_updates=300,
            distill=dict(SMALL_TIME, updates=300), episodes=1),
        "hopper": dict(
            SMOKE_MUJOCO,
            collect=dict(total_steps=1_000, learning_starts=500, hidden=32, batch_size=64, eval_every=500)),
        "halfcheetah": dict(
            SMOKE_MUJOCO,
            collect=dict(total_steps=800, learning_starts=400, hidden=32, batch_size=64, eval_every=400)),
        "thermostat": dict(
            SMOKE_MUJOCO,
            collect=dict(total_steps=480, learning_starts=192, hidden=32, batch_size=64, eval_every=240)),
    },
    "default": {
        "point": dict(  # the toy's budgets; docs/presets.md#toy-recipe
            collect=dict(total_steps=5_000, learning_starts=1_000, hidden=64, batch_size=128, eval_every=500),
            teacher_kind="batch_sac", teacher=dict(hidden=64, batch_size=128), teacher_updates=10_000,
            batch_sac=dict(hidden=64, batch_size=128), batch_sac_updates=10_000,
            distill=dict(TOY_DISTILL, updates=40_000), episodes=5),
        "hopper": dict(
            collect=dict(total_steps=40_000, learning_starts=5_000, hidden=128, update_ratio=0.5,  # paper: 1M steps,
                         eval_every=5_000),  # 256 wide, 1 update a step; docs/presets.md#cpu-budgets
            teacher=dict(hidden1=128, hidden2=128, vae_hidden=128, updates=20_000),  # Fujimoto: 400-300, VAE 750
            batch_sac=dict(hidden=128), batch_sac_updates=10_000,
            distill=dict(PAPER_TIME["hopper"], **HOPPER_DISTILL), **MUJOCO_EPISODES),
        "halfcheetah": dict(
            collect=dict(total_steps=60_000, learning_starts=2_000, hidden=128, update_ratio=0.5,  # docs/presets.md
                         eval_every=2_000),  # #cpu-budgets
            teacher=dict(hidden1=128, hidden2=128, vae_hidden=128,
                         updates=10_000, lr=6e-4),  # half the updates, twice the lr: docs/presets.md
            batch_sac=dict(hidden=128), batch_sac_updates=10_000,
            distill=dict(HALFCHEETAH_DISTILL, embedding_dim=64,
                         encoder_layers=2, encoder_width=128, q_layers=3, q_width=128,  # paper: f 7x512, Q_S 8x512
                         test_context="episode"),  # paper: the last transition; docs/presets.md#whole-episode-context
            **MUJOCO_EPISODES,
            precision="bf16",  # where the hardware has bf16 units; docs/presets.md#bf16
            recent_fraction=0.5),  # the later half of each buffer; docs/presets.md#later-half-data
        "thermostat": THERMOSTAT_DEFAULT,
    },
    "paper": {
        "point": dict(
            collect=dict(total_steps=10_000, learning_starts=1_000, eval_every=1_000),
            teacher_kind="batch_sac", teacher=dict(), teacher_updates=10_000,
            batch_sac=dict(), batch_sac_updates=10_000,
            distill=dict(TOY_DISTILL, updates=40_000), episodes=5),  # the default's recipe: docs/presets.md#toy-recipe
        "hopper": dict(
            collect=dict(total_steps=1_000_000, learning_starts=1_000, eval_every=10_000),
            teacher=dict(updates=100_000), batch_sac=dict(), batch_sac_updates=100_000,
            distill=dict(PAPER_TIME["hopper"], updates=200_000), **MUJOCO_EPISODES),
        "halfcheetah": dict(
            collect=dict(total_steps=60_000, learning_starts=1_000, eval_every=2_000),
            teacher=dict(updates=50_000), batch_sac=dict(), batch_sac_updates=50_000,
            distill=dict(PAPER_TIME["halfcheetah"], updates=200_000), **MUJOCO_EPISODES),
        "thermostat": dict(  # no paper budget: appendix-B sizes; docs/presets.md#thermostat
            collect=dict(total_steps=20_000, learning_starts=1_000, eval_every=1_000),
            teacher=dict(updates=50_000), batch_sac=dict(), batch_sac_updates=50_000,
            distill=dict(PAPER_TIME["hopper"], updates=200_000), episodes=5),
    },
}
# halfcheetah-mass takes halfcheetah's budgets; at `default` what its seeds were measured with
# (docs/presets.md#halfcheetah-mass).
for _preset in PRESETS:
    PRESETS[_preset]["halfcheetah-mass"] = PRESETS[_preset]["halfcheetah"]
PRESETS["default"]["halfcheetah-mass"] = dict(
    PRESETS["default"]["halfcheetah"], recent_fraction=1.0,
    teacher=dict(PRESETS["default"]["halfcheetah"]["teacher"], updates=20_000, lr=3e-4),
    distill=dict(PRESETS["default"]["halfcheetah"]["distill"], test_context="recent", generator_layers=3,
                 generator_width=512, act_nearest=0))
# A family from any gymnasium env takes the thermostat's budgets, measured on no other env; a user
# tunes them in the run's config.json (docs/presets.md#any-env).
ANY_ENV = "any gymnasium env"
for _preset in PRESETS:
    PRESETS[_preset][ANY_ENV] = PRESETS[_preset]["thermostat"]


def preset_row(preset: str, family: str) -> dict:
    return PRESETS[preset][family if family in envs.FAMILIES else ANY_ENV]


def phase_settings(preset: str, family: str, precision: str = "fp32") -> dict:
    """Every setting of every phase, as stored in a run's config.json. ``precision`` applies to the
    SAC and BCQ updates (collect, extract, oracle) and to tiMe's heads (their output layers stay
    float32: see ``tiMe.head``)."""
    p = preset_row(preset, family)
    sac_config = replace(sac.SACConfig(), precision=precision)
    # The toy's phase 1 is Batch SAC per MDP (paper section 5.1); every other family's is BCQ.
    if p.get("teacher_kind", "bcq") == "batch_sac":
        teacher = {"kind": "batch_sac", "updates": p["teacher_updates"],
                   "sac": asdict(replace(sac_config, **p["teacher"]))}
    else:
        teacher = {"kind": "bcq", "bcq": asdict(replace(bcq.BCQConfig(precision=precision), **p["teacher"]))}
    return {
        "collect": asdict(replace(sac_config, **p["collect"])),
        "extract": {"teacher": teacher, "batch_sac": {
            "updates": p["batch_sac_updates"], "sac": asdict(replace(sac_config, **p["batch_sac"]))},
            "recent_fraction": p.get("recent_fraction", 1.0)},
        "distill": asdict(replace(tiMe.TiMeConfig(precision=precision), **p["distill"])),
        "evaluate": {"episodes": p["episodes"], "reference_episodes": p.get("reference_episodes", p["episodes"])},
    }


def at_equal_compute(phases: dict, distilled_mdps: int) -> dict:
    """``phases`` with the merged baselines (Batch SAC, and merged BCQ where the teachers are BCQ)
    seeing at least the distillation's transitions, updates x minibatch, on ``distilled_mdps`` MDPs'
    data: as many updates as the distillation, or more, and a minibatch as large as it takes. Their
    widths are the teachers' at the smoke and default presets (tests/test_baselines.py checks that)."""
    distill = phases["distill"]
    samples = distill["updates"] * distill["batch_per_task"] * distilled_mdps

    def budget(updates: int, batch_size: int) -> dict:
        updates = max(updates, distill["updates"])
        return {"updates": updates, "batch_size": max(batch_size, -(-samples // updates))}

    extract = phases["extract"]
    batch_sac = budget(extract["batch_sac"]["updates"], extract["batch_sac"]["sac"]["batch_size"])
    out = {**extract, "batch_sac": {"updates": batch_sac["updates"],
                                    "sac": {**extract["batch_sac"]["sac"], "batch_size": batch_sac["batch_size"]}}}
    teacher = extract["teacher"]
    if teacher["kind"] == "bcq":
        out["bcq_merged"] = {**teacher["bcq"], **budget(teacher["bcq"]["updates"], teacher["bcq"]["batch_size"])}
    return {**phases, "extract": out}


# What each phase adds to the run's seed, so that no two phases draw the same random numbers; one pair
# does: the oracle's SAC evaluates at its seed + 10_000, the diagnose seed, but on the test tasks, and
# diagnose on the train tasks (where a test task is a train task, the oracle is not trained). A run
# records the table in config.json ("seed_offsets"). (sac.py and bcq.py add 10_000 for their own evaluations, and
# tiMe.py's command line 20_000 for its test: those stay each file's own business.) Group g of a
# per-MDP phase adds g times GROUP_SEED_STRIDE, which is above every offset (``group_seed``).
GROUP_SEED_STRIDE = 100_000
SEED_OFFSETS = {"collect": 0, "teachers": 1, "batch_sac": 2, "distill": 3, "bcq_merged": 4, "context_bcq": 5,
                "value_check": 30_000, "evaluate": 40_000, "oracle": 50_000, "diagnose": 60_000}
