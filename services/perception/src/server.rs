//! The gRPC edge of perception: decodes and checks images, forwards to the actor, maps errors to
//! status codes in one place ([`status`]).

use std::path::PathBuf;
use tonic::server::NamedService;
use tonic::service::Routes;

use miles_proto::security::Security;
use miles_proto::v1::{
    self,
    perception_server::{Perception, PerceptionServer},
};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};

use miles_store::remote::Remote;

use crate::actor::{PerceptionHandle, Reference, Rgb};
use crate::features::FeatureModel;
use crate::policy_actor::{ModelEntry, PolicyHandle};
use crate::{PerceptionError, runtime};

/// The int8 DINO backbone at 112² (8×8 patches), cut after 8 of its 12 blocks: a quarter of the
/// 168² model's time per check, and the widest margin around θ of the models calibrated
/// (docs/benchmarks.md#smaller-feature-models-fewer-patches-fewer-blocks).
pub const DEFAULT_FEATURE_MODEL: &str = "dino-int8-112-b8";
/// The MILES paper's similarity threshold θ.
pub const DEFAULT_THRESHOLD: f64 = 0.94;
/// Images larger than this are refused rather than resampled.
pub const MAX_IMAGE_SIDE: u32 = 2048;
/// Largest message: a check with two raw RGB8 images of the largest size, plus headroom.
pub const MAX_MESSAGE_BYTES: usize =
    2 * (MAX_IMAGE_SIDE as usize * MAX_IMAGE_SIDE as usize * 3) + 1024 * 1024;

#[derive(Debug, Clone)]
pub struct PerceptionConfig {
    /// Directory with `onnxruntime/` and `dino/manifest.json` (scripts/fetch-models.sh fills it).
    pub models: PathBuf,
    /// Feature model directory under `models`: `dino-int8-112-b8` by default (int8 at 112², 8
    /// blocks), `dino-int8-168` (int8 at 168²), `dino-int8` (int8 at 224²) or `dino` (fp32 at 224²).
    pub feature_model: String,
    /// ONNX Runtime intra-op threads per session.
    pub threads: usize,
    pub max_cached_references: usize,
    /// Most policy sessions kept at once (the least recently used is evicted beyond it).
    pub max_sessions: usize,
    /// An object store holding the policy registry (`<url>/policies/<name>/<version>/`): its
    /// versions are brought into `<models>/policies` when models are listed or loaded, so a
    /// version published there (by a daemon elsewhere) is loaded by `LoadModel(name, 0)`.
    pub registry: Option<Remote>,
    /// ONNX Runtime's per-operator profile of the feature model's session, written under this
    /// prefix when the service stops (`<prefix>_<timestamp>.json`); off by default.
    pub ort_profile: Option<PathBuf>,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        Self {
            models: default_models_dir(),
            feature_model: DEFAULT_FEATURE_MODEL.into(),
            threads: 2,
            max_cached_references: 4096,
            max_sessions: 1024,
            registry: None,
            ort_profile: None,
        }
    }
}

/// `$MILES_MODELS`, else `.cache/models` under the workspace this binary was built from.
pub fn default_models_dir() -> PathBuf {
    std::env::var_os("MILES_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../.cache/models"))
        })
}

/// The one place where perception errors become gRPC status codes.
pub fn status(e: PerceptionError) -> Status {
    match e {
        PerceptionError::InvalidArgument(m) => Status::invalid_argument(m),
        PerceptionError::NotFound(m) => Status::not_found(m),
        PerceptionError::Setup(m) => Status::failed_precondition(m),
        PerceptionError::Runtime(m) => Status::internal(m),
        PerceptionError::Unavailable => Status::unavailable("the perception service has shut down"),
        e @ PerceptionError::Busy(_) => Status::resource_exhausted(e.to_string()),
    }
}

/// The loaded service: the feature-model actor, the policy actor, where ONNX Runtime came from,
/// and the object store the policy registry is mirrored from (if any).
#[derive(Clone)]
pub struct Loaded {
    pub features: PerceptionHandle,
    pub policies: PolicyHandle,
    pub library: PathBuf,
    pub registry: Option<RegistryMirror>,
}

/// The policy registry in an object store and the local registry it fills.
#[derive(Clone, Debug)]
pub struct RegistryMirror {
    pub remote: Remote,
    pub local: PathBuf,
}

