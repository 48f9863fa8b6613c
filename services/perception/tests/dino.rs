//! The real DINO model through ONNX Runtime on images rendered by the simulator. Needs
//! `bash scripts/fetch-models.sh` (the README's test command runs it first).

use miles::robot::ImageEncoding;
use miles::vision::patch_similarity;
use miles_perception::features::FeatureModel;
use miles_perception::runtime;
use miles_perception::server::default_models_dir;
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::tasks::TaskKind;
use miles_robot_sim::world::RobotConfig;

fn model_named(name: &str) -> FeatureModel {
    let lib = runtime::find_library(&default_models_dir()).unwrap_or_else(|e| panic!("{e}"));
    let env = runtime::environment(&lib).unwrap_or_else(|e| panic!("{e}"));
    let manifest = default_models_dir().join(name).join("manifest.json");
    FeatureModel::load(&env, &manifest, 2).unwrap_or_else(|e| panic!("{e}"))
}

fn wrist(ep: &Episode) -> (u32, Vec<u8>) {
    let o = ep.capture(224, ImageEncoding::Rgb8);
    (224, o.wrist_rgb.data)
}

fn sim(
    m: &mut FeatureModel,
    a: &(u32, Vec<u8>),
    b: &(u32, Vec<u8>),
) -> miles::vision::PatchSimilarity {
    let (fa, _) = m.extract(a.0, a.0, &a.1).unwrap();
    let (fb, _) = m.extract(b.0, b.0, &b.1).unwrap();
    patch_similarity(&fa, &fb, m.manifest.output.dim, 0.94).unwrap()
}

fn reset(task: TaskKind, seed: u64, v: Variation) -> Episode {
    Episode::reset(task, seed, v, RobotConfig::default())
}

fn model() -> FeatureModel {
    model_named(miles_perception::server::DEFAULT_FEATURE_MODEL)
}

#[test]
fn the_same_image_scores_one() {
    let mut m = model();
    assert_eq!(m.manifest.patches(), 64);
    let ep = reset(TaskKind::UsbInsertion, 3, Variation::default());
    let a = wrist(&ep);
    let s = sim(&mut m, &a, &a);
    assert!((s.mean - 1.0).abs() < 1e-5, "{s:?}");
    assert!(!s.disturbed());
}

#[test]
fn int8_features_match_fp32() {
    let ep = reset(TaskKind::OpenLid, 2, Variation::default());
    let img = wrist(&ep);
    let (a, _) = model_named("dino").extract(img.0, img.0, &img.1).unwrap();
    let (b, _) = model_named("dino-int8")
        .extract(img.0, img.0, &img.1)
        .unwrap();
    let s = patch_similarity(&a, &b, 384, 0.94).unwrap();
    assert!(s.mean > 0.99 && s.min > 0.95, "{s:?}");
}

#[test]
fn lighting_changes_stay_above_threshold_and_disturbances_fall_below() {
    for name in ["dino", "dino-int8", "dino-int8-168", "dino-int8-112-b8"] {
        check_separation(name);
    }
}

