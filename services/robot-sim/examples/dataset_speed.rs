//! Benchmark of the dataset store (`miles-store`): `episodes` appends of real simulator
//! demonstrations (plug_in_socket, seeds 4–7, 128² wrist images as collection records them) to a
//! fresh dataset, then one `read_all`. Prints the size on disk, the append time (p50, p90, max,
//! the mean of the last ten — an append rewrites the open data file), the write rate and the
//! read time. Uses only `DatasetStore::{open, append, read_all}`, so it runs unchanged against
//! an older store for a before/after comparison.
//!
//! `cargo run -p miles-robot-sim --example dataset_speed -- [episodes] [dir]`
//! (default 120 episodes in a temporary directory)
use std::time::Instant;

use miles::dataset::{EpisodeKind, episode_from_observations};
use miles_robot_sim::demo::run_demonstration;
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::tasks::TaskKind;
use miles_robot_sim::world::RobotConfig;
use miles_store::DatasetStore;

fn main() {
    let mut args = std::env::args().skip(1);
    let episodes: usize = args.next().map_or(120, |a| a.parse().expect("episodes"));
    let dir = args.next().map_or_else(
        || std::env::temp_dir().join(format!("miles-dataset-speed-{}", std::process::id())),
        std::path::PathBuf::from,
    );
    let _ = std::fs::remove_dir_all(&dir);
    let demos: Vec<_> = (4..8)
        .map(|seed| {
            let mut ep = Episode::reset(
                TaskKind::PlugInSocket,
                seed,
                Variation::default(),
                RobotConfig::default(),
            );
            let frames = run_demonstration(&mut ep, 10.0, 128).expect("demonstration");
            let stages: Vec<u32> = frames.iter().map(|f| f.stage).collect();
            let obs: Vec<_> = frames.into_iter().map(|f| f.observation).collect();
            episode_from_observations(
                &obs,
                EpisodeKind::Augmentation,
                "plug_in_socket",
                Some(1),
                10.0,
                &stages,
            )
            .expect("episode")
        })
        .collect();
    let mut store = DatasetStore::open(&dir).expect("open");
    let mut times = Vec::with_capacity(episodes);
    let mut raw = 0usize;
    let started = Instant::now();
    for i in 0..episodes {
        let e = &demos[i % demos.len()];
        raw += e.frames.iter().map(|f| f.rgb.len()).sum::<usize>();
        let t = Instant::now();
        store.append(e).expect("append");
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let total = started.elapsed().as_secs_f64();
    let last10 =
        times[times.len().saturating_sub(10)..].iter().sum::<f64>() / times.len().min(10) as f64;
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    let pct = |p: f64| sorted[((sorted.len() - 1) as f64 * p).round() as usize];
    let on_disk: u64 = walk(&dir);
    let t = Instant::now();
    let back = DatasetStore::open_read_only(&dir)
        .expect("reopen")
        .read_all()
        .expect("read");
    let read_s = t.elapsed().as_secs_f64();
    let frames: usize = back.iter().map(|e| e.frames.len()).sum();
    println!(
        "{episodes} episodes, {frames} frames of 128² RGB ({:.1} MB raw) → {:.1} MB on disk",
        raw as f64 / 1e6,
        on_disk as f64 / 1e6
    );
    println!(
        "append: p50 {:.1} ms, p90 {:.1} ms, max {:.1} ms, last ten {:.1} ms; {:.1} s in all, {:.1} frames/s",
        pct(0.5),
        pct(0.9),
        sorted[sorted.len() - 1],
        last10,
        total,
        frames as f64 / total
    );
    println!(
        "read_all: {:.2} s, {:.0} frames/s",
        read_s,
        frames as f64 / read_s
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn walk(dir: &std::path::Path) -> u64 {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| {
            let p = e.path();
            if p.is_dir() {
                walk(&p)
            } else {
                e.metadata().map_or(0, |m| m.len())
            }
        })
        .sum()
}
