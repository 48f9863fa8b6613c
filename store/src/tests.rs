use std::fs;
use std::path::PathBuf;

use miles::dataset::EpisodeKind;
use miles::testing::test_episode;

use super::*;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("miles-store-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&d);
    d
}

/// A catalog row of episode `index`: `length` frames from row `from` of the first data file.
fn entry(
    index: u64,
    from: u64,
    length: u64,
    task: &str,
    kind: EpisodeKind,
    waypoint: Option<u32>,
) -> EpisodeEntry {
    EpisodeEntry {
        episode_index: index,
        tasks: vec![task.into()],
        length,
        kind,
        waypoint,
        data: FileId::FIRST,
        from,
        to: from + length,
        stats: None,
    }
}

fn info(root: &Path) -> Info {
    serde_json::from_str(&fs::read_to_string(root.join(layout::INFO)).unwrap()).unwrap()
}

#[test]
fn episodes_round_trip_through_one_data_file() {
    let root = tmp("roundtrip");
    let mut store = DatasetStore::open(&root).unwrap();
    let a = test_episode(0, 5, 8);
    let mut b = test_episode(0, 3, 8);
    b.task = "other".into();
    b.kind = EpisodeKind::Demo;
    b.waypoint = None;
    assert_eq!(store.append(&a).unwrap(), 0);
    assert_eq!(store.append(&b).unwrap(), 1);
    drop(store);
    let store = DatasetStore::open(&root).unwrap();
    assert_eq!(store.total_frames(), 8);
    assert_eq!(store.image_size(), Some((8, 8)));
    let back = store.read_all().unwrap();
    assert_eq!(back[0].frames, a.frames);
    assert_eq!(back[1].frames, b.frames);
    assert_eq!(back[1].task, "other");
    assert_eq!(back[1].kind, EpisodeKind::Demo);
    assert_eq!(back[0].waypoint, Some(3));
    assert_eq!(back[1].waypoint, None);
    assert_eq!(store.read(1).unwrap().frames, b.frames);
    // Both episodes in one data file, at consecutive rows.
    let e = store.episodes();
    assert_eq!((e[0].data, e[1].data), (FileId::FIRST, FileId::FIRST));
    assert_eq!((e[0].from, e[0].to, e[1].from, e[1].to), (0, 5, 5, 8));
    assert_eq!(
        frames::row_count(&FileId::FIRST.data_path(&root)).unwrap(),
        8
    );
    let i = info(&root);
    assert_eq!(
        (i.total_episodes, i.total_frames, i.total_tasks, i.fps),
        (2, 8, 2, 10)
    );
    assert_eq!(i.codebase_version, "v3.0");
    assert_eq!(i.splits["train"], "0:2");
    assert_eq!(
        catalog::read_tasks(&root.join(layout::TASKS)).unwrap(),
        vec!["t".to_string(), "other".to_string()]
    );
    fs::remove_dir_all(root).unwrap();
}

