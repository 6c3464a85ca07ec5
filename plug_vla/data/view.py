"""``plug-vla data view <dataset> --episode N``: one episode as a video a person can check by eye.

The second source document's debugging advice is to look at the data before blaming the policy.
The mp4 shows every camera side by side at the dataset's fps with the state and action curves
under them and a cursor at the current frame; the PNG summary shows a strip of frames above the
same curves. Frames come straight from the dataset's video files (PyAV), values from its parquet
rows, so the view shows what is on disk, not what a loader made of it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def episode_data(root: str | Path, episode: int) -> dict[str, Any]:
    """Frames per camera (T, H, W, 3) uint8, vector columns (T, D), fps and the instruction."""
    import av

    from plug_vla.data.validate import _columns, load_files

    f = load_files(root)
    rows = [r for r in f.episodes.to_dict("records") if int(r["episode_index"]) == episode]
    if not rows:
        have = f.all_episodes()
        raise FileNotFoundError(
            f"{root}: no episode {episode} (episodes {min(have, default=0)}..{max(have, default=-1)})"
        )
    r = rows[0]
    n = int(r["length"])
    cams: dict[str, np.ndarray] = {}
    for key in f.video_keys():
        path = f.root / f.info["video_path"].format(
            video_key=key,
            chunk_index=int(r[f"videos/{key}/chunk_index"]),
            file_index=int(r[f"videos/{key}/file_index"]),
        )
        t0 = float(r.get(f"videos/{key}/from_timestamp") or 0.0)
        out = []
        with av.open(str(path)) as c:
            for fr in c.decode(c.streams.video[0]):
                if fr.time is not None and fr.time >= t0 - 0.5 / f.fps:
                    out.append(fr.to_ndarray(format="rgb24"))
                if len(out) == n:
                    break
        if len(out) < n:
            raise ValueError(
                f"{path}: decoded {len(out)} of {n} frames of episode {episode}; run data validate"
            )
        cams[key] = np.stack(out)
    cols = _columns(f)
    vectors = {k: v[episode] for k, v in cols.data.items() if episode in v}
    tasks = r.get("tasks")
    task = str(tasks[0]) if tasks is not None and len(tasks) else ""
    return {"cameras": cams, "vectors": vectors, "fps": f.fps, "task": task, "length": n}


def _curves(vectors: dict[str, np.ndarray], width: int, height: int, fps: float) -> tuple[Any, np.ndarray]:
    """The curves figure rendered once: (figure, RGB image (height, width, 3))."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(vectors)
    fig, axes = plt.subplots(len(keys), 1, figsize=(width / 100, height / 100), dpi=100, squeeze=False)
    for ax, k in zip(axes[:, 0], keys, strict=True):
        x = vectors[k]
        t = np.arange(len(x)) / fps
        for d in range(x.shape[1]):
            ax.plot(t, x[:, d], lw=1, label=str(d))
        ax.set_title(k, fontsize=8, loc="left")
        ax.tick_params(labelsize=6)
        ax.set_xlim(0, max(t[-1], 1e-6) if len(t) else 1)
        if x.shape[1] <= 10:
            ax.legend(fontsize=5, ncol=min(10, x.shape[1]), loc="upper right")
    axes[-1, 0].set_xlabel("s", fontsize=7)
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    return fig, img


def _even(x: int) -> int:
    return x + (x % 2)


