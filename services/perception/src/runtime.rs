//! Where the ONNX Runtime shared library comes from. It is not bundled: `scripts/fetch-models.sh`
//! extracts the pinned `libonnxruntime.so.1.32.0` from the `onnxruntime` wheel on PyPI into the
//! models directory; `ORT_DYLIB_PATH` overrides it.

use std::path::{Path, PathBuf};

use ort::environment::Environment;

use crate::PerceptionError;

pub const ORT_LIBRARY: &str = "libonnxruntime.so.1.32.0";
pub const FETCH_HINT: &str = "run `bash scripts/fetch-models.sh` (or set ORT_DYLIB_PATH)";

/// The library to load: `ORT_DYLIB_PATH` if set, else `<models>/onnxruntime/libonnxruntime.so.1.32.0`.
pub fn find_library(models: &Path) -> Result<PathBuf, PerceptionError> {
    let path = match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) => PathBuf::from(p),
        None => models.join("onnxruntime").join(ORT_LIBRARY),
    };
    if !path.is_file() {
        return Err(PerceptionError::Setup(format!(
            "ONNX Runtime library not found at {}; {FETCH_HINT}",
            path.display()
        )));
    }
    Ok(path)
}

/// Loads the library and creates the process-wide ONNX Runtime environment. A library of the
/// wrong version is an error naming its version, not a crash.
pub fn init_environment(library: &Path) -> Result<Environment, PerceptionError> {
    let builder = ort::init_from(library).map_err(|e| {
        PerceptionError::Setup(format!(
            "cannot load ONNX Runtime from {}: {e}; {FETCH_HINT}",
            library.display()
        ))
    })?;
    builder
        .with_name("miles-perception")
        .build()
        .map_err(|e| PerceptionError::Setup(format!("ONNX Runtime environment: {e}")))
}

/// The process-wide environment (ONNX Runtime allows one per process), created on first use from
/// `library`; later calls return the same one whatever library they name.
pub fn environment(library: &Path) -> Result<Environment, PerceptionError> {
    static ENV: std::sync::Mutex<Option<Environment>> = std::sync::Mutex::new(None);
    let mut guard = ENV.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(env) = guard.as_ref() {
        return Ok(env.clone());
    }
    let env = init_environment(library)?;
    *guard = Some(env.clone());
    Ok(env)
}

/// Why a model file could not be used.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelFileError {
    Unreadable(String),
    ChecksumMismatch(String),
}

/// Reads a model file and checks it against the SHA-256 its manifest records.
pub fn read_checked(path: &Path, sha256: &str) -> Result<Vec<u8>, ModelFileError> {
    use sha2::{Digest, Sha256};
    let bytes = std::fs::read(path)
        .map_err(|e| ModelFileError::Unreadable(format!("cannot read {}: {e}", path.display())))?;
    let digest: String = Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    if digest != sha256 {
        return Err(ModelFileError::ChecksumMismatch(format!(
            "{}: SHA-256 {digest} does not match the manifest's {sha256}",
            path.display()
        )));
    }
    Ok(bytes)
}

/// An ONNX Runtime session on model bytes: full graph optimisation, `threads` intra-op threads.
pub fn session(
    env: &Environment,
    model: &[u8],
    threads: usize,
) -> Result<ort::session::Session, PerceptionError> {
    profiled_session(env, model, threads, None)
}

/// [`session`], with ONNX Runtime's profiler on when `profile` is given: every operator's
/// kernel time is written to `<profile>_<timestamp>.json` (Chrome trace format) when the
/// session ends, the same file Python's `SessionOptions.enable_profiling` writes, so the two
/// runtimes' per-operator times can be compared (`benches/reference/ort_profile.py`).
pub fn profiled_session(
    env: &Environment,
    model: &[u8],
    threads: usize,
    profile: Option<&Path>,
) -> Result<ort::session::Session, PerceptionError> {
    use ort::session::builder::GraphOptimizationLevel;
    let mut builder = ort::session::Session::builder(env)?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(ort::Error::from)?
        .with_intra_threads(threads)
        .map_err(ort::Error::from)?;
    if let Some(prefix) = profile {
        builder = builder.with_profiling(prefix).map_err(ort::Error::from)?;
    }
    Ok(builder.commit_from_memory(model)?)
}
