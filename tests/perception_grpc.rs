//! End-to-end tests of miles-perception over loopback gRPC with the real DINO model and a real
//! ONNX policy (built by scripts/make_test_policy.py), against ONNX Runtime called directly.

use std::sync::OnceLock;

use miles::robot::ImageEncoding;
use miles::vision::{Preprocess, preprocess_rgb8};
use miles_perception::policy::PolicyManifest;
use miles_perception::server::{Loaded, PerceptionConfig, default_models_dir, load, serve};
use miles_proto::v1::{self, perception_client::PerceptionClient};
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::tasks::TaskKind;
use miles_robot_sim::world::RobotConfig;
use tokio_util::sync::CancellationToken;
use tonic::Code;
use tonic::transport::Channel;

/// The models load once per process (ONNX Runtime allows one environment); each test serves them
/// on its own port and runtime.
fn loaded() -> Loaded {
    static LOADED: OnceLock<Loaded> = OnceLock::new();
    LOADED
        .get_or_init(|| {
            load(&PerceptionConfig::default(), CancellationToken::new())
                .unwrap_or_else(|e| panic!("{e}"))
        })
        .clone()
}

struct Server {
    client: PerceptionClient<Channel>,
    cancel: CancellationToken,
}

impl Drop for Server {
    fn drop(&mut self) {
        self.cancel.cancel();
    }
}

async fn start() -> Server {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let cancel = CancellationToken::new();
    tokio::spawn(serve(
        listener,
        loaded(),
        Default::default(),
        cancel.clone(),
    ));
    let client = PerceptionClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    Server { client, cancel }
}

fn rgb(o: &miles::Observation) -> v1::Image {
    miles_proto::image_to_pb(&o.wrist_rgb)
}

fn scene(task: TaskKind, seed: u64) -> Episode {
    Episode::reset(task, seed, Variation::default(), RobotConfig::default())
}

