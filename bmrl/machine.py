"""The machine a run is on: package versions and the code's commit, the processor, and the device
and precision a run asks for resolved against what the hardware has."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import sac
from bmrl.errors import BadInput
from bmrl.presets import preset_row


def versions() -> dict[str, str]:
    import mujoco

    return {"bmrl": source_commit(), "python": platform.python_version(), "torch": torch.__version__,
            "gymnasium": gym.__version__, "mujoco": mujoco.__version__, "numpy": np.__version__}


def source_commit() -> str:
    """The git commit of the code that runs (``+changes`` if its files differ from it), or "unknown"
    for an install outside a git checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        changed = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                 capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + ("+changes" if changed else "")


def machine(device: str) -> str:
    """The processor a phase ran on, for phases.json: a run resumed in another session may finish on
    another kind of CPU, and its phases' wall times are only comparable on the same one. With
    ``--engine ray`` it is the driver's; the groups ran wherever Ray placed them."""
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(device)
    try:
        fields = dict(line.split(":", 1) for line in Path("/proc/cpuinfo").read_text().split("\n\n")[0].splitlines()
                      if ":" in line)
        fields = {key.strip(): value.strip() for key, value in fields.items()}
        model = fields["model name"]
    except (OSError, KeyError):
        return f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs"
    # a virtual machine may name every generation alike ("AMD EPYC"): family and model tell them apart
    generation = f" (family {fields['cpu family']}, model {fields['model']})" if "cpu family" in fields else ""
    return f"{model}{generation}, {os.cpu_count()} logical CPUs"


def bf16_matrix_units(device: str) -> bool:
    """CUDA, or a CPU whose flags list bfloat16 matrix or dot-product units (AMX, AVX-512 BF16):
    where bf16 autocast pays (on other CPUs it is emulated and slower)."""
    if device == "cuda":
        return True
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, preset: str, family: str, device: str) -> str:
    """``auto``: the preset's precision (bf16 only where a preset says it was measured to keep the
    scores and is needed for the time budget) if the hardware has bf16 units, else fp32."""
    if precision == "auto":
        wanted = preset_row(preset, family).get("precision", "fp32")
        return "bf16" if wanted == "bf16" and bf16_matrix_units(device) else "fp32"
    if precision not in sac.PRECISIONS:
        raise BadInput(f"unknown precision {precision!r}; choose auto or one of {', '.join(sac.PRECISIONS)}")
    return precision


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise BadInput("--device cuda asked for, but torch sees no CUDA device")
    if device not in ("cpu", "cuda"):
        raise BadInput(f"unknown device {device!r}; choose auto, cpu or cuda")
    return device
