//! A file that is not ONNX Runtime fails to load with a clear error. Its own test binary: the
//! library is loaded once per process, so this must run before anything loads the real one.

use miles_perception::runtime;

#[test]
fn a_library_that_is_not_onnxruntime_is_an_error() {
    let dir = std::env::temp_dir().join(format!("miles-bad-ort-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let fake = dir.join("libonnxruntime.so.1.32.0");
    std::fs::write(&fake, b"not a shared library").unwrap();
    // Loading happens once per process; a failed load must report, not abort.
    let e = runtime::init_environment(&fake).unwrap_err();
    assert!(e.to_string().contains("cannot load ONNX Runtime"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