impl RegistryMirror {
    /// Brings the store's versions of `name` (every policy's when None) that the local
    /// registry lacks into it.
    async fn sync(&self, name: Option<&str>) -> Result<(), Status> {
        let names = match name {
            Some(n) => vec![n.to_string()],
            None => self.remote.policy_names().await.map_err(unavailable)?,
        };
        for n in names {
            // Only names that stay a directory of the local registry (the actor refuses others).
            let plain = n
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
            if n.is_empty() || n.starts_with('.') || !plain {
                continue;
            }
            let got = self
                .remote
                .pull_policy(&self.local, &n)
                .await
                .map_err(unavailable)?;
            if !got.is_empty() {
                tracing::info!(name = n, versions = ?got, store = self.remote.url(), "policy versions fetched");
            }
        }
        Ok(())
    }
}

fn unavailable(e: miles_store::StoreError) -> Status {
    Status::unavailable(format!("the policy registry's store: {e}"))
}

/// Loads the runtime and the feature model and starts the policy registry; fails with a message
/// naming the fix.
pub fn load(
    config: &PerceptionConfig,
    cancel: CancellationToken,
) -> Result<Loaded, PerceptionError> {
    let library = runtime::find_library(&config.models)?;
    let env = runtime::environment(&library)?;
    let manifest = config
        .models
        .join(&config.feature_model)
        .join("manifest.json");
    let model = FeatureModel::load_profiled(
        &env,
        &manifest,
        config.threads,
        config.ort_profile.as_deref(),
    )?;
    let registry = config.registry.clone().map(|remote| RegistryMirror {
        remote,
        local: config.models.join("policies"),
    });
    Ok(Loaded {
        features: PerceptionHandle::spawn(model, config.max_cached_references, cancel),
        policies: PolicyHandle::spawn(
            env,
            config.models.join("policies"),
            config.threads,
            config.max_sessions,
        ),
        library,
        registry,
    })
}

/// Serves `miles.v1.Perception` (+ health, reflection) on `listener` until `shutdown`.
pub async fn serve(
    listener: TcpListener,
    loaded: Loaded,
    security: Security,
    shutdown: CancellationToken,
) -> Result<(), tonic::transport::Error> {
    let workers = vec![
        loaded.features.liveness().ended(),
        loaded.policies.liveness().ended(),
    ];
    let svc = PerceptionService {
        handle: loaded.features,
        policies: loaded.policies,
        library: loaded.library,
        registry: loaded.registry,
    };
    tracing::info!("miles-perception serving");
    let services = Routes::new(
        PerceptionServer::new(svc)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
    );
    let names = [PerceptionServer::<PerceptionService>::NAME];
    miles_proto::server::serve(
        listener,
        services,
        &names,
        &security,
        workers,
        shutdown.cancelled_owned(),
    )
    .await
}

/// The request metadata key a client may set to keep its reference ids apart from others'.
pub const CLIENT_METADATA: &str = "x-miles-client";

/// Whose references these are: the client certificate's fingerprint under mutual TLS (a
/// client cannot read or overwrite another's), else the `x-miles-client` metadata (cooperating
/// clients keep their ids apart), else the shared space.
fn client_namespace<T>(req: &Request<T>) -> String {
    use sha2::Digest;
    if let Some(cert) = req.peer_certs().as_deref().and_then(|c| c.first()) {
        let d = sha2::Sha256::digest(cert.as_ref());
        return format!(
            "cert:{}",
            d.iter()
                .take(12)
                .map(|b| format!("{b:02x}"))
                .collect::<String>()
        );
    }
    match req
        .metadata()
        .get(CLIENT_METADATA)
        .and_then(|v| v.to_str().ok())
    {
        Some(c) if !c.is_empty() && c.len() <= 64 => format!("client:{c}"),
        _ => String::new(),
    }
}

/// A reference id inside its client's namespace.
fn scoped(namespace: &str, id: &str) -> String {
    if namespace.is_empty() {
        id.to_string()
    } else {
        format!("{namespace}/{id}")
    }
}

#[derive(Clone)]
struct PerceptionService {
    handle: PerceptionHandle,
    policies: PolicyHandle,
    library: PathBuf,
    registry: Option<RegistryMirror>,
}

fn entry_to_pb(e: ModelEntry) -> v1::ModelEntry {
    v1::ModelEntry {
        name: e.name,
        versions: e.versions,
        active_version: e.active.unwrap_or(0),
        description: e.description,
    }
}

