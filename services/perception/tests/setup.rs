//! Set-up failures are clear errors naming the fix, not panics.

use miles_perception::PerceptionError;
use miles_perception::features::FeatureModel;
use miles_perception::runtime;
use miles_perception::server::default_models_dir;

#[test]
fn a_missing_library_says_how_to_install_it() {
    if std::env::var_os("ORT_DYLIB_PATH").is_some() {
        return; // An explicit library path wins over the models directory by design.
    }
    let e = runtime::find_library(std::path::Path::new("/nonexistent/models")).unwrap_err();
    assert!(matches!(e, PerceptionError::Setup(_)));
    assert!(e.to_string().contains("scripts/fetch-models.sh"), "{e}");
}

#[test]
fn a_model_whose_checksum_does_not_match_is_refused() {
    let models = default_models_dir();
    let lib = runtime::find_library(&models).unwrap_or_else(|e| panic!("{e}"));
    let env = runtime::environment(&lib).unwrap_or_else(|e| panic!("{e}"));
    let dir = std::env::temp_dir().join(format!("miles-bad-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(models.join("dino/manifest.json")).unwrap();
    let mut manifest: serde_json::Value = serde_json::from_str(&text).unwrap();
    manifest["file"] = serde_json::Value::String(
        models
            .join("dino")
            .join(manifest["file"].as_str().unwrap())
            .display()
            .to_string(),
    );
    manifest["sha256"] = serde_json::Value::String("0".repeat(64));
    std::fs::write(dir.join("manifest.json"), manifest.to_string()).unwrap();
    let e = FeatureModel::load(&env, &dir.join("manifest.json"), 1)
        .err()
        .expect("must fail");
    assert!(e.to_string().contains("does not match"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
