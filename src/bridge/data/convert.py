"""UMI zarr replay buffer <-> LeRobotDataset v3 (parquet + mp4).

LeRobot v3 layout written here (one data file and one video file per camera; fine up to a few GB):

    meta/info.json                                  codebase_version v3.0, fps, features, path templates
    meta/stats.json                                 min/max/mean/std/count per feature
    meta/tasks.parquet                              task string (index) -> task_index
    meta/episodes/chunk-000/file-000.parquet        per episode: length, tasks, dataset_from/to_index,
                                                    data/..., videos/<key>/{chunk,file}_index, from/to_timestamp,
                                                    bridge_meta (our EpisodeMeta as JSON)
    data/chunk-000/file-000.parquet                 one row per frame
    videos/observation.images.<cam>/chunk-000/file-000.mp4   all episodes back to back (h264, yuv420p)

Columns: ``observation.state`` = pos3 + rotvec3 + gripper (7), ``action`` = the desired action where
recorded (teleop), else the observed state (what UMI trains handheld data on), with
``action_is_desired`` saying which; every other array of the buffer travels as its own column
(``observation.eef_force``, ``observation.scene_state``, ``observation.demo_start_pose`` ...,
``support_label``, ``source_timestamp``, ``umi.<key>`` for anything else), so a round trip keeps
every array; images come back within the video codec's tolerance.
Outputs are built in a temporary folder beside the target and renamed into place.
"""

from __future__ import annotations

import json
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from bridge.atomic_io import atomic_dir, atomic_path, json_default
from bridge.data import schema
from bridge.data.replay_buffer import ReplayBuffer, is_zip
from bridge.data.schema import EpisodeMeta
from bridge.errors import DataError

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
STATE = "observation.state"
ACTION = "action"
STATE_NAMES = ["x", "y", "z", "rx", "ry", "rz", "gripper"]

# buffer key -> LeRobot column (besides state/action, built from several keys)
COLUMN_OF = {
    schema.FORCE: "observation.eef_force",
    schema.SCENE: "observation.scene_state",
    schema.START_POSE: "observation.demo_start_pose",
    schema.END_POSE: "observation.demo_end_pose",
    schema.SUPPORT_LABEL: "support_label",
    schema.TIMESTAMP: "source_timestamp",
}
KEY_OF = {v: k for k, v in COLUMN_OF.items()}
BUILTIN = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def camera_feature(key: str) -> str:
    return "observation.images." + (key[: -len("_rgb")] if key.endswith("_rgb") else key)


def camera_key(feature: str) -> str:
    name = feature[len("observation.images."):]
    return name if name.endswith("_rgb") else name + "_rgb"


def _refuse_existing(dst: Path, overwrite: bool) -> None:
    if dst.exists() and not overwrite:
        raise DataError(f"{dst}: already exists (use --overwrite)")


def _replacing_buffer(dst: Path):
    """A temp path beside ``dst`` for ``ReplayBuffer.create`` (a folder, or a zip by its suffix); it
    replaces ``dst`` only once the buffer is complete, so a failed conversion leaves ``dst`` as it was."""
    return atomic_path(dst, suffix=".zip") if is_zip(dst) else atomic_dir(dst)


# ---------------------------------------------------------------------------------------------- video
def _encode_video(path: Path, frames_iter, fps: float, height: int, width: int, crf: int = 18) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    rate = Fraction(fps).limit_denominator(1001)
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=rate)
        stream.width, stream.height = width, height
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": str(crf), "g": "2", "bf": "0"}  # frequent keyframes: cheap seeking
        for frame in frames_iter:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _decode_range(path: Path, t0: float, t1: float, fps: float, n: int) -> np.ndarray:
    """``n`` frames with timestamps in [t0, t1) (to half a frame) from an mp4."""
    import av

    half = 0.5 / fps
    out = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if t0 > 0:
            container.seek(int(max(t0 - 1.0, 0) / stream.time_base), stream=stream, backward=True, any_frame=False)
        for frame in container.decode(stream):
            t = float(frame.pts * stream.time_base) if frame.pts is not None else float(frame.time)
            if t < t0 - half:
                continue
            if t >= t1 - half or len(out) == n:
                break
            out.append(frame.to_ndarray(format="rgb24"))
    if len(out) != n:
        raise DataError(f"{path}: expected {n} frames in [{t0:.3f}, {t1:.3f}) s, decoded {len(out)}")
    return np.stack(out)


