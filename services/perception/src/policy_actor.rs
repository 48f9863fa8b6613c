//! The policy actor: owns every loaded policy and every client session (with its recurrent
//! state). Loading a new version of a name swaps it in for new sessions without a restart;
//! sessions already open keep the version they started with until they close.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::mpsc;

use miles::robot::Gripper;
use miles::se3::Pose;
use ort::environment::Environment;

use crate::PerceptionError;
use crate::actor::{Reply, Rgb, ask};
use crate::policy::{PolicyModel, PolicyOutput, manifest_path, scan_registry};
use miles_proto::metrics::Mailbox;

#[derive(Debug, Clone)]
pub struct ModelEntry {
    pub name: String,
    pub versions: Vec<u32>,
    /// The version new sessions get, if loaded.
    pub active: Option<u32>,
    pub description: String,
}

#[derive(Debug, Clone)]
pub struct SessionInfo {
    pub id: u64,
    pub model: String,
    pub version: u32,
}

#[derive(Debug, Clone)]
pub struct ActOutput {
    pub delta: Pose,
    pub gripper: Gripper,
    pub raw: Vec<f32>,
    pub elapsed_ms: f64,
    /// Steps taken by this session since it was created or reset.
    pub step: u64,
    /// Self-Replay models only (empty / `None` for MILES policies).
    pub stage_probabilities: Vec<f32>,
    pub reached_probability: Option<f32>,
    pub keypoints: Vec<f32>,
}

enum Request {
    List(Reply<Vec<ModelEntry>>),
    Load(String, u32, Reply<ModelEntry>),
    Unload(String, Reply<bool>),
    Create(String, Reply<SessionInfo>),
    Act(u64, Rgb, [f64; 6], Reply<ActOutput>),
    Reset(u64, Reply<()>),
    Close(u64, Reply<bool>),
}

/// The policies' mailbox in the metrics.
const MAILBOX: Mailbox = Mailbox("miles-policies");

#[derive(Clone)]
pub struct PolicyHandle {
    tx: mpsc::SyncSender<Request>,
    liveness: miles_proto::server::Liveness,
}

impl PolicyHandle {
    /// Tells when the actor thread has ended (health turns NOT_SERVING).
    pub fn liveness(&self) -> &miles_proto::server::Liveness {
        &self.liveness
    }

    pub fn spawn(env: Environment, registry: PathBuf, threads: usize, max_sessions: usize) -> Self {
        let (tx, rx) = mpsc::sync_channel(crate::actor::QUEUE);
        let actor = PolicyActor {
            rx,
            env,
            registry,
            threads,
            max_sessions,
            models: HashMap::new(),
            active: HashMap::new(),
            sessions: HashMap::new(),
            clock: 0,
        };
        let liveness = miles_proto::server::spawn_worker("miles-policies", move || actor.run());
        Self { tx, liveness }
    }

    async fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Request) -> Result<T, PerceptionError> {
        ask(&self.tx, MAILBOX, make).await
    }

    pub async fn list(&self) -> Result<Vec<ModelEntry>, PerceptionError> {
        self.call(Request::List).await
    }
    /// Loads `version` of `name` (0 = the newest) and makes it the active version.
    pub async fn load(&self, name: String, version: u32) -> Result<ModelEntry, PerceptionError> {
        self.call(|r| Request::Load(name, version, r)).await
    }
    pub async fn unload(&self, name: String) -> Result<bool, PerceptionError> {
        self.call(|r| Request::Unload(name, r)).await
    }
    pub async fn create_session(&self, name: String) -> Result<SessionInfo, PerceptionError> {
        self.call(|r| Request::Create(name, r)).await
    }
    pub async fn act(
        &self,
        id: u64,
        image: Rgb,
        wrench: [f64; 6],
    ) -> Result<ActOutput, PerceptionError> {
        self.call(|r| Request::Act(id, image, wrench, r)).await
    }
    pub async fn reset(&self, id: u64) -> Result<(), PerceptionError> {
        self.call(|r| Request::Reset(id, r)).await
    }
    pub async fn close(&self, id: u64) -> Result<bool, PerceptionError> {
        self.call(|r| Request::Close(id, r)).await
    }
}

struct ClientSession {
    model: String,
    version: u32,
    state: Vec<Vec<f32>>,
    step: u64,
    last_used: u64,
}

struct PolicyActor {
    rx: mpsc::Receiver<Request>,
    env: Environment,
    registry: PathBuf,
    threads: usize,
    max_sessions: usize,
    /// Loaded models by (name, version).
    models: HashMap<(String, u32), PolicyModel>,
    /// The version new sessions of a name get.
    active: HashMap<String, u32>,
    sessions: HashMap<u64, ClientSession>,
    clock: u64,
}

fn check_name(name: &str) -> Result<(), PerceptionError> {
    let ok = !name.is_empty()
        && name.len() <= 128
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        && !name.starts_with('.');
    if ok {
        Ok(())
    } else {
        Err(PerceptionError::InvalidArgument(format!(
            "model name {name:?} must be 1..=128 characters of [A-Za-z0-9-_.], not starting with '.'"
        )))
    }
}

