"""Ego and top-down PNGs of one episode, rendered by the project's own env (docs/img, the README)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write(out: Path, profile: str, seed: int, episode: int, steps: int, top_px: int) -> list[Path]:
    """Drive episode ``episode`` of ``seed`` for ``steps`` pursuit steps, then write ego.png and top.png."""
    from PIL import Image

    from vlnav.common.env import VecEnv
    from vlnav.common.pursuit import PursuitExpert
    from vlnav.common.task import get_profile

    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps!r}")
    task = get_profile(profile)
    expert = PursuitExpert(task)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with VecEnv(task, 1, obs_mode="pixels") as env:
        env.reset(0, seed, episode)
        for _ in range(steps):
            if env.done[0]:
                break
            env.step(expert.act(env.observe().state.astype(np.float64)))
        obs = env.observe()
        assert obs.images is not None  # a pixels-mode env
        ego, top = obs.images[0], env.render_top(0, size=top_px)
    paths = [out / "ego.png", out / "top.png"]
    Image.fromarray(ego).save(paths[0])
    Image.fromarray(top).save(paths[1])
    (out / "snapshot.txt").write_text(
        f"profile={profile} seed={seed} episode={episode} steps={steps}\ninstruction: {obs.instructions[0]}\n"
    )
    return [*paths, out / "snapshot.txt"]
