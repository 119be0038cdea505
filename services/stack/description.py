"""Command lines of the services an orchestrator starts, in one place (the other services own their flags).

Each function returns the ``vlnav`` arguments (without bus options, which the launcher appends) of one
service as its engineer's ``commands.py`` defines them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SimSpec:
    """What a set of sim workers runs."""

    run: str
    driver: str
    episodes: int
    seed: int
    profile: str = "paper"
    workers: int = 2
    envs: int = 4
    obs_mode: str = "pixels"
    evaluation: bool = False
    prompt_style: str = "spatial"


def sim_args(spec: SimSpec, index: int) -> list[str]:
    args = ["sim", "--run", spec.run, "--driver", spec.driver, "--episodes", str(spec.episodes),
            "--seed", str(spec.seed), "--profile", spec.profile, "--envs", str(spec.envs),
            "--worker-index", str(index), "--num-workers", str(spec.workers), "--obs-mode", spec.obs_mode,
            "--log-level", "info"]
    if spec.evaluation:
        args.append("--eval")
    if spec.prompt_style != "spatial":
        args += ["--task", f"prompt_style={spec.prompt_style}"]
    return args


def encoder_args(run: str, model: str, ident: str = "enc0", kind: str = "joint") -> list[str]:
    args = ["encoder", "--run", run, "--model", model, "--id", ident]
    if kind != "joint":
        args += ["--kind", kind]
    return args


def expert_args(run: str, policy: str = "pursuit", checkpoint: str = "", profile: str = "paper") -> list[str]:
    if policy == "scripted":
        # The sim engineer's scripted pursuit actor: no torch import, starts in a second (tests).
        return ["scripted-actor", "--run", run, "--actor", "expert", "--policy", "pursuit", "--id", "scripted-expert"]
    # `expert serve` has no profile option: a PPO checkpoint records the profile it was trained on.
    args = ["expert", "serve", "--run", run, "--policy", policy]
    if checkpoint:
        args += ["--checkpoint", checkpoint]
    return args


def student_args(run: str, checkpoint: str) -> list[str]:
    return ["student", "--run", run, "--checkpoint", checkpoint]


def record_args(run: str, out_dir: str) -> list[str]:
    """The recorder writes <out_dir>/<run>_NNN.mcap."""
    return ["record", "--run", run, "--out", out_dir]


def reencode_args(files: list[str], out: str, model: str, kind: str) -> list[str]:
    return ["reencode", *files, "--model", model, "--out", out, "--kind", kind]


def train_args(data: list[str], out: str, epochs: int, model: str, profile: str, prompt_style: str) -> list[str]:
    args = ["learner", "train", "--out", out, "--epochs", str(epochs), "--encoder-model", model,
            "--task-profile", profile, "--prompt-style", prompt_style, "--no-progress"]
    for d in data:
        args += ["--data", d]
    return args
