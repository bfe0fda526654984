"""What the distillation kept of its teachers, and which part of tiMe loses the return.

``fidelity`` measures Q_S, G_S and xi_S against the teachers on transitions held out of training
(does Q_S rank G_j's candidates as Q_j does, is G_S conditioned on the MDP, does the embedding carry
the task); ``diagnosis`` rolls tiMe out on the train tasks (and on the validation MDPs, against
their own teachers) with its parts swapped for the teachers' one at a time (``PartSwapAgent``), and
``fidelity_at_visits`` repeats the fidelity measurement at the states the policies visit.
docs/diagnosis.md explains how to read them.
"""

from __future__ import annotations

import numpy as np
import torch

import bcq
import tiMe
from bmrl.evaluation import NO_ENV, MemorylessPolicy, checked_episodes, random_policy, run_episodes
from bmrl.progress import Progress
from bmrl.report import VISIT_MEASURES, r_squared
from bmrl.run import Run, acting, phase


def split_holdout(batches: list[dict[str, np.ndarray]], fraction: float, seed: int
                  ) -> tuple[list[dict[str, np.ndarray]], list[dict[str, np.ndarray]]]:
    """Each MDP's batch cut at random into the transitions the distillation learns from and a
    held-out share on which its fidelity to the teachers is measured: ``fraction`` of the batch, at
    least one transition and never the last two (the distillation needs one to learn from and one
    as context). A batch with none to spare (``fraction`` 0, or 2 transitions) is measured on the
    transitions it learns from."""
    rng = np.random.default_rng(seed)
    train, held_out = [], []
    for batch in batches:
        n = len(batch["rewards"])
        held = min(max(1, round(fraction * n)), n - 2) if fraction > 0 else 0
        order = rng.permutation(n)
        for out, rows in ((train, order[held:]), (held_out, order[:held] if held else order)):
            out.append({key: value[np.sort(rows)] for key, value in batch.items()})
    return train, held_out


