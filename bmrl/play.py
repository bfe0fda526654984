"""`bmrl play`: tiMe rolled out zero-shot at any task value, one summary per episode, and the rollout
as a video with a caption per frame (a second method beside it with ``compare``).

MuJoCo families render through gymnasium's ``rgb_array`` mode (headless: Mesa's EGL, which ``play``
picks where MUJOCO_GL is unset and there is no display); the toy and the thermostat are drawn with
matplotlib. GIFs are written with Pillow, MP4s with imageio's ffmpeg (the ``video`` extra).
"""

from __future__ import annotations

import gc
import os
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image, ImageDraw, ImageFont  # noqa: E402

from bmrl import context_bcq, evaluation, report  # noqa: E402
from bmrl.agent import Agent, env_of, load_agent  # noqa: E402
from bmrl.config import MAX_EPISODES  # noqa: E402
from bmrl.errors import BadInput  # noqa: E402
from bmrl.run import Run  # noqa: E402

WIDTH, HEIGHT, CAPTION = 320, 240, 32  # pixels: frame and caption band, multiples of 16 for MP4
MAX_FPS = 50  # GIF frames last at least 20 ms in most viewers
COMPARABLE = ("teacher", "context_bcq", "bcq_merged", "batch_sac", "oracle", "random")
NO_GL = ("cannot render {env_id} here ({why}); on a machine without a display install Mesa's EGL "
         "(apt install libegl1 libgl1-mesa-dri) and set MUJOCO_GL=egl")
NO_FFMPEG = "writing MP4 needs imageio with its ffmpeg: pip install 'bmrl[video]' (a .gif needs nothing more)"


class Memoryless:
    """A policy without context (a teacher, a baseline, random) in the Agent's one-env interface."""

    def __init__(self, policy: evaluation.MemorylessPolicy):
        self.policy = policy

    def reset(self) -> None:
        pass

    def act(self, obs) -> np.ndarray:
        return self.policy.act(np.asarray(obs, dtype=np.float32)[None])[0]

    def observe(self, *transition) -> None:
        pass

    def task_estimate(self) -> None:
        return None


def compared_policy(run: Run, method: str, task: float, seed: int) -> tuple[Agent | Memoryless, str]:
    """``method``'s policy as ``bmrl evaluate`` builds it, and its name in the caption: the teacher
    of the nearest train task, the oracle only on a test task; context_bcq acts as tiMe does."""
    if method not in COMPARABLE:
        raise BadInput(f"--compare: choose one of {', '.join(COMPARABLE)}, got {method!r}")
    if method in report.BASELINES and method not in run.baselines:
        raise BadInput(f"--compare {method}: this run has none (left out by --baselines, its teachers are not BCQ, "
                       "or it predates it)")
    if method == "context_bcq":
        model = run.model("context_bcq baseline", "baselines/context_bcq.safetensors", context_bcq.load_model)
        return Agent(model, seed, run.config["parameter"], None), method
    train = np.asarray(run.config["train_tasks"])
    at = float(train[np.abs(train - task).argmin()]) if method == "teacher" else task
    if method == "oracle" and not any(np.isclose(task, run.config["test_tasks"])):
        raise BadInput(f"--compare oracle: the oracle is trained on the test tasks only "
                       f"({', '.join(f'{t:g}' for t in run.config['test_tasks'])}), not {task:g}")
    methods, _ = evaluation.evaluation_methods(run, [at], seed)
    if method not in methods:
        raise BadInput(f"--compare {method}: this run has none (no oracle was trained)")
    return Memoryless(methods[method][0]), f"teacher of {at:.4g}" if method == "teacher" else method


# --------------------------------------------------------------------------- frames


def rendered(env, env_id: str) -> np.ndarray:
    """``env.render()``'s frame; where no GL backend can be had, BadInput with what to install."""
    quiet, sys.unraisablehook = sys.unraisablehook, lambda _: None  # a half-made viewer fails again in __del__
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # glfw's warnings, before its error
            return env.render()
    except Exception as e:  # noqa: BLE001 (each GL backend fails in its own way)
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
    finally:
        gc.collect()
        sys.unraisablehook = quiet
    raise BadInput(NO_GL.format(env_id=env_id, why=why))


class Canvas:
    """A matplotlib figure of WIDTH x HEIGHT pixels, read back as an RGB frame."""

    def __init__(self):
        self.fig, self.ax = plt.subplots(figsize=(WIDTH / 80, HEIGHT / 80), dpi=80)

    def read(self) -> np.ndarray:
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        plt.close(self.fig)


