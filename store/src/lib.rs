//! The on-disk dataset: LeRobot's v2.1 layout, so the ecosystem's tools read what miles collects.
//!
//! ```text
//! <root>/meta/info.json        fps, image size, features, totals (rewritten atomically)
//! <root>/meta/episodes.jsonl   the catalog: one line per complete episode (appended last)
//! <root>/meta/tasks.jsonl      task index → task name
//! <root>/data/chunk-000/episode_000000.parquet   one row per frame
//! ```
//!
//! Frame columns: `index, episode_index, frame_index, timestamp, task_index` (int64 / float),
//! `observation.images.wrist` (struct of PNG `bytes` and `path`, as Hugging Face `datasets`
//! stores images), `observation.state` (7 floats: EE position + quaternion xyzw),
//! `observation.wrench` (6), `action` (7: relative EE translation, rotation vector, gripper),
//! `stage` (int32), `reached` (bool).
//!
//! Crash safety: an episode's parquet file is written to a temporary name, synced and renamed,
//! and only then is its catalog line appended. A crash mid-episode leaves at most an orphan file
//! that no catalog line names; [`DatasetStore::open`] deletes it, and a torn last catalog line is
//! dropped. This crate is the only place a dataset touches disk; the library's algorithms never see it.

use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::basic::{ConvertedType, LogicalType, Repetition, Type as PhysicalType};
use parquet::data_type::{BoolType, ByteArray, ByteArrayType, FloatType, Int32Type, Int64Type};
use parquet::file::properties::WriterProperties;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::writer::SerializedFileWriter;
use parquet::record::{ListAccessor, RowAccessor};
use parquet::schema::types::{Type, TypePtr};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use miles::codec::{decode_png, encode_png};
use miles::dataset::{Episode, EpisodeKind, Frame};

const CHUNK_SIZE: u64 = 1000;

#[derive(Debug, Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn format(path: &Path, message: impl ToString) -> StoreError {
    StoreError::Format {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// One catalog line (LeRobot's `episodes.jsonl`, plus miles' provenance fields).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEntry {
    pub episode_index: u64,
    pub tasks: Vec<String>,
    pub length: u64,
    pub kind: EpisodeKind,
    #[serde(default)]
    pub waypoint: Option<u32>,
}

/// `meta/info.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    pub robot_type: String,
    pub fps: f32,
    pub total_episodes: u64,
    pub total_frames: u64,
    pub total_tasks: u64,
    pub chunks_size: u64,
    pub data_path: String,
    pub features: serde_json::Value,
}

fn features(width: u32, height: u32) -> serde_json::Value {
    serde_json::json!({
        "observation.images.wrist": {"dtype": "image", "shape": [height, width, 3], "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": [7], "names": ["x", "y", "z", "qx", "qy", "qz", "qw"]},
        "observation.wrench": {"dtype": "float32", "shape": [6], "names": ["fx", "fy", "fz", "tx", "ty", "tz"]},
        "action": {"dtype": "float32", "shape": [7], "names": ["dx", "dy", "dz", "rx", "ry", "rz", "gripper"]},
        "stage": {"dtype": "int32", "shape": [1]},
        "reached": {"dtype": "bool", "shape": [1]},
        "timestamp": {"dtype": "float32", "shape": [1]},
        "frame_index": {"dtype": "int64", "shape": [1]},
        "episode_index": {"dtype": "int64", "shape": [1]},
        "index": {"dtype": "int64", "shape": [1]},
        "task_index": {"dtype": "int64", "shape": [1]},
    })
}

/// A dataset directory: append episodes, list them, read them back.
#[derive(Debug)]
pub struct DatasetStore {
    root: PathBuf,
    entries: Vec<EpisodeEntry>,
    tasks: Vec<String>,
    size: Option<(u32, u32)>,
    fps: f32,
    /// Opened with [`open_read_only`](Self::open_read_only): appends are refused.
    read_only: bool,
}

