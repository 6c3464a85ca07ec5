"""A small physical scene recorded through lerobot's own writer, clean or with exactly one defect.

A point moves in 3-D with an orientation (roll, pitch, yaw) and a gripper, in segments of motion and
rest; the actions are absolute targets that the state reaches one frame later; the camera sees a
texture shifted by the point's x, y, so the image moves exactly when the state does. Each defect
changes one thing of this recording, so a check that fires on a clean scene or stays silent on its
own defect is wrong, not the data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FPS = 10
FRAMES = 40
EPISODES = 3
SIZE = 32
CAMERA = "observation.images.front"
# motion (1) and rest (0) segments of every episode, 40 frames: the second motion segment is 10 long
SEGMENTS = [(0, 3), (1, 8), (0, 5), (1, 10), (0, 4), (1, 10)]
FROZEN = (16, 26)  # the frames the frozen camera repeats (episode 1), inside the second motion segment
LAG = 3  # frames the lagging camera is late (0.3 s at 10 fps)
TASKS = ["pick up the red cube", "put the bowl on the plate", "open the top drawer"]
BAD_TASKS = ["12 34 !!", "pick", "do the task do the task do the task"]
DEFECTS = ("clean", "frozen", "stuck", "lag", "degrees", "mixed", "instructions", "truncated")


def episode(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(state (T, 7), action (T, 7)): xyz, rpy, gripper; action t = state t+1 (absolute targets)."""
    vel = np.zeros((FRAMES, 6))
    t = 0
    for moving, n in SEGMENTS:
        if moving:
            d = rng.normal(size=6)
            d /= np.linalg.norm(d[:3]) + 1e-9
            vel[t : t + n] = d * rng.uniform(0.6, 1.0) * np.r_[[0.02] * 3, [0.02] * 3]
        t += n
    state = np.zeros((FRAMES + 1, 7))
    state[0, :6] = rng.normal(scale=0.1, size=6)
    state[0, 6] = 0.08
    cmd = -np.ones(FRAMES)
    close, reopen = int(rng.integers(10, 20)), int(rng.integers(28, 34))
    cmd[close:reopen] = 1.0
    for i in range(FRAMES):
        state[i + 1, :6] = state[i, :6] + vel[i]
        target = 0.0 if cmd[i] > 0 else 0.08
        state[i + 1, 6] = state[i, 6] + 0.5 * (target - state[i, 6])
    action = np.concatenate([state[1:, :6], cmd[:, None]], 1)
    return state[:FRAMES], action


def render(xy: np.ndarray) -> np.ndarray:
    """The camera image (H, W, 3) uint8 of a texture shifted by the point's x, y (50 px per unit)."""
    u, v = np.meshgrid(np.arange(SIZE), np.arange(SIZE), indexing="xy")
    x, y = 50.0 * xy[0], 50.0 * xy[1]
    base = (
        128
        + 45 * np.sin(2 * np.pi * (u + x) / 11)
        + 45 * np.sin(2 * np.pi * (v + y) / 13)
        + 20 * np.sin(2 * np.pi * (u - v + x - y) / 7)
    )
    return np.clip(np.stack([base, 0.8 * base + 20, 255 - base], -1), 0, 255).astype(np.uint8)


def write_scene(root: Path, defect: str = "clean", seed: int = 0) -> Path:
    """Record EPISODES episodes with ``defect`` (one of DEFECTS) through LeRobotDataset; returns root."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    assert defect in DEFECTS, defect
    rng = np.random.default_rng(seed)
    features = {
        CAMERA: {"dtype": "video", "shape": (SIZE, SIZE, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (7,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
    }
    ds = LeRobotDataset.create(
        "test/scene",
        fps=FPS,
        features=features,
        root=root,
        use_videos=True,
        rgb_encoder=RGBEncoderConfig(vcodec="h264", preset="ultrafast"),
    )
    try:
        for ep in range(EPISODES):
            state, action = episode(rng)
            if defect == "stuck" and ep == 1:
                state[:, 6] = 0.04
            if defect == "degrees":
                action[:, 3:6] = np.degrees(action[:, 3:6])
            if defect == "mixed":  # orientation as relative deltas beside absolute positions
                nxt = np.concatenate([state[1:, 3:6], action[-1:, 3:6]], 0)
                action[:, 3:6] = nxt - state[:, 3:6]
            images = [render(s[:2]) for s in state]
            if defect == "frozen" and ep == 1:
                a, b = FROZEN
                images[a:b] = [images[a]] * (b - a)
            if defect == "lag":
                images = [images[max(0, i - LAG)] for i in range(FRAMES)]
            task = (BAD_TASKS if defect == "instructions" else TASKS)[ep % len(TASKS)]
            for i in range(FRAMES):
                ds.add_frame(
                    {
                        CAMERA: images[i],
                        "observation.state": state[i].astype(np.float32),
                        "action": action[i].astype(np.float32),
                        "task": task,
                    }
                )
            ds.save_episode(parallel_encoding=False)
    finally:
        ds.finalize()
    if defect == "truncated":
        video = next((root / "videos" / CAMERA).rglob("*.mp4"))
        data = video.read_bytes()
        video.write_bytes(data[: int(len(data) * 0.6)])
    return root