/// Decodes a wire image (RGB8 or PNG) into RGB8, with messages that say what is wrong.
pub fn decode(field: &str, img: Option<&v1::Image>) -> Result<Rgb, Status> {
    let img = img.ok_or_else(|| Status::invalid_argument(format!("{field} is missing")))?;
    let (w, h) = (img.width, img.height);
    let rgb = match v1::ImageEncoding::try_from(img.encoding) {
        Ok(v1::ImageEncoding::Rgb8) | Ok(v1::ImageEncoding::Unspecified) => {
            if w == 0 || h == 0 || w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
                return Err(Status::invalid_argument(format!(
                    "{field}: {w}x{h} is not a usable size (1..={MAX_IMAGE_SIDE} per side)"
                )));
            }
            let expected = (w as usize) * (h as usize) * 3;
            if img.data.len() != expected {
                return Err(Status::invalid_argument(format!(
                    "{field}: an RGB8 image of {w}x{h} needs {expected} bytes, got {}",
                    img.data.len()
                )));
            }
            Rgb {
                width: w,
                height: h,
                data: img.data.clone(),
            }
        }
        Ok(v1::ImageEncoding::Png) => decode_png(field, &img.data)?,
        Err(_) => {
            return Err(Status::invalid_argument(format!(
                "{field}.encoding = {} is not an ImageEncoding (1 RGB8, 2 PNG)",
                img.encoding
            )));
        }
    };
    if rgb.width < 14 || rgb.height < 14 {
        return Err(Status::invalid_argument(format!(
            "{field}: {}x{} is smaller than one 14-pixel ViT patch",
            rgb.width, rgb.height
        )));
    }
    Ok(rgb)
}

fn decode_png(field: &str, bytes: &[u8]) -> Result<Rgb, Status> {
    let (data, width, height) = miles::codec::decode_png_within(bytes, MAX_IMAGE_SIDE)
        .map_err(|e| Status::invalid_argument(format!("{field}: undecodable PNG: {e}")))?;
    Ok(Rgb {
        width,
        height,
        data,
    })
}

fn check_id(id: &str) -> Result<(), Status> {
    if id.is_empty() || id.len() > 256 {
        return Err(Status::invalid_argument(
            "reference id must be 1..=256 bytes",
        ));
    }
    Ok(())
}

#[tonic::async_trait]
impl Perception for PerceptionService {
    async fn get_perception_info(
        &self,
        _: Request<v1::GetPerceptionInfoRequest>,
    ) -> Result<Response<v1::PerceptionInfo>, Status> {
        let i = self.handle.info().await.map_err(status)?;
        let m = &i.manifest;
        Ok(Response::new(v1::PerceptionInfo {
            feature_model: Some(v1::FeatureModelInfo {
                name: m.name.clone(),
                description: m.description.clone(),
                input_size: m.input.size,
                patches: m.patches() as u32,
                dim: m.output.dim as u32,
                sha256: i.sha256,
            }),
            cached_references: i.cached as u32,
            max_cached_references: i.max_cached as u32,
            onnxruntime_library: self.library.display().to_string(),
        }))
    }

    async fn set_reference(
        &self,
        req: Request<v1::SetReferenceRequest>,
    ) -> Result<Response<v1::SetReferenceResponse>, Status> {
        let ns = client_namespace(&req);
        let r = req.into_inner();
        check_id(&r.id)?;
        let img = decode("image", r.image.as_ref())?;
        let (patches, ms) = self
            .handle
            .set_reference(scoped(&ns, &r.id), img)
            .await
            .map_err(status)?;
        Ok(Response::new(v1::SetReferenceResponse {
            id: r.id,
            patches: patches as u32,
            elapsed_ms: ms,
        }))
    }

    async fn delete_reference(
        &self,
        req: Request<v1::DeleteReferenceRequest>,
    ) -> Result<Response<v1::DeleteReferenceResponse>, Status> {
        let ns = client_namespace(&req);
        let existed = self
            .handle
            .delete_reference(scoped(&ns, &req.into_inner().id))
            .await
            .map_err(status)?;
        Ok(Response::new(v1::DeleteReferenceResponse { existed }))
    }

    async fn check_disturbance(
        &self,
        req: Request<v1::CheckDisturbanceRequest>,
    ) -> Result<Response<v1::DisturbanceCheck>, Status> {
        let ns = client_namespace(&req);
        let r = req.into_inner();
        let threshold = if r.threshold == 0.0 {
            DEFAULT_THRESHOLD
        } else if r.threshold.is_finite() && (-1.0..=1.0).contains(&r.threshold) {
            r.threshold
        } else {
            return Err(Status::invalid_argument(format!(
                "threshold = {} is out of range: a cosine similarity in [-1, 1] (0 = {DEFAULT_THRESHOLD})",
                r.threshold
            )));
        };
        let reference = match r.reference {
            Some(v1::check_disturbance_request::Reference::ReferenceId(id)) => {
                check_id(&id)?;
                Reference::Cached(scoped(&ns, &id))
            }
            Some(v1::check_disturbance_request::Reference::ReferenceImage(img)) => {
                Reference::Image(decode("reference_image", Some(&img))?)
            }
            None => {
                return Err(Status::invalid_argument(
                    "set reference_id or reference_image",
                ));
            }
        };
        let img = decode("image", r.image.as_ref())?;
        let c = self
            .handle
            .check(reference, img, threshold)
            .await
            .map_err(status)?;
        let s = c.similarity;
        Ok(Response::new(v1::DisturbanceCheck {
            mean_similarity: s.mean,
            min_similarity: s.min,
            p05_similarity: s.p05,
            fraction_below_threshold: s.fraction_below,
            threshold: s.threshold,
            disturbed: c.disturbed,
            patches: s.patches as u32,
            elapsed_ms: c.elapsed_ms,
        }))
    }