@torch.no_grad()
def fidelity(model: tiMe.TiMe, teachers: tiMe.Teachers, held_out: list[dict[str, np.ndarray]],
             contexts: list[dict[str, np.ndarray]], tasks: list[float], seed: int = 0,
             states_per_task: int = 256) -> dict:
    """What the distillation kept of each teacher, on ``states_per_task`` held-out transitions of
    every train MDP, each with a context drawn from that MDP's ``contexts`` batch:

    - ``q_error``: RMSE of Q_S against Q_j over the candidate actions at a state (G_j's with BCQ
      teachers, uniform random ones for random shooting; as many as tiMe weighs when it acts, so
      ``act_candidates`` or ``shooting_candidates``), relative to ``q_spread``, the spread (std)
      of Q_j over those candidates; ``q_ranking_error`` the same after removing each state's mean
      (what an argmax sees); ``q_agreement`` the share of states where Q_S and Q_j pick the same
      candidate, ``q_regret`` what Q_S's pick loses in Q_j against Q_j's own pick, in spreads;
      ``q_agreement_empty_context`` the agreement with the zero embedding that opens an episode;
      ``q_buffer_rmse`` RMSE at the data's own actions, in Q_j's units;
    - with BCQ teachers: ``generator_error`` the mean squared distance of G_S(s, z, M) to
      G_j(s, z) for the same z, ``generator_error_to_average`` its distance to the average of all
      teachers' G_i(s, z) and ``generator_teacher_to_average`` that of G_j itself (a G_S that ignored
      M would match the average: its error to its teacher would be the last figure);
      ``perturbation_error`` of xi_S(s, a, M) against xi_j(s, a) at a = G_j(s, z), against
      ``perturbation_size``, the mean squared size of xi_j; ``generator_spread`` the variance of
      G_S(s, z, M) over the candidates' z at a state (summed over action dimensions), against
      ``generator_teacher_spread``, that of G_j(s, z): a G_S that ignores z proposes one action
      however many candidates acting draws;
    - ``probe``: a least-squares line from the embedding M to the task value, its R² on these
      buffer contexts and its weights (``report`` applies them to the evaluation's embeddings).
    """
    device = model.transition_mean.device
    generator = np.random.default_rng(seed)
    torch.manual_seed(seed)
    k, s, c = teachers.k, states_per_task, model.config.context_size
    picks = [generator.choice(len(b["rewards"]), s, replace=len(b["rewards"]) < s) for b in held_out]
    stack = lambda key: torch.as_tensor(np.stack([b[key][i] for b, i in zip(held_out, picks)]),  # noqa: E731
                                        dtype=torch.float32, device=device)
    obs, actions = stack("obs"), stack("actions")
    sampler = tiMe.ContextSampler(contexts, device)
    ctx = (torch.rand(k, s, c, device=device) * sampler.sizes[:, None, None]).long()
    context = sampler.transitions[torch.arange(k, device=device)[:, None, None], ctx]
    embedding = model.embed(context.flatten(0, 1)).view(k, s, -1)

    n = model.config.act_candidates if teachers.is_bcq else model.config.shooting_candidates
    repeat = lambda x: x.repeat_interleave(n, dim=1)  # noqa: E731  [K, S, .] -> [K, S * n, .]
    obs_n, embedding_n = repeat(obs), repeat(embedding)
    candidates = tiMe.teacher_candidates(teachers, obs_n, model.max_action)
    teacher_values = teachers.q(obs_n, candidates).view(k, s, n)
    student_values = model.q(obs_n, candidates, embedding_n).view(k, s, n)
    empty_values = model.q(obs_n, candidates, torch.zeros_like(embedding_n)).view(k, s, n)
    spread = teacher_values.std(-1).mean(-1)  # [K]
    best, picked = teacher_values.argmax(-1), student_values.argmax(-1)
    regret = teacher_values.max(-1).values - teacher_values.gather(-1, picked[..., None]).squeeze(-1)
    per_task = {
        "q_spread": spread,
        "q_error": (student_values - teacher_values).pow(2).mean((1, 2)).sqrt() / spread,
        "q_ranking_error": (tiMe.centred(student_values) - tiMe.centred(teacher_values)).pow(2).mean((1, 2)).sqrt()
        / spread,
        "q_agreement": (picked == best).float().mean(-1),
        "q_regret": regret.mean(-1) / spread,
        "q_agreement_empty_context": (empty_values.argmax(-1) == best).float().mean(-1),
        "q_buffer_rmse": (model.q(obs, actions, embedding) - teachers.q(obs, actions)).pow(2).mean((1, 2)).sqrt(),
    }
    if teachers.is_bcq:
        z = bcq.sample_latent((k, s, model.latent_dim), device)
        own = teachers.generate(obs, z)
        # every teacher on every MDP's states: row i of [K, K * S, .] is teacher i
        everyone = teachers.generate(obs.reshape(1, k * s, -1).expand(k, -1, -1),
                                     z.reshape(1, k * s, -1).expand(k, -1, -1))
        average = everyone.mean(0).view(k, s, -1)
        student = model.generate(obs, z, embedding)
        distance = lambda x, y: (x - y).pow(2).sum(-1).mean(-1)  # noqa: E731
        teacher_perturbation = teachers.perturbation(obs, own)
        latents = bcq.sample_latent((k, s * n, model.latent_dim), device)
        spread_over_z = lambda x: x.view(k, s, n, -1).var(2).sum(-1).mean(-1)  # noqa: E731
        per_task.update({
            "generator_error": distance(student, own),
            "generator_error_to_average": distance(student, average),
            "generator_teacher_to_average": distance(own, average),
            "generator_spread": spread_over_z(model.generate(obs_n, latents, embedding_n)),
            "generator_teacher_spread": spread_over_z(teachers.generate(obs_n, latents)),
            "perturbation_error": distance(model.perturbation(obs, own, embedding), teacher_perturbation),
            "perturbation_size": teacher_perturbation.pow(2).sum(-1).mean(-1),
        })
    per_task = {name: value.cpu().numpy() for name, value in per_task.items()}
    probe = linear_probe(embedding.flatten(0, 1).cpu().numpy(), np.repeat(np.asarray(tasks, dtype=np.float64), s))
    return {
        "states_per_task": s, "candidates": n, "context_size": c,
        "held_out_transitions": [int(len(b["rewards"])) for b in held_out],
        "mean": {name: float(value.mean()) for name, value in per_task.items()},
        "per_task": [{"task": float(task), **{name: float(value[i]) for name, value in per_task.items()}}
                     for i, task in enumerate(tasks)],
        "probe": probe,
    }