impl DatasetStore {
    /// Opens (or creates) a dataset to append to, dropping what a crash left half-written.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self, StoreError> {
        let root = root.into();
        for d in ["meta", "data"] {
            fs::create_dir_all(root.join(d)).map_err(io(&root))?;
        }
        let store = Self::read_meta(root, false)?;
        store.remove_orphans()?;
        // Rewrite the catalog without a torn tail so the next append starts on a clean line.
        store.rewrite_meta()?;
        Ok(store)
    }

    /// Opens an existing dataset for reading only: nothing on disk is created, removed or
    /// rewritten (a dataset being written by a collection stays exactly as it is), and
    /// [`append`](Self::append) is refused. A torn catalog line is still passed over.
    pub fn open_read_only(root: impl Into<PathBuf>) -> Result<Self, StoreError> {
        let root = root.into();
        let info = root.join("meta/info.json");
        if !info.is_file() {
            return Err(format(&root, "not a dataset (no meta/info.json)"));
        }
        Self::read_meta(root, true)
    }

    fn read_meta(root: PathBuf, read_only: bool) -> Result<Self, StoreError> {
        let catalog = root.join("meta/episodes.jsonl");
        let mut entries = Vec::new();
        if catalog.exists() {
            let f = File::open(&catalog).map_err(io(&catalog))?;
            for line in BufReader::new(f).lines() {
                let line = line.map_err(io(&catalog))?;
                if line.trim().is_empty() {
                    continue;
                }
                match serde_json::from_str::<EpisodeEntry>(&line) {
                    Ok(e) => entries.push(e),
                    // A torn final line from a crash mid-append: the episode it announced is
                    // not part of the dataset.
                    Err(_) => break,
                }
            }
        }
        let tasks_path = root.join("meta/tasks.jsonl");
        let mut tasks = Vec::new();
        if tasks_path.exists() {
            let text = fs::read_to_string(&tasks_path).map_err(io(&tasks_path))?;
            for line in text.lines().filter(|l| !l.trim().is_empty()) {
                #[derive(Deserialize)]
                struct T {
                    task: String,
                }
                if let Ok(t) = serde_json::from_str::<T>(line) {
                    tasks.push(t.task);
                }
            }
        }
        let info_path = root.join("meta/info.json");
        let (size, fps) = match fs::read_to_string(&info_path) {
            Ok(text) => {
                let info: Info = serde_json::from_str(&text).map_err(|e| format(&info_path, e))?;
                let shape = &info.features["observation.images.wrist"]["shape"];
                let h = shape[0].as_u64().unwrap_or(0) as u32;
                let w = shape[1].as_u64().unwrap_or(0) as u32;
                ((w > 0).then_some((w, h)), info.fps)
            }
            Err(_) => (None, 10.0),
        };
        Ok(Self {
            root,
            entries,
            tasks,
            size,
            fps,
            read_only,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn episodes(&self) -> &[EpisodeEntry] {
        &self.entries
    }

    pub fn total_frames(&self) -> u64 {
        self.entries.iter().map(|e| e.length).sum()
    }

    pub fn image_size(&self) -> Option<(u32, u32)> {
        self.size
    }

    fn episode_path(&self, index: u64) -> PathBuf {
        self.root.join(format!(
            "data/chunk-{:03}/episode_{:06}.parquet",
            index / CHUNK_SIZE,
            index
        ))
    }

    fn remove_orphans(&self) -> Result<(), StoreError> {
        let data = self.root.join("data");
        for chunk in fs::read_dir(&data).map_err(io(&data))? {
            let chunk = chunk.map_err(io(&data))?.path();
            if !chunk.is_dir() {
                continue;
            }
            for f in fs::read_dir(&chunk).map_err(io(&chunk))? {
                let f = f.map_err(io(&chunk))?.path();
                let name = f.file_name().and_then(|n| n.to_str()).unwrap_or("");
                let known = name
                    .strip_prefix("episode_")
                    .and_then(|n| n.strip_suffix(".parquet"))
                    .and_then(|n| n.parse::<u64>().ok())
                    .is_some_and(|i| self.entries.iter().any(|e| e.episode_index == i));
                if !known {
                    fs::remove_file(&f).map_err(io(&f))?;
                }
            }
        }
        Ok(())
    }

    fn rewrite_meta(&self) -> Result<(), StoreError> {
        let mut catalog = String::new();
        for e in &self.entries {
            catalog.push_str(&serde_json::to_string(e).expect("entry serialises"));
            catalog.push('\n');
        }
        write_atomic(&self.root.join("meta/episodes.jsonl"), catalog.as_bytes())?;
        let mut tasks = String::new();
        for (i, t) in self.tasks.iter().enumerate() {
            tasks.push_str(&serde_json::json!({"task_index": i, "task": t}).to_string());
            tasks.push('\n');
        }
        write_atomic(&self.root.join("meta/tasks.jsonl"), tasks.as_bytes())?;
        let (w, h) = self.size.unwrap_or((0, 0));
        let info = Info {
            codebase_version: "v2.1".into(),
            robot_type: "miles".into(),
            fps: self.fps,
            total_episodes: self.entries.len() as u64,
            total_frames: self.total_frames(),
            total_tasks: self.tasks.len() as u64,
            chunks_size: CHUNK_SIZE,
            data_path: "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet".into(),
            features: features(w, h),
        };
        write_atomic(
            &self.root.join("meta/info.json"),
            serde_json::to_string_pretty(&info)
                .expect("info serialises")
                .as_bytes(),
        )
    }

    /// Appends a complete episode (its `index` is assigned here) and returns its index.
    pub fn append(&mut self, episode: &Episode) -> Result<u64, StoreError> {
        if self.read_only {
            return Err(StoreError::Invalid(format!(
                "{} was opened read-only",
                self.root.display()
            )));
        }
        if episode.frames.is_empty() {
            return Err(StoreError::Invalid(
                "an episode needs at least one frame".into(),
            ));
        }
        let size = (episode.width, episode.height);
        if let Some(s) = self.size
            && s != size
        {
            return Err(StoreError::Invalid(format!(
                "episode images are {}x{}, the dataset's are {}x{}",
                size.0, size.1, s.0, s.1
            )));
        }
        let expected = (episode.width * episode.height * 3) as usize;
        if let Some(i) = episode.frames.iter().position(|f| f.rgb.len() != expected) {
            return Err(StoreError::Invalid(format!(
                "frame {i}: image has {} bytes, expected {expected}",
                episode.frames[i].rgb.len()
            )));
        }
        let index = self.entries.last().map_or(0, |e| e.episode_index + 1);
        let task_index = match self.tasks.iter().position(|t| *t == episode.task) {
            Some(i) => i,
            None => {
                self.tasks.push(episode.task.clone());
                self.tasks.len() - 1
            }
        } as i64;
        let first_global = self.total_frames();
        let path = self.episode_path(index);
        let dir = path.parent().expect("chunk dir");
        fs::create_dir_all(dir).map_err(io(dir))?;
        let bytes = encode_episode(episode, index, task_index, first_global)
            .map_err(|e| format(&path, e))?;
        write_atomic(&path, &bytes)?;
        self.size = Some(size);
        self.fps = episode.fps;
        let entry = EpisodeEntry {
            episode_index: index,
            tasks: vec![episode.task.clone()],
            length: episode.frames.len() as u64,
            kind: episode.kind,
            waypoint: episode.waypoint,
        };
        let catalog = self.root.join("meta/episodes.jsonl");
        let mut f = OpenOptions::new()
            .append(true)
            .create(true)
            .open(&catalog)
            .map_err(io(&catalog))?;
        let mut line = serde_json::to_string(&entry).expect("entry serialises");
        line.push('\n');
        f.write_all(line.as_bytes()).map_err(io(&catalog))?;
        f.sync_all().map_err(io(&catalog))?;
        self.entries.push(entry);
        // info.json and tasks.jsonl are derived; a crash before this line is repaired by `open`.
        self.rewrite_meta()?;
        Ok(index)
    }

    /// Reads one episode back (images decoded to RGB8).
    pub fn read(&self, index: u64) -> Result<Episode, StoreError> {
        let entry = self
            .entries
            .iter()
            .find(|e| e.episode_index == index)
            .ok_or_else(|| StoreError::Invalid(format!("no episode {index}")))?;
        let path = self.episode_path(index);
        let file = File::open(&path).map_err(io(&path))?;
        let reader = SerializedFileReader::new(file).map_err(|e| format(&path, e))?;
        let mut frames = Vec::with_capacity(entry.length as usize);
        let mut size = (0, 0);
        let mut fps_t = Vec::new();
        for row in reader.get_row_iter(None).map_err(|e| format(&path, e))? {
            let row = row.map_err(|e| format(&path, e))?;
            let f = |e: parquet::errors::ParquetError| format(&path, e);
            let timestamp = row.get_float(3).map_err(f)?;
            fps_t.push(timestamp);
            let png = row.get_group(5).map_err(f)?.get_bytes(0).map_err(f)?;
            let (rgb, w, h) = decode_png(png.data()).map_err(|e| format(&path, e))?;
            size = (w, h);
            frames.push(Frame {
                rgb,
                ee_pose: floats::<7>(row.get_list(6).map_err(f)?).map_err(|e| format(&path, e))?,
                wrench: floats::<6>(row.get_list(7).map_err(f)?).map_err(|e| format(&path, e))?,
                action: floats::<7>(row.get_list(8).map_err(f)?).map_err(|e| format(&path, e))?,
                stage: row.get_int(9).map_err(f)? as u32,
                reached: row.get_bool(10).map_err(f)?,
            });
        }
        if frames.len() as u64 != entry.length {
            return Err(format(
                &path,
                format!(
                    "holds {} frames, the catalog says {}",
                    frames.len(),
                    entry.length
                ),
            ));
        }
        Ok(Episode {
            index,
            kind: entry.kind,
            task: entry.tasks.first().cloned().unwrap_or_default(),
            waypoint: entry.waypoint,
            width: size.0,
            height: size.1,
            fps: self.fps,
            frames,
        })
    }

    /// Every episode, in catalog order.
    pub fn read_all(&self) -> Result<Vec<Episode>, StoreError> {
        self.entries
            .iter()
            .map(|e| self.read(e.episode_index))
            .collect()
    }
}

fn floats<const N: usize>(list: &parquet::record::List) -> Result<[f32; N], String> {
    if list.len() != N {
        return Err(format!("list of {} values, expected {N}", list.len()));
    }
    let mut out = [0f32; N];
    for (i, o) in out.iter_mut().enumerate() {
        *o = list.get_float(i).map_err(|e| e.to_string())?;
    }
    Ok(out)
}

/// Writes `bytes` to `path` so that readers see the old file or the new one, never half.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreError> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    {
        let mut f = File::create(&tmp).map_err(io(&tmp))?;
        f.write_all(bytes).map_err(io(&tmp))?;
        f.sync_all().map_err(io(&tmp))?;
    }
    fs::rename(&tmp, path).map_err(io(path))?;
    if let Some(dir) = path.parent()
        && let Ok(d) = File::open(dir)
    {
        let _ = d.sync_all();
    }
    Ok(())
}

