//! Policies: ONNX models described by a manifest (input image size and normalisation, wrench
//! input and scaling, recurrent state tensors, action output and its de-normalisation), a
//! registry directory of versioned models, and per-client sessions that carry recurrent state.
//!
//! Registry layout: `<models>/policies/<name>/<version>/policy.json` (+ the ONNX file it names).

use std::path::{Path, PathBuf};
use std::time::Instant;

use miles::action::{ActionScaling, pose_from_action};
use miles::robot::Gripper;
use miles::se3::Pose;
use miles::vision::{self, Preprocess};
use ort::environment::Environment;
use ort::session::{Session, SessionInputValue};
use ort::value::Tensor;

use crate::PerceptionError;
use crate::actor::Rgb;
use crate::runtime::{self, ModelFileError};

pub use miles::manifest::{ActionOutput, ImageInput, PolicyManifest, StateTensor, WrenchInput};

/// Reads and checks a policy manifest.
pub fn read_manifest(path: &Path) -> Result<PolicyManifest, PerceptionError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| PerceptionError::NotFound(format!("cannot read {}: {e}", path.display())))?;
    let m: PolicyManifest = serde_json::from_str(&text).map_err(|e| {
        PerceptionError::InvalidArgument(format!("bad policy manifest {}: {e}", path.display()))
    })?;
    match (m.kind.as_str(), &m.wrench, &m.self_replay) {
        ("policy", Some(_), None) | ("self_replay", _, Some(_)) => {}
        ("policy", _, _) => {
            return Err(PerceptionError::InvalidArgument(format!(
                "{}: a \"policy\" needs a wrench input and no self_replay outputs",
                path.display()
            )));
        }
        ("self_replay", _, None) => {
            return Err(PerceptionError::InvalidArgument(format!(
                "{}: a \"self_replay\" model needs its self_replay outputs",
                path.display()
            )));
        }
        (kind, _, _) => {
            return Err(PerceptionError::InvalidArgument(format!(
                "{}: kind is {kind:?}, expected \"policy\" or \"self_replay\"",
                path.display()
            )));
        }
    }
    if m.wrench
        .as_ref()
        .is_some_and(|w| w.std.iter().any(|s| *s <= 0.0))
    {
        return Err(PerceptionError::InvalidArgument(format!(
            "{}: wrench.std must be positive",
            path.display()
        )));
    }
    Ok(m)
}

/// What one policy step returns.
#[derive(Debug, Clone)]
pub struct PolicyOutput {
    /// The network's 7 outputs, before de-normalisation.
    pub raw: Vec<f32>,
    pub delta: Pose,
    pub gripper: Gripper,
    pub elapsed_ms: f64,
    /// Self-Replay models only: stage probabilities, P(bottleneck reached), keypoints.
    pub stage_probabilities: Vec<f32>,
    pub reached_probability: Option<f32>,
    pub keypoints: Vec<f32>,
}

/// A loaded policy.
pub struct PolicyModel {
    pub manifest: PolicyManifest,
    session: Session,
}

impl PolicyModel {
    pub fn load(
        env: &Environment,
        manifest_path: &Path,
        threads: usize,
    ) -> Result<Self, PerceptionError> {
        let manifest = read_manifest(manifest_path)?;
        let path = manifest_path
            .parent()
            .unwrap_or(Path::new("."))
            .join(&manifest.file);
        let bytes = runtime::read_checked(&path, &manifest.sha256).map_err(|e| match e {
            ModelFileError::Unreadable(m) => PerceptionError::NotFound(m),
            ModelFileError::ChecksumMismatch(m) => PerceptionError::InvalidArgument(m),
        })?;
        let session = runtime::session(env, &bytes, threads)?;
        let inputs: Vec<&str> = session.inputs().iter().map(|i| i.name()).collect();
        let outputs: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
        let mut need_in = vec![manifest.image.input.as_str()];
        need_in.extend(manifest.wrench.iter().map(|w| w.input.as_str()));
        need_in.extend(manifest.state.iter().map(|s| s.input.as_str()));
        let mut need_out = vec![manifest.action.output.as_str()];
        need_out.extend(manifest.state.iter().map(|s| s.output.as_str()));
        if let Some(k) = &manifest.self_replay {
            need_out.extend([k.keypoints.as_str(), k.stage.as_str(), k.reached.as_str()]);
        }
        for n in need_in {
            if !inputs.contains(&n) {
                return Err(PerceptionError::InvalidArgument(format!(
                    "{}: the manifest names input {n:?}, the model has {inputs:?}",
                    path.display()
                )));
            }
        }
        for n in need_out {
            if !outputs.contains(&n) {
                return Err(PerceptionError::InvalidArgument(format!(
                    "{}: the manifest names output {n:?}, the model has {outputs:?}",
                    path.display()
                )));
            }
        }
        Ok(Self { manifest, session })
    }