@torch.no_grad()
def distance_to_data(model: tiMe.TiMe, states: np.ndarray, data: np.ndarray, reference: int = 20_000,
                     seed: int = 0) -> float:
    """How far ``states`` [S, obs] lie from the observations ``data`` [N, obs] an MDP's heads were
    fitted on: the mean over ``states`` of the distance to the nearest of ``reference`` of them, in
    the data's standard deviations per observation dimension (the root mean square over dimensions)."""
    pick = np.random.default_rng(seed).choice(len(data), min(reference, len(data)), replace=False)
    scaled = lambda x: model.normalize_obs(torch.as_tensor(x, dtype=torch.float32,  # noqa: E731
                                                           device=model.transition_mean.device))
    nearest = torch.cdist(scaled(states), scaled(data[pick])).min(1).values
    return float(nearest.mean() / np.sqrt(model.obs_dim))


def linear_probe(embeddings: np.ndarray, targets: np.ndarray) -> dict:
    """Least-squares fit targets ~ embeddings @ w + b: its R² on the same points and (w, b)."""
    design = np.concatenate([embeddings, np.ones((len(embeddings), 1))], 1)
    coef, *_ = np.linalg.lstsq(design, targets, rcond=None)
    return {"r2_buffer": r_squared(design @ coef, targets), "weights": coef[:-1].tolist(), "bias": float(coef[-1])}


def buffer_embeddings(model: tiMe.TiMe, batches: list[dict[str, np.ndarray]], per_task: int = 512,
                      seed: int = 0) -> torch.Tensor:
    """Each MDP's mean embedding over ``per_task`` contexts drawn from its batch: [K, embedding]."""
    torch.manual_seed(seed)
    return tiMe.mdp_embeddings(model, tiMe.ContextSampler(batches, model.transition_mean.device), per_task)


class PartSwapAgent(tiMe.ZeroShotAgent):
    """tiMe with some of its parts swapped for the teachers', to tell which part loses the return:
    env i is train MDP ``rows[i]`` and its teacher is j = rows[i]. ``proposer`` "teacher" takes the
    candidates from G_j and xi_j (BCQ teachers only), ``ranker`` "teacher" ranks them with Q_j, and
    a given ``embedding`` [N, embedding] replaces the one inferred from the episode's context."""

    def __init__(self, model: tiMe.TiMe, teachers: tiMe.Teachers, rows: list[int], proposer: str = "tiMe",
                 ranker: str = "tiMe", embedding: torch.Tensor | None = None, seed: int = 0):
        super().__init__(model, len(rows), seed)
        if proposer == "teacher" and not teachers.is_bcq:
            raise ValueError("Batch SAC teachers propose no candidates (tiMe acts by random shooting)")
        if len(set(rows)) != len(rows):
            raise ValueError("each train MDP at most once")
        self.teachers, self.rows, self.proposer, self.ranker = teachers, list(rows), proposer, ranker
        self.fixed_embedding = embedding

    @torch.no_grad()
    def embedding(self) -> torch.Tensor:
        return super().embedding() if self.fixed_embedding is None else self.fixed_embedding

    def as_teacher_input(self, x: torch.Tensor) -> torch.Tensor:
        """[N, n, .] -> [K, n, .] with env i's rows at teacher rows[i] (the others zero)."""
        full = torch.zeros(self.teachers.k, *x.shape[1:], device=x.device)
        full[self.rows] = x
        return full

    def propose(self, obs, embedding, n):
        if self.proposer != "teacher":
            return super().propose(obs, embedding, n)
        obs = self.as_teacher_input(obs[:, None].expand(-1, n, -1))
        return tiMe.teacher_candidates(self.teachers, obs, self.model.max_action, self.generator)[self.rows]

    def rank(self, obs, candidates, embedding):
        if self.ranker != "teacher":
            return super().rank(obs, candidates, embedding)
        n = candidates.shape[1]
        values = self.teachers.q(self.as_teacher_input(obs[:, None].expand(-1, n, -1)),
                                 self.as_teacher_input(candidates))
        return values[self.rows].squeeze(-1)


