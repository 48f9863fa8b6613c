//! The perception actor: one thread owns the ONNX Runtime sessions (a session runs with
//! `&mut self`) and the cache of reference features, and answers requests in order. ONNX Runtime
//! parallelises each forward pass over its intra-op threads, so one owner loses no throughput.

use std::num::NonZeroUsize;

use lru::LruCache;
use std::sync::mpsc;

use miles::vision::{self, PatchSimilarity};
use miles_proto::metrics::Mailbox;
use tokio::sync::oneshot;
use tokio_util::sync::CancellationToken;

use crate::PerceptionError;
use crate::features::{FeatureManifest, FeatureModel};

/// An RGB8 image, already decoded.
#[derive(Debug, Clone)]
pub struct Rgb {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// What to compare the live image against.
#[derive(Debug, Clone)]
pub enum Reference {
    Cached(String),
    Image(Rgb),
}

#[derive(Debug, Clone)]
pub struct CheckResult {
    pub similarity: PatchSimilarity,
    pub disturbed: bool,
    pub elapsed_ms: f64,
}

#[derive(Debug, Clone)]
pub struct Info {
    pub manifest: FeatureManifest,
    pub sha256: String,
    pub cached: usize,
    pub max_cached: usize,
}

/// Requests an actor holds before callers get RESOURCE_EXHAUSTED: a bounded queue, so a burst
/// of clients costs bounded memory (each request holds its image) and a bounded wait.
pub(crate) const QUEUE: usize = 64;

pub(crate) type Reply<T> = oneshot::Sender<Result<T, PerceptionError>>;

/// Sends an actor a request built around a reply channel and awaits the answer.
pub(crate) async fn ask<R, T>(
    tx: &mpsc::SyncSender<R>,
    mailbox: Mailbox,
    make: impl FnOnce(Reply<T>) -> R,
) -> Result<T, PerceptionError> {
    let (reply, rx) = oneshot::channel();
    tx.try_send(make(reply)).map_err(|e| match e {
        mpsc::TrySendError::Full(_) => {
            mailbox.rejected();
            PerceptionError::Busy(QUEUE)
        }
        mpsc::TrySendError::Disconnected(_) => PerceptionError::Unavailable,
    })?;
    mailbox.sent();
    rx.await.map_err(|_| PerceptionError::Unavailable)?
}

/// The feature model's mailbox in the metrics.
pub(crate) const MAILBOX: Mailbox = Mailbox("miles-perception");

enum Request {
    Info(Reply<Info>),
    SetReference(String, Rgb, Reply<(usize, f64)>),
    Delete(String, Reply<bool>),
    Check(Reference, Rgb, f64, Reply<CheckResult>),
}

#[derive(Clone)]
pub struct PerceptionHandle {
    tx: mpsc::SyncSender<Request>,
    liveness: miles_proto::server::Liveness,
}

impl PerceptionHandle {
    /// Tells when the actor thread has ended (health turns NOT_SERVING).
    pub fn liveness(&self) -> &miles_proto::server::Liveness {
        &self.liveness
    }

    /// Starts the actor thread with a loaded feature model.
    pub fn spawn(model: FeatureModel, max_cached: usize, cancel: CancellationToken) -> Self {
        let (tx, rx) = mpsc::sync_channel(crate::actor::QUEUE);
        let actor = PerceptionActor {
            rx,
            model,
            references: LruCache::new(NonZeroUsize::new(max_cached.max(1)).expect("at least 1")),
            max_cached,
            cancel,
        };
        let liveness = miles_proto::server::spawn_worker("miles-perception", move || actor.run());
        Self { tx, liveness }
    }

    async fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Request) -> Result<T, PerceptionError> {
        ask(&self.tx, MAILBOX, make).await
    }

    pub async fn info(&self) -> Result<Info, PerceptionError> {
        self.call(Request::Info).await
    }

    pub async fn set_reference(
        &self,
        id: String,
        image: Rgb,
    ) -> Result<(usize, f64), PerceptionError> {
        self.call(|r| Request::SetReference(id, image, r)).await
    }

    pub async fn delete_reference(&self, id: String) -> Result<bool, PerceptionError> {
        self.call(|r| Request::Delete(id, r)).await
    }

    pub async fn check(
        &self,
        reference: Reference,
        image: Rgb,
        threshold: f64,
    ) -> Result<CheckResult, PerceptionError> {
        self.call(|r| Request::Check(reference, image, threshold, r))
            .await
    }
}

struct PerceptionActor {
    rx: mpsc::Receiver<Request>,
    model: FeatureModel,
    /// Reference features by id; the least recently used is evicted when full. Each entry is
    /// one image's patch features (patches × dim floats), so the count bounds the bytes.
    references: LruCache<String, Vec<f32>>,
    max_cached: usize,
    cancel: CancellationToken,
}

impl PerceptionActor {
    fn run(mut self) {
        tracing::info!(model = %self.model.manifest.name, "perception ready");
        while let Ok(req) = self.rx.recv() {
            MAILBOX.taken();
            if self.cancel.is_cancelled() {
                break;
            }
            match req {
                Request::Info(r) => {
                    let _ = r.send(Ok(Info {
                        manifest: self.model.manifest.clone(),
                        sha256: self.model.manifest.sha256.clone(),
                        cached: self.references.len(),
                        max_cached: self.max_cached,
                    }));
                }
                Request::SetReference(id, img, r) => {
                    let _ = r.send(self.set_reference(id, &img));
                }
                Request::Delete(id, r) => {
                    let existed = self.references.pop(&id).is_some();
                    let _ = r.send(Ok(existed));
                }
                Request::Check(reference, img, threshold, r) => {
                    let _ = r.send(self.check(reference, &img, threshold));
                }
            }
        }
    }

    fn set_reference(&mut self, id: String, img: &Rgb) -> Result<(usize, f64), PerceptionError> {
        let (features, ms) = self.model.extract(img.width, img.height, &img.data)?;
        let patches = features.len() / self.model.manifest.output.dim;
        self.references.put(id, features);
        Ok((patches, ms))
    }

    /// MILES Algorithm 5 on one pair of images.
    fn check(
        &mut self,
        reference: Reference,
        img: &Rgb,
        threshold: f64,
    ) -> Result<CheckResult, PerceptionError> {
        let dim = self.model.manifest.output.dim;
        let (live, mut ms) = self.model.extract(img.width, img.height, &img.data)?;
        let owned;
        let reference: &[f32] = match reference {
            Reference::Cached(id) => self.references.get(&id).ok_or_else(|| {
                PerceptionError::NotFound(format!(
                    "no reference with id {id:?}; call SetReference first"
                ))
            })?,
            Reference::Image(r) => {
                let (f, t) = self.model.extract(r.width, r.height, &r.data)?;
                ms += t;
                owned = f;
                &owned
            }
        };
        let similarity = vision::patch_similarity(reference, &live, dim, threshold)?;
        Ok(CheckResult {
            disturbed: similarity.disturbed(),
            similarity,
            elapsed_ms: ms,
        })
    }
}
