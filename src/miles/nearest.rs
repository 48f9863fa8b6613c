//! MILES B.5: generalisation to an unseen object instance by the nearest demonstration. With
//! one demonstration (and its collection) per training instance, deployment replays "the
//! remaining actions from the [instance] in the training set whose RGB image in the
//! demonstration has the highest similarity in terms of DINO features with the [instance]
//! during deployment" (seed `miles-supplementary.txt`, B.5). The similarity is MILES' `sim` of
//! Algorithm 5 — the mean per-patch cosine similarity of DINO features — through the same
//! [`Perception`] the disturbance check uses, with no threshold.

use super::deploy::{
    DeployConfig, DeployError, DeployOutcome, replay_tail, run_policy_until_identity,
};
use crate::demonstration::Demonstration;
use crate::interfaces::{InterfaceError, Perception, Policy, Robot};
use crate::robot::Image;

/// One training instance's demonstration, and the frame whose image stands for it (0 before
/// any policy ran, or R, the hand-over frame whose tail would be replayed).
#[derive(Debug, Clone, Copy)]
pub struct DemoCandidate<'a> {
    pub demo: &'a Demonstration,
    pub frame: usize,
}

/// Which demonstration B.5 chose, with every candidate's similarity to the live image (for the
/// episode's report) and how far the choice stood above the runner-up.
#[derive(Debug, Clone, PartialEq)]
pub struct NearestDemo {
    pub index: usize,
    pub similarities: Vec<f64>,
    /// The chosen similarity minus the second highest (0 with one candidate).
    pub margin: f64,
}

/// The reference id a candidate's image is cached under: its task and frame, so candidates of
/// different instances never share one.
fn candidate_reference(c: &DemoCandidate<'_>) -> String {
    format!("nearest/{}", c.demo.reference_id(c.frame))
}