def diagnosis(run: Run, model: tiMe.TiMe, teachers: tiMe.Teachers, batches: list[dict[str, np.ndarray]],
              held_out: list[dict[str, np.ndarray]], progress: Progress, episodes: int,
              mdps: list[int] | None = None) -> dict:
    """Which part of tiMe loses the return, by rollouts on the MDPs ``mdps`` (the run's indices;
    the distilled ones unless given), ``teachers``, ``batches`` and ``held_out`` being theirs: the
    teacher; tiMe with one part swapped for the teacher's (its candidates ranked by Q_S, tiMe's
    candidates ranked by Q_j: both with the embedding fixed to the MDP's mean over buffer contexts,
    so that identifying the MDP is not in question); tiMe with that fixed embedding; tiMe as tested
    (zero embedding, then its own transitions); random. ``vs_teacher`` is (R - R_random) /
    (R_teacher - R_random) per task, then the mean. With BCQ teachers, also what tiMe kept of them
    where the teacher and tiMe go (``fidelity_at_visits``)."""
    config, seed = run.config, run.seed("diagnose")
    mdps = run.distilled_rows if mdps is None else mdps
    rows = list(range(teachers.k))
    fixed = buffer_embeddings(model, batches, seed=seed)
    swap = lambda **parts: PartSwapAgent(model, teachers, rows, embedding=fixed, seed=seed, **parts)  # noqa: E731
    _, act_dim, max_action = run.spaces()
    rng = np.random.default_rng(seed)
    own = "G_S, xi_S" if model.bcq_heads else "uniform"
    if model.bcq_heads and model.config.act_nearest:
        own += f", also at the {model.config.act_nearest} nearest train MDPs"
        if model.config.act_nearest_after:
            own += f" from step {model.config.act_nearest_after + 1} of an episode on"
    policies = {"teacher": ("teacher's policy", "", "", MemorylessPolicy(lambda o: teachers.act(o, rows)))}
    if teachers.is_bcq:
        policies["teacher's candidates, Q_S"] = ("G_j, xi_j", "Q_S", "buffer mean", swap(proposer="teacher"))
    policies["tiMe's candidates, Q_j"] = (own, "Q_j", "buffer mean", swap(ranker="teacher"))
    policies["tiMe, buffer embedding"] = (own, "Q_S", "buffer mean", swap())
    context = ("its whole episode" if model.config.test_context == "episode"
               else f"its last {model.config.recent_context_size}")
    policies["tiMe as tested"] = (own, "Q_S", f"zero, then {context}", tiMe.ZeroShotAgent(model, teachers.k, seed))
    policies["random"] = ("uniform", "", "", random_policy(rng, max_action, act_dim))
    tasks = [config["train_tasks"][k] for k in mdps]
    env_kwargs = [{config["parameter"]: t} for t in tasks]
    bar = progress.bar("diagnose" if mdps == run.distilled_rows else "diagnose validation", len(policies))
    results = {}
    for name, (*_, policy) in policies.items():
        progress.update(bar, status=name)
        results[name] = run_episodes(policy, config["env_id"], env_kwargs, episodes, seed)
        progress.advance(bar)
    teacher, random = (results[name]["returns"].mean(1) for name in ("teacher", "random"))
    gap = np.where(teacher - random > 1e-9, teacher - random, np.nan)  # a task whose teacher is no better: no score
    table = []
    for name, (proposer, ranker, embedding, _) in policies.items():
        returns = results[name]["returns"].mean(1)
        row = {"policy": name, "proposer": proposer, "ranker": ranker, "embedding": embedding,
               "return_mean": float(returns.mean()), "vs_teacher": float(np.nanmean((returns - random) / gap)),
               "returns": returns.tolist()}
        if "mean_velocity" in results[name]:
            row["mean_velocity"] = float(results[name]["mean_velocity"].mean())
        table.append(row)
    result = {"tasks": tasks, "episodes": episodes, "rows": table,
              "acting": acting(model)}
    if teachers.is_bcq:
        first = {name: results[name]["returns"][:, 0] for name in ("teacher", "tiMe as tested", "random")}
        failed = first["tiMe as tested"] < (first["teacher"] + first["random"]) / 2
        result["fidelity_at_visits"] = fidelity_at_visits(
            model, teachers, batches, held_out, {name: results[name]["trajectories"] for name in first},
            failed, tasks, seed)
    return result


