//! Model manifests: the JSON beside every ONNX policy that says how to feed it (image size and
//! normalisation, wrench standardisation, recurrent state tensors) and how to read its action
//! (de-normalisation constants, gripper threshold). The trainer writes them; the perception
//! service reads them. Kinds: `"policy"` (MILES' BC policy) and `"self_replay"` (the keypoint
//! network: reaching action + stage + reached). Format documented in `models/README.md`.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ImageInput {
    pub input: String,
    pub size: u32,
    pub resize: u32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WrenchInput {
    pub input: String,
    /// The network sees (wrench − mean) / std, per component (fx fy fz tx ty tz).
    pub mean: [f32; 6],
    pub std: [f32; 6],
}

/// A recurrent state tensor: fed as `input`, read back from `output` after each step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StateTensor {
    pub input: String,
    pub output: String,
    pub shape: Vec<usize>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ActionOutput {
    pub output: String,
    /// De-normalisation of the 7 outputs from [-1, 1].
    pub min: [f64; 7],
    pub max: [f64; 7],
    pub gripper_threshold: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PolicyManifest {
    pub name: String,
    pub version: u32,
    pub kind: String,
    #[serde(default)]
    pub description: String,
    pub file: String,
    pub sha256: String,
    pub image: ImageInput,
    /// Absent for networks that see only the image (Self-Replay's keypoint network).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wrench: Option<WrenchInput>,
    #[serde(default)]
    pub state: Vec<StateTensor>,
    pub action: ActionOutput,
    /// Self-Replay's extra outputs (kind `"self_replay"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub self_replay: Option<SelfReplayOutputs>,
}

/// The outputs of a Self-Replay keypoint network beside its reaching action: keypoints
/// [1, 2K] (x…, y… in [-1, 1]), stage logits [1, stages], "bottleneck reached" logit [1, 1],
/// and the autoencoder's grayscale reconstruction [1, recon²].
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SelfReplayOutputs {
    pub keypoints: String,
    pub stage: String,
    pub reached: String,
    pub reconstruction: String,
    pub stages: u32,
    pub keypoint_count: u32,
    pub recon_size: u32,
    /// Channels of the reconstruction (1 grayscale, 3 RGB; channel-major).
    #[serde(default = "one")]
    pub recon_channels: u32,
}

fn one() -> u32 {
    1
}
