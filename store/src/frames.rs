//! The frame rows of `data/chunk-*/file-*.parquet`: one arrow record batch per episode, written
//! through parquet's `ArrowWriter`, read back by column name (so a LeRobot dataset recorded
//! elsewhere reads too).
//!
//! Columns: `index, episode_index, frame_index, task_index` (int64), `timestamp` (float32),
//! `observation.images.wrist` (struct of PNG `bytes` and `path`, Hugging Face's `Image`),
//! `observation.state` (7 × float32: EE position + quaternion xyzw), `observation.wrench` (6),
//! `action` (7: relative EE translation, rotation vector, gripper), `stage` (int32), `reached`
//! (bool). The vectors are fixed-size lists, as `datasets.Sequence(length=n)` reads them.

use std::collections::HashMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Int32Array,
    Int64Array, RecordBatch, StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReaderBuilder, RowSelection, RowSelector};
use parquet::file::properties::WriterProperties;

use miles::codec::{decode_png, encode_png};
use miles::dataset::{Episode, Frame};

/// The wrist camera's feature name; the image miles writes and prefers when reading.
pub const IMAGE: &str = "observation.images.wrist";

/// The vector features miles writes, with their lengths.
const VECTORS: [(&str, i32); 3] = [
    ("observation.state", 7),
    ("observation.wrench", 6),
    ("action", 7),
];

/// The unit quaternion a frame without `observation.state` gets.
const NO_POSE: [f32; 7] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

fn item() -> Arc<Field> {
    Arc::new(Field::new("item", DataType::Float32, true))
}

/// The data files' arrow schema, with the Hugging Face `datasets` feature description in its
/// metadata so `datasets` decodes the image column without being told.
pub fn schema() -> SchemaRef {
    let mut fields = vec![
        Field::new("index", DataType::Int64, false),
        Field::new("episode_index", DataType::Int64, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new("timestamp", DataType::Float32, false),
        Field::new("task_index", DataType::Int64, false),
        Field::new(IMAGE, DataType::Struct(image_fields()), false),
    ];
    for (name, n) in VECTORS {
        fields.push(Field::new(name, DataType::FixedSizeList(item(), n), false));
    }
    fields.push(Field::new("stage", DataType::Int32, false));
    fields.push(Field::new("reached", DataType::Boolean, false));
    let value = |dtype: &str| serde_json::json!({"dtype": dtype, "_type": "Value"});
    let mut hf = serde_json::Map::new();
    for (k, t) in [
        ("index", "int64"),
        ("episode_index", "int64"),
        ("frame_index", "int64"),
        ("timestamp", "float32"),
        ("task_index", "int64"),
    ] {
        hf.insert(k.into(), value(t));
    }
    hf.insert(IMAGE.into(), serde_json::json!({"_type": "Image"}));
    for (name, n) in VECTORS {
        hf.insert(
            name.into(),
            serde_json::json!({"feature": value("float32"), "length": n, "_type": "Sequence"}),
        );
    }
    hf.insert("stage".into(), value("int32"));
    hf.insert("reached".into(), value("bool"));
    let metadata = HashMap::from([(
        "huggingface".to_string(),
        serde_json::json!({"info": {"features": hf}}).to_string(),
    )]);
    Arc::new(Schema::new_with_metadata(fields, metadata))
}

/// One episode's rows; `first_global` is the dataset-wide `index` of its first frame.
pub fn episode_batch(
    e: &Episode,
    episode_index: u64,
    task_index: i64,
    first_global: u64,
) -> Result<RecordBatch, String> {
    let n = e.frames.len();
    let ints = |f: &dyn Fn(usize) -> i64| -> ArrayRef {
        Arc::new(Int64Array::from_iter_values((0..n).map(f)))
    };
    let pngs: Vec<Vec<u8>> = e
        .frames
        .iter()
        .map(|f| encode_png(&f.rgb, e.width, e.height))
        .collect();
    let image = StructArray::try_new(
        image_fields(),
        vec![
            Arc::new(BinaryArray::from_iter_values(pngs.iter())),
            Arc::new(StringArray::new_null(n)),
        ],
        None,
    )
    .map_err(|x| x.to_string())?;
    let vector = |get: &dyn Fn(&Frame) -> &[f32], len: i32| -> Result<ArrayRef, String> {
        let values =
            Float32Array::from_iter_values(e.frames.iter().flat_map(|f| get(f).iter().copied()));
        Ok(Arc::new(
            FixedSizeListArray::try_new(item(), len, Arc::new(values), None)
                .map_err(|x| x.to_string())?,
        ))
    };
    let fps = e.fps.max(1e-6);
    let columns: Vec<ArrayRef> = vec![
        ints(&|i| (first_global + i as u64) as i64),
        ints(&|_| episode_index as i64),
        ints(&|i| i as i64),
        Arc::new(Float32Array::from_iter_values(
            (0..n).map(|i| i as f32 / fps),
        )),
        ints(&|_| task_index),
        Arc::new(image),
        vector(&|f| &f.ee_pose, 7)?,
        vector(&|f| &f.wrench, 6)?,
        vector(&|f| &f.action, 7)?,
        Arc::new(Int32Array::from_iter_values(
            e.frames.iter().map(|f| f.stage as i32),
        )),
        Arc::new(BooleanArray::from(
            e.frames.iter().map(|f| f.reached).collect::<Vec<_>>(),
        )),
    ];
    RecordBatch::try_new(schema(), columns).map_err(|x| x.to_string())
}

/// A parquet file of `batches` (snappy), as bytes for an atomic write.
pub fn encode(schema: SchemaRef, batches: &[RecordBatch]) -> Result<Vec<u8>, String> {
    let props = WriterProperties::builder()
        .set_compression(parquet::basic::Compression::SNAPPY)
        .build();
    let mut out = Vec::new();
    let mut w = ArrowWriter::try_new(&mut out, schema, Some(props)).map_err(|x| x.to_string())?;
    for b in batches {
        w.write(b).map_err(|x| x.to_string())?;
    }
    w.close().map_err(|x| x.to_string())?;
    Ok(out)
}

/// Rows `skip .. skip + take` of a parquet file (every row when `take` is `None`).
pub fn read_rows(
    path: &Path,
    skip: usize,
    take: Option<usize>,
) -> Result<Vec<RecordBatch>, String> {
    let file = File::open(path).map_err(|x| x.to_string())?;
    let mut builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|x| x.to_string())?;
    if let Some(take) = take {
        builder = builder.with_row_selection(RowSelection::from(vec![
            RowSelector::skip(skip),
            RowSelector::select(take),
        ]));
    }
    builder
        .build()
        .map_err(|x| x.to_string())?
        .map(|b| b.map_err(|x| x.to_string()))
        .collect()
}