#[test]
fn the_dataset_statistics_pool_the_episodes() {
    let root = tmp("stats");
    let mut store = DatasetStore::open(&root).unwrap();
    store.append(&test_episode(0, 4, 8)).unwrap();
    store.append(&test_episode(0, 6, 8)).unwrap();
    let stats: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(root.join(layout::STATS)).unwrap()).unwrap();
    // test_episode's wrench x is the frame index: 0..4 and 0..6.
    let fx: Vec<f64> = (0..4).chain(0..6).map(f64::from).collect();
    let mean = fx.iter().sum::<f64>() / 10.0;
    let got = stats["observation.wrench"]["mean"][0].as_f64().unwrap();
    assert!((got - mean).abs() < 1e-9, "{got} vs {mean}");
    assert_eq!(
        stats["observation.wrench"]["count"],
        serde_json::json!([10])
    );
    assert_eq!(stats["observation.wrench"]["max"][0].as_f64(), Some(5.0));
    assert_eq!(stats["index"]["max"][0].as_f64(), Some(9.0));
    let image = &stats[frames::IMAGE]["mean"];
    assert_eq!(image.as_array().unwrap().len(), 3, "{image}");
    // Statistics survive a reopen (they are read back from the catalog).
    let again = DatasetStore::open_read_only(&root).unwrap();
    assert_eq!(again.episodes()[1].stats, store.episodes()[1].stats);
    fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_full_data_file_is_followed_by_a_new_one() {
    let root = tmp("rollover");
    let mut store = DatasetStore::open(&root).unwrap();
    store.append(&test_episode(0, 2, 8)).unwrap();
    // Pad the open file past the size limit, as many episodes would.
    let path = FileId::FIRST.data_path(&root);
    // The open file past the size limit (as many episodes would make it): its rows with a
    // large key-value entry in the footer.
    let rows = frames::read_rows(&path, 0, None).unwrap();
    let pad = layout::DATA_FILES_SIZE_IN_MB as usize * 1024 * 1024;
    let big = arrow_schema::Schema::new_with_metadata(
        frames::schema().fields().clone(),
        std::collections::HashMap::from([("pad".to_string(), "x".repeat(pad))]),
    );
    let rows: Vec<_> = rows
        .into_iter()
        .map(|b| b.with_schema(std::sync::Arc::new(big.clone())).unwrap())
        .collect();
    fs::write(
        &path,
        frames::encode(std::sync::Arc::new(big.clone()), &rows).unwrap(),
    )
    .unwrap();
    store.append(&test_episode(0, 3, 8)).unwrap();
    let next = FileId { chunk: 0, file: 1 };
    assert_eq!(store.episodes()[1].data, next);
    assert_eq!(frames::row_count(&next.data_path(&root)).unwrap(), 3);
    drop(store);
    let back = DatasetStore::open(&root).unwrap().read_all().unwrap();
    assert_eq!(
        back.iter().map(|e| e.frames.len()).collect::<Vec<_>>(),
        [2, 3]
    );
    fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_crash_never_leaves_half_an_episode() {
    let root = tmp("crash");
    let mut store = DatasetStore::open(&root).unwrap();
    let a = test_episode(0, 4, 8);
    store.append(&a).unwrap();
    drop(store);
    // A crash after the data file's rename but before the catalog's: the file holds a second
    // episode's rows that no catalog row names. And a file of a third no catalog row names,
    // and a torn temporary.
    let path = FileId::FIRST.data_path(&root);
    let batches = vec![
        frames::episode_batch(&a, 0, 0, 0).unwrap(),
        frames::episode_batch(&test_episode(0, 2, 8), 1, 0, 4).unwrap(),
    ];
    fs::write(&path, frames::encode(frames::schema(), &batches).unwrap()).unwrap();
    let orphan = FileId { chunk: 0, file: 1 }.data_path(&root);
    fs::write(&orphan, b"half").unwrap();
    let torn = root.join("meta/episodes/chunk-000/.file-000.parquet.tmp");
    fs::write(&torn, b"x").unwrap();
    let ro = DatasetStore::open_read_only(&root).unwrap();
    assert_eq!(
        ro.read_all().unwrap().len(),
        1,
        "a reader looks past the catalog"
    );
    let mut store = DatasetStore::open(&root).unwrap();
    assert_eq!(store.episodes().len(), 1);
    assert_eq!(
        frames::row_count(&path).unwrap(),
        4,
        "uncommitted rows stay"
    );
    assert!(!orphan.exists() && !torn.exists());
    assert_eq!(store.append(&test_episode(0, 2, 8)).unwrap(), 1);
    drop(store);
    let store = DatasetStore::open(&root).unwrap();
    assert_eq!(store.read(1).unwrap().frames.len(), 2);
    assert_eq!(store.read(0).unwrap().frames, a.frames);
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
    e = test_episode(0, 2, 8);
    e.fps = 12.5;
    let err = store.append(&e).unwrap_err();
    assert!(err.to_string().contains("whole number"), "{err}");
    e.fps = 20.0;
    let err = store.append(&e).unwrap_err();
    assert!(err.to_string().contains("at 10"), "{err}");
    drop(store);
    assert_eq!(DatasetStore::open(&root).unwrap().episodes().len(), 1);
    fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_read_only_open_changes_nothing_and_refuses_appends() {
    let dir = tmp("read-only");
    let mut store = DatasetStore::open(&dir).unwrap();
    store.append(&test_episode(0, 2, 8)).unwrap();
    let info_before = fs::read(dir.join(layout::INFO)).unwrap();
    let torn = dir.join("data/chunk-000/.file-000.parquet.tmp");
    fs::write(&torn, b"x").unwrap();
    let mut ro = DatasetStore::open_read_only(&dir).unwrap();
    assert_eq!(ro.episodes().len(), 1);
    assert_eq!(ro.read_all().unwrap().len(), 1);
    assert!(ro.append(&test_episode(0, 2, 8)).is_err());
    assert!(torn.exists(), "a read-only open removed a file");
    assert_eq!(fs::read(dir.join(layout::INFO)).unwrap(), info_before);
    assert!(DatasetStore::open_read_only(dir.join("nowhere")).is_err());
    assert!(!dir.join("nowhere").exists());
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn an_older_format_is_refused_with_what_to_do() {
    let dir = tmp("v21");
    fs::create_dir_all(dir.join("meta")).unwrap();
    fs::write(
        dir.join(layout::INFO),
        r#"{"codebase_version": "v2.1", "fps": 10.0}"#,
    )
    .unwrap();
    let err = DatasetStore::open_read_only(&dir).unwrap_err().to_string();
    assert!(err.contains("v2.1") && err.contains("convert"), "{err}");
    fs::write(
        dir.join(layout::INFO),
        r#"{"codebase_version": "v2.1", "robot_type": "miles", "fps": 10.0}"#,
    )
    .unwrap();
    let err = DatasetStore::open(&dir).unwrap_err().to_string();
    assert!(err.contains("older miles"), "{err}");
    let _ = fs::remove_dir_all(&dir);
}

/// A dataset as another LeRobot writer makes it: a different camera name, no miles columns,
/// the vectors as variable-length float64 lists, episodes without miles' provenance.
#[test]
fn a_dataset_recorded_elsewhere_reads_by_column_name() {
    use arrow_array::builder::{Float64Builder, ListBuilder};
    use arrow_array::{
        Array, ArrayRef, BinaryArray, Int64Array, RecordBatch, StringArray, StructArray,
    };
    use arrow_schema::{DataType, Field, Fields, Schema};
    use std::sync::Arc;

    let dir = tmp("foreign");
    let e = test_episode(0, 3, 8);
    let n = e.frames.len();
    let image_fields = Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]);
    let pngs: Vec<Vec<u8>> = e
        .frames
        .iter()
        .map(|f| miles::codec::encode_png(&f.rgb, 8, 8))
        .collect();
    let image = StructArray::try_new(
        image_fields.clone(),
        vec![
            Arc::new(BinaryArray::from_iter_values(pngs.iter())),
            Arc::new(StringArray::new_null(n)),
        ],
        None,
    )
    .unwrap();
    let mut action = ListBuilder::new(Float64Builder::new());
    for f in &e.frames {
        for v in f.action {
            action.values().append_value(f64::from(v));
        }
        action.append(true);
    }
    let action = action.finish();
    let schema = Arc::new(Schema::new(vec![
        Field::new(
            "observation.images.front",
            DataType::Struct(image_fields),
            false,
        ),
        Field::new("action", action.data_type().clone(), true),
        Field::new("episode_index", DataType::Int64, false),
        Field::new("index", DataType::Int64, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(image),
        Arc::new(action),
        Arc::new(Int64Array::from(vec![0i64; n])),
        Arc::new(Int64Array::from_iter_values(0..n as i64)),
    ];
    let batch = RecordBatch::try_new(schema.clone(), cols).unwrap();
    let data = FileId::FIRST.data_path(&dir);
    fs::create_dir_all(data.parent().unwrap()).unwrap();
    fs::write(&data, frames::encode(schema, &[batch]).unwrap()).unwrap();
    let entry = entry(0, 0, n as u64, "pick", EpisodeKind::Demo, None);
    let (schema, batch) = catalog::episodes_batch(&[entry]).unwrap();
    // Without miles' own columns, as LeRobot writes it.
    let keep: Vec<usize> = (0..schema.fields().len())
        .filter(|i| !schema.field(*i).name().starts_with("miles/"))
        .collect();
    let batch = batch.project(&keep).unwrap();
    let episodes = FileId::FIRST.episodes_path(&dir);
    fs::create_dir_all(episodes.parent().unwrap()).unwrap();
    fs::write(&episodes, frames::encode(batch.schema(), &[batch]).unwrap()).unwrap();
    fs::write(
        dir.join(layout::INFO),
        serde_json::json!({
            "codebase_version": "v3.0", "robot_type": "so100", "total_episodes": 1,
            "total_frames": n, "total_tasks": 1, "chunks_size": 1000, "fps": 30,
            "data_path": layout::DATA_PATH, "video_path": null,
            "features": {
                "observation.images.front": {"dtype": "image", "shape": [8, 8, 3]},
                "action": {"dtype": "float32", "shape": [7]},
            },
        })
        .to_string(),
    )
    .unwrap();
    let store = DatasetStore::open_read_only(&dir).unwrap();
    let back = store.read_all().unwrap();
    assert_eq!(back.len(), 1);
    assert_eq!(back[0].kind, EpisodeKind::Demo);
    assert_eq!((back[0].width, back[0].height, back[0].fps), (8, 8, 30.0));
    for (got, want) in back[0].frames.iter().zip(&e.frames) {
        assert_eq!(got.rgb, want.rgb);
        assert_eq!(got.action, want.action);
        assert_eq!(got.wrench, [0.0; 6]);
        assert_eq!(got.ee_pose[6], 1.0);
    }
    let err = DatasetStore::open(&dir).unwrap_err().to_string();
    assert!(err.contains("read-only"), "{err}");
    let _ = fs::remove_dir_all(&dir);
}

/// LeRobot's aggregation rewrites the episodes table through pandas: a nullable integer comes
/// back as float64 with NaN for the missing ones.
#[test]
fn a_waypoint_pandas_turned_into_floats_reads_back() {
    use arrow_array::{ArrayRef, Float64Array, RecordBatch};
    use arrow_schema::{DataType, Field, Schema};
    use std::sync::Arc;

    let kind = EpisodeKind::Augmentation;
    let (schema, batch) = catalog::episodes_batch(&[
        entry(0, 0, 2, "t", kind, Some(3)),
        entry(1, 2, 2, "t", kind, None),
    ])
    .unwrap();
    let at = schema.index_of("miles/waypoint").unwrap();
    let mut fields: Vec<Field> = schema.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields[at] = Field::new("miles/waypoint", DataType::Float64, true);
    let mut columns: Vec<ArrayRef> = batch.columns().to_vec();
    columns[at] = Arc::new(Float64Array::from(vec![3.0, f64::NAN]));
    let floats = RecordBatch::try_new(Arc::new(Schema::new(fields)), columns).unwrap();
    let back = catalog::entries_of(&floats).unwrap();
    assert_eq!(back[0].waypoint, Some(3));
    assert_eq!(back[1].waypoint, None);
    assert_eq!(back[0].kind, EpisodeKind::Augmentation);
}

#[test]
fn one_writer_at_a_time() {
    let root = tmp("lock");
    let mut store = DatasetStore::open(&root).unwrap();
    store.append(&test_episode(0, 2, 8)).unwrap();
    let err = DatasetStore::open(&root).unwrap_err().to_string();
    assert!(err.contains("open for writing elsewhere"), "{err}");
    // Readers are not kept out.
    assert_eq!(
        DatasetStore::open_read_only(&root)
            .unwrap()
            .episodes()
            .len(),
        1
    );
    drop(store);
    assert_eq!(DatasetStore::open(&root).unwrap().episodes().len(), 1);
    fs::remove_dir_all(root).unwrap();
}

/// An append whose data file was written but whose catalog was not (the disk filled up, say)
/// leaves rows at the file's end; the next append in the same process must not keep them.
#[test]
fn a_failed_append_leaves_nothing_for_the_next() {
    let root = tmp("failed-append");
    let mut store = DatasetStore::open(&root).unwrap();
    let a = test_episode(0, 3, 8);
    store.append(&a).unwrap();
    let path = FileId::FIRST.data_path(&root);
    let ghost = frames::episode_batch(&test_episode(0, 5, 8), 1, 0, 3).unwrap();
    let with_ghost = vec![frames::episode_batch(&a, 0, 0, 0).unwrap(), ghost];
    fs::write(
        &path,
        frames::encode(frames::schema(), &with_ghost).unwrap(),
    )
    .unwrap();
    let mut b = test_episode(0, 2, 8);
    b.frames[0].wrench[0] = 42.0;
    assert_eq!(store.append(&b).unwrap(), 1);
    assert_eq!(frames::row_count(&path).unwrap(), 5);
    assert_eq!(store.read(1).unwrap().frames, b.frames);
    drop(store);
    let back = DatasetStore::open(&root).unwrap().read_all().unwrap();
    assert_eq!(back[1].frames, b.frames);
    fs::remove_dir_all(root).unwrap();
}

#[test]
fn another_datasets_episodes_append_after_this_ones() {
    let dir = tmp("merge");
    let mut a = DatasetStore::open(dir.join("a")).unwrap();
    a.append(&test_episode(0, 3, 8)).unwrap();
    let mut b = DatasetStore::open(dir.join("b")).unwrap();
    b.append(&test_episode(0, 2, 8)).unwrap();
    b.append(&test_episode(0, 4, 8)).unwrap();
    let b = DatasetStore::open_read_only(dir.join("b")).unwrap();
    assert_eq!(a.append_from(&b).unwrap(), 2);
    let a = DatasetStore::open_read_only(dir.join("a")).unwrap();
    assert_eq!(a.episodes().len(), 3);
    assert_eq!(a.total_frames(), 9);
    assert_eq!(a.read(2).unwrap().frames.len(), 4);
    let _ = std::fs::remove_dir_all(&dir);
}
