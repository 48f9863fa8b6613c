//! A patch-feature model (a ViT such as DINO) described by a manifest: which file, its checksum,
//! how to preprocess its input and which output holds the tokens. Any ONNX ViT whose manifest
//! names its token output works; `scripts/fetch_models.py` writes the default one.

use std::path::{Path, PathBuf};
use std::time::Instant;

use miles::vision::{self, Preprocess};
use ort::environment::Environment;
use ort::session::Session;
use ort::value::Tensor;
use serde::{Deserialize, Serialize};

use crate::PerceptionError;
use crate::runtime::{self, FETCH_HINT, ModelFileError};

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ManifestInput {
    pub name: String,
    pub size: u32,
    pub resize: u32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ManifestOutput {
    /// The output tensor holding [batch, prefix + grid², dim] tokens.
    pub name: String,
    /// Tokens before the patch tokens (CLS, registers).
    pub prefix_tokens: usize,
    pub grid: usize,
    pub dim: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FeatureManifest {
    pub name: String,
    pub kind: String,
    #[serde(default)]
    pub description: String,
    pub file: String,
    pub sha256: String,
    pub input: ManifestInput,
    pub output: ManifestOutput,
}

impl FeatureManifest {
    pub fn read(path: &Path) -> Result<Self, PerceptionError> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            PerceptionError::Setup(format!(
                "cannot read model manifest {}: {e}; {FETCH_HINT}",
                path.display()
            ))
        })?;
        let m: Self = serde_json::from_str(&text).map_err(|e| {
            PerceptionError::Setup(format!("bad model manifest {}: {e}", path.display()))
        })?;
        if m.kind != "patch_features" {
            return Err(PerceptionError::Setup(format!(
                "{}: kind is {:?}, expected \"patch_features\"",
                path.display(),
                m.kind
            )));
        }
        Ok(m)
    }

    pub fn preprocess(&self) -> Preprocess {
        Preprocess {
            size: self.input.size,
            resize: self.input.resize,
            mean: self.input.mean,
            std: self.input.std,
        }
    }

    pub fn patches(&self) -> usize {
        self.output.grid * self.output.grid
    }
}

/// A loaded patch-feature model.
pub struct FeatureModel {
    pub manifest: FeatureManifest,
    pub path: PathBuf,
    session: Session,
    /// ONNX Runtime's profiler is on: its file is written when the model is dropped.
    profiling: bool,
}

impl FeatureModel {
    /// Loads the model a manifest describes, checking its SHA-256 first.
    pub fn load(
        env: &Environment,
        manifest_path: &Path,
        threads: usize,
    ) -> Result<Self, PerceptionError> {
        Self::load_profiled(env, manifest_path, threads, None)
    }

    /// [`FeatureModel::load`] with ONNX Runtime's per-operator profiler writing under
    /// `profile` (see [`runtime::profiled_session`]).
    pub fn load_profiled(
        env: &Environment,
        manifest_path: &Path,
        threads: usize,
        profile: Option<&Path>,
    ) -> Result<Self, PerceptionError> {
        let manifest = FeatureManifest::read(manifest_path)?;
        let dir = manifest_path.parent().unwrap_or(Path::new("."));
        let path = dir.join(&manifest.file);
        let bytes = runtime::read_checked(&path, &manifest.sha256).map_err(|e| match e {
            ModelFileError::Unreadable(m) | ModelFileError::ChecksumMismatch(m) => {
                PerceptionError::Setup(format!("{m}; {FETCH_HINT}"))
            }
        })?;
        let session = runtime::profiled_session(env, &bytes, threads, profile)?;
        if !session
            .inputs()
            .iter()
            .any(|i| i.name() == manifest.input.name)
        {
            return Err(PerceptionError::Setup(format!(
                "{}: no input named {:?}",
                path.display(),
                manifest.input.name
            )));
        }
        if !session
            .outputs()
            .iter()
            .any(|o| o.name() == manifest.output.name)
        {
            return Err(PerceptionError::Setup(format!(
                "{}: no output named {:?}",
                path.display(),
                manifest.output.name
            )));
        }
        Ok(Self {
            manifest,
            path,
            session,
            profiling: profile.is_some(),
        })
    }

    /// Unit-normalised patch features (prefix tokens dropped), `patches × dim` values, and the
    /// time the forward pass took.
    pub fn extract(
        &mut self,
        width: u32,
        height: u32,
        rgb: &[u8],
    ) -> Result<(Vec<f32>, f64), PerceptionError> {
        let m = &self.manifest;
        let pixels = vision::preprocess_rgb8(width, height, rgb, &m.preprocess())?;
        let s = m.input.size as usize;
        let input = Tensor::from_array(([1usize, 3, s, s], pixels.into_boxed_slice()))?;
        let started = Instant::now();
        let outputs = self
            .session
            .run(ort::inputs![m.input.name.as_str() => input])?;
        let elapsed = started.elapsed().as_secs_f64() * 1e3;
        let (shape, data) = outputs[m.output.name.as_str()].try_extract_tensor::<f32>()?;
        let (prefix, dim, n) = (
            m.output.prefix_tokens,
            m.output.dim,
            self.manifest.patches(),
        );
        let expected = (prefix + n) * dim;
        if data.len() != expected {
            return Err(PerceptionError::Runtime(format!(
                "{} output {:?} has shape {shape:?}; the manifest expects [1, {}, {dim}]",
                m.name,
                m.output.name,
                prefix + n
            )));
        }
        let mut patches = data[prefix * dim..].to_vec();
        vision::normalise_patches(&mut patches, dim);
        Ok((patches, elapsed))
    }
}

/// Ends ONNX Runtime's profile (it writes the file) and says where it went.
impl Drop for FeatureModel {
    fn drop(&mut self) {
        if self.profiling {
            match self.session.end_profiling() {
                Ok(file) => {
                    tracing::info!(%file, "ONNX Runtime profile of the feature model written")
                }
                Err(e) => tracing::warn!(error = %e, "ONNX Runtime profile not written"),
            }
        }
    }
}
