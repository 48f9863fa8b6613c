//! Training throughput on synthetic data: forward + backward + AdamW step on one batch of
//! sequences, the same step `train::run` takes (augmentation excluded, it runs on the CPU
//! beside the step and is measured separately by the `train` progress).

use std::time::Instant;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;

use crate::TrainError;
use crate::nets::{Architecture, BcPolicy, PolicyConfig};
use crate::train::{masked_mse, to_tensors};

pub struct Throughput {
    pub batch: usize,
    pub seq: usize,
    pub frames_per_s: f64,
    pub seconds_per_step: f64,
    pub parameters: usize,
    /// Where a step's time goes (BC policies only).
    pub phases: Option<Phases>,
}

/// Mean wall seconds per step of each part of the step (the CPU backends run eagerly, so each
/// part's kernels have finished when the next starts).
#[derive(Debug, Clone, Copy, Default, serde::Deserialize)]
pub struct Phases {
    /// The host batch into tensors on the device.
    pub upload: f64,
    /// Forward pass and loss, up to reading the loss back.
    pub forward: f64,
    pub backward: f64,
    /// Gradients collected per parameter and the AdamW update.
    pub optimizer: f64,
}

impl Phases {
    /// Adds `other`'s parts to these.
    pub fn add(&mut self, other: &Phases) {
        self.upload += other.upload;
        self.forward += other.forward;
        self.backward += other.backward;
        self.optimizer += other.optimizer;
    }

    /// These parts, summed over `steps` steps, per step.
    pub fn per_step(&self, steps: usize) -> Phases {
        let k = steps.max(1) as f64;
        Phases {
            upload: self.upload / k,
            forward: self.forward / k,
            backward: self.backward / k,
            optimizer: self.optimizer / k,
        }
    }
}

/// Seconds per call of `step` over `steps` calls (at least one), after one warm-up call
/// (allocations, kernel selection).
pub(crate) fn seconds_per_step<M>(
    model: M,
    steps: usize,
    mut step: impl FnMut(M) -> Result<M, TrainError>,
) -> Result<(M, f64), TrainError> {
    let mut model = step(model)?;
    let t0 = Instant::now();
    for _ in 0..steps.max(1) {
        model = step(model)?;
    }
    Ok((model, t0.elapsed().as_secs_f64() / steps.max(1) as f64))
}

pub fn throughput(arch: Architecture, size: u32, steps: usize) -> Result<Throughput, TrainError> {
    Ok(throughput_beside(arch, size, steps, None)?.0)
}

/// Per-step wall seconds of this process's step and of the peer's, taken in turns.
#[derive(Debug, Clone, Default)]
pub struct Turns {
    pub ours: Vec<f64>,
    pub peer: Vec<f64>,
    /// The peer's step parts, summed over its steps.
    pub peer_phases: Phases,
}

/// [`throughput`]; with a peer, the `steps` steps go in turns of `per_turn` with as many of
/// the peer's (the host's speed drifts from one second to the next, so the two are measured
/// in the same seconds), and the per-step times of both come back.
pub fn throughput_beside(
    arch: Architecture,
    size: u32,
    steps: usize,
    mut peer: Option<(&mut PeerTurns, usize)>,
) -> Result<(Throughput, Turns), TrainError> {
    let (batch, seq) = (16, 8);
    let size = size as usize;
    let device = Device::default().autodiff();
    device.seed(0);
    let model = BcPolicy::new(&PolicyConfig::new(arch, size), &device);
    let mut optim = crate::adamw::AdamW::default().init();
    let n = batch * seq;
    let b = crate::data::Batch::random(batch, seq, size, 0);
    let mut phases = Phases::default();
    let mut timed = 0usize;
    // The step `optimizer_step` takes in training, its parts timed; the warm-up not counted.
    let step = |model: BcPolicy| {
        // Training samples a fresh batch every step and moves it in; the bench reuses one.
        let batch = b.clone();
        let t0 = Instant::now();
        let (images, wrench, action, mask) = to_tensors(batch, size, &device);
        let t1 = Instant::now();
        let (pred, _) = model.forward(images, wrench, None);
        let loss = masked_mse(pred, action, mask);
        if !loss.clone().into_scalar::<f32>().is_finite() {
            return Err(TrainError::Diverged { epoch: 0, step: 0 });
        }
        let t2 = Instant::now();
        let grads = loss.backward();
        let t3 = Instant::now();
        let grads = GradientsParams::from_grads(grads, &model);
        let model = optim.step(1e-3, model, grads);
        let t4 = Instant::now();
        if timed > 0 {
            phases.upload += (t1 - t0).as_secs_f64();
            phases.forward += (t2 - t1).as_secs_f64();
            phases.backward += (t3 - t2).as_secs_f64();
            phases.optimizer += (t4 - t3).as_secs_f64();
        }
        timed += 1;
        Ok(model)
    };
    let mut turns = Turns::default();
    let (model, dt) = match peer.as_mut() {
        None => seconds_per_step(model, steps, step)?,
        Some((peer, per_turn)) => {
            let model = take_turns(model, steps, *per_turn, step, |n| peer.steps(n), &mut turns)?;
            (
                model,
                turns.ours.iter().sum::<f64>() / turns.ours.len() as f64,
            )
        }
    };
    let phases = phases.per_step(steps.max(1));
    let throughput = Throughput {
        batch,
        seq,
        frames_per_s: n as f64 / dt,
        seconds_per_step: dt,
        parameters: model.num_params(),
        phases: Some(phases),
    };
    Ok((throughput, turns))
}