def write_view(
    root: str | Path, episode: int, out_dir: str | Path, max_width: int = 960
) -> tuple[Path, Path]:
    """Write ``episode_<N>.mp4`` and ``episode_<N>.png`` into ``out_dir``; returns both paths."""
    import av
    import matplotlib.pyplot as plt
    from tqdm.auto import tqdm

    ep = episode_data(root, episode)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cams = list(ep["cameras"].values())
    n, fps = ep["length"], ep["fps"]
    h = max((c.shape[1] for c in cams), default=64)
    top = [np.pad(c, ((0, 0), (0, h - c.shape[1]), (0, 0), (0, 0))) for c in cams]
    strip = np.concatenate(top, 2) if top else np.zeros((n, h, 256, 3), np.uint8)
    scale = min(1.0, max_width / strip.shape[2])
    width = _even(max(256, int(strip.shape[2] * scale)))
    curves_h = 120 * max(1, len(ep["vectors"]))
    fig, curves = _curves(ep["vectors"], width, curves_h, fps)
    ax0 = fig.axes[0] if fig.axes else None

    # the cursor's pixel column for time t, from the first axes' data -> display transform
    def cursor_x(t: float) -> int:
        if ax0 is None:
            return 0
        return int(round(ax0.transData.transform((t, 0))[0]))

    plt.close(fig)
    mp4 = out_dir / f"episode_{episode}.mp4"
    frame_h = _even(int(round(h * scale)) + curves.shape[0])
    with av.open(str(mp4), "w") as c:
        st = c.add_stream("h264", rate=int(round(fps)))
        st.width, st.height, st.pix_fmt = width, frame_h, "yuv420p"
        for i in tqdm(range(n), desc=f"episode {episode}", disable=n < 200, leave=False):
            canvas = np.zeros((frame_h, width, 3), np.uint8)
            img = strip[i]
            if scale < 1.0:
                ys = (np.arange(int(round(h * scale))) / scale).astype(int)
                xs = (np.arange(int(strip.shape[2] * scale)) / scale).astype(int)
                img = img[ys][:, xs]
            canvas[: img.shape[0], : img.shape[1]] = img
            cv = curves[:, :width].copy()
            x = min(max(cursor_x(i / fps), 0), cv.shape[1] - 1)
            cv[:, max(0, x - 2) : x + 2] = (255, 0, 0)  # 4 px: survives 4:2:0 chroma
            canvas[img.shape[0] : img.shape[0] + cv.shape[0], : cv.shape[1]] = cv
            for pkt in st.encode(av.VideoFrame.from_ndarray(canvas, format="rgb24")):
                c.mux(pkt)
        for pkt in st.encode():
            c.mux(pkt)
    png = out_dir / f"episode_{episode}.png"
    k = min(8, n)
    picks = np.linspace(0, n - 1, k).round().astype(int) if n else []
    rows = max(1, len(cams))
    nvec = len(ep["vectors"])
    fig = plt.figure(figsize=(2 * k, 2 * rows + 1.6 * nvec))
    grid = fig.add_gridspec(rows + nvec, k)
    for r_, cam in enumerate(cams):
        for j, t in enumerate(picks):
            ax = fig.add_subplot(grid[r_, j])
            ax.imshow(cam[t])
            ax.set_axis_off()
            ax.set_title(f"{t / fps:.1f} s", fontsize=7)
    for v, (key, x) in enumerate(ep["vectors"].items()):
        ax = fig.add_subplot(grid[rows + v, :])
        ax.plot(np.arange(len(x)) / fps, x, lw=1)
        ax.set_title(key, fontsize=8, loc="left")
        for t in picks:
            ax.axvline(t / fps, color="0.8", lw=0.5)
    fig.suptitle(f"episode {episode}: {ep['task']!r} ({n} frames, {fps:g} fps)", fontsize=9)
    fig.savefig(png, dpi=80)
    plt.close(fig)
    return mp4, png


def cmd_view(args: Any) -> int:
    out = Path(args.out or Path("outputs") / "data_view" / Path(args.root).name)
    mp4, png = write_view(args.root, args.episode, out)
    print(f"wrote {mp4} and {png}")
    return 0


def add_view_parser(dsub: Any) -> None:
    s = dsub.add_parser("view", help="one episode as an mp4 (cameras over state/action curves) and a PNG")
    s.add_argument("root", help="the dataset folder (meta/info.json inside)")
    s.add_argument("--episode", type=int, default=0, help="episode index (default 0)")
    s.add_argument("--out", default=None, help="output folder (default outputs/data_view/<dataset name>)")
    s.set_defaults(fn=cmd_view)
