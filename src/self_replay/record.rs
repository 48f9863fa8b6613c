//! What a Self-Replay collection reports as it goes, where its episodes go, and its tally per
//! stage.

use serde::{Deserialize, Serialize};

use super::{SelfReplayConfig, SelfReplayError};
use crate::dataset::Episode;
use crate::interfaces::MotionOutcome;

/// What a Self-Replay collection runs with: the arm, perception for the disturbance check,
/// the task its episodes are recorded under, the settings, the random source of the sampled
/// states, and where the episodes and events go.
pub struct Collector<'a, R, P, G, S> {
    pub robot: &'a mut R,
    pub perception: &'a mut P,
    pub task: &'a str,
    pub cfg: &'a SelfReplayConfig,
    pub rng: &'a mut G,
    pub sink: &'a mut S,
}

/// What a Self-Replay collection tells whoever watches it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SelfReplayEvent {
    StageStarted {
        stage: u32,
        of: u32,
    },
    Trajectory {
        stage: u32,
        sample: usize,
        frames: usize,
        reached: bool,
    },
    /// Active Self-Replay: where the networks' drive from a sampled state ended, and how far
    /// that was from the bottleneck (the robot knows both poses).
    NetworkStopped {
        stage: u32,
        sample: usize,
        steps: usize,
        said_reached: bool,
        error_mm: f64,
        error_deg: f64,
    },
    /// The arm could not get to the sampled state (force limit, workspace): skipped.
    SampleRefused {
        stage: u32,
        sample: usize,
        outcome: MotionOutcome,
    },
    InteractionReplayed {
        stage: u32,
        actions: usize,
    },
    /// `relocations`: the stage's object was put down moved by this much (mm, degrees about the
    /// vertical) from where the demonstration had it, and the stage is collected there again.
    Relocated {
        stage: u32,
        scene: usize,
        offset_mm: f64,
        yaw_deg: f64,
    },
    /// A relocation's move was refused or stopped: the round stops.
    RelocationFailed {
        stage: u32,
        scene: usize,
        why: String,
    },
    /// Back at the bottleneck the scene no longer looks as when the stage started: this
    /// flight is dropped and the round stops (later stages would start from a wrong scene).
    Disturbed {
        stage: u32,
        sample: usize,
        similarity: f64,
    },
}

/// Where collected episodes go (the orchestrator writes them to a dataset as they come).
pub trait SelfReplaySink: Send {
    fn event(&mut self, event: SelfReplayEvent);
    fn keep(&mut self, episode: Episode) -> Result<(), SelfReplayError>;
}

/// Outcome of one stage's collection.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageCollection {
    pub trajectories: usize,
    pub reached: usize,
    pub refused: usize,
    pub frames: usize,
    /// Active Self-Replay only: where the current networks, driving from the sampled state,
    /// stopped at the bottleneck (`network_reached`), said "reached" too far from it
    /// (`network_false_reached`), or never said it (`network_lost`).
    pub network_reached: usize,
    pub network_false_reached: usize,
    pub network_lost: usize,
    /// The sample after whose flight the disturbance check fired (that flight was dropped),
    /// and the similarity it measured.
    #[serde(default)]
    pub disturbed: Option<(usize, f64)>,
    /// Scenes made by putting the stage's object down elsewhere (`relocations`) and collected
    /// (their counts are in the fields above), and why a relocation failed, if one did: the
    /// scene is then unknown, and the round stops as after a disturbance.
    #[serde(default)]
    pub relocated_scenes: usize,
    #[serde(default)]
    pub relocation_failed: Option<String>,
    /// How often the stage was stopped by a disturbance and its collection resumed after a
    /// reset of the scene (the stop itself is in the collection's disturbance list).
    #[serde(default)]
    pub resumed: usize,
    /// The arm did not get to the bottleneck at the stage's start (why, measured): no reference
    /// image, no flights; the round stops there.
    #[serde(default)]
    pub bottleneck_missed: Option<String>,
}

impl StageCollection {
    /// The round cannot go on in this scene (a disturbance, a relocation that failed, a
    /// bottleneck the arm did not get to).
    pub fn stopped(&self) -> bool {
        self.disturbed.is_some()
            || self.relocation_failed.is_some()
            || self.bottleneck_missed.is_some()
    }

    /// Adds a relocated scene's collection to the stage's.
    pub(super) fn absorb(&mut self, more: StageCollection) {
        self.add(more);
        self.relocated_scenes += 1;
    }

    /// Adds the rest of the stage, collected after a reset (see [`Resume`](super::Resume)), to what was
    /// collected before it: the counts add up, and whether the stage stopped is the rest's.
    pub fn resumed_with(&mut self, more: StageCollection) {
        self.add(more);
        self.resumed += 1;
    }

    fn add(&mut self, more: StageCollection) {
        self.trajectories += more.trajectories;
        self.reached += more.reached;
        self.refused += more.refused;
        self.frames += more.frames;
        self.network_reached += more.network_reached;
        self.network_false_reached += more.network_false_reached;
        self.network_lost += more.network_lost;
        self.disturbed = more.disturbed;
        self.relocated_scenes += more.relocated_scenes;
        self.relocation_failed = more.relocation_failed;
        self.resumed += more.resumed;
        self.bottleneck_missed = more.bottleneck_missed;
    }
}
