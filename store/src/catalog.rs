//! The catalog tables: `meta/episodes/chunk-*/file-*.parquet` (one row per complete episode:
//! where its frames are, its tasks, its statistics, miles' provenance) and `meta/tasks.parquet`
//! (task → task index, a pandas frame indexed by task as LeRobot writes it).

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, Int64Array, ListArray, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema, SchemaRef};

use miles::dataset::EpisodeKind;

use crate::frames::{self, ints};
use crate::layout::FileId;
use crate::stats::{EpisodeStats, FeatureStats, QUANTILES};

/// One catalog row: a complete episode (LeRobot's episode fields, plus miles' provenance).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeEntry {
    pub episode_index: u64,
    pub tasks: Vec<String>,
    pub length: u64,
    pub kind: EpisodeKind,
    pub waypoint: Option<u32>,
    /// The data file holding its frames.
    pub data: FileId,
    /// Its frames' dataset-wide `index` range, `from .. to`.
    pub from: u64,
    pub to: u64,
    /// Per-feature statistics (absent in a dataset written without them).
    pub stats: Option<EpisodeStats>,
}

/// miles' own columns, which LeRobot passes over.
const KIND: &str = "miles/kind";
const WAYPOINT: &str = "miles/waypoint";

fn kind_name(k: EpisodeKind) -> String {
    serde_json::to_value(k)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

fn float_list() -> DataType {
    DataType::List(Arc::new(Field::new("item", DataType::Float64, true)))
}

/// The episodes table for `entries`, with a `stats/<feature>/<stat>` column for every feature
/// the first entry has statistics for.
pub fn episodes_batch(entries: &[EpisodeEntry]) -> Result<(SchemaRef, RecordBatch), String> {
    let int = |f: &dyn Fn(&EpisodeEntry) -> u64| -> ArrayRef {
        Arc::new(Int64Array::from_iter_values(
            entries.iter().map(|e| f(e) as i64),
        ))
    };
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for e in entries {
        for t in &e.tasks {
            tasks.values().append_value(t);
        }
        tasks.append(true);
    }
    let mut fields = vec![
        Field::new("episode_index", DataType::Int64, false),
        Field::new(
            "tasks",
            DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))),
            true,
        ),
        Field::new("length", DataType::Int64, false),
        Field::new("data/chunk_index", DataType::Int64, false),
        Field::new("data/file_index", DataType::Int64, false),
        Field::new("dataset_from_index", DataType::Int64, false),
        Field::new("dataset_to_index", DataType::Int64, false),
        Field::new("meta/episodes/chunk_index", DataType::Int64, false),
        Field::new("meta/episodes/file_index", DataType::Int64, false),
        Field::new(KIND, DataType::Utf8, true),
        Field::new(WAYPOINT, DataType::Int64, true),
    ];
    let mut columns: Vec<ArrayRef> = vec![
        int(&|e| e.episode_index),
        Arc::new(tasks.finish()),
        int(&|e| e.length),
        int(&|e| e.data.chunk),
        int(&|e| e.data.file),
        int(&|e| e.from),
        int(&|e| e.to),
        int(&|_| 0),
        int(&|_| 0),
        Arc::new(StringArray::from_iter_values(
            entries.iter().map(|e| kind_name(e.kind)),
        )),
        Arc::new(Int64Array::from(
            entries
                .iter()
                .map(|e| e.waypoint.map(i64::from))
                .collect::<Vec<_>>(),
        )),
    ];
    let features: Vec<String> = entries
        .first()
        .and_then(|e| e.stats.as_ref())
        .map(|s| s.keys().cloned().collect())
        .unwrap_or_default();
    let stat_names: Vec<&str> = ["min", "max", "mean", "std", "count"]
        .into_iter()
        .chain(QUANTILES.iter().map(|(_, n)| *n))
        .collect();
    for feature in &features {
        for (si, stat) in stat_names.iter().enumerate() {
            let lists = entries.iter().map(|e| {
                let s = e.stats.as_ref()?.get(feature)?;
                Some(s.named().swap_remove(si).1.into_iter().map(Some))
            });
            fields.push(Field::new(
                format!("stats/{feature}/{stat}"),
                float_list(),
                true,
            ));
            columns.push(Arc::new(
                ListArray::from_iter_primitive::<Float64Type, _, _>(lists),
            ));
        }
    }
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), columns).map_err(|x| x.to_string())?;
    Ok((schema, batch))
}

