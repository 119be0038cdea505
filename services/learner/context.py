"""Students with memory (`--context K`): each input row is the current embedding followed by the K - 1 before
it in the same episode, newest first; before the episode's first step the first embedding stands in (the robot
has seen nothing else). The paper's student (K = 1) sees the current frame only, and the paper blames that
lack of memory for some of its failures.

Stacked embeddings, not a recurrent layer (our choice): the MLP, its standardisation, the deterministic
fixed-shape calls and the checkpoint format stay as they are, training rows stay independent (the same
minibatches and episode split), and the student's state is K embeddings per env, reset at each episode start.
"""

from __future__ import annotations

from collections import deque

import numpy as np


def stack(x: np.ndarray, episodes: np.ndarray, k: int) -> np.ndarray:
    """[M, D] rows in canonical order (an episode's rows together, in step order; ``episodes`` unique per
    episode across the data set) -> [M, K * D]: each row beside the K - 1 rows before it in its episode."""
    if k == 1:
        return x
    m = len(x)
    idx = np.arange(m)
    starts = np.r_[True, episodes[1:] != episodes[:-1]] if m else np.zeros(0, dtype=bool)
    first = np.maximum.accumulate(np.where(starts, idx, 0)) if m else idx
    return np.concatenate([x[np.maximum(idx - j, first)] for j in range(k)], axis=1)


class Memory:
    """The student's per-env state: the last K embeddings of each (worker, env), reset when the env's episode
    changes, so that an env's rows are stacked as they were in training. A batch answered again (the sim
    re-published it) does not advance the state: its step is not newer than the last one seen."""

    def __init__(self, k: int) -> None:
        self.k = k
        self._last: dict[tuple[str, int], tuple[int, int, deque[np.ndarray]]] = {}
        """(worker, env) -> (episode, step, the last K embeddings newest first)."""

    def rows(
        self, worker: str, env_ids: np.ndarray, episodes: np.ndarray, steps: np.ndarray, emb: np.ndarray
    ) -> np.ndarray:
        """The stacked input rows of one embedding batch (and the state advanced by it)."""
        if self.k == 1:
            return emb
        out = np.empty((len(emb), self.k * emb.shape[1]), dtype=emb.dtype)
        for row, (env, episode, step) in enumerate(
            zip(env_ids.tolist(), episodes.tolist(), steps.tolist(), strict=True)
        ):
            known = self._last.get((worker, env))
            if known is None or known[0] != episode:
                ring: deque[np.ndarray] = deque([emb[row]] * self.k, maxlen=self.k)
                self._last[(worker, env)] = (episode, step, ring)
            elif step > known[1]:
                ring = known[2]
                ring.appendleft(emb[row])
                self._last[(worker, env)] = (episode, step, ring)
            else:  # the same step again: answered as before, the state stays
                ring = deque([emb[row], *list(known[2])[1:]], maxlen=self.k)
            out[row] = np.concatenate(list(ring))
        return out
