"""Recorded episodes as frame tables: per (run, episode), what each step observed (privileged state,
instruction), how the episode ended, and the per-step reward and done flags, read through common.dataset.

The sims do not publish a per-step reward; it is a function of the pose after the step (common.task.reward),
and that pose is the next step's recorded state. So the reward of step t < T-1 is recomputed from the state of
step t+1 (its goal distance and the goal's forward offset give the heading cosine) under the recording's task
profile, and the reward of the last step, whose next pose no observation shows, is the episode's recorded
return minus the others: the per-step rewards then sum to the return the sim reported, outcome bonus or
penalty included. ``done`` is true on the last step of an episode whose end event is recorded.

Images are not kept here: :func:`scan` hands each one to a callback (the video writer), so memory holds the
states and instructions only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vlnav.common import dataset
from vlnav.common import task as task_mod
from vlnav.common.errors import UserError
from vlnav.common.messages import EpisodeEvent

EpisodeKey = tuple[str, int]
"""(run, episode): episodes are numbered globally per run."""

_DIST = task_mod.STATE_INDEX["goal_distance_m"]
_FORWARD = task_mod.STATE_INDEX["goal_forward_m"]


@dataclass
class Episode:
    """One recorded episode: its start and end facts and what each recorded step observed."""

    run: str
    episode: int
    worker: str
    env_id: int
    driver: str
    profile: str
    target_name: str
    outcome: str | None = None
    """None while no end event is recorded."""
    steps: int | None = None
    """Policy steps the sim reported at the end."""
    ret: float | None = None
    """The return the sim reported at the end (sum of its per-step rewards)."""
    states: dict[int, np.ndarray] = field(default_factory=dict)
    instructions: dict[int, str] = field(default_factory=dict)

    @property
    def key(self) -> EpisodeKey:
        return (self.run, self.episode)

    @property
    def complete(self) -> bool:
        """Ended, and every step 0..steps-1 observed."""
        return self.steps is not None and len(self.states) == self.steps and set(self.states) == set(range(self.steps))

    def state_array(self) -> np.ndarray:
        """float32 [T, state_dim] in step order (complete episodes)."""
        return np.stack([self.states[t] for t in range(len(self.states))]).astype(np.float32)

    def rewards(self, task: task_mod.Task) -> np.ndarray:
        """float32 [T] per-step rewards (module docstring); NaN where no next state and no end tell it."""
        n = max(self.states) + 1 if self.states else 0
        out = np.full(n, np.nan, dtype=np.float64)
        for t in range(n - 1):
            nxt = self.states.get(t + 1)
            if t in self.states and nxt is not None:
                dist = float(nxt[_DIST])
                cos = float(nxt[_FORWARD]) / dist if dist > 1e-9 else 0.0
                out[t] = float(task_mod.reward(task, dist, cos, [None])[0])
        if self.complete and self.ret is not None:
            out[n - 1] = self.ret - float(np.sum(out[: n - 1], dtype=np.float64))
        return out.astype(np.float32)

    def dones(self) -> np.ndarray:
        """bool [T]: true on the last step of an ended episode."""
        n = max(self.states) + 1 if self.states else 0
        out = np.zeros(n, dtype=bool)
        if self.steps is not None and self.steps == n and n:
            out[-1] = True
        return out


ImageSink = Callable[[Episode, int, np.ndarray], None]
"""Called with (episode, step, uint8 [H, W, 3] image) for every recorded image of a wanted episode."""


def episode_events(files: Iterable[Path]) -> dict[EpisodeKey, Episode]:
    """Every episode whose start or end event is recorded, with its end facts where the end is."""
    from vlnav.common import messages

    episodes: dict[EpisodeKey, Episode] = {}
    for rec in dataset.iter_bus(files, ("episode",)):
        try:
            m = messages.decode(rec.payload)
        except messages.MessageError:
            continue  # the reader counts what it cannot read; an episode needs only its readable events
        if not isinstance(m, EpisodeEvent):
            continue
        ep = episodes.get((m.run, m.episode))
        if ep is None:
            ep = episodes[(m.run, m.episode)] = Episode(
                run=m.run,
                episode=m.episode,
                worker=m.worker,
                env_id=m.env_id,
                driver=m.driver,
                profile=m.profile,
                target_name=m.target_name,
            )
        if m.event == "end" and ep.steps is None:  # a repeated end (failover) counts once
            ep.outcome, ep.steps, ep.ret = m.outcome, int(m.steps), float(m.ret)
    return episodes


def scan(
    files: Iterable[Path],
    wanted: Callable[[Episode], bool] = lambda ep: True,
    on_image: ImageSink | None = None,
) -> dict[EpisodeKey, Episode]:
    """The recorded episodes that ``wanted`` keeps, filled with their observed steps (one pass over the
    observation batches after one over the episode events); ``on_image`` gets their images in file order."""
    files = list(files)
    episodes = {k: ep for k, ep in episode_events(files).items() if wanted(ep)}
    for obs, row, ep, step in dataset.episode_rows(files, episodes):
        if step in ep.states:
            continue  # the same step again (re-published under another seq): kept once
        ep.states[step] = np.asarray(obs.state[row], dtype=np.float32)
        ep.instructions[step] = obs.instructions[row]
        if on_image is not None and obs.images is not None:
            on_image(ep, step, obs.images[row])
    return episodes


def task_of(episodes: Iterable[Episode]) -> task_mod.Task:
    """The task profile the episodes ran under (its reward weights), or a UserError when they mix profiles."""
    profiles = {ep.profile for ep in episodes}
    if len(profiles) > 1:
        raise UserError(f"the recordings mix task profiles: {sorted(profiles)}")
    try:
        return task_mod.get_profile(profiles.pop() if profiles else "paper")
    except ValueError as exc:
        raise UserError(f"the recordings' task profile: {exc}") from None


def row_columns(
    episodes: dict[EpisodeKey, Episode], runs: np.ndarray, eps: np.ndarray, steps: np.ndarray
) -> dict[str, np.ndarray]:
    """``state`` [M, state_dim], ``reward`` [M] and ``done`` [M] for rows given by (run, episode, step): the
    columns `vlnav export npz` puts beside the embeddings (NaN state or reward where the recording cannot
    tell, e.g. the last observed step of an episode whose end is not recorded)."""
    task = task_of(episodes.values())
    rewards = {k: ep.rewards(task) for k, ep in episodes.items()}
    dones = {k: ep.dones() for k, ep in episodes.items()}
    state = np.full((len(eps), task_mod.state_dim), np.nan, dtype=np.float32)
    reward = np.full(len(eps), np.nan, dtype=np.float32)
    done = np.zeros(len(eps), dtype=bool)
    for i, (run, ep_id, step) in enumerate(zip(runs, eps, steps, strict=True)):
        key, t = (str(run), int(ep_id)), int(step)
        ep = episodes.get(key)
        if ep is None or t not in ep.states:
            continue
        state[i] = ep.states[t]
        if t < len(rewards[key]):
            reward[i], done[i] = rewards[key][t], dones[key][t]
    return {"state": state, "reward": reward, "done": done}
