//! Vision as pure functions over image buffers: ViT input preprocessing (`preprocess`), the
//! patch-similarity statistics of MILES' environment-disturbance check (`similarity`, MILES
//! Algorithm 5), and image registration for the fine alignment (`registration`). The
//! perception service feeds them ONNX Runtime outputs, the servo the wrist camera, tests
//! anything.

mod preprocess;
pub mod registration;
mod similarity;

use thiserror::Error;

pub use preprocess::{Preprocess, preprocess_rgb8};
pub use registration::{
    ImageShift, RegisterConfig, Registration, ServoImage, register, static_mask,
};
pub use similarity::{PatchSimilarity, normalise_patches, patch_similarity};

#[derive(Debug, Clone, PartialEq, Error)]
pub enum VisionError {
    #[error("an RGB8 image of {width}x{height} needs {expected} bytes, got {got}")]
    BadBuffer {
        width: u32,
        height: u32,
        expected: usize,
        got: usize,
    },
    #[error("image is empty ({width}x{height})")]
    Empty { width: u32, height: u32 },
    #[error("feature maps differ: reference has {reference} values, live image {live}")]
    Mismatch { reference: usize, live: usize },
    /// An image registration cannot use (undecodable, not RGB, too small).
    #[error("image: {0}")]
    Image(String),
}