/// MILES B.5's choice: the candidate whose demonstration image at its frame is most similar
/// to `live` (ties go to the lowest index).
pub async fn select_nearest_demo<P: Perception>(
    perception: &mut P,
    candidates: &[DemoCandidate<'_>],
    live: &Image,
) -> Result<NearestDemo, InterfaceError> {
    if candidates.is_empty() {
        return Err(InterfaceError::Rejected(
            "B.5 needs at least one training demonstration to choose from".into(),
        ));
    }
    let mut similarities = Vec::with_capacity(candidates.len());
    for c in candidates {
        let frame = c.demo.observations.get(c.frame).ok_or_else(|| {
            InterfaceError::Rejected(format!(
                "{}'s demonstration has {} frames, no frame {}",
                c.demo.task,
                c.demo.observations.len(),
                c.frame
            ))
        })?;
        let id = candidate_reference(c);
        perception.set_reference(&id, &frame.wrist_rgb).await?;
        similarities.push(perception.similarity(&id, live).await?.mean);
    }
    Ok(choose(similarities))
}

/// The highest similarity's index (the first of equals) and its margin over the runner-up.
fn choose(similarities: Vec<f64>) -> NearestDemo {
    let index = (0..similarities.len()).fold(0, |best, i| {
        if similarities[i] > similarities[best] {
            i
        } else {
            best
        }
    });
    let runner_up = similarities
        .iter()
        .enumerate()
        .filter(|&(i, _)| i != index)
        .map(|(_, &s)| s)
        .fold(f64::NEG_INFINITY, f64::max);
    let margin = match runner_up.is_finite() {
        true => similarities[index] - runner_up,
        false => 0.0,
    };
    NearestDemo {
        index,
        similarities,
        margin,
    }
}

/// What B.5's deployment did: Algorithm 8's outcome, and which demonstration's tail it
/// replayed (none when the policy phase ended on a safety stop).
#[derive(Debug, Clone, PartialEq)]
pub struct NearestDeployOutcome {
    pub choice: Option<NearestDemo>,
    pub deploy: DeployOutcome,
}

/// Algorithm 8 with B.5's choice: the (shared) policy until it predicts the identity, then the
/// candidate whose image at its hand-over frame R_i is nearest the live wrist image, and that
/// demonstration's remaining actions from R_i. `candidates[i].frame` is instance i's R.
pub async fn deploy_nearest_demo<R: Robot, P: Perception, Q: Policy>(
    robot: &mut R,
    perception: &mut P,
    policy: &mut Q,
    candidates: &[DemoCandidate<'_>],
    cfg: &DeployConfig,
) -> Result<NearestDeployOutcome, DeployError> {
    let phase = run_policy_until_identity(robot, policy, cfg).await?;
    let mut deploy = DeployOutcome::after_policy(phase);
    if deploy.aborted.is_some() {
        return Ok(NearestDeployOutcome {
            choice: None,
            deploy,
        });
    }
    let live = robot.observe().await.map_err(DeployError::Robot)?.wrist_rgb;
    let choice = select_nearest_demo(perception, candidates, &live)
        .await
        .map_err(DeployError::Perception)?;
    let chosen = candidates[choice.index];
    replay_tail(robot, chosen.demo, chosen.frame, cfg, &mut deploy).await?;
    Ok(NearestDeployOutcome {
        choice: Some(choice),
        deploy,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::{Gripper, ImageEncoding};
    use crate::se3::pose_error;
    use crate::testing::{ImageDino, KinematicArm, ServoingPolicy, block_on, observation, pose};

    fn image(value: u8) -> Image {
        Image {
            width: 2,
            height: 2,
            encoding: ImageEncoding::Rgb8,
            data: vec![value; 12],
        }
    }

    /// A demonstration of `task` whose frames see images 0, 1, … + `first`.
    fn demo(task: &str, first: u8) -> Demonstration {
        let frames = (0..3)
            .map(|k| {
                let mut o = observation(pose(0.5, 0.0, 0.2 - 0.01 * k as f64), Gripper::Open);
                o.wrist_rgb = image(first + k as u8);
                o
            })
            .collect();
        Demonstration::from_observations(task, frames, 3)
    }

    #[test]
    fn the_demonstration_whose_image_matches_the_live_one_is_chosen() {
        let demos = [demo("bin_i0", 0), demo("bin_i1", 10), demo("bin_i2", 20)];
        let candidates: Vec<_> = demos
            .iter()
            .map(|demo| DemoCandidate { demo, frame: 1 })
            .collect();
        let mut dino = ImageDino::default();
        // The live scene looks like instance 1's demonstration at frame 1.
        let n = block_on(select_nearest_demo(&mut dino, &candidates, &image(11))).unwrap();
        assert_eq!(n.index, 1);
        assert_eq!(n.similarities, vec![0.5, 1.0, 0.5]);
        assert!((n.margin - 0.5).abs() < 1e-12);
        assert_eq!(dino.refs.len(), 3, "one reference per instance");
    }

    #[test]
    fn ties_go_to_the_first_and_one_candidate_has_no_margin() {
        let n = choose(vec![0.7, 0.9, 0.9]);
        assert_eq!((n.index, n.margin), (1, 0.0));
        assert_eq!(choose(vec![0.4]).margin, 0.0);
    }

    #[test]
    fn no_candidates_or_a_frame_past_the_end_is_refused() {
        let mut dino = ImageDino::default();
        let e = block_on(select_nearest_demo(&mut dino, &[], &image(0))).unwrap_err();
        assert!(e.to_string().contains("at least one"), "{e}");
        let d = demo("bin_i0", 0);
        let far = [DemoCandidate { demo: &d, frame: 9 }];
        let e = block_on(select_nearest_demo(&mut dino, &far, &image(0))).unwrap_err();
        assert!(e.to_string().contains("no frame 9"), "{e}");
    }

    /// Two instances' demonstrations: the same approach to (0.5, 0, 0.18) at frame 2, then
    /// tails that go down 2 cm (instance 0) and 5 cm (instance 1).
    fn tailed_demo(task: &str, drop_m: f64, look: u8) -> Demonstration {
        let poses = [
            pose(0.5, 0.0, 0.2),
            pose(0.5, 0.0, 0.19),
            pose(0.5, 0.0, 0.18),
            pose(0.5, 0.0, 0.18 - drop_m / 2.0),
            pose(0.5, 0.0, 0.18 - drop_m),
        ];
        let frames = poses
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let mut o = observation(*p, Gripper::Open);
                // Frame 2 is the hand-over image B.5 compares with the live one.
                o.wrist_rgb = image(if k == 2 { look } else { 200 });
                o
            })
            .collect();
        Demonstration::from_observations(task, frames, poses.len())
    }

    #[test]
    fn the_chosen_demonstrations_tail_is_replayed_from_where_the_policy_stopped() {
        let demos = [
            tailed_demo("bin_i0", 0.02, 30),
            tailed_demo("bin_i1", 0.05, 40),
        ];
        let candidates: Vec<_> = demos
            .iter()
            .map(|demo| DemoCandidate { demo, frame: 2 })
            .collect();
        // The live scene at the stop looks like instance 1's hand-over image.
        let mut arm = KinematicArm::at(pose(0.48, 0.02, 0.22)).with_camera(|_| image(40));
        let mut policy = ServoingPolicy {
            target: pose(0.5, 0.01, 0.18),
            drift: false,
            resets: 0,
        };
        let cfg = DeployConfig {
            fine_align: false,
            ..Default::default()
        };
        let mut dino = ImageDino::default();
        let out = block_on(deploy_nearest_demo(
            &mut arm,
            &mut dino,
            &mut policy,
            &candidates,
            &cfg,
        ))
        .unwrap();
        assert!(out.deploy.converged, "{out:?}");
        let choice = out.choice.expect("a choice after a converged policy");
        assert_eq!(choice.index, 1);
        assert_eq!(choice.similarities, vec![0.5, 1.0]);
        // Instance 1's two tail steps, from the stop (shifted 1 cm in y): down 5 cm in all.
        assert_eq!(out.deploy.replayed, 2);
        let end = arm.moves.last().expect("the tail was replayed");
        assert!(
            pose_error(end, &pose(0.5, 0.01, 0.13)).translation_m < 1e-6,
            "{end:?}"
        );
    }
}