fn knock_bottle(ep: &mut Episode) {
    let bottle = ep.world.object_index("bottle").unwrap();
    let body = ep.world.objects[bottle].body;
    let rb = &mut ep.world.phys.bodies[body];
    let top = rb.position().translation + rapier3d::math::Vector::new(0.0, 0.0, 0.1);
    rb.apply_impulse_at_point(rapier3d::math::Vector::new(0.0, 0.02, 0.0), top, true);
    ep.world.run_for(1.5);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn disturbance_checks_with_a_cached_reference() {
    let mut s = start().await;
    let info = s
        .client
        .get_perception_info(v1::GetPerceptionInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    let fm = info.feature_model.unwrap();
    assert_eq!((fm.patches, fm.dim, fm.input_size), (64, 384, 112));

    let mut ep = scene(TaskKind::PickAndPlace, 5);
    let demo = ep.capture(224, ImageEncoding::Rgb8);
    let r = s
        .client
        .set_reference(v1::SetReferenceRequest {
            id: "demo/k=0".into(),
            image: Some(rgb(&demo)),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.patches, 64);

    let check = |image: v1::Image| v1::CheckDisturbanceRequest {
        reference: Some(v1::check_disturbance_request::Reference::ReferenceId(
            "demo/k=0".into(),
        )),
        image: Some(image),
        threshold: 0.0,
    };
    let same = s
        .client
        .check_disturbance(check(rgb(&demo)))
        .await
        .unwrap()
        .into_inner();
    assert!((same.mean_similarity - 1.0).abs() < 1e-5, "{same:?}");
    assert!(!same.disturbed);
    assert_eq!(same.threshold, 0.94);

    // The same scene as PNG, at another size: still the same scene.
    let png = ep.capture(128, ImageEncoding::Png);
    let p = s
        .client
        .check_disturbance(check(rgb(&png)))
        .await
        .unwrap()
        .into_inner();
    assert!(!p.disturbed && p.mean_similarity > 0.95, "{p:?}");

    knock_bottle(&mut ep);
    assert!(ep.ground_truth().disturbed, "the bottle is down");
    let knocked = ep.capture(224, ImageEncoding::Rgb8);
    let k = s
        .client
        .check_disturbance(check(rgb(&knocked)))
        .await
        .unwrap()
        .into_inner();
    assert!(k.disturbed, "{k:?}");
    assert!(k.fraction_below_threshold > 0.2 && k.min_similarity < k.p05_similarity);

    // A reference sent along instead of cached.
    let inline = s
        .client
        .check_disturbance(v1::CheckDisturbanceRequest {
            reference: Some(v1::check_disturbance_request::Reference::ReferenceImage(
                rgb(&demo),
            )),
            image: Some(rgb(&knocked)),
            threshold: 0.5,
        })
        .await
        .unwrap()
        .into_inner();
    assert!((inline.mean_similarity - k.mean_similarity).abs() < 1e-5);
    assert_eq!(inline.threshold, 0.5);

    // Concurrent clients.
    let mut tasks = Vec::new();
    for _ in 0..4 {
        let mut c = s.client.clone();
        let req = check(rgb(&demo));
        tasks.push(tokio::spawn(async move { c.check_disturbance(req).await }));
    }
    for t in tasks {
        assert!(!t.await.unwrap().unwrap().into_inner().disturbed);
    }
    // A client naming its own namespace (x-miles-client) does not see the shared one's ids.
    let mut other = tonic::Request::new(check(rgb(&demo)));
    other
        .metadata_mut()
        .insert("x-miles-client", "daemon-b".parse().unwrap());
    let e = s.client.check_disturbance(other).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
    assert!(
        s.client
            .delete_reference(v1::DeleteReferenceRequest {
                id: "demo/k=0".into()
            })
            .await
            .unwrap()
            .into_inner()
            .existed
    );
    let gone = s
        .client
        .check_disturbance(check(rgb(&demo)))
        .await
        .unwrap_err();
    assert_eq!(gone.code(), Code::NotFound, "{gone:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_images_and_arguments_get_clear_status_codes() {
    let mut s = start().await;
    let bad = |image: v1::Image, threshold: f64| {
        let mut c = s.client.clone();
        async move {
            c.check_disturbance(v1::CheckDisturbanceRequest {
                reference: Some(v1::check_disturbance_request::Reference::ReferenceImage(
                    image.clone(),
                )),
                image: Some(image),
                threshold,
            })
            .await
            .unwrap_err()
        }
    };
    let png = |data: Vec<u8>| v1::Image {
        width: 0,
        height: 0,
        encoding: v1::ImageEncoding::Png as i32,
        data,
    };
    let e = bad(png(b"\x89PNG\r\n\x1a\nnot really".to_vec()), 0.0).await;
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("undecodable PNG"), "{}", e.message());
    let short = v1::Image {
        width: 64,
        height: 64,
        encoding: v1::ImageEncoding::Rgb8 as i32,
        data: vec![0; 100],
    };
    let e = bad(short, 0.0).await;
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message().contains("needs 12288 bytes, got 100"),
        "{}",
        e.message()
    );
    let tiny = v1::Image {
        width: 8,
        height: 8,
        encoding: v1::ImageEncoding::Rgb8 as i32,
        data: vec![0; 192],
    };
    assert!(bad(tiny, 0.0).await.message().contains("14-pixel"));
    let ok = v1::Image {
        width: 64,
        height: 64,
        encoding: v1::ImageEncoding::Rgb8 as i32,
        data: vec![90; 64 * 64 * 3],
    };
    let e = bad(ok.clone(), 3.0).await;
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("threshold"));
    let e = s
        .client
        .check_disturbance(v1::CheckDisturbanceRequest {
            reference: None,
            image: Some(ok),
            threshold: 0.0,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let e = s
        .client
        .set_reference(v1::SetReferenceRequest {
            id: String::new(),
            image: None,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
}

/// Runs the policy directly through ONNX Runtime, threading the LSTM state by hand.
struct Direct {
    session: ort::session::Session,
    manifest: PolicyManifest,
    h: Vec<f32>,
    c: Vec<f32>,
}

impl Direct {
    fn new(version: u32) -> Self {
        let dir = default_models_dir()
            .join("policies/test-compact")
            .join(version.to_string());
        let manifest = miles_perception::policy::read_manifest(&dir.join("policy.json")).unwrap();
        let lib = miles_perception::runtime::find_library(&default_models_dir()).unwrap();
        let env = miles_perception::runtime::environment(&lib).unwrap();
        let session = ort::session::Session::builder(&env)
            .unwrap()
            .commit_from_file(dir.join("policy.onnx"))
            .unwrap();
        let n = manifest.state[0].shape.iter().product();
        Self {
            session,
            manifest,
            h: vec![0.0; n],
            c: vec![0.0; n],
        }
    }

    fn step(&mut self, o: &miles::Observation) -> Vec<f32> {
        let m = &self.manifest;
        let pre = Preprocess {
            size: m.image.size,
            resize: m.image.resize,
            mean: m.image.mean,
            std: m.image.std,
        };
        let img = preprocess_rgb8(
            o.wrist_rgb.width,
            o.wrist_rgb.height,
            &o.wrist_rgb.data,
            &pre,
        )
        .unwrap();
        let w = o.state.wrench.to_array();
        let wn: Vec<f32> = (0..6)
            .map(|i| {
                (w[i] as f32 - m.wrench.as_ref().unwrap().mean[i])
                    / m.wrench.as_ref().unwrap().std[i]
            })
            .collect();
        let shape = m.state[0].shape.clone();
        let t = |shape: Vec<usize>, v: Vec<f32>| {
            ort::value::Tensor::from_array((shape, v.into_boxed_slice())).unwrap()
        };
        let out = self
            .session
            .run(ort::inputs![
                "image" => t(vec![1, 3, 64, 64], img),
                "wrench" => t(vec![1, 6], wn),
                "h_in" => t(shape.clone(), self.h.clone()),
                "c_in" => t(shape, self.c.clone()),
            ])
            .unwrap();
        self.h = out["h_out"].try_extract_tensor::<f32>().unwrap().1.to_vec();
        self.c = out["c_out"].try_extract_tensor::<f32>().unwrap().1.to_vec();
        out["action"]
            .try_extract_tensor::<f32>()
            .unwrap()
            .1
            .to_vec()
    }
}

fn observations() -> Vec<miles::Observation> {
    let mut ep = scene(TaskKind::UsbInsertion, 2);
    let mut out = Vec::new();
    for i in 0..3 {
        let d = miles::se3::pose_from_xyz_rotvec([0.004 * i as f64, 0.0, -0.01], [0.0, 0.0, 0.05]);
        let m = miles_robot_sim::motion::Motion::action(&mut ep.world, &d, None, 0.1);
        miles_robot_sim::motion::run_to_end(&mut ep.world, m);
        out.push(ep.capture(128, ImageEncoding::Rgb8));
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn policy_sessions_match_onnxruntime_and_carry_state() {
    let mut s = start().await;
    let c = &mut s.client;
    the_registry_lists_versions_and_refuses_bad_names(c).await;
    let (id, obs, first) = a_session_matches_onnxruntime_and_carries_state(c).await;
    a_hot_swap_keeps_open_sessions_on_their_version(c, id, &obs, &first).await;
    bad_steps_are_refused_and_sessions_close(c, id, &obs).await;
}

type Client = PerceptionClient<Channel>;

/// An `Act` of session `id` on observation `o`.
fn act_request(id: u64, o: &miles::Observation) -> v1::ActRequest {
    v1::ActRequest {
        session_id: id,
        observation: Some(miles_proto::observation_to_pb(o)),
    }
}

/// The test policy's versions are listed; a bad name, an unknown version or model are refused.
async fn the_registry_lists_versions_and_refuses_bad_names(c: &mut Client) {
    let models = c
        .list_models(v1::ListModelsRequest {})
        .await
        .unwrap()
        .into_inner()
        .models;
    let m = models
        .iter()
        .find(|m| m.name == "test-compact")
        .expect("scripts/make_test_policy.py ran");
    assert_eq!(m.versions, vec![1, 2]);

    let e = c
        .load_model(v1::LoadModelRequest {
            name: "../etc".into(),
            version: 0,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let e = c
        .load_model(v1::LoadModelRequest {
            name: "test-compact".into(),
            version: 9,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().contains("[1, 2]"), "{}", e.message());
    let e = c
        .create_session(v1::CreateSessionRequest {
            model: "nope".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
}

/// Version 1 in a session: every step equals ONNX Runtime called directly, the LSTM state
/// carries and a reset brings the first action back. Returns the session, the observations
/// and the first actions.
async fn a_session_matches_onnxruntime_and_carries_state(
    c: &mut Client,
) -> (u64, Vec<miles::Observation>, Vec<Vec<f32>>) {
    let loaded = c
        .load_model(v1::LoadModelRequest {
            name: "test-compact".into(),
            version: 1,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(loaded.active_version, 1);
    let session = c
        .create_session(v1::CreateSessionRequest {
            model: "test-compact".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(session.version, 1);
    let id = session.session_id;

    let obs = observations();
    let mut direct = Direct::new(1);
    let mut first = Vec::new();
    for (i, o) in obs.iter().enumerate() {
        let r = c.act(act_request(id, o)).await.unwrap().into_inner();
        let d = direct.step(o);
        assert_eq!(r.step, i as u64 + 1);
        assert_eq!(r.raw.len(), 7);
        for (a, b) in r.raw.iter().zip(&d) {
            assert!(
                (a - b).abs() <= 1e-5,
                "step {i}: service {:?} vs direct {d:?}",
                r.raw
            );
        }
        // De-normalised into the manifest's ranges.
        let delta = miles_proto::pose_from_pb("delta", r.delta.as_ref()).unwrap();
        assert!(delta.translation.vector.amax() <= 0.01 + 1e-9);
        first.push(r.raw);
    }
    // State carries: the same observation again gives another action...
    let again = c.act(act_request(id, &obs[0])).await.unwrap().into_inner();
    assert!(
        again
            .raw
            .iter()
            .zip(&first[0])
            .any(|(a, b)| (a - b).abs() > 1e-4),
        "the LSTM state had no effect"
    );
    // ...and after a reset the first action comes back.
    c.reset_session(v1::SessionRequest { session_id: id })
        .await
        .unwrap();
    let fresh = c.act(act_request(id, &obs[0])).await.unwrap().into_inner();
    assert_eq!(fresh.step, 1);
    for (a, b) in fresh.raw.iter().zip(&first[0]) {
        assert!((a - b).abs() <= 1e-6);
    }

    (id, obs, first)
}

/// Hot swap: version 2 for new sessions, the open session keeps version 1.
async fn a_hot_swap_keeps_open_sessions_on_their_version(
    c: &mut Client,
    id: u64,
    obs: &[miles::Observation],
    first: &[Vec<f32>],
) {
    let swapped = c
        .load_model(v1::LoadModelRequest {
            name: "test-compact".into(),
            version: 0,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(swapped.active_version, 2);
    let s2 = c
        .create_session(v1::CreateSessionRequest {
            model: "test-compact".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s2.version, 2);
    let v2 = c
        .act(v1::ActRequest {
            session_id: s2.session_id,
            observation: Some(miles_proto::observation_to_pb(&obs[0])),
        })
        .await
        .unwrap()
        .into_inner();
    let mut direct2 = Direct::new(2);
    for (a, b) in v2.raw.iter().zip(&direct2.step(&obs[0])) {
        assert!((a - b).abs() <= 1e-5);
    }
    c.reset_session(v1::SessionRequest { session_id: id })
        .await
        .unwrap();
    let still_v1 = c.act(act_request(id, &obs[0])).await.unwrap().into_inner();
    for (a, b) in still_v1.raw.iter().zip(&first[0]) {
        assert!((a - b).abs() <= 1e-6, "the open session kept version 1");
    }
}

/// A NaN wrench and an unknown session are refused; closing and unloading end the model's use.
async fn bad_steps_are_refused_and_sessions_close(
    c: &mut Client,
    id: u64,
    obs: &[miles::Observation],
) {
    let mut nan = miles_proto::observation_to_pb(&obs[0]);
    nan.state
        .as_mut()
        .unwrap()
        .wrench
        .as_mut()
        .unwrap()
        .force
        .as_mut()
        .unwrap()
        .y = f64::NAN;
    let e = c
        .act(v1::ActRequest {
            session_id: id,
            observation: Some(nan),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("wrench.force.y"), "{}", e.message());
    let e = c
        .act(v1::ActRequest {
            session_id: 999_999,
            observation: Some(miles_proto::observation_to_pb(&obs[0])),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);

    assert!(
        c.close_session(v1::SessionRequest { session_id: id })
            .await
            .unwrap()
            .into_inner()
            .existed
    );
    assert!(
        c.unload_model(v1::UnloadModelRequest {
            name: "test-compact".into()
        })
        .await
        .unwrap()
        .into_inner()
        .was_loaded
    );
    let e = c
        .create_session(v1::CreateSessionRequest {
            model: "test-compact".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
}