/// The number of rows a parquet file holds, from its footer.
pub fn row_count(path: &Path) -> Result<u64, String> {
    let file = File::open(path).map_err(|x| x.to_string())?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|x| x.to_string())?;
    Ok(builder.metadata().file_metadata().num_rows().max(0) as u64)
}

/// The frames of `batch`, read by column name: the image (`image_key`) and `action` are
/// required; a dataset without miles' other columns gets the identity pose, a zero wrench,
/// stage 0 and `reached = false`. Returns the frames and the images' `(width, height)`.
pub fn frames_of(batch: &RecordBatch, image_key: &str) -> Result<(Vec<Frame>, (u32, u32)), String> {
    let n = batch.num_rows();
    let images = batch
        .column_by_name(image_key)
        .ok_or_else(|| format!("no `{image_key}` column"))?;
    let bytes = images
        .as_struct_opt()
        .and_then(|s| s.column_by_name("bytes"))
        .ok_or_else(|| format!("`{image_key}` is not an image struct with `bytes`"))?;
    let action = vectors::<7>(batch, "action")?.ok_or("no `action` column")?;
    let state = vectors::<7>(batch, "observation.state")?;
    let wrench = vectors::<6>(batch, "observation.wrench")?;
    let stage = ints(batch, "stage")?;
    let reached = batch
        .column_by_name("reached")
        .map(|c| c.as_boolean_opt().ok_or("`reached` is not bool"))
        .transpose()?;
    let mut size = (0, 0);
    let mut frames = Vec::with_capacity(n);
    for i in 0..n {
        let png = binary_at(bytes, i).ok_or_else(|| {
            format!(
                "row {i}: `{image_key}` has no embedded bytes (image files and videos are not read)"
            )
        })?;
        let (rgb, w, h) = decode_png(png).map_err(|x| format!("row {i}: {x}"))?;
        size = (w, h);
        frames.push(Frame {
            rgb,
            ee_pose: state.as_ref().map_or(NO_POSE, |s| s[i]),
            wrench: wrench.as_ref().map_or([0.0; 6], |s| s[i]),
            action: action[i],
            stage: stage.as_ref().map_or(0, |s| s[i] as u32),
            reached: reached.is_some_and(|r| r.value(i)),
        });
    }
    Ok((frames, size))
}