fn schema() -> TypePtr {
    let prim = |name: &str, t: PhysicalType| {
        Arc::new(
            Type::primitive_type_builder(name, t)
                .with_repetition(Repetition::REQUIRED)
                .build()
                .expect("schema"),
        )
    };
    let list = |name: &str| {
        let element = Arc::new(
            Type::primitive_type_builder("element", PhysicalType::FLOAT)
                .with_repetition(Repetition::REQUIRED)
                .build()
                .expect("schema"),
        );
        let repeated = Arc::new(
            Type::group_type_builder("list")
                .with_repetition(Repetition::REPEATED)
                .with_fields(vec![element])
                .build()
                .expect("schema"),
        );
        Arc::new(
            Type::group_type_builder(name)
                .with_repetition(Repetition::REQUIRED)
                .with_logical_type(Some(LogicalType::List))
                .with_fields(vec![repeated])
                .build()
                .expect("schema"),
        )
    };
    let image = Arc::new(
        Type::group_type_builder("observation.images.wrist")
            .with_repetition(Repetition::REQUIRED)
            .with_fields(vec![
                prim("bytes", PhysicalType::BYTE_ARRAY),
                Arc::new(
                    Type::primitive_type_builder("path", PhysicalType::BYTE_ARRAY)
                        .with_repetition(Repetition::OPTIONAL)
                        .with_converted_type(ConvertedType::UTF8)
                        .build()
                        .expect("schema"),
                ),
            ])
            .build()
            .expect("schema"),
    );
    Arc::new(
        Type::group_type_builder("schema")
            .with_fields(vec![
                prim("index", PhysicalType::INT64),
                prim("episode_index", PhysicalType::INT64),
                prim("frame_index", PhysicalType::INT64),
                prim("timestamp", PhysicalType::FLOAT),
                prim("task_index", PhysicalType::INT64),
                image,
                list("observation.state"),
                list("observation.wrench"),
                list("action"),
                prim("stage", PhysicalType::INT32),
                prim("reached", PhysicalType::BOOLEAN),
            ])
            .build()
            .expect("schema"),
    )
}