    async fn list_models(
        &self,
        _: Request<v1::ListModelsRequest>,
    ) -> Result<Response<v1::ListModelsResponse>, Status> {
        if let Some(r) = &self.registry {
            r.sync(None).await?;
        }
        let models = self.policies.list().await.map_err(status)?;
        Ok(Response::new(v1::ListModelsResponse {
            models: models.into_iter().map(entry_to_pb).collect(),
        }))
    }

    async fn load_model(
        &self,
        req: Request<v1::LoadModelRequest>,
    ) -> Result<Response<v1::ModelEntry>, Status> {
        let r = req.into_inner();
        if let Some(m) = &self.registry {
            m.sync(Some(&r.name)).await?;
        }
        let e = self
            .policies
            .load(r.name, r.version)
            .await
            .map_err(status)?;
        Ok(Response::new(entry_to_pb(e)))
    }

    async fn unload_model(
        &self,
        req: Request<v1::UnloadModelRequest>,
    ) -> Result<Response<v1::UnloadModelResponse>, Status> {
        let was_loaded = self
            .policies
            .unload(req.into_inner().name)
            .await
            .map_err(status)?;
        Ok(Response::new(v1::UnloadModelResponse { was_loaded }))
    }

    async fn create_session(
        &self,
        req: Request<v1::CreateSessionRequest>,
    ) -> Result<Response<v1::PolicySession>, Status> {
        let s = self
            .policies
            .create_session(req.into_inner().model)
            .await
            .map_err(status)?;
        Ok(Response::new(v1::PolicySession {
            session_id: s.id,
            model: s.model,
            version: s.version,
        }))
    }

    async fn act(&self, req: Request<v1::ActRequest>) -> Result<Response<v1::ActResponse>, Status> {
        let r = req.into_inner();
        let obs = r
            .observation
            .ok_or_else(|| Status::invalid_argument("observation is missing"))?;
        let img = decode("observation.wrist_rgb", obs.wrist_rgb.as_ref())?;
        let state = obs
            .state
            .ok_or_else(|| Status::invalid_argument("observation.state is missing"))?;
        let w = state
            .wrench
            .as_ref()
            .ok_or_else(|| Status::invalid_argument("observation.state.wrench is missing"))?;
        let v = |x: Option<&v1::Vec3>, f: &str| -> Result<[f64; 3], Status> {
            let x = x.ok_or_else(|| {
                Status::invalid_argument(format!("observation.state.wrench.{f} is missing"))
            })?;
            miles::validate::vector3(&format!("observation.state.wrench.{f}"), [x.x, x.y, x.z])
                .map(|v| [v.x, v.y, v.z])
                .map_err(|e| Status::invalid_argument(e.to_string()))
        };
        let (f, t) = (
            v(w.force.as_ref(), "force")?,
            v(w.torque.as_ref(), "torque")?,
        );
        let wrench = [f[0], f[1], f[2], t[0], t[1], t[2]];
        let out = self
            .policies
            .act(r.session_id, img, wrench)
            .await
            .map_err(status)?;
        Ok(Response::new(v1::ActResponse {
            delta: Some(miles_proto::pose_to_pb(&out.delta)),
            gripper: miles_proto::gripper_to_pb(out.gripper) as i32,
            raw: out.raw,
            step: out.step,
            elapsed_ms: out.elapsed_ms,
            stage_probabilities: out.stage_probabilities,
            reached_probability: out.reached_probability,
            keypoints: out.keypoints,
        }))
    }

    async fn reset_session(
        &self,
        req: Request<v1::SessionRequest>,
    ) -> Result<Response<v1::ResetSessionResponse>, Status> {
        self.policies
            .reset(req.into_inner().session_id)
            .await
            .map_err(status)?;
        Ok(Response::new(v1::ResetSessionResponse {}))
    }

    async fn close_session(
        &self,
        req: Request<v1::SessionRequest>,
    ) -> Result<Response<v1::CloseSessionResponse>, Status> {
        let existed = self
            .policies
            .close(req.into_inner().session_id)
            .await
            .map_err(status)?;
        Ok(Response::new(v1::CloseSessionResponse { existed }))
    }
}
