//! The on-disk dataset: LeRobot's v3.0 format, so LeRobot loads what miles collects and miles
//! trains on datasets recorded elsewhere.
//!
//! ```text
//! <root>/meta/info.json                          fps, features, totals, path templates
//! <root>/meta/stats.json                         per-feature statistics over the dataset
//! <root>/meta/tasks.parquet                      task → task_index
//! <root>/meta/episodes/chunk-000/file-000.parquet  the catalog: one row per complete episode
//! <root>/data/chunk-000/file-000.parquet         frames of many episodes, one row per frame
//! ```
//!
//! Frames are arrow record batches written through parquet's `ArrowWriter` (columns in
//! [`frames`]); the catalog row of an episode says which data file holds it and its
//! `dataset_from_index .. dataset_to_index` rows, with its statistics (`stats/<feature>/…`) and
//! miles' provenance (`miles/kind`, `miles/waypoint`). A data file takes episodes until it
//! reaches [`layout::DATA_FILES_SIZE_IN_MB`].
//!
//! Crash safety (no half episode is ever part of the dataset): parquet files cannot be
//! appended to, so an append writes the open data file anew with the episode's rows at its
//! end — to a temporary name, synced, renamed — and only then replaces the catalog the same
//! way. The catalog's rename is the commit. A crash before it leaves rows at a data file's end
//! that no catalog row names (or a file none names, or a temporary file); [`DatasetStore::open`]
//! cuts them off, and read-only readers never look past the catalog's ranges. `stats.json`,
//! `tasks.parquet` and `info.json` are derived from the catalog and rewritten by `open`
//! (`info.json` is also written before the first commit: it holds the fps and image size).
//! One writer at a time: [`DatasetStore::open`] holds an exclusive lock on `meta/.lock` for
//! the store's life (a second writer's repair would cut the first one's append in flight);
//! readers take no lock. An append reads back only its file's committed rows, so one that
//! failed before its commit leaves nothing the next one keeps.
//! This crate is the only place a dataset touches disk; the library's algorithms never see it.

mod catalog;
pub mod frames;
pub mod layout;
#[cfg(feature = "remote")]
pub mod remote;
pub mod stats;

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use thiserror::Error;

use miles::dataset::{Episode, Frame};

pub use catalog::EpisodeEntry;
pub use layout::{FileId, Info};
pub use stats::{EpisodeStats, FeatureStats};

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
    /// An object store refused or failed (its URL and what it said).
    #[error("object store {0}")]
    Remote(String),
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

/// A dataset directory: append episodes, list them, read them back.
#[derive(Debug)]
pub struct DatasetStore {
    root: PathBuf,
    entries: Vec<EpisodeEntry>,
    tasks: Vec<String>,
    size: Option<(u32, u32)>,
    fps: Option<u32>,
    /// The image feature read back (miles' wrist camera, or a foreign dataset's first image).
    image_key: String,
    /// Opened with [`open_read_only`](Self::open_read_only): appends are refused.
    read_only: bool,
    /// The writer's exclusive lock on `meta/.lock`, held while the store lives: a second
    /// writer would cut the rows of this one's append in flight.
    _lock: Option<File>,
}

impl DatasetStore {
    /// Opens (or creates) a miles dataset to append to, cutting off what a crash left
    /// half-written. A dataset recorded elsewhere opens with [`open_read_only`](Self::open_read_only).
    pub fn open(root: impl Into<PathBuf>) -> Result<Self, StoreError> {
        let root = root.into();
        for d in ["meta", "data"] {
            fs::create_dir_all(root.join(d)).map_err(io(&root))?;
        }
        let lock = lock_for_writing(&root)?;
        remove_temporaries(&root)?;
        let mut store = Self::read_meta(root, false)?;
        store._lock = Some(lock);
        if store.image_key != frames::IMAGE {
            return Err(format(
                &store.root,
                "not a miles dataset (no observation.images.wrist): open it read-only",
            ));
        }
        store.cut_uncommitted_rows()?;
        store.write_derived()?;
        Ok(store)
    }

