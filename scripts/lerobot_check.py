#!/usr/bin/env python3
"""A miles dataset read the way LeRobot reads it, and a LeRobot dataset read by miles.

  check DIR DUMP       LeRobot v3.0's loading path without torch (pyarrow, pandas, Hugging Face
                       `datasets`, as lerobot.datasets does it): the schema, info, tasks,
                       episodes and every frame against DUMP (`miles-trainer inspect --frames`).
  lerobot DIR DUMP     The same through `lerobot.datasets.lerobot_dataset.LeRobotDataset` itself.
  write OUT DUMP       Records a dataset with LeRobot's own writer (embedded images) and dumps
                       what it wrote, in `inspect --frames`' form.
  compare A B          Two dumps hold the same episodes and frames (miles' read of a LeRobot
                       dataset against what LeRobot wrote).
  aggregate OUT A,B    LeRobot's `aggregate_datasets` merges datasets A and B into OUT.

Exits non-zero naming the first difference.
"""

import glob
import hashlib
import json
import os
import sys

import numpy as np


def fail(msg):
    sys.exit(f"lerobot_check: {msg}")


def load_dump(path):
    with open(path) as f:
        return json.load(f)


def hf_features(features):
    """lerobot.datasets.utils.get_hf_features_from_features, for the dtypes miles writes."""
    import datasets

    out = {}
    for key, ft in features.items():
        shape = tuple(ft["shape"])
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            out[key] = datasets.Image()
        elif shape == (1,):
            out[key] = datasets.Value(dtype=ft["dtype"])
        elif len(shape) == 1:
            out[key] = datasets.Sequence(length=shape[0], feature=datasets.Value(dtype=ft["dtype"]))
        else:
            fail(f"{key}: shape {shape} is not one miles writes")
    return datasets.Features(out)


def check_frame(where, got, want):
    for key in ("action", "state", "wrench"):
        g = np.asarray(got[key], dtype=np.float32)
        w = np.asarray(want[key], dtype=np.float32)
        if g.shape != w.shape or not np.array_equal(g, w):
            fail(f"{where}: {key} {g.tolist()} != {w.tolist()}")
    if got["rgb_sha256"] != want["rgb_sha256"]:
        fail(f"{where}: the image differs")


def check(root, dump):
    import datasets
    import pandas as pd
    import pyarrow.parquet as pq

    with open(os.path.join(root, "meta/info.json")) as f:
        info = json.load(f)
    if info["codebase_version"] != "v3.0":
        fail(f"codebase_version {info['codebase_version']}")
    if not isinstance(info["fps"], int):
        fail(f"fps {info['fps']!r} is not an integer")
    for key in ("total_episodes", "total_frames", "total_tasks", "chunks_size",
                "data_files_size_in_mb", "video_files_size_in_mb", "splits", "data_path",
                "video_path", "features"):
        if key not in info:
            fail(f"info.json has no {key}")
    if info["total_episodes"] != dump["total_episodes"] or info["total_frames"] != dump["total_frames"]:
        fail("info.json's totals differ from the dump's")
    if info["splits"].get("train") != f"0:{info['total_episodes']}":
        fail(f"splits {info['splits']}")

    # meta/tasks.parquet: a frame indexed by task (lerobot.datasets.utils.load_tasks).
    tasks = pd.read_parquet(os.path.join(root, "meta/tasks.parquet"))
    tasks.index.name = "task"
    if list(tasks.columns) != ["task_index"] or not all(isinstance(t, str) for t in tasks.index):
        fail(f"tasks.parquet reads as {tasks!r}")
    task_of = {int(i): t for t, i in zip(tasks.index, tasks["task_index"])}

    # meta/episodes: LeRobot's load_episodes.
    ep_paths = sorted(glob.glob(os.path.join(root, "meta/episodes/*/*.parquet")))
    episodes = datasets.Dataset.from_parquet(ep_paths)
    for col in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index",
                "meta/episodes/file_index"):
        if col not in episodes.column_names:
            fail(f"the episodes table has no {col}")

    # data: LeRobot's load_nested_dataset with the features from info.json.
    paths = sorted(glob.glob(os.path.join(root, "data/*/*.parquet")))
    for p in paths:
        schema = pq.read_schema(p)
        for name, ft in info["features"].items():
            if name not in schema.names:
                fail(f"{p}: no column {name}")
    frames = datasets.Dataset.from_parquet(paths, features=hf_features(info["features"]))
    if len(frames) != info["total_frames"]:
        fail(f"{len(frames)} rows, info.json says {info['total_frames']}")

    with open(os.path.join(root, "meta/stats.json")) as f:
        stats = json.load(f)
    for key in ("action", "observation.state", "observation.images.wrist"):
        for s in ("min", "max", "mean", "std", "count", "q01", "q50", "q99"):
            if s not in stats.get(key, {}):
                fail(f"stats.json has no {key}/{s}")
    if np.asarray(stats["observation.images.wrist"]["mean"]).shape != (3, 1, 1):
        fail("image statistics are not per channel (3, 1, 1)")

    checked = 0
    for ep, want in zip(episodes, dump["episodes"]):
        lo, hi = ep["dataset_from_index"], ep["dataset_to_index"]
        if (lo, hi, ep["length"]) != (want["dataset_from_index"], want["dataset_to_index"], want["length"]):
            fail(f"episode {ep['episode_index']}: boundaries differ")
        rows = frames.select(range(lo, hi))
        if set(rows["episode_index"]) != {ep["episode_index"]}:
            fail(f"episode {ep['episode_index']}: rows {lo}..{hi} belong to {set(rows['episode_index'])}")
        if list(rows["frame_index"]) != list(range(hi - lo)):
            fail(f"episode {ep['episode_index']}: frame_index is not 0..{hi - lo}")
        for k, (row, w) in enumerate(zip(rows, want["frames"])):
            img = np.asarray(row["observation.images.wrist"].convert("RGB"), dtype=np.uint8)
            got = {
                "action": row["action"],
                "state": row["observation.state"],
                "wrench": row["observation.wrench"],
                "rgb_sha256": hashlib.sha256(img.tobytes()).hexdigest(),
            }
            check_frame(f"episode {ep['episode_index']} frame {k}", got, w)
            if task_of[row["task_index"]] != want["tasks"][0]:
                fail(f"episode {ep['episode_index']}: task {task_of[row['task_index']]!r}")
            checked += 1
    import pyarrow

    print(f"LeRobot v3.0 loading path (pyarrow {pyarrow.__version__}, pandas {pd.__version__}, "
          f"datasets {datasets.__version__}): {len(episodes)} episodes, {checked} frames equal")


