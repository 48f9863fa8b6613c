//! Test helpers shared by the library's unit tests.

use std::future::Future;
use std::pin::pin;
use std::task::{Context, Poll, Waker};

use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use crate::se3::Pose;

/// The in-memory robots and perception of the tests are always ready, so polling completes them.
pub fn block_on<F: Future>(f: F) -> F::Output {
    let mut f = pin!(f);
    let mut cx = Context::from_waker(Waker::noop());
    loop {
        if let Poll::Ready(v) = f.as_mut().poll(&mut cx) {
            return v;
        }
    }
}

/// A pose with the identity rotation.
pub fn pose(x: f64, y: f64, z: f64) -> Pose {
    Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

/// What a fake "DINO" answers: one patch whose similarity is `mean`, against MILES' θ.
pub fn one_patch_similarity(mean: f64) -> crate::vision::PatchSimilarity {
    crate::vision::PatchSimilarity {
        mean,
        min: mean,
        p05: mean,
        fraction_below: 0.0,
        threshold: 0.94,
        patches: 1,
    }
}
