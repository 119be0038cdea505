"""Run by tests/datasets/test_export_lerobot_readback.py in the Python 3.12 environment that
scripts/lerobot_env.sh makes (lerobot[dataset]==0.7.1): load a `vlnav export lerobot` directory with lerobot's
own LeRobotDataset and save what it returns as an .npz, for the test (in vlnav's environment) to compare with
the recording. No vlnav import here: this interpreter has lerobot, not vlnav.

    python lerobot_readback.py DATASET_DIR OUT.npz
"""

from __future__ import annotations

import json
import sys

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.video_utils import get_safe_default_video_backend


def main(root: str, out: str) -> None:
    ds = LeRobotDataset("vlnav/export", root=root)
    camera = ds.meta.camera_keys[0]
    items = [ds[i] for i in range(len(ds))]
    arrays = {
        "images": np.stack([(it[camera].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for it in items]),
        "tasks": np.array([it["task"] for it in items]),
    }
    for key in ("action", "observation.state", "observation.embedding", "next.reward", "next.done", "next.success"):
        arrays[key] = np.stack([it[key].numpy() for it in items])
    for key in ("episode_index", "frame_index", "index", "task_index", "timestamp"):
        arrays[key] = np.array([it[key].item() for it in items])
    episodes = ds.meta.episodes
    for key in ("vlnav/run", "vlnav/episode", "vlnav/outcome"):
        arrays[key] = np.array(episodes[key])

    # What a policy's training loop asks for: an action chunk by delta_timestamps, batched by a DataLoader.
    fps = ds.meta.fps
    chunked = LeRobotDataset("vlnav/export", root=root, delta_timestamps={"action": [0.0, 1 / fps, 2 / fps]})
    batch = next(iter(torch.utils.data.DataLoader(chunked, batch_size=4, shuffle=False)))
    arrays["chunk_actions"] = batch["action"].numpy()
    arrays["chunk_pad"] = batch["action_is_pad"].numpy()
    # vlnav's columns of the episodes table are there for lerobot's episode_filter.
    succeeded = LeRobotDataset("vlnav/export", root=root, episode_filter=lambda ep: ep["vlnav/outcome"] == "success")
    facts = {
        "success_episodes": [int(episodes[i]["vlnav/episode"]) for i in succeeded.episodes],
        "success_frames": len(succeeded),
        "frames": len(ds),
        "episodes": ds.num_episodes,
        "fps": fps,
        "camera": camera,
        "video_backend": get_safe_default_video_backend(),
        "codebase_version": ds.meta.info.codebase_version,
    }
    arrays["facts"] = np.array(json.dumps(facts))
    np.savez(out, **arrays)
    print(json.dumps(facts))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