/// After one warm-up step, `steps` calls of `step` (at least one), each timed, `per_turn` at
/// a time, each run of ours followed by as many of the peer's (`peer(n)` runs `n`).
fn take_turns<M>(
    model: M,
    steps: usize,
    per_turn: usize,
    mut step: impl FnMut(M) -> Result<M, TrainError>,
    mut peer: impl FnMut(usize) -> Result<(Vec<f64>, Phases), String>,
    turns: &mut Turns,
) -> Result<M, TrainError> {
    let mut model = step(model)?;
    let steps = steps.max(1);
    while turns.ours.len() < steps {
        let n = per_turn.clamp(1, steps - turns.ours.len());
        for _ in 0..n {
            let t0 = Instant::now();
            model = step(model)?;
            turns.ours.push(t0.elapsed().as_secs_f64());
        }
        let (seconds, p) = peer(n).map_err(TrainError::Io)?;
        turns.peer.extend(seconds);
        turns.peer_phases.add(&p);
    }
    Ok(model)
}

/// One network's figures from the PyTorch reference (`benches/reference/torch_bench.py`).
#[derive(Debug, Clone, serde::Deserialize)]
pub struct Reference {
    pub network: String,
    pub frames_per_s: f64,
    pub seconds_per_step: f64,
    pub parameters: usize,
    pub framework: String,
    pub threads: usize,
    /// The BC policies' step by part, as [`Throughput::phases`].
    #[serde(default)]
    pub phases: Option<Phases>,
}

/// The reference script's command line, with this process's heap settings.
fn reference_command(
    python: &std::path::Path,
    networks: &[&str],
    image_size: u32,
    threads: usize,
    adamw: PeerAdamW,
) -> std::process::Command {
    let mut cmd = std::process::Command::new(python);
    cmd.arg(reference_script())
        .args(["--image-size", &image_size.to_string()])
        .args(["--threads", &threads.to_string()])
        .args(["--adamw", adamw.flag()]);
    for n in networks {
        cmd.args(["--network", n]);
    }
    if crate::heap::enabled() {
        // Like for like: the peer's glibc keeps its heap between steps as this process's does.
        let tunables = match std::env::var("GLIBC_TUNABLES") {
            Ok(t) if !t.is_empty() => format!("{t}:{}", crate::heap::glibc_tunables()),
            _ => crate::heap::glibc_tunables(),
        };
        cmd.env("GLIBC_TUNABLES", tunables);
    }
    cmd
}

fn cannot_run(python: &std::path::Path, e: std::io::Error) -> String {
    format!(
        "cannot run {}: {e} (bash scripts/torch-env.sh installs PyTorch and prints its python)",
        python.display()
    )
}

/// PyTorch's step of one BC network in a process of its own that runs steps when asked
/// (`torch_bench.py --turns`), so that this process and it can take turns.
pub struct PeerTurns {
    child: std::process::Child,
    stdin: Option<std::process::ChildStdin>,
    stdout: std::io::BufReader<std::process::ChildStdout>,
}

impl PeerTurns {
    /// Starts the peer and waits for its warm-up step.
    pub fn start(
        python: &std::path::Path,
        network: &str,
        image_size: u32,
        threads: usize,
        adamw: PeerAdamW,
    ) -> Result<Self, String> {
        use std::process::Stdio;
        let mut cmd = reference_command(python, &[network], image_size, threads, adamw);
        cmd.arg("--turns")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        let mut child = cmd.spawn().map_err(|e| cannot_run(python, e))?;
        let stdin = child.stdin.take();
        let stdout = std::io::BufReader::new(child.stdout.take().expect("piped"));
        let mut peer = Self {
            child,
            stdin,
            stdout,
        };
        let ready: serde_json::Value = peer.read_line("before its turns")?;
        if ready.get("ready") != Some(&serde_json::Value::Bool(true)) {
            return Err(format!("the reference did not start its turns: {ready}"));
        }
        Ok(peer)
    }