    /// Opens an existing dataset (miles' or any LeRobot v3.0 dataset with embedded images) for
    /// reading only: nothing on disk is created, removed or rewritten (a dataset being written
    /// by a collection stays exactly as it is), and [`append`](Self::append) is refused.
    pub fn open_read_only(root: impl Into<PathBuf>) -> Result<Self, StoreError> {
        let root = root.into();
        if !root.join(layout::INFO).is_file() {
            return Err(format(&root, "not a dataset (no meta/info.json)"));
        }
        Self::read_meta(root, true)
    }

    fn read_meta(root: PathBuf, read_only: bool) -> Result<Self, StoreError> {
        let info_path = root.join(layout::INFO);
        let info = match fs::read_to_string(&info_path) {
            Ok(text) => Some(parse_info(&info_path, &text)?),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(io(&info_path)(e)),
        };
        let mut entries = Vec::new();
        let episodes_dir = root.join(layout::EPISODES_DIR);
        for (_, path) in layout::parquet_files(&episodes_dir).map_err(io(&episodes_dir))? {
            for b in frames::read_rows(&path, 0, None).map_err(|e| format(&path, e))? {
                entries.extend(catalog::entries_of(&b).map_err(|e| format(&path, e))?);
            }
        }
        entries.sort_by_key(|e| e.episode_index);
        // Two catalog files naming one episode: a crash between the commit and the removal of
        // the files it replaced (see `write_catalog`).
        entries.dedup_by_key(|e| e.episode_index);
        let tasks_path = root.join(layout::TASKS);
        let mut tasks = if tasks_path.is_file() {
            catalog::read_tasks(&tasks_path).map_err(|e| format(&tasks_path, e))?
        } else {
            Vec::new()
        };
        // A task first named by the episode whose commit the crash interrupted the rewrite of
        // tasks.parquet after: rebuilt from the catalog, in order of first appearance.
        for t in entries.iter().flat_map(|e| &e.tasks) {
            if !tasks.contains(t) {
                tasks.push(t.clone());
            }
        }
        let has_episodes = !entries.is_empty();
        let (image_key, size, fps) = match &info {
            Some(info) => {
                let key = info.image_key().map_err(|e| format(&info_path, e))?;
                let size = info.image_size(&key);
                (key, size, Some(info.fps))
            }
            None => (frames::IMAGE.to_string(), None, None),
        };
        Ok(Self {
            root,
            entries,
            tasks,
            size: size.filter(|_| has_episodes),
            fps,
            image_key,
            read_only,
            _lock: None,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn episodes(&self) -> &[EpisodeEntry] {
        &self.entries
    }

    pub fn total_frames(&self) -> u64 {
        self.entries.last().map_or(0, |e| e.to)
    }

    pub fn image_size(&self) -> Option<(u32, u32)> {
        self.size
    }

    /// Drops the rows and files a crash left past the catalog: the catalog's commit comes
    /// after its data file's, so uncommitted rows sit at a file's end.
    fn cut_uncommitted_rows(&self) -> Result<(), StoreError> {
        let data = self.root.join("data");
        let mut committed: BTreeMap<FileId, u64> = BTreeMap::new();
        for e in &self.entries {
            *committed.entry(e.data).or_default() += e.length;
        }
        let on_disk = layout::parquet_files(&data).map_err(io(&data))?;
        for (id, path) in &on_disk {
            let Some(&rows) = committed.get(id) else {
                fs::remove_file(path).map_err(io(path))?;
                continue;
            };
            let held = frames::row_count(path).map_err(|e| format(path, e))?;
            if held < rows {
                return Err(format(
                    path,
                    format!("holds {held} frames, the catalog says {rows}"),
                ));
            }
            if held > rows {
                let keep =
                    frames::read_rows(path, 0, Some(rows as usize)).map_err(|e| format(path, e))?;
                let schema = keep.first().map_or_else(frames::schema, |b| b.schema());
                write_parquet(path, schema, &keep)?;
            }
        }
        if let Some(id) = committed
            .keys()
            .find(|id| !on_disk.iter().any(|(d, _)| d == *id))
        {
            return Err(format(
                &id.data_path(&self.root),
                "missing, but the catalog names it",
            ));
        }
        Ok(())
    }

    /// Rewrites what is derived from the catalog: the tasks table, stats.json and info.json.
    fn write_derived(&self) -> Result<(), StoreError> {
        let tasks = self.root.join(layout::TASKS);
        let (schema, batch) = catalog::tasks_batch(&self.tasks).map_err(|e| format(&tasks, e))?;
        write_parquet(&tasks, schema, &[batch])?;
        let stats = stats::dataset_stats(self.entries.iter().filter_map(|e| e.stats.as_ref()));
        write_atomic(
            &self.root.join(layout::STATS),
            serde_json::to_string_pretty(&stats)
                .expect("stats serialise")
                .as_bytes(),
        )?;
        let info = Info::new(
            self.entries.len() as u64,
            self.total_frames(),
            self.tasks.len() as u64,
            self.fps.unwrap_or(10),
            self.size.unwrap_or((0, 0)),
        );
        write_atomic(
            &self.root.join(layout::INFO),
            serde_json::to_string_pretty(&info)
                .expect("info serialises")
                .as_bytes(),
        )
    }

    /// Appends a complete episode (its `index` is assigned here) and returns its index.
    pub fn append(&mut self, episode: &Episode) -> Result<u64, StoreError> {
        let fps = self.check_appendable(episode)?;
        let index = self.entries.last().map_or(0, |e| e.episode_index + 1);
        let task_index = match self.tasks.iter().position(|t| *t == episode.task) {
            Some(i) => i,
            None => {
                self.tasks.push(episode.task.clone());
                let tasks = self.root.join(layout::TASKS);
                let (schema, batch) =
                    catalog::tasks_batch(&self.tasks).map_err(|e| format(&tasks, e))?;
                write_parquet(&tasks, schema, &[batch])?;
                self.tasks.len() - 1
            }
        } as i64;
        if self.entries.is_empty() {
            // info.json is where a reopen finds the fps and image size: written before the
            // first commit so that a committed episode always has them.
            self.fps = Some(fps);
            self.size = Some((episode.width, episode.height));
            self.write_derived()?;
        }
        let from = self.total_frames();
        let data = self.write_frames(episode, index, task_index, from)?;
        let entry = EpisodeEntry {
            episode_index: index,
            tasks: vec![episode.task.clone()],
            length: episode.frames.len() as u64,
            kind: episode.kind,
            waypoint: episode.waypoint,
            data,
            from,
            to: from + episode.frames.len() as u64,
            stats: Some(stats::episode_stats(episode, index, task_index, from)),
        };
        self.entries.push(entry);
        if let Err(e) = self.write_catalog() {
            self.entries.pop();
            return Err(e);
        }
        // The episode is committed: an error from here on must not make a caller record it
        // twice. stats.json and info.json are derived; `open` rewrites them.
        if let Err(e) = self.write_derived() {
            tracing::warn!(dataset = %self.root.display(), "episode {index} committed, its statistics not yet written: {e}");
        }
        Ok(index)
    }

    /// Refuses what cannot join this dataset; returns the episode's integer fps.
    fn check_appendable(&self, episode: &Episode) -> Result<u32, StoreError> {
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
        if episode.fps < 1.0 || episode.fps.fract() != 0.0 {
            return Err(StoreError::Invalid(format!(
                "the episode is recorded at {} fps; LeRobot datasets need a whole number",
                episode.fps
            )));
        }
        let fps = episode.fps as u32;
        if let Some(have) = self.fps.filter(|_| !self.entries.is_empty())
            && have != fps
        {
            return Err(StoreError::Invalid(format!(
                "the episode is recorded at {fps} fps, the dataset at {have}"
            )));
        }
        Ok(fps)
    }

    /// Writes the episode's rows at the end of the open data file (or into a new one once it
    /// is full) and returns the file.
    fn write_frames(
        &self,
        episode: &Episode,
        index: u64,
        task_index: i64,
        from: u64,
    ) -> Result<FileId, StoreError> {
        let batch = frames::episode_batch(episode, index, task_index, from)
            .map_err(|e| StoreError::Invalid(e.to_string()))?;
        let full = layout::DATA_FILES_SIZE_IN_MB * 1024 * 1024;
        let (id, mut batches) = match self.entries.last() {
            None => (FileId::FIRST, Vec::new()),
            Some(last) => {
                let path = last.data.data_path(&self.root);
                let len = fs::metadata(&path).map_err(io(&path))?.len();
                let next = (last.data.next(layout::CHUNKS_SIZE), Vec::new());
                if len >= full {
                    next
                } else {
                    // Only the committed rows: a failed append before this one may have left
                    // its rows at the end.
                    let committed = self.rows_in(last.data);
                    let old = frames::read_rows(&path, 0, Some(committed as usize))
                        .map_err(|e| format(&path, e))?;
                    // A file another writer rewrote under its own schema is left as it is.
                    match old
                        .into_iter()
                        .map(|b| b.with_schema(frames::schema()))
                        .collect::<Result<Vec<_>, _>>()
                    {
                        Ok(old) => (last.data, old),
                        Err(_) => next,
                    }
                }
            }
        };
        batches.push(batch);
        let path = id.data_path(&self.root);
        let dir = path.parent().expect("chunk dir");
        fs::create_dir_all(dir).map_err(io(dir))?;
        write_parquet(&path, frames::schema(), &batches)?;
        Ok(id)
    }

    /// Replaces the catalog: the commit point of an append. The whole catalog goes into the
    /// first episodes file; others (a dataset LeRobot split) are removed after the commit.
    fn write_catalog(&self) -> Result<(), StoreError> {
        let path = FileId::FIRST.episodes_path(&self.root);
        let dir = path.parent().expect("chunk dir");
        fs::create_dir_all(dir).map_err(io(dir))?;
        let (schema, batch) =
            catalog::episodes_batch(&self.entries).map_err(|e| format(&path, e))?;
        write_parquet(&path, schema, &[batch])?;
        let episodes = self.root.join(layout::EPISODES_DIR);
        for (id, other) in layout::parquet_files(&episodes).map_err(io(&episodes))? {
            if id != FileId::FIRST {
                fs::remove_file(&other).map_err(io(&other))?;
            }
        }
        Ok(())
    }

    /// The committed rows of a data file.
    fn rows_in(&self, id: FileId) -> u64 {
        self.in_file(id).map(|e| e.length).sum()
    }

    /// Reads one episode back (images decoded to RGB8).
    pub fn read(&self, index: u64) -> Result<Episode, StoreError> {
        let entry = self
            .entries
            .iter()
            .find(|e| e.episode_index == index)
            .ok_or_else(|| StoreError::Invalid(format!("no episode {index}")))?;
        let start = self.file_start(entry.data);
        let path = entry.data.data_path(&self.root);
        let batches = frames::read_rows(
            &path,
            (entry.from - start) as usize,
            Some(entry.length as usize),
        )
        .map_err(|e| format(&path, e))?;
        frames::check_episode(&batches, index).map_err(|e| format(&path, e))?;
        let (frames, size) = self.decode(&path, &batches)?;
        self.episode(entry, frames, size, &path)
    }

    /// Appends every episode of `other` (in its catalog order, one at a time): MILES B.5's
    /// shared policy trains on the training instances' fused datasets merged. Returns how many.
    pub fn append_from(&mut self, other: &DatasetStore) -> Result<u64, StoreError> {
        for e in other.episodes() {
            self.append(&other.read(e.episode_index)?)?;
        }
        Ok(other.episodes().len() as u64)
    }

    /// Every episode, in catalog order; each data file is read once.
    pub fn read_all(&self) -> Result<Vec<Episode>, StoreError> {
        let files: std::collections::BTreeSet<FileId> =
            self.entries.iter().map(|e| e.data).collect();
        let mut by_index = BTreeMap::new();
        for id in files {
            let path = id.data_path(&self.root);
            let batches = frames::read_rows(&path, 0, None).map_err(|e| format(&path, e))?;
            let rows = concat(&batches).map_err(|e| format(&path, e))?;
            let start = self.file_start(id);
            for e in self.in_file(id) {
                let lo = (e.from - start) as usize;
                let n = e.length as usize;
                if lo + n > rows.num_rows() {
                    return Err(format(
                        &path,
                        format!("episode {} lies past the file's end", e.episode_index),
                    ));
                }
                let mine = [rows.slice(lo, n)];
                frames::check_episode(&mine, e.episode_index).map_err(|x| format(&path, x))?;
                let (frames, size) = self.decode(&path, &mine)?;
                by_index.insert(e.episode_index, self.episode(e, frames, size, &path)?);
            }
        }
        Ok(by_index.into_values().collect())
    }

    /// The dataset-wide index of a data file's first row.
    fn file_start(&self, id: FileId) -> u64 {
        self.in_file(id).map(|e| e.from).min().unwrap_or(0)
    }

    /// The catalog's episodes whose frames are in data file `id`.
    fn in_file(&self, id: FileId) -> impl Iterator<Item = &EpisodeEntry> {
        self.entries.iter().filter(move |e| e.data == id)
    }

    fn decode(
        &self,
        path: &Path,
        batches: &[arrow_array::RecordBatch],
    ) -> Result<(Vec<Frame>, (u32, u32)), StoreError> {
        let mut all = Vec::new();
        let mut size = self.size.unwrap_or((0, 0));
        for b in batches {
            let (f, s) = frames::frames_of(b, &self.image_key).map_err(|e| format(path, e))?;
            if !f.is_empty() {
                size = s;
            }
            all.extend(f);
        }
        Ok((all, size))
    }

    fn episode(
        &self,
        entry: &EpisodeEntry,
        frames: Vec<Frame>,
        size: (u32, u32),
        path: &Path,
    ) -> Result<Episode, StoreError> {
        if frames.len() as u64 != entry.length {
            return Err(format(
                path,
                format!(
                    "episode {} holds {} frames, the catalog says {}",
                    entry.episode_index,
                    frames.len(),
                    entry.length
                ),
            ));
        }
        Ok(Episode {
            index: entry.episode_index,
            kind: entry.kind,
            task: entry.tasks.first().cloned().unwrap_or_default(),
            waypoint: entry.waypoint,
            width: size.0,
            height: size.1,
            fps: self.fps.unwrap_or(10) as f32,
            frames,
        })
    }
}

/// One record batch of `batches`' rows (a file's batches share its schema).
fn concat(batches: &[arrow_array::RecordBatch]) -> Result<arrow_array::RecordBatch, String> {
    let Some(first) = batches.first() else {
        return Ok(arrow_array::RecordBatch::new_empty(frames::schema()));
    };
    arrow_select::concat::concat_batches(&first.schema(), batches).map_err(|e| e.to_string())
}

/// Takes the writer's lock on `<root>/meta/.lock`, or says another writer holds it.
fn lock_for_writing(root: &Path) -> Result<File, StoreError> {
    let path = root.join("meta/.lock");
    let file = File::options()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(io(&path))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(fs::TryLockError::WouldBlock) => Err(StoreError::Invalid(format!(
            "{} is open for writing elsewhere (a collection still running?)",
            root.display()
        ))),
        Err(fs::TryLockError::Error(e)) => Err(io(&path)(e)),
    }
}

/// `info.json`, refusing other format versions with what to do about them.
fn parse_info(path: &Path, text: &str) -> Result<Info, StoreError> {
    let value: serde_json::Value = serde_json::from_str(text).map_err(|e| format(path, e))?;
    let version = value["codebase_version"].as_str().unwrap_or("unknown");
    if !version.starts_with("v3.") {
        // miles wrote v2.1 until 2026-12-17, without the episode statistics LeRobot's
        // converter needs.
        let what_to_do = if value["robot_type"] == "miles" {
            "written by an older miles: record it again"
        } else {
            "LeRobot converts v2.1 with `python -m lerobot.datasets.v30.convert_dataset_v21_to_v30`"
        };
        return Err(format(
            path,
            format!("a LeRobot {version} dataset; miles reads v3.0 ({what_to_do})"),
        ));
    }
    serde_json::from_value(value).map_err(|e| format(path, e))
}

/// Removes the temporary files an interrupted [`write_atomic`] leaves.
fn remove_temporaries(root: &Path) -> Result<(), StoreError> {
    let mut dirs = vec![root.join("meta"), root.join("data")];
    while let Some(dir) = dirs.pop() {
        for f in fs::read_dir(&dir).map_err(io(&dir))? {
            let f = f.map_err(io(&dir))?.path();
            let name = f.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if f.is_dir() {
                dirs.push(f);
            } else if name.starts_with('.') && name.ends_with(".tmp") {
                fs::remove_file(&f).map_err(io(&f))?;
            }
        }
    }
    Ok(())
}

fn write_parquet(
    path: &Path,
    schema: arrow_schema::SchemaRef,
    batches: &[arrow_array::RecordBatch],
) -> Result<(), StoreError> {
    let bytes = frames::encode(schema, batches).map_err(|e| format(path, e))?;
    write_atomic(path, &bytes)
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

#[cfg(test)]
mod tests;