/// The catalog rows of one episodes file, read by column name.
pub fn entries_of(batch: &RecordBatch) -> Result<Vec<EpisodeEntry>, String> {
    let need = |name: &str| -> Result<Vec<i64>, String> {
        ints(batch, name)?.ok_or_else(|| format!("no `{name}` column"))
    };
    let index = need("episode_index")?;
    let length = need("length")?;
    let chunk = need("data/chunk_index")?;
    let file = need("data/file_index")?;
    let from = need("dataset_from_index")?;
    let to = need("dataset_to_index")?;
    let tasks = batch
        .column_by_name("tasks")
        .and_then(|c| c.as_list_opt::<i32>())
        .ok_or("no `tasks` list column")?;
    let kinds = batch.column_by_name(KIND);
    let waypoint = optional_ints(batch, WAYPOINT)?;
    let stats_columns: HashMap<&str, &ArrayRef> = batch
        .schema_ref()
        .fields()
        .iter()
        .zip(batch.columns())
        .filter(|(f, _)| f.name().starts_with("stats/"))
        .map(|(f, c)| (f.name().as_str(), c))
        .collect();
    let mut features: Vec<&str> = stats_columns
        .keys()
        .filter_map(|k| k.strip_prefix("stats/")?.rsplit_once('/').map(|(f, _)| f))
        .collect();
    features.sort_unstable();
    features.dedup();
    let mut out = Vec::with_capacity(batch.num_rows());
    for i in 0..batch.num_rows() {
        let list = tasks.value(i);
        let names: Vec<String> = (0..list.len())
            .map(|j| frames::string_at(list.as_ref(), j).ok_or("`tasks` is not a list of strings"))
            .collect::<Result<_, _>>()?;
        let kind = match kinds {
            Some(k) if !k.is_null(i) => {
                let name = frames::string_at(k.as_ref(), i)
                    .ok_or_else(|| format!("`{KIND}` is {}, not strings", k.data_type()))?;
                serde_json::from_value(serde_json::json!(name))
                    .map_err(|_| format!("unknown episode kind `{name}`"))?
            }
            // An episode recorded elsewhere: a demonstration.
            _ => EpisodeKind::Demo,
        };
        let stats = episode_stats_at(&stats_columns, &features, i);
        out.push(EpisodeEntry {
            episode_index: index[i] as u64,
            tasks: names,
            length: length[i] as u64,
            kind,
            waypoint: waypoint.as_ref().and_then(|w| w[i]).map(|w| w as u32),
            data: FileId {
                chunk: chunk[i] as u64,
                file: file[i] as u64,
            },
            from: from[i] as u64,
            to: to[i] as u64,
            stats,
        });
    }
    Ok(out)
}

/// A nullable integer column, also as pandas writes one after a round trip (float64, NaN for
/// missing: LeRobot's aggregation does this to `miles/waypoint`); `None` when absent.
fn optional_ints(batch: &RecordBatch, name: &str) -> Result<Option<Vec<Option<i64>>>, String> {
    let Some(col) = batch.column_by_name(name) else {
        return Ok(None);
    };
    let present = |i: usize| !col.is_null(i);
    let values: Vec<Option<i64>> = if let Some(a) = col.as_primitive_opt::<Int64Type>() {
        (0..a.len())
            .map(|i| present(i).then(|| a.value(i)))
            .collect()
    } else if let Some(a) = col.as_primitive_opt::<Int32Type>() {
        (0..a.len())
            .map(|i| present(i).then(|| i64::from(a.value(i))))
            .collect()
    } else if let Some(a) = col.as_primitive_opt::<Float64Type>() {
        (0..a.len())
            .map(|i| {
                Some(a.value(i))
                    .filter(|v| present(i) && v.is_finite())
                    .map(|v| v as i64)
            })
            .collect()
    } else {
        return Err(format!("`{name}` is {}, not an integer", col.data_type()));
    };
    Ok(Some(values))
}

fn episode_stats_at(
    columns: &HashMap<&str, &ArrayRef>,
    features: &[&str],
    row: usize,
) -> Option<EpisodeStats> {
    let mut out = EpisodeStats::new();
    for feature in features {
        let get = |stat: &str| -> Option<Vec<f64>> {
            let col = columns.get(format!("stats/{feature}/{stat}").as_str())?;
            if col.is_null(row) {
                return None;
            }
            let list = col.as_list_opt::<i32>()?;
            flat_floats(list.value(row).as_ref())
        };
        if let Some(s) = FeatureStats::from_named(get) {
            out.insert(feature.to_string(), s);
        }
    }
    (!out.is_empty()).then_some(out)
}

/// The numbers of a (possibly nested, as LeRobot writes image statistics) list, flattened.
fn flat_floats(values: &dyn Array) -> Option<Vec<f64>> {
    if let Some(f) = values.as_primitive_opt::<Float64Type>() {
        return Some(f.values().to_vec());
    }
    if let Some(f) = values.as_primitive_opt::<Int64Type>() {
        return Some(f.values().iter().map(|v| *v as f64).collect());
    }
    let inner = values.as_list_opt::<i32>()?;
    let mut out = Vec::new();
    for i in 0..inner.len() {
        out.extend(flat_floats(inner.value(i).as_ref())?);
    }
    Some(out)
}

/// `meta/tasks.parquet`: columns `task_index` and `task`, with pandas' metadata naming `task` the
/// index, so `pd.read_parquet` gives LeRobot its task-indexed frame.
pub fn tasks_batch(tasks: &[String]) -> Result<(SchemaRef, RecordBatch), String> {
    let pandas = serde_json::json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
                "numpy_type": "object", "metadata": null},
        ],
        "creator": {"library": "miles", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0",
    });
    let schema = Arc::new(Schema::new_with_metadata(
        vec![
            Field::new("task_index", DataType::Int64, false),
            Field::new("task", DataType::Utf8, false),
        ],
        HashMap::from([("pandas".to_string(), pandas.to_string())]),
    ));
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
            Arc::new(StringArray::from_iter_values(tasks)),
        ],
    )
    .map_err(|x| x.to_string())?;
    Ok((schema, batch))
}

/// The tasks in task-index order, from `meta/tasks.parquet` (the task column is `task`, or
/// pandas' unnamed index).
pub fn read_tasks(path: &Path) -> Result<Vec<String>, String> {
    let mut out: Vec<(i64, String)> = Vec::new();
    for b in frames::read_rows(path, 0, None)? {
        let index = ints(&b, "task_index")?.ok_or("no `task_index` column")?;
        let column = ["task", "__index_level_0__"]
            .iter()
            .find_map(|n| b.column_by_name(n))
            .ok_or("no `task` column")?;
        let name = |i: usize| frames::string_at(column.as_ref(), i);
        for (i, t) in index.iter().enumerate() {
            out.push((*t, name(i).ok_or("the `task` column is not strings")?));
        }
    }
    out.sort_by_key(|(i, _)| *i);
    Ok(out.into_iter().map(|(_, t)| t).collect())
}