impl PolicyActor {
    fn run(mut self) {
        while let Ok(req) = self.rx.recv() {
            MAILBOX.taken();
            match req {
                Request::List(r) => {
                    let _ = r.send(Ok(self.list()));
                }
                Request::Load(name, version, r) => {
                    let _ = r.send(self.load(&name, version));
                }
                Request::Unload(name, r) => {
                    let existed = self.active.remove(&name).is_some();
                    self.collect_unused();
                    let _ = r.send(Ok(existed));
                }
                Request::Create(name, r) => {
                    let _ = r.send(self.create(&name));
                }
                Request::Act(id, img, wrench, r) => {
                    let _ = r.send(self.act(id, &img, &wrench));
                }
                Request::Reset(id, r) => {
                    let res = match self.sessions.get_mut(&id) {
                        Some(s) => {
                            let model = &self.models[&(s.model.clone(), s.version)];
                            s.state = model.initial_state();
                            s.step = 0;
                            Ok(())
                        }
                        None => Err(unknown_session(id)),
                    };
                    let _ = r.send(res);
                }
                Request::Close(id, r) => {
                    let existed = self.sessions.remove(&id).is_some();
                    self.collect_unused();
                    let _ = r.send(Ok(existed));
                }
            }
        }
    }

    fn entry(&self, name: &str, versions: Vec<u32>) -> ModelEntry {
        let active = self.active.get(name).copied();
        let description = active
            .and_then(|v| self.models.get(&(name.to_string(), v)))
            .map(|m| m.manifest.description.clone())
            .unwrap_or_default();
        ModelEntry {
            name: name.to_string(),
            versions,
            active,
            description,
        }
    }

    fn list(&self) -> Vec<ModelEntry> {
        scan_registry(&self.registry)
            .into_iter()
            .map(|(name, versions)| self.entry(&name, versions))
            .collect()
    }

    fn load(&mut self, name: &str, version: u32) -> Result<ModelEntry, PerceptionError> {
        check_name(name)?;
        let versions = scan_registry(&self.registry)
            .into_iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| {
                PerceptionError::NotFound(format!(
                    "no policy named {name:?} in the registry {}",
                    self.registry.display()
                ))
            })?;
        let version = if version == 0 {
            *versions.last().expect("non-empty")
        } else {
            version
        };
        if !versions.contains(&version) {
            return Err(PerceptionError::NotFound(format!(
                "policy {name:?} has no version {version}; available: {versions:?}"
            )));
        }
        let key = (name.to_string(), version);
        if !self.models.contains_key(&key) {
            let path = manifest_path(&self.registry, name, version);
            let model = PolicyModel::load(&self.env, &path, self.threads)?;
            tracing::info!(name, version, "policy loaded");
            self.models.insert(key, model);
        }
        self.active.insert(name.to_string(), version);
        self.collect_unused();
        Ok(self.entry(name, versions))
    }

    /// Drops loaded versions that are neither active nor used by a session.
    fn collect_unused(&mut self) {
        let sessions = &self.sessions;
        let active = &self.active;
        self.models.retain(|(name, v), _| {
            active.get(name) == Some(v)
                || sessions
                    .values()
                    .any(|s| &s.model == name && s.version == *v)
        });
    }

    fn create(&mut self, name: &str) -> Result<SessionInfo, PerceptionError> {
        let version = *self.active.get(name).ok_or_else(|| {
            PerceptionError::NotFound(format!(
                "policy {name:?} is not loaded; call LoadModel first"
            ))
        })?;
        if self.sessions.len() >= self.max_sessions {
            // Evict the session unused for longest.
            if let Some((&old, _)) = self.sessions.iter().min_by_key(|(_, s)| s.last_used) {
                self.sessions.remove(&old);
            }
        }
        let model = &self.models[&(name.to_string(), version)];
        // Random, not sequential: a session id is all another client would need to drive or
        // close it. 53 bits, so JSON clients read it exactly.
        let id = loop {
            let id = rand::random::<u64>() >> 11;
            if id != 0 && !self.sessions.contains_key(&id) {
                break id;
            }
        };
        self.clock += 1;
        self.sessions.insert(
            id,
            ClientSession {
                model: name.to_string(),
                version,
                state: model.initial_state(),
                step: 0,
                last_used: self.clock,
            },
        );
        Ok(SessionInfo {
            id,
            model: name.to_string(),
            version,
        })
    }

    fn act(&mut self, id: u64, img: &Rgb, wrench: &[f64; 6]) -> Result<ActOutput, PerceptionError> {
        self.clock += 1;
        let s = self
            .sessions
            .get_mut(&id)
            .ok_or_else(|| unknown_session(id))?;
        let model = self
            .models
            .get_mut(&(s.model.clone(), s.version))
            .expect("a session's model stays loaded");
        let PolicyOutput {
            raw,
            delta,
            gripper,
            elapsed_ms,
            stage_probabilities,
            reached_probability,
            keypoints,
        } = model.step(img, wrench, &mut s.state)?;
        s.step += 1;
        s.last_used = self.clock;
        Ok(ActOutput {
            delta,
            gripper,
            raw,
            elapsed_ms,
            step: s.step,
            stage_probabilities,
            reached_probability,
            keypoints,
        })
    }
}

fn unknown_session(id: u64) -> PerceptionError {
    PerceptionError::NotFound(format!(
        "no policy session {id}; call CreateSession (sessions are per client and not kept across restarts)"
    ))
}