class PlaneDrawing(Canvas):
    """The toy: the half circle of goals, this MDP's goal and the point's path so far."""

    def __init__(self, task: float):
        super().__init__()
        angles = np.linspace(0, np.pi, 100)
        self.ax.plot(10 * np.cos(angles), 10 * np.sin(angles), color="0.8", lw=1)
        self.ax.plot(10 * np.cos(task), 10 * np.sin(task), "*", color="C3", ms=12)
        self.path, = self.ax.plot([0], [0], "o-", color="C0", ms=2, lw=1)
        self.ax.set(xlim=(-12, 12), ylim=(-2, 12), aspect="equal", xticks=[], yticks=[])
        self.fig.tight_layout(pad=0.2)
        self.x, self.y = [0.0], [0.0]

    def __call__(self, env, obs: np.ndarray, info: dict) -> np.ndarray:
        self.x.append(float(obs[0]))
        self.y.append(float(obs[1]))
        self.path.set_data(self.x, self.y)
        return self.read()


class ThermostatDrawing(Canvas):
    """The greenhouse's day so far: indoor and outdoor temperature, the setpoint, the heater power."""

    def __init__(self, task: float):
        super().__init__()
        self.hours, self.indoor, self.outdoor, self.power = [], [], [], []
        self.indoor_line, = self.ax.plot([], [], color="C3", label="indoor °C")
        self.outdoor_line, = self.ax.plot([], [], color="C0", label="outdoor °C")
        self.ax.axhline(20, color="0.6", ls="--", lw=1)
        self.power_ax = self.ax.twinx()
        self.power_line, = self.power_ax.plot([], [], color="C1", lw=1, label="heater kW")
        self.ax.set(xlim=(0, 24), ylim=(-12, 32), xlabel="hour")
        self.power_ax.set(ylim=(0, 13))
        self.ax.legend(handles=[self.indoor_line, self.outdoor_line, self.power_line], fontsize=6, loc="lower right")
        self.fig.tight_layout(pad=0.3)

    def __call__(self, env, obs: np.ndarray, info: dict) -> np.ndarray:
        self.hours.append(len(self.hours) * 0.25 + 0.25)
        self.indoor.append(info["indoor_c"])
        self.outdoor.append(info["outdoor_c"])
        self.power.append(info["power_kw"])
        self.indoor_line.set_data(self.hours, self.indoor)
        self.outdoor_line.set_data(self.hours, self.outdoor)
        self.power_line.set_data(self.hours, self.power)
        return self.read()


class EnvFrames:
    """The env's own ``rgb_array`` frames (the MuJoCo families, any env that has the mode)."""

    def __init__(self, env_id: str):
        self.env_id = env_id

    def __call__(self, env, obs: np.ndarray, info: dict) -> np.ndarray:
        return rendered(env, self.env_id)

    def close(self) -> None:
        pass


DRAWINGS = {"point": PlaneDrawing, "thermostat": ThermostatDrawing}


def video_env(config: dict, task: float):
    """The run's env at ``task`` and what draws its frames."""
    if config["family"] in DRAWINGS:
        return env_of(config, task), DRAWINGS[config["family"]](task)
    env = env_of(config, task)
    if "rgb_array" not in env.metadata.get("render_modes", []):
        raise BadInput(f"{config['env_id']} has no rgb_array render mode, so no video of it can be made")
    env.close()
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"  # headless: Mesa's software EGL
    return env_of(config, task, render_mode="rgb_array", width=WIDTH, height=HEIGHT), EnvFrames(config["env_id"])


def captioned(frame: np.ndarray, lines: list[str]) -> np.ndarray:
    image = Image.fromarray(frame).resize((WIDTH, HEIGHT))
    out = Image.new("RGB", (WIDTH, HEIGHT + CAPTION), "white")
    out.paste(image, (0, CAPTION))
    ImageDraw.Draw(out).multiline_text((4, 2), "\n".join(lines), fill="black", spacing=2,
                                       font=ImageFont.load_default(size=12))
    return np.asarray(out)


# --------------------------------------------------------------------------- rollouts


@dataclass
class Episode:
    """One episode's summary, and its captioned frames (when a video is made)."""

    steps: int = 0
    total: float = 0.0
    velocities: list[float] = field(default_factory=list)
    named: float | None = None
    frames: list[np.ndarray] = field(default_factory=list)


def roll_out(policy: Agent | Memoryless, name: str, config: dict, task: float, episodes: int, seed: int,
             video: bool, every: int) -> list[Episode]:
    """``episodes`` episodes of ``policy`` at ``task``, in the order ``bmrl evaluate`` plays them (the
    env reset with ``seed``, then on from there); a frame at every ``every``-th step with ``video``."""
    env, draw = video_env(config, task) if video else (env_of(config, task), None)
    if isinstance(policy, Agent):
        policy.check(env)
    torch.manual_seed(seed)  # BCQ's candidates come from torch's global generator (run_episodes does the same)
    played = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed if e == 0 else None)
        policy.reset()
        episode, done = Episode(), False
        while not done:
            action = policy.act(obs)
            next_obs, reward, terminated, truncated, info = env.step(action)
            policy.observe(obs, action, reward, next_obs)
            episode.steps, episode.total = episode.steps + 1, episode.total + float(reward)
            if "x_velocity" in info:
                episode.velocities.append(float(info["x_velocity"]))
            episode.named = policy.task_estimate()
            if draw is not None and (episode.steps - 1) % every == 0:
                named = "" if episode.named is None else f"named {episode.named:.3g}, "
                episode.frames.append(captioned(draw(env, next_obs, info), [
                    f"{name}  episode {e}  step {episode.steps}",
                    f"return {episode.total:.1f}  {named}true {config['parameter']} {task:.3g}"]))
            obs, done = next_obs, terminated or truncated
        played.append(episode)
    env.close()
    if draw is not None:
        draw.close()
    return played


