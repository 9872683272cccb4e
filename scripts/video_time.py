"""How long a video of a task takes to render and encode (BENCHMARKS.md, videos).

    MUJOCO_GL=egl python scripts/video_time.py [--task pouring] [--size 640x480] [--fps 30]

Runs the task once on the C backend with traces (not timed), then times `bioimp.video.write`
(every frame rendered, captioned and encoded, plus the still strip) ``--repeats`` times, each
into a new temporary directory, and prints the frames, the seconds of each repeat and the
median's frames per second. Also times the parts of one frame: the scene built, the GL render
and read back, the caption drawn.
"""

import argparse
import statistics
import tempfile
import time

from bioimp import reproduce, tasks, video


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="pouring")
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--fps", type=float, default=video.DEFAULT_FPS)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    width, height = video.parse_size(args.size)
    options = video.VideoOptions(fps=args.fps, width=width, height=height)
    rep = reproduce.run(tasks.get(args.task), backend="mujoco")
    clip = video.from_reproduction(rep)
    n = options.n_frames(clip.duration) + options.strip_frames
    walls = []
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as out:
            t0 = time.perf_counter()
            video.write(clip, out, options)
            walls.append(time.perf_counter() - t0)
    median = statistics.median(walls)
    print(
        f"{args.task}, {clip.duration:g} s at {args.fps:g} fps, {width}x{height}: {n} frames "
        f"(video and strip) in " + ", ".join(f"{w:.2f}" for w in walls) + f" s; median "
        f"{median:.2f} s, {n / median:.0f} frames/s"
    )
    with video.Frames(clip, width, height) as frames:
        parts = {"scene": 0.0, "render": 0.0, "caption": 0.0}
        picks = range(0, len(clip.times), max(1, len(clip.times) // 100))
        for i in picks:
            t0 = time.perf_counter()
            frames.scene_at(i)
            t1 = time.perf_counter()
            image = frames.renderer.render()
            t2 = time.perf_counter()
            frames.caption(image, i, clip.times[i])
            t3 = time.perf_counter()
            parts["scene"] += t1 - t0
            parts["render"] += t2 - t1
            parts["caption"] += t3 - t2
    print(
        "per frame: "
        + ", ".join(f"{k} {1e3 * v / len(picks):.1f} ms" for k, v in parts.items())
    )


if __name__ == "__main__":
    main()