fn binary_at(col: &ArrayRef, i: usize) -> Option<&[u8]> {
    if col.is_null(i) {
        return None;
    }
    if let Some(b) = col.as_binary_opt::<i32>() {
        return Some(b.value(i));
    }
    if let Some(b) = col.as_binary_view_opt() {
        return Some(b.value(i));
    }
    col.as_binary_opt::<i64>().map(|b| b.value(i))
}

/// Row `i` of a string column of any arrow string type (pandas 3 writes `large_string`, newer
/// pyarrow may write string views); `None` for a null or a column that holds no strings.
pub fn string_at(col: &dyn Array, i: usize) -> Option<String> {
    if col.is_null(i) {
        return None;
    }
    if let Some(s) = col.as_string_opt::<i32>() {
        return Some(s.value(i).to_string());
    }
    if let Some(s) = col.as_string_opt::<i64>() {
        return Some(s.value(i).to_string());
    }
    col.as_string_view_opt().map(|s| s.value(i).to_string())
}

/// A vector column as `[f32; N]` rows, from fixed-size or variable lists of float32 / float64;
/// `None` when the column is absent.
fn vectors<const N: usize>(
    batch: &RecordBatch,
    name: &str,
) -> Result<Option<Vec<[f32; N]>>, String> {
    let Some(col) = batch.column_by_name(name) else {
        return Ok(None);
    };
    let row = |values: ArrayRef| -> Result<[f32; N], String> {
        let v: Vec<f32> = if let Some(a) = values.as_primitive_opt::<Float32Type>() {
            a.values().to_vec()
        } else if let Some(a) = values.as_primitive_opt::<Float64Type>() {
            a.values().iter().map(|x| *x as f32).collect()
        } else {
            return Err(format!("`{name}` holds {}, not floats", values.data_type()));
        };
        v.try_into().map_err(|v: Vec<f32>| {
            format!("`{name}` has {} values per frame, miles needs {N}", v.len())
        })
    };
    if let Some(i) = (0..col.len()).find(|i| col.is_null(*i)) {
        return Err(format!("`{name}` is null in row {i}"));
    }
    let rows = if let Some(l) = col.as_fixed_size_list_opt() {
        (0..l.len()).map(|i| row(l.value(i))).collect()
    } else if let Some(l) = col.as_list_opt::<i32>() {
        (0..l.len()).map(|i| row(l.value(i))).collect()
    } else if let Some(l) = col.as_list_opt::<i64>() {
        (0..l.len()).map(|i| row(l.value(i))).collect()
    } else {
        Err(format!(
            "`{name}` is {}, not a list of floats",
            col.data_type()
        ))
    };
    rows.map(Some)
}

/// An integer column (int32 or int64) as i64; `None` when absent.
pub fn ints(batch: &RecordBatch, name: &str) -> Result<Option<Vec<i64>>, String> {
    let Some(col) = batch.column_by_name(name) else {
        return Ok(None);
    };
    if let Some(a) = col.as_primitive_opt::<Int64Type>() {
        return Ok(Some(a.values().to_vec()));
    }
    if let Some(a) = col.as_primitive_opt::<Int32Type>() {
        return Ok(Some(a.values().iter().map(|x| i64::from(*x)).collect()));
    }
    Err(format!("`{name}` is {}, not an integer", col.data_type()))
}

/// Checks that every row of `batches` belongs to episode `index` (when the column exists).
pub fn check_episode(batches: &[RecordBatch], index: u64) -> Result<(), String> {
    for b in batches {
        if let Some(rows) = ints(b, "episode_index")?
            && let Some(other) = rows.iter().find(|r| **r != index as i64)
        {
            return Err(format!(
                "rows of episode {other} where the catalog puts episode {index}"
            ));
        }
    }
    Ok(())
}