def side_by_side(left: list[Episode], right: list[Episode]) -> list[np.ndarray]:
    """Both methods' frames, episode by episode; the one that ended first holds its last frame."""
    frames = []
    for a, b in zip(left, right):
        for i in range(max(len(a.frames), len(b.frames))):
            frames.append(np.concatenate([a.frames[min(i, len(a.frames) - 1)], b.frames[min(i, len(b.frames) - 1)]], 1))
    return frames


def check_video_path(video: Path) -> None:
    if video.suffix.lower() not in (".gif", ".mp4"):
        raise BadInput(f"--video: a .gif or .mp4 file, got {video.name}")
    if video.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise BadInput(NO_FFMPEG) from None
    if not video.parent.is_dir():
        raise BadInput(f"--video: no folder {video.parent}")


def write_video(video: Path, frames: list[np.ndarray], fps: float) -> None:
    """The frames as a GIF (Pillow) or an MP4 (imageio's ffmpeg), written whole or not at all."""
    part = video.with_name(f".{video.stem}.part{video.suffix}")
    if video.suffix.lower() == ".gif":
        # one 64-colour palette from a strip of frames, undithered: a rollout's colours change little,
        # and a palette per frame makes the file several times larger (docs/using.md)
        strip = np.concatenate(frames[:: max(1, len(frames) // 8)], 0)
        palette = Image.fromarray(strip).quantize(colors=64)
        images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
        images[0].save(part, format="GIF", save_all=True, append_images=images[1:], loop=0, optimize=True,
                       duration=max(20, round(1000 / fps)))
    else:
        import imageio.v2 as imageio

        imageio.mimwrite(part, frames, fps=fps, codec="libx264", quality=6, macro_block_size=16)
    os.replace(part, video)


def frame_rate(config: dict, every: int) -> float:
    """Real time where the env says its rate (MuJoCo's render_fps), within what a GIF can show."""
    fps = {"point": 5.0, "thermostat": 8.0}.get(config["family"])
    if fps is None:
        fps = env_of(config, config["train_tasks"][0]).metadata.get("render_fps", 30) / every
    return min(fps, MAX_FPS)


def play(run: Path, task: float, episodes: int = 1, seed: int | None = None, video: Path | None = None,
         compare: str | None = None, every: int = 1, device: str = "cpu") -> dict[str, list[Episode]]:
    """tiMe (and ``compare``) at ``task``; with ``video``, the rollout written there. Returns each
    method's episodes under its caption name."""
    if not 1 <= episodes <= MAX_EPISODES:
        raise BadInput(f"--episodes must be in [1, {MAX_EPISODES}], got {episodes}")
    if every < 1:
        raise BadInput(f"--every must be at least 1, got {every}")
    if video is not None:
        check_video_path(video)
    folder = Run.open(run, device, lock=False)
    if folder.offline:
        raise BadInput(f"{run}: the data came with no env, so there is nothing to play in")
    env_of(folder.config, task).close()  # a task outside the interval stops here, before anything is loaded
    agent = load_agent(run, device, seed)
    seed = agent.seed
    policies = {"tiMe": agent}
    if compare is not None:
        other, name = compared_policy(folder, compare, task, seed)
        policies[name] = other
    played = {name: roll_out(policy, name, folder.config, task, episodes, seed, video is not None, every)
              for name, policy in policies.items()}
    if video is not None:
        runs = list(played.values())
        frames = side_by_side(*runs) if len(runs) == 2 else [f for e in runs[0] for f in e.frames]
        write_video(video, frames, frame_rate(folder.config, every))
    return played


def summary(played: dict[str, list[Episode]], task: float) -> list[str]:
    """A line per method and episode: return, steps, mean velocity where the env reports one, the
    task the embedding named at the end."""
    lines = []
    for name, episodes in played.items():
        for e, episode in enumerate(episodes):
            velocity = f", mean velocity {np.mean(episode.velocities):.3g}" if episode.velocities else ""
            named = "" if episode.named is None else f", named task {episode.named:.4g} (true {task:g})"
            lines.append(f"{name} episode {e}: return {episode.total:.1f} over {episode.steps} steps{velocity}{named}")
    return lines