# ---------------------------------------------------------------------------------------------- to LeRobot
def umi_to_lerobot(src: str | os.PathLike, dst: str | os.PathLike, overwrite: bool = False,
                   repo_id: str | None = None, crf: int = 18) -> Path:
    """Write a LeRobotDataset v3 folder at ``dst`` from a replay buffer at ``src``."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    rb = ReplayBuffer.open(src)
    dst = Path(dst)
    if rb.n_episodes == 0:
        raise DataError(f"{src}: no episodes to convert")
    metas = rb.episode_metas()
    fps_set = {m.fps for m in metas}
    if len(fps_set) != 1:
        raise DataError(f"{src}: episodes have different fps {sorted(fps_set)}; LeRobot needs one fps per dataset")
    fps = fps_set.pop()
    n = rb.n_frames
    _refuse_existing(dst, overwrite)
    with atomic_dir(dst) as tmp:
        lengths = rb.episode_lengths
        starts = rb.episode_starts
        ep_index = np.repeat(np.arange(rb.n_episodes), lengths)
        frame_index = np.arange(n) - np.repeat(starts, lengths)
        tasks = sorted({m.task or "default" for m in metas})
        task_of = {t: i for i, t in enumerate(tasks)}
        arrays = {k: np.asarray(rb.array(k)[:n]) for k in rb.keys if k not in schema.camera_keys(rb.keys)}
        state = np.concatenate([arrays[schema.POS], arrays[schema.ROT], arrays[schema.GRIPPER]], axis=-1)
        state = state.astype(np.float32)
        desired = np.zeros(n, dtype=bool)
        action = state.copy()
        if schema.ACTION in arrays:
            desired = np.isfinite(arrays[schema.ACTION]).all(axis=1)
            action[desired] = arrays[schema.ACTION][desired]
        columns: dict[str, np.ndarray] = {STATE: state, ACTION: action, "action_is_desired": desired}
        for k, v in arrays.items():
            if k in (schema.POS, schema.ROT, schema.GRIPPER, schema.ACTION):
                continue
            columns[COLUMN_OF.get(k, f"umi.{k}")] = v
        columns.update({
            "timestamp": (frame_index / fps).astype(np.float32),
            "frame_index": frame_index.astype(np.int64),
            "episode_index": ep_index.astype(np.int64),
            "index": np.arange(n, dtype=np.int64),
            "task_index": np.asarray([task_of[metas[e].task or "default"] for e in ep_index], dtype=np.int64),
        })
        features: dict = {}
        table_cols = {}
        for name, v in columns.items():
            shape = list(v.shape[1:]) or [1]
            dtype = "bool" if v.dtype == bool else str(v.dtype)
            features[name] = {"dtype": dtype, "shape": shape, "names": STATE_NAMES if name in (STATE, ACTION) else None}
            if v.ndim == 1:
                table_cols[name] = pa.array(v)
            else:
                flat = v.reshape(n, -1)
                table_cols[name] = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), flat.shape[1])
        data_file = tmp / DATA_PATH.format(chunk_index=0, file_index=0)
        data_file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(table_cols), data_file)

        cams = schema.camera_keys(rb.keys)
        video_stats = {}
        for cam in cams:
            arr = rb.array(cam)
            h, w = arr.shape[1:3]
            if h % 2 or w % 2:
                raise DataError(f"{src}: key={cam}: h264/yuv420p needs even image sizes, got {h}x{w}")
            feat = camera_feature(cam)
            features[feat] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                              "info": {"video.height": h, "video.width": w, "video.codec": "h264",
                                       "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                                       "video.channels": 3, "has_audio": False}}
            _encode_video(tmp / VIDEO_PATH.format(video_key=feat, chunk_index=0, file_index=0),
                          (arr[i] for i in range(n)), fps, h, w, crf)
            sample = np.asarray(arr[np.linspace(0, n - 1, min(n, 64)).astype(int)], dtype=np.float64) / 255.0
            video_stats[feat] = {"min": sample.min(axis=(0, 1, 2)), "max": sample.max(axis=(0, 1, 2)),
                                 "mean": sample.mean(axis=(0, 1, 2)), "std": sample.std(axis=(0, 1, 2)),
                                 "count": np.array([len(sample)])}

        ends = rb.episode_ends
        rows = []
        for e, m in enumerate(metas):
            row = {"episode_index": e, "tasks": [m.task or "default"], "length": int(lengths[e]),
                   "data/chunk_index": 0, "data/file_index": 0,
                   "dataset_from_index": int(starts[e]), "dataset_to_index": int(ends[e]),
                   "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                   "bridge_meta": json.dumps(m.to_dict())}
            for cam in cams:
                feat = camera_feature(cam)
                row[f"videos/{feat}/chunk_index"] = 0
                row[f"videos/{feat}/file_index"] = 0
                row[f"videos/{feat}/from_timestamp"] = float(starts[e] / fps)
                row[f"videos/{feat}/to_timestamp"] = float(ends[e] / fps)
            rows.append(row)
        ep_file = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), ep_file)
        task_table = pd.DataFrame({"task_index": np.arange(len(tasks))}, index=pd.Index(tasks, name="task"))
        task_table.to_parquet(tmp / "meta" / "tasks.parquet")

        stats = {}
        for name, v in columns.items():
            if name in BUILTIN or v.dtype == bool:
                continue
            x = v.reshape(n, -1).astype(np.float64)
            stats[name] = {"min": np.nanmin(x, 0), "max": np.nanmax(x, 0), "mean": np.nanmean(x, 0),
                           "std": np.nanstd(x, 0), "count": np.array([n])}
        for feat, s in video_stats.items():
            stats[feat] = {k: (v.reshape(3, 1, 1) if k != "count" else v) for k, v in s.items()}
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=1, default=json_default))
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": "umi",
            "total_episodes": int(rb.n_episodes),
            "total_frames": int(n),
            "total_tasks": len(tasks),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "fps": fps,
            "splits": {"train": f"0:{rb.n_episodes}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if cams else None,
            "features": features,
            "bridge": {"source": str(src), "repo_id": repo_id or dst.name, "schema_version": schema.SCHEMA_VERSION},
        }
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    return dst


# ---------------------------------------------------------------------------------------------- to UMI
def to_umi(src: str | os.PathLike, dst: str | os.PathLike, overwrite: bool = False, image_codec: str = "blosc") -> Path:
    """``--to umi``: from a LeRobot v3 folder, or re-encode a replay buffer (e.g. JpegXl -> Blosc images,
    which decode ~10x faster for training; arrays and metadata are kept, images losslessly)."""
    src = Path(src)
    if (src / "meta" / "info.json").exists():
        return lerobot_to_umi(src, dst, overwrite=overwrite, image_codec=image_codec)
    return recompress(src, dst, overwrite=overwrite, image_codec=image_codec)


def recompress(src: str | os.PathLike, dst: str | os.PathLike, overwrite: bool = False,
               image_codec: str = "blosc") -> Path:
    """Copy a replay buffer episode by episode into a new one with our chunking and ``image_codec``."""
    rb = ReplayBuffer.open(src)
    dst = Path(dst)
    _refuse_existing(dst, overwrite)
    if dst.resolve() == Path(src).resolve():
        raise DataError(f"{dst}: destination is the source")
    with _replacing_buffer(dst) as tmp:
        with ReplayBuffer.create(tmp, overwrite=True, image_codec=image_codec) as out:
            for i in range(rb.n_episodes):
                out.add_episode(rb.get_episode(i), rb.episode_meta(i))
    return dst


def lerobot_to_umi(src: str | os.PathLike, dst: str | os.PathLike, overwrite: bool = False,
                   image_codec: str = "blosc") -> Path:
    """Write a replay buffer (directory, or ``*.zip``) at ``dst`` from a LeRobotDataset v3 folder."""
    import pandas as pd
    import pyarrow.parquet as pq

    src, dst = Path(src), Path(dst)
    info_path = src / "meta" / "info.json"
    if not info_path.exists():
        raise DataError(f"{src}: not a LeRobot dataset (no meta/info.json)")
    info = json.loads(info_path.read_text())
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise DataError(f"{info_path}: codebase_version={info.get('codebase_version')!r}; only v3.x is supported")
    features = info.get("features", {})
    for need in (STATE,):
        if need not in features:
            raise DataError(f"{info_path}: feature {need!r} missing")
    if list(features[STATE]["shape"]) != [7]:
        raise DataError(f"{info_path}: feature {STATE} has shape {features[STATE]['shape']}; expected [7] "
                        f"(x, y, z, rx, ry, rz as axis-angle, gripper width)")
    fps = float(info["fps"])
    ep_files = sorted((src / "meta" / "episodes").rglob("*.parquet"))
    if not ep_files:
        raise DataError(f"{src}: no meta/episodes/*.parquet")
    episodes = pd.concat([pq.read_table(f).to_pandas() for f in ep_files])
    episodes = episodes.sort_values("episode_index").reset_index(drop=True)
    data_files = sorted((src / "data").rglob("*.parquet"))
    if not data_files:
        raise DataError(f"{src}: no data/*.parquet")
    table = pd.concat([pq.read_table(f).to_pandas() for f in data_files]).sort_values("index").reset_index(drop=True)
    video_feats = [k for k, f in features.items() if f.get("dtype") in ("video", "image")]

    def column(name: str, rows: slice) -> np.ndarray:
        values = table[name].values[rows]
        if len(values) and isinstance(values[0], (np.ndarray, list)):
            return np.stack([np.asarray(v) for v in values])
        return np.asarray(values)

    _refuse_existing(dst, overwrite)
    with _replacing_buffer(dst) as tmp:
        with ReplayBuffer.create(tmp, overwrite=True, image_codec=image_codec) as rb:  # tmp: an empty placeholder
            for _, ep in episodes.iterrows():
                e = int(ep["episode_index"])
                lo, hi = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
                rows = np.flatnonzero(table["episode_index"].values == e)
                if len(rows) != hi - lo:
                    raise DataError(f"{src}: episode={e}: {len(rows)} data rows but length {hi - lo}")
                rows = slice(int(rows[0]), int(rows[-1]) + 1)
                state = column(STATE, rows).astype(np.float32)
                data = {schema.POS: state[:, :3], schema.ROT: state[:, 3:6], schema.GRIPPER: state[:, 6:7]}
                if "action_is_desired" in table.columns:
                    desired = column("action_is_desired", rows).astype(bool)
                    if desired.any():
                        act = column(ACTION, rows).astype(np.float32)
                        act[~desired] = np.nan
                        data[schema.ACTION] = act
                elif ACTION in table.columns and list(features[ACTION]["shape"]) == [7]:
                    data[schema.ACTION] = column(ACTION, rows).astype(np.float32)
                for name in table.columns:
                    if name in KEY_OF:
                        data[KEY_OF[name]] = column(name, rows)
                    elif name.startswith("umi."):
                        data[name[4:]] = column(name, rows)
                for feat in video_feats:
                    path = src / info["video_path"].format(video_key=feat,
                                                           chunk_index=int(ep[f"videos/{feat}/chunk_index"]),
                                                           file_index=int(ep[f"videos/{feat}/file_index"]))
                    data[camera_key(feat)] = _decode_range(path, float(ep[f"videos/{feat}/from_timestamp"]),
                                                           float(ep[f"videos/{feat}/to_timestamp"]), fps, hi - lo)
                if "bridge_meta" in ep and isinstance(ep["bridge_meta"], str):
                    meta = EpisodeMeta.from_dict(json.loads(ep["bridge_meta"]))
                else:
                    tasks = ep.get("tasks")
                    task = str(tasks[0]) if tasks is not None and len(tasks) else ""
                    src_kind = "teleop" if schema.ACTION in data else "handheld"
                    meta = EpisodeMeta(source=src_kind, role="full_teleop" if src_kind == "teleop" else "base",
                                       task=task, fps=fps)
                rb.add_episode(data, meta)
    return dst
