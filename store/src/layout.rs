//! Where a LeRobot v3.0 dataset keeps what, and what `meta/info.json` says about it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub const CODEBASE_VERSION: &str = "v3.0";
/// Files per chunk directory (LeRobot's default).
pub const CHUNKS_SIZE: u64 = 1000;
/// A data file takes episodes until it reaches this size. LeRobot's default is 100 MB; miles
/// keeps its files small because an append rewrites the open file (see the crate docs): at 4 MB
/// an append of a 57-frame 128² episode costs ~70 ms against ~80 ms at 8 MB
/// (`docs/benchmarks.md`, dataset store).
pub const DATA_FILES_SIZE_IN_MB: u64 = 4;
/// Unused (miles embeds images rather than encoding video), recorded as LeRobot's default.
const VIDEO_FILES_SIZE_IN_MB: u64 = 500;
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const INFO: &str = "meta/info.json";
pub const STATS: &str = "meta/stats.json";
pub const TASKS: &str = "meta/tasks.parquet";
pub const EPISODES_DIR: &str = "meta/episodes";

/// A `chunk-XXX/file-YYY` pair: which parquet file of a directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FileId {
    pub chunk: u64,
    pub file: u64,
}

impl FileId {
    pub const FIRST: Self = Self { chunk: 0, file: 0 };

    /// The file after this one, moving to the next chunk after `chunks_size` files.
    pub fn next(self, chunks_size: u64) -> Self {
        if self.file + 1 >= chunks_size {
            Self {
                chunk: self.chunk + 1,
                file: 0,
            }
        } else {
            Self {
                chunk: self.chunk,
                file: self.file + 1,
            }
        }
    }

    pub fn data_path(self, root: &Path) -> PathBuf {
        self.under(root, "data")
    }

    pub fn episodes_path(self, root: &Path) -> PathBuf {
        self.under(root, EPISODES_DIR)
    }

    fn under(self, root: &Path, dir: &str) -> PathBuf {
        root.join(format!(
            "{dir}/chunk-{:03}/file-{:03}.parquet",
            self.chunk, self.file
        ))
    }

    /// Parses `…/chunk-XXX/file-YYY.parquet`.
    pub fn of_path(path: &Path) -> Option<Self> {
        let file = path.file_name()?.to_str()?;
        let chunk = path.parent()?.file_name()?.to_str()?;
        Some(Self {
            chunk: chunk.strip_prefix("chunk-")?.parse().ok()?,
            file: file
                .strip_prefix("file-")?
                .strip_suffix(".parquet")?
                .parse()
                .ok()?,
        })
    }
}

/// Every `chunk-*/file-*.parquet` under `dir`, in order.
pub fn parquet_files(dir: &Path) -> std::io::Result<Vec<(FileId, PathBuf)>> {
    let mut out = Vec::new();
    if !dir.is_dir() {
        return Ok(out);
    }
    for chunk in std::fs::read_dir(dir)? {
        let chunk = chunk?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk)? {
            let f = f?.path();
            if let Some(id) = FileId::of_path(&f) {
                out.push((id, f));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// `meta/info.json`, LeRobot v3.0's fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub total_episodes: u64,
    pub total_frames: u64,
    pub total_tasks: u64,
    pub chunks_size: u64,
    #[serde(default = "default_data_mb")]
    pub data_files_size_in_mb: u64,
    #[serde(default = "default_video_mb")]
    pub video_files_size_in_mb: u64,
    pub fps: u32,
    #[serde(default)]
    pub splits: BTreeMap<String, String>,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    pub features: serde_json::Value,
}

fn default_data_mb() -> u64 {
    100
}

fn default_video_mb() -> u64 {
    VIDEO_FILES_SIZE_IN_MB
}

impl Info {
    /// What miles writes for a dataset of `episodes` episodes, `frames` frames and `tasks` tasks.
    pub fn new(episodes: u64, frames: u64, tasks: u64, fps: u32, size: (u32, u32)) -> Self {
        let mut splits = BTreeMap::new();
        if episodes > 0 {
            splits.insert("train".to_string(), format!("0:{episodes}"));
        }
        Self {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: Some("miles".into()),
            total_episodes: episodes,
            total_frames: frames,
            total_tasks: tasks,
            chunks_size: CHUNKS_SIZE,
            data_files_size_in_mb: DATA_FILES_SIZE_IN_MB,
            video_files_size_in_mb: VIDEO_FILES_SIZE_IN_MB,
            fps,
            splits,
            data_path: DATA_PATH.into(),
            video_path: None,
            features: features(size.0, size.1),
        }
    }

    /// The `(width, height)` of the image feature `key`, from its `[h, w, c]` shape.
    pub fn image_size(&self, key: &str) -> Option<(u32, u32)> {
        let shape = &self.features[key]["shape"];
        let h = shape[0].as_u64()? as u32;
        let w = shape[1].as_u64()? as u32;
        (w > 0 && h > 0).then_some((w, h))
    }

    /// The image feature to read: miles' wrist camera if present, else the first image
    /// feature; an error naming the video features when the images are only in videos.
    pub fn image_key(&self) -> Result<String, String> {
        let features = self
            .features
            .as_object()
            .ok_or("`features` is not an object")?;
        let of = |dtype: &str| -> Vec<&String> {
            features
                .iter()
                .filter(|(_, f)| f["dtype"] == dtype)
                .map(|(k, _)| k)
                .collect()
        };
        if features.contains_key(crate::frames::IMAGE) {
            return Ok(crate::frames::IMAGE.into());
        }
        if let Some(k) = of("image").first() {
            return Ok((*k).clone());
        }
        let videos = of("video");
        if videos.is_empty() {
            Err("the dataset has no image feature".into())
        } else {
            Err(format!(
                "the dataset's images are videos ({}); miles reads embedded images only",
                videos
                    .iter()
                    .map(|s| s.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        }
    }
}

fn features(width: u32, height: u32) -> serde_json::Value {
    serde_json::json!({
        "observation.images.wrist": {"dtype": "image", "shape": [height, width, 3], "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": [7], "names": ["x", "y", "z", "qx", "qy", "qz", "qw"]},
        "observation.wrench": {"dtype": "float32", "shape": [6], "names": ["fx", "fy", "fz", "tx", "ty", "tz"]},
        "action": {"dtype": "float32", "shape": [7], "names": ["dx", "dy", "dz", "rx", "ry", "rz", "gripper"]},
        "stage": {"dtype": "int32", "shape": [1], "names": null},
        "reached": {"dtype": "bool", "shape": [1], "names": null},
        "timestamp": {"dtype": "float32", "shape": [1], "names": null},
        "frame_index": {"dtype": "int64", "shape": [1], "names": null},
        "episode_index": {"dtype": "int64", "shape": [1], "names": null},
        "index": {"dtype": "int64", "shape": [1], "names": null},
        "task_index": {"dtype": "int64", "shape": [1], "names": null},
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_ids_roll_over_into_the_next_chunk() {
        let id = FileId {
            chunk: 0,
            file: 998,
        };
        assert_eq!(
            id.next(1000),
            FileId {
                chunk: 0,
                file: 999
            }
        );
        assert_eq!(id.next(1000).next(1000), FileId { chunk: 1, file: 0 });
        let p = FileId { chunk: 2, file: 7 }.data_path(Path::new("/d"));
        assert_eq!(p, Path::new("/d/data/chunk-002/file-007.parquet"));
        assert_eq!(FileId::of_path(&p), Some(FileId { chunk: 2, file: 7 }));
    }
}
