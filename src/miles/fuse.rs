//! MILES Algorithm 6: the augmentation trajectories fused with the demonstration's tail into
//! training episodes.

use super::collect::CollectError;
use crate::dataset::{Episode, EpisodeKind, episode_from_observations};
use crate::demonstration::Demonstration;
use crate::robot::Observation;

/// Algorithm 6: each augmentation trajectory τ_k followed by the demonstration segment from
/// w_k to w_R, as one training episode (actions from consecutive poses; the last is identity).
/// Trajectories come as (waypoint k, observations of τ_k): what collection just kept, or what
/// the augmentation store gives back after a resumed collection.
pub fn fuse_augmentations_with_demo<'a>(
    trajectories: impl IntoIterator<Item = (usize, &'a [Observation])>,
    r: usize,
    demo: &Demonstration,
    fps: f32,
) -> Result<Vec<Episode>, CollectError> {
    let mut out = Vec::new();
    for (waypoint, observations) in trajectories {
        if waypoint > r {
            continue;
        }
        let mut obs = observations.to_vec();
        obs.extend(demo.observations[waypoint + 1..=r].iter().cloned());
        out.push(
            episode_from_observations(
                &obs,
                EpisodeKind::Augmentation,
                &demo.task,
                Some(waypoint as u32),
                fps,
                &[],
            )
            .map_err(CollectError::Invalid)?,
        );
    }
    // The demonstration itself up to R is a trajectory too.
    out.push(
        episode_from_observations(
            &demo.observations[..=r],
            EpisodeKind::Demo,
            &demo.task,
            Some(0),
            fps,
            &[],
        )
        .map_err(CollectError::Invalid)?,
    );
    Ok(out)
}