fn encode_episode(
    e: &Episode,
    episode_index: u64,
    task_index: i64,
    first_global: u64,
) -> Result<Vec<u8>, parquet::errors::ParquetError> {
    let n = e.frames.len();
    let props = Arc::new(
        WriterProperties::builder()
            .set_compression(parquet::basic::Compression::SNAPPY)
            .build(),
    );
    let mut out = Vec::new();
    let mut writer = SerializedFileWriter::new(&mut out, schema(), props)?;
    let mut rg = writer.next_row_group()?;
    let ints = |f: &dyn Fn(usize) -> i64| (0..n).map(f).collect::<Vec<i64>>();
    let list = |get: &dyn Fn(&Frame) -> Vec<f32>| {
        let mut values = Vec::new();
        let mut rep = Vec::new();
        for f in &e.frames {
            let v = get(f);
            rep.extend((0..v.len()).map(|i| if i == 0 { 0i16 } else { 1 }));
            values.extend(v);
        }
        let def = vec![1i16; values.len()];
        (values, def, rep)
    };
    let mut column = 0;
    while let Some(mut col) = rg.next_column()? {
        match column {
            0 => {
                col.typed::<Int64Type>().write_batch(
                    &ints(&|i| (first_global + i as u64) as i64),
                    None,
                    None,
                )?;
            }
            1 => {
                col.typed::<Int64Type>().write_batch(
                    &ints(&|_| episode_index as i64),
                    None,
                    None,
                )?;
            }
            2 => {
                col.typed::<Int64Type>()
                    .write_batch(&ints(&|i| i as i64), None, None)?;
            }
            3 => {
                let t: Vec<f32> = (0..n).map(|i| i as f32 / e.fps.max(1e-6)).collect();
                col.typed::<FloatType>().write_batch(&t, None, None)?;
            }
            4 => {
                col.typed::<Int64Type>()
                    .write_batch(&ints(&|_| task_index), None, None)?;
            }
            5 => {
                let pngs: Vec<ByteArray> = e
                    .frames
                    .iter()
                    .map(|f| ByteArray::from(encode_png(&f.rgb, e.width, e.height)))
                    .collect();
                col.typed::<ByteArrayType>()
                    .write_batch(&pngs, None, None)?;
            }
            6 => {
                // path: null for every row (the bytes are embedded).
                col.typed::<ByteArrayType>()
                    .write_batch(&[], Some(&vec![0i16; n]), None)?;
            }
            7..=9 => {
                let (v, d, r) = match column {
                    7 => list(&|f| f.ee_pose.to_vec()),
                    8 => list(&|f| f.wrench.to_vec()),
                    _ => list(&|f| f.action.to_vec()),
                };
                col.typed::<FloatType>()
                    .write_batch(&v, Some(&d), Some(&r))?;
            }
            10 => {
                let s: Vec<i32> = e.frames.iter().map(|f| f.stage as i32).collect();
                col.typed::<Int32Type>().write_batch(&s, None, None)?;
            }
            _ => {
                let s: Vec<bool> = e.frames.iter().map(|f| f.reached).collect();
                col.typed::<BoolType>().write_batch(&s, None, None)?;
            }
        }
        col.close()?;
        column += 1;
    }
    rg.close()?;
    writer.close()?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use miles::testing::test_episode;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("miles-store-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn episodes_round_trip_through_parquet() {
        let root = tmp("roundtrip");
        let mut store = DatasetStore::open(&root).unwrap();
        let a = test_episode(0, 5, 8);
        let mut b = test_episode(0, 3, 8);
        b.task = "other".into();
        b.kind = EpisodeKind::Demo;
        b.waypoint = None;
        assert_eq!(store.append(&a).unwrap(), 0);
        assert_eq!(store.append(&b).unwrap(), 1);
        let store = DatasetStore::open(&root).unwrap();
        assert_eq!(store.total_frames(), 8);
        assert_eq!(store.image_size(), Some((8, 8)));
        let back = store.read_all().unwrap();
        assert_eq!(back[0].frames, a.frames);
        assert_eq!(back[1].frames, b.frames);
        assert_eq!(back[1].task, "other");
        assert_eq!(back[1].kind, EpisodeKind::Demo);
        assert_eq!(back[0].waypoint, Some(3));
        let info: Info =
            serde_json::from_str(&fs::read_to_string(root.join("meta/info.json")).unwrap())
                .unwrap();
        assert_eq!(
            (info.total_episodes, info.total_frames, info.total_tasks),
            (2, 8, 2)
        );
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn a_crash_never_leaves_half_an_episode() {
        let root = tmp("crash");
        let mut store = DatasetStore::open(&root).unwrap();
        store.append(&test_episode(0, 4, 8)).unwrap();
        drop(store);
        // A crash after the parquet rename but before the catalog line, and a torn line.
        fs::write(root.join("data/chunk-000/episode_000001.parquet"), b"half").unwrap();
        fs::write(
            root.join("data/chunk-000/.episode_000002.parquet.tmp"),
            b"x",
        )
        .unwrap();
        let mut f = OpenOptions::new()
            .append(true)
            .open(root.join("meta/episodes.jsonl"))
            .unwrap();
        f.write_all(b"{\"episode_index\": 1, \"tas").unwrap();
        drop(f);
        let mut store = DatasetStore::open(&root).unwrap();
        assert_eq!(store.episodes().len(), 1);
        assert!(!root.join("data/chunk-000/episode_000001.parquet").exists());
        assert_eq!(store.append(&test_episode(0, 2, 8)).unwrap(), 1);
        let store = DatasetStore::open(&root).unwrap();
        assert_eq!(store.read(1).unwrap().frames.len(), 2);
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn bad_episodes_are_refused() {
        let root = tmp("bad");
        let mut store = DatasetStore::open(&root).unwrap();
        store.append(&test_episode(0, 2, 8)).unwrap();
        let err = store.append(&test_episode(0, 2, 16)).unwrap_err();
        assert!(err.to_string().contains("16x16"), "{err}");
        let mut e = test_episode(0, 0, 8);
        assert!(store.append(&e).is_err());
        e = test_episode(0, 2, 8);
        e.frames[0].rgb.truncate(5);
        assert!(store.append(&e).is_err());
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn a_read_only_open_changes_nothing_and_refuses_appends() {
        let dir = tmp("read-only");
        let mut store = DatasetStore::open(&dir).unwrap();
        store.append(&test_episode(0, 2, 8)).unwrap();
        // A torn line, as a crash mid-append leaves it.
        let catalog = dir.join("meta/episodes.jsonl");
        let mut f = OpenOptions::new().append(true).open(&catalog).unwrap();
        f.write_all(b"{\"episode_index\": 1, \"tas").unwrap();
        drop(f);
        let before = std::fs::read(&catalog).unwrap();
        let mut ro = DatasetStore::open_read_only(&dir).unwrap();
        assert_eq!(ro.episodes().len(), 1);
        assert_eq!(ro.read_all().unwrap().len(), 1);
        assert!(ro.append(&test_episode(0, 2, 8)).is_err());
        assert_eq!(
            std::fs::read(&catalog).unwrap(),
            before,
            "the catalog was rewritten"
        );
        assert!(DatasetStore::open_read_only(dir.join("nowhere")).is_err());
        assert!(!dir.join("nowhere").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