def check_with_lerobot(root, dump):
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("miles/roundtrip", root=root)
    if ds.num_episodes != dump["total_episodes"] or ds.num_frames != dump["total_frames"]:
        fail(f"LeRobotDataset has {ds.num_episodes} episodes / {ds.num_frames} frames")
    checked = 0
    for want in dump["episodes"]:
        ep = ds.meta.episodes[want["episode_index"]]
        lo, hi = ep["dataset_from_index"], ep["dataset_to_index"]
        if (lo, hi) != (want["dataset_from_index"], want["dataset_to_index"]):
            fail(f"episode {want['episode_index']}: boundaries {lo}..{hi}")
        for k, w in enumerate(want["frames"]):
            item = ds[lo + k]
            img = (item["observation.images.wrist"] * 255).round().byte().permute(1, 2, 0).numpy()
            got = {
                "action": item["action"].numpy(),
                "state": item["observation.state"].numpy(),
                "wrench": item["observation.wrench"].numpy(),
                "rgb_sha256": hashlib.sha256(np.ascontiguousarray(img).tobytes()).hexdigest(),
            }
            check_frame(f"episode {want['episode_index']} frame {k}", got, w)
            if item["task"] != want["tasks"][0] or int(item["episode_index"]) != want["episode_index"]:
                fail(f"episode {want['episode_index']} frame {k}: task / episode index differ")
            checked += 1
    print(f"lerobot {lerobot.__version__} LeRobotDataset loaded the miles dataset: "
          f"{ds.num_episodes} episodes, {checked} frames equal (fps {ds.fps})")


def write_with_lerobot(out, dump_path):
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(7)
    size = 32
    features = {
        "observation.images.front": {"dtype": "image", "shape": (size, size, 3),
                                     "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": (7,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
    }
    ds = LeRobotDataset.create("miles/recorded-elsewhere", fps=15, root=out, features=features,
                               use_videos=False, robot_type="elsewhere")
    dump = {"episodes": []}
    start = 0
    for e, length in enumerate([5, 8, 4]):
        frames = []
        for k in range(length):
            img = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
            state = rng.normal(size=7).astype(np.float32)
            action = rng.normal(scale=0.01, size=7).astype(np.float32)
            ds.add_frame({"observation.images.front": img, "observation.state": state,
                          "action": action, "task": f"task {e % 2}"})
            frames.append({"rgb_sha256": hashlib.sha256(img.tobytes()).hexdigest(),
                           "action": action.tolist(), "state": state.tolist(),
                           "wrench": [0.0] * 6})
        ds.save_episode()
        dump["episodes"].append({"episode_index": e, "tasks": [f"task {e % 2}"], "length": length,
                                 "dataset_from_index": start, "dataset_to_index": start + length,
                                 "frames": frames})
        start += length
    ds.finalize()
    dump["total_episodes"] = len(dump["episodes"])
    dump["total_frames"] = start
    with open(dump_path, "w") as f:
        json.dump(dump, f)
    print(f"lerobot {lerobot.__version__} wrote {start} frames in 3 episodes to {out}")


def aggregate(out, roots):
    from pathlib import Path

    from lerobot.datasets.aggregate import aggregate_datasets

    roots = [Path(r) for r in roots.split(",")]
    aggregate_datasets([r.name for r in roots], "miles/aggregated", roots=roots, aggr_root=Path(out))
    print(f"lerobot's aggregate_datasets merged {len(roots)} miles datasets into {out}")


def compare(a_path, b_path):
    a, b = load_dump(a_path), load_dump(b_path)
    if (a["total_episodes"], a["total_frames"]) != (b["total_episodes"], b["total_frames"]):
        fail("the totals differ")
    n = 0
    for ea, eb in zip(a["episodes"], b["episodes"]):
        for key in ("episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index"):
            if ea[key] != eb[key]:
                fail(f"episode {ea['episode_index']}: {key} {ea[key]} != {eb[key]}")
        for k, (fa, fb) in enumerate(zip(ea["frames"], eb["frames"])):
            check_frame(f"episode {ea['episode_index']} frame {k}", fa, fb)
            n += 1
    print(f"the two readings agree: {a['total_episodes']} episodes, {n} frames")


def main():
    if len(sys.argv) != 4 or sys.argv[1] not in ("check", "lerobot", "write", "compare", "aggregate"):
        sys.exit(__doc__)
    cmd, x, y = sys.argv[1:]
    if cmd == "check":
        check(x, load_dump(y))
    elif cmd == "lerobot":
        check_with_lerobot(x, load_dump(y))
    elif cmd == "write":
        write_with_lerobot(x, y)
    elif cmd == "aggregate":
        aggregate(x, y)
    else:
        compare(x, y)


if __name__ == "__main__":
    main()