fn check_separation(name: &str) {
    let mut m = model_named(name);
    for (task, seed) in [
        (TaskKind::UsbInsertion, 3u64),
        (TaskKind::PickAndPlace, 5),
        (TaskKind::OpenLid, 7),
    ] {
        let base = reset(task, seed, Variation::default());
        let a = wrist(&base);
        let lit = reset(
            task,
            seed,
            Variation {
                lighting: 1.0,
                camera_noise: 2.0,
                ..Default::default()
            },
        );
        let s_light = sim(&mut m, &a, &wrist(&lit));

        // Knock the bottle over (the harness may touch ground truth; the learner never does).
        let mut knocked = reset(task, seed, Variation::default());
        let bottle = knocked.world.object_index("bottle").unwrap();
        let body = knocked.world.objects[bottle].body;
        let rb = &mut knocked.world.phys.bodies[body];
        let top = rb.position().translation + rapier3d::math::Vector::new(0.0, 0.0, 0.1);
        rb.apply_impulse_at_point(rapier3d::math::Vector::new(0.0, 0.02, 0.0), top, true);
        knocked.world.run_for(1.5);
        let gt = knocked.ground_truth();
        assert!(gt.disturbed, "{task:?}: the bottle should be down: {gt:?}");
        let s_knock = sim(&mut m, &a, &wrist(&knocked));

        // Move the main task object 3 cm.
        let mut moved = reset(task, seed, Variation::default());
        let main = moved.scene.parts[0];
        let body = moved.world.objects[main].body;
        let rb = &mut moved.world.phys.bodies[body];
        let p = rb.position().translation + rapier3d::math::Vector::new(0.03, 0.02, 0.0);
        rb.set_translation(p, true);
        moved.world.run_for(0.5);
        let s_moved = sim(&mut m, &a, &wrist(&moved));
        println!(
            "{name} {task:?}: lighting {:.3} (min {:.3}, {:.0}% below), bottle knocked {:.3} ({:.0}% below), moved {:.3} (p05 {:.3})",
            s_light.mean,
            s_light.min,
            100.0 * s_light.fraction_below,
            s_knock.mean,
            100.0 * s_knock.fraction_below,
            s_moved.mean,
            s_moved.p05
        );
        // MILES' mean rule at θ = 0.94: lighting and sensor noise pass, a toppled bottle does not.
        assert!(!s_light.disturbed(), "{task:?} lighting: {s_light:?}");
        assert!(s_knock.disturbed(), "{task:?} knocked: {s_knock:?}");
        // The per-patch statistics separate with a wide margin, also for a moved object that
        // covers little of the view (the USB port under the stick).
        // The 8×8 grid of the 112² model (64 patches) gives each patch 2.25× the 12×12 grid's
        // area, so a toppled bottle or a moved object takes fewer patches below θ with it: its
        // bounds are looser (measured: knocked 14–22% below θ, a moved lid's p05 0.83).
        let coarse = s_light.patches < 100;
        let (knocked_fraction, moved_p05) = if coarse { (0.1, 0.85) } else { (0.2, 0.8) };
        assert!(s_light.min > 0.85, "{task:?} lighting: {s_light:?}");
        assert!(
            s_knock.fraction_below > knocked_fraction,
            "{task:?} knocked: {s_knock:?}"
        );
        assert!(
            s_moved.fraction_below > 0.05 && s_moved.p05 < moved_p05,
            "{task:?} moved: {s_moved:?}"
        );
        if task == TaskKind::PickAndPlace {
            assert!(
                s_moved.disturbed(),
                "the moved cube fills the view: {s_moved:?}"
            );
        }
    }
}

/// `--ort-profile`: ONNX Runtime's profiler records every run of the feature model, and the
/// derived model's fixed input lets it fold the position embeddings' interpolation into a
/// constant (no Resize runs per check; scripts/fetch_models.py's `resize_dino`).
#[test]
fn the_profiler_records_each_run_and_no_resize() {
    let dir = std::env::temp_dir().join(format!("miles-ort-profile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let lib = runtime::find_library(&default_models_dir()).unwrap();
    let env = runtime::environment(&lib).unwrap();
    let manifest = default_models_dir()
        .join(miles_perception::server::DEFAULT_FEATURE_MODEL)
        .join("manifest.json");
    let mut m = FeatureModel::load_profiled(&env, &manifest, 2, Some(&dir.join("p"))).unwrap();
    let ep = reset(TaskKind::UsbInsertion, 3, Variation::default());
    let img = wrist(&ep);
    for _ in 0..2 {
        m.extract(img.0, img.0, &img.1).unwrap();
    }
    drop(m);
    let file = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "json"))
        .expect("a profile file");
    let events: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    let runs = events.iter().filter(|e| e["name"] == "model_run").count();
    assert_eq!(runs, 2, "{}", file.display());
    let ops: std::collections::BTreeSet<&str> = events
        .iter()
        .filter_map(|e| e["args"]["op_name"].as_str())
        .collect();
    assert!(
        ops.contains("MatMulIntegerToFloat") || ops.contains("DynamicQuantizeMatMul"),
        "{ops:?}"
    );
    assert!(
        !ops.contains("Resize"),
        "the position embeddings are resized per run: {ops:?}"
    );
}