    /// Runs `n` of the peer's steps; each one's wall seconds, and their parts summed.
    pub fn steps(&mut self, n: usize) -> Result<(Vec<f64>, Phases), String> {
        use std::io::Write;
        let stdin = self.stdin.as_mut().expect("open until drop");
        writeln!(stdin, "{n}")
            .and_then(|_| stdin.flush())
            .map_err(|e| format!("the reference's turns: {e}"))?;
        #[derive(serde::Deserialize)]
        struct Turn {
            seconds: Vec<f64>,
            phases: Phases,
        }
        let turn: Turn = self.read_line("during its turns")?;
        Ok((turn.seconds, turn.phases))
    }

    /// One JSON line from the peer; `when` says where in the protocol, for the error.
    fn read_line<T: serde::de::DeserializeOwned>(&mut self, when: &str) -> Result<T, String> {
        use std::io::BufRead;
        let mut line = String::new();
        match self.stdout.read_line(&mut line) {
            Ok(0) => {
                let status = match self.child.wait() {
                    Ok(s) => s.to_string(),
                    Err(e) => e.to_string(),
                };
                Err(format!(
                    "the reference ({}) exited {when} ({status}; its stderr is above)",
                    reference_script().display()
                ))
            }
            Ok(_) => {
                serde_json::from_str(&line).map_err(|e| format!("bad reference line {line:?}: {e}"))
            }
            Err(e) => Err(format!("the reference's turns: {e}")),
        }
    }
}

impl Drop for PeerTurns {
    /// Closing its stdin ends the peer's loop; then it is reaped.
    fn drop(&mut self) {
        drop(self.stdin.take());
        let _ = self.child.wait();
    }
}

/// Which of PyTorch's AdamW implementations the reference steps with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum PeerAdamW {
    /// PyTorch's default on the CPU: a loop of tensor ops per parameter.
    #[default]
    ForLoop,
    /// `fused=True`: one ATen kernel over all parameters (what the LibTorch backend's step
    /// calls per parameter).
    Fused,
}

impl PeerAdamW {
    fn flag(self) -> &'static str {
        match self {
            Self::ForLoop => "for-loop",
            Self::Fused => "fused",
        }
    }
}

/// The PyTorch reference script, where this source tree keeps it.
pub fn reference_script() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../benches/reference/torch_bench.py")
}

/// Runs the same networks and step in PyTorch (`python` must import torch) with `threads`
/// intra-op threads and parses its JSON lines.
pub fn pytorch_reference(
    python: &std::path::Path,
    networks: &[&str],
    image_size: u32,
    steps: usize,
    threads: usize,
    adamw: PeerAdamW,
) -> Result<Vec<Reference>, String> {
    let mut cmd = reference_command(python, networks, image_size, threads, adamw);
    cmd.args(["--steps", &steps.to_string()]);
    let out = cmd.output().map_err(|e| cannot_run(python, e))?;
    if !out.status.success() {
        return Err(format!(
            "{} {} failed ({}): {}",
            python.display(),
            reference_script().display(),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).map_err(|e| format!("bad reference line {l:?}: {e}")))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ours and the peer's alternate a turn at a time, the last turn cut to the steps asked
    /// for, and every step of both sides is timed.
    #[test]
    fn the_two_take_turns() {
        let log = std::cell::RefCell::new(Vec::new());
        let mut turns = Turns::default();
        let step = |m: u32| {
            log.borrow_mut().push("ours".to_string());
            Ok(m + 1)
        };
        let peer = |n: usize| {
            log.borrow_mut().push(format!("peer {n}"));
            let p = Phases {
                forward: 0.5 * n as f64,
                ..Phases::default()
            };
            Ok((vec![0.25; n], p))
        };
        let model = take_turns(0u32, 7, 3, step, peer, &mut turns).unwrap();
        assert_eq!(model, 8, "a warm-up step and 7 timed");
        let expected: Vec<&str> = ["ours"; 4]
            .into_iter()
            .chain(["peer 3"])
            .chain(["ours"; 3])
            .chain(["peer 3", "ours", "peer 1"])
            .collect();
        assert_eq!(*log.borrow(), expected);
        assert_eq!(turns.ours.len(), 7);
        assert_eq!(turns.peer, vec![0.25; 7]);
        assert_eq!(turns.peer_phases.forward, 3.5);
    }

    #[test]
    fn the_phases_are_the_step() {
        let r = throughput(Architecture::Compact, 32, 2).unwrap();
        let p = r.phases.expect("a BC policy's step by part");
        let parts = [p.upload, p.forward, p.backward, p.optimizer];
        assert!(parts.iter().all(|&s| s > 0.0), "{p:?}");
        // The parts are the step but for the loop and the timer reads.
        let sum: f64 = parts.iter().sum();
        assert!(
            sum <= r.seconds_per_step && sum >= 0.9 * r.seconds_per_step,
            "{p:?} against {} s/step",
            r.seconds_per_step
        );
    }
}