def fidelity_at_visits(model: tiMe.TiMe, teachers: tiMe.Teachers, batches: list[dict[str, np.ndarray]],
                       held_out: list[dict[str, np.ndarray]], trajectories: dict[str, list[np.ndarray]],
                       failed: np.ndarray, tasks: list[float], seed: int, states: int = 256) -> list[dict]:
    """``fidelity`` where the policies go: model/fidelity.json measures G_S, xi_S and Q_S on
    held-out transitions of the data, but a policy that drifts off the data's states meets states
    that measurement never saw. Rows: the held-out transitions, then ``states`` evenly spaced states
    of each policy's first episode on every train task (``trajectories``), tiMe's split into the
    tasks whose episode ``failed`` and the rest; each with ``distance_to_data``."""
    def visited(trajectory: np.ndarray) -> dict[str, np.ndarray]:
        picks = np.linspace(0, len(trajectory) - 2, states).round().astype(int)  # the states it acted in
        return {"obs": trajectory[picks].astype(np.float32), "actions": np.zeros((states, model.act_dim), np.float32),
                "rewards": np.zeros(states, np.float32)}

    sources = {"held-out transitions": held_out, "teacher's visits": [visited(t) for t in trajectories["teacher"]],
               "tiMe's visits": [visited(t) for t in trajectories["tiMe as tested"]]}
    per_task = {}
    for name, where in sources.items():
        kept = fidelity(model, teachers, where, batches, tasks, seed, states)["per_task"]
        per_task[name] = [{**row, "distance_to_data": distance_to_data(model, at["obs"], data["obs"], seed=seed)}
                          for row, at, data in zip(kept, where, batches)]
    everywhere = np.ones(len(tasks), bool)
    groups = [(name, name, everywhere) for name in sources] + [
        ("tiMe's visits, tasks it failed", "tiMe's visits", failed),
        ("tiMe's visits, the rest", "tiMe's visits", ~failed)]
    rows = []
    for name, source, keep in groups:
        picked = [row for row, k in zip(per_task[source], keep) if k]
        if picked:
            rows.append({"states": name, "tasks": len(picked),
                         **{c: float(np.mean([row[c] for row in picked]))
                            for c in ("distance_to_data", *VISIT_MEASURES)}})
    return rows


@phase("diagnose", needs="distill")
def diagnose(run: Run, progress: Progress, episodes: int | None = None) -> None:
    """Writes ``diagnosis`` to eval/diagnosis.json."""
    if run.offline:
        progress.note(NO_ENV.format(phase="diagnose"))
        return
    every = run.batches_as_distilled(progress)
    model = run.model()
    distilled, episodes = run.distilled_rows, checked_episodes(episodes, run.config)
    train, held_out = split_holdout([every[k] for k in distilled], model.config.holdout_fraction,
                                    run.seed("distill"))
    result = diagnosis(run, model, run.teachers(distilled), train, held_out, progress, episodes)
    if validation := run.validation_rows:  # tiMe saw none of their data: all of it is held out
        unseen = [every[k] for k in validation]
        result["validation"] = diagnosis(run, model, run.teachers(validation), unseen, unseen, progress, episodes,
                                         validation)
    run.folder("eval")
    run.write("eval/diagnosis.json", result)