    /// Zeros for every recurrent state tensor.
    pub fn initial_state(&self) -> Vec<Vec<f32>> {
        self.manifest
            .state
            .iter()
            .map(|s| vec![0.0; s.shape.iter().product()])
            .collect()
    }

    /// One closed-loop step: image + wrench (+ state) → action; `state` is updated in place.
    pub fn step(
        &mut self,
        image: &Rgb,
        wrench: &[f64; 6],
        state: &mut [Vec<f32>],
    ) -> Result<PolicyOutput, PerceptionError> {
        let m = &self.manifest;
        let pre = Preprocess {
            size: m.image.size,
            resize: m.image.resize,
            mean: m.image.mean,
            std: m.image.std,
        };
        let pixels = vision::preprocess_rgb8(image.width, image.height, &image.data, &pre)?;
        let s = m.image.size as usize;
        let mut inputs: Vec<(std::borrow::Cow<'_, str>, SessionInputValue<'_>)> = vec![(
            m.image.input.as_str().into(),
            Tensor::from_array(([1usize, 3, s, s], pixels.into_boxed_slice()))?.into(),
        )];
        if let Some(wi) = &m.wrench {
            let w: Vec<f32> = (0..6)
                .map(|i| (wrench[i] as f32 - wi.mean[i]) / wi.std[i])
                .collect();
            inputs.push((
                wi.input.as_str().into(),
                Tensor::from_array(([1usize, 6], w.into_boxed_slice()))?.into(),
            ));
        }
        for (spec, value) in m.state.iter().zip(state.iter()) {
            inputs.push((
                spec.input.as_str().into(),
                Tensor::from_array((spec.shape.clone(), value.clone().into_boxed_slice()))?.into(),
            ));
        }
        let started = Instant::now();
        let outputs = self.session.run(inputs)?;
        let elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
        let (_, raw) = outputs[m.action.output.as_str()].try_extract_tensor::<f32>()?;
        if raw.len() != 7 {
            return Err(PerceptionError::Runtime(format!(
                "{}: action output has {} values, expected 7",
                m.name,
                raw.len()
            )));
        }
        let raw = raw.to_vec();
        for (spec, value) in m.state.iter().zip(state.iter_mut()) {
            let (_, out) = outputs[spec.output.as_str()].try_extract_tensor::<f32>()?;
            if out.len() != value.len() {
                return Err(PerceptionError::Runtime(format!(
                    "{}: state {:?} has {} values, the manifest says {}",
                    m.name,
                    spec.output,
                    out.len(),
                    value.len()
                )));
            }
            value.copy_from_slice(out);
        }
        let (mut stage_probabilities, mut reached_probability, mut keypoints) =
            (vec![], None, vec![]);
        if let Some(k) = &m.self_replay {
            let (_, logits) = outputs[k.stage.as_str()].try_extract_tensor::<f32>()?;
            let top = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let e: Vec<f32> = logits.iter().map(|l| (l - top).exp()).collect();
            let z: f32 = e.iter().sum();
            stage_probabilities = e.iter().map(|v| v / z).collect();
            let (_, r) = outputs[k.reached.as_str()].try_extract_tensor::<f32>()?;
            reached_probability = r.first().map(|l| 1.0 / (1.0 + (-l).exp()));
            let (_, kp) = outputs[k.keypoints.as_str()].try_extract_tensor::<f32>()?;
            keypoints = kp.to_vec();
        }
        let scaling = ActionScaling {
            min: m.action.min,
            max: m.action.max,
        };
        let x: [f64; 7] = std::array::from_fn(|i| raw[i] as f64);
        let (delta, gripper) =
            pose_from_action(&scaling.denormalise(&x), m.action.gripper_threshold);
        Ok(PolicyOutput {
            raw,
            delta,
            gripper,
            elapsed_ms,
            stage_probabilities,
            reached_probability,
            keypoints,
        })
    }
}

/// The versions available in the registry for each policy name, sorted.
pub fn scan_registry(root: &Path) -> Vec<(String, Vec<u32>)> {
    miles_store::remote::local_policy_versions(root)
}

/// The manifest path of a policy version in the registry.
pub fn manifest_path(root: &Path, name: &str, version: u32) -> PathBuf {
    root.join(name)
        .join(version.to_string())
        .join("policy.json")
}
