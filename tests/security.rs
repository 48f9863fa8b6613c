//! Safe on a network, end to end over loopback sockets: the bearer token, TLS and mutual TLS,
//! one driver per arm (the lease), a demonstration reader that stops reading, and health
//! turning NOT_SERVING when a worker dies.

use std::time::Duration;

use miles_proto::client::{ClientSecurity, Conn};
use miles_proto::security::Security;
use miles_proto::v1::{
    self, robot_control_client::RobotControlClient, sim_control_client::SimControlClient,
};
use miles_robot_sim::{ServerConfig, serve};
use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};
use tokio_util::sync::CancellationToken;
use tonic::Code;
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

const TOKEN: &str = "a-long-random-token-0123456789";

/// A throwaway CA and certificates it issued: the server's for `localhost`, and a client's.
struct Pki {
    ca: String,
    server: (String, String),
    client: (String, String),
}

fn pki() -> Pki {
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca = CertifiedIssuer::self_signed(params, KeyPair::generate().unwrap()).unwrap();
    let issue = |names: &[&str]| {
        let key = KeyPair::generate().unwrap();
        let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
        let cert = CertificateParams::new(names)
            .unwrap()
            .signed_by(&key, &ca)
            .unwrap();
        (cert.pem(), key.serialize_pem())
    };
    Pki {
        ca: ca.pem(),
        server: issue(&["localhost"]),
        client: issue(&["a-client"]),
    }
}

/// A simulator serving with `security` on a free loopback port; its address.
async fn sim(security: Security, cancel: &CancellationToken) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = listener.local_addr().unwrap().port();
    tokio::spawn(serve(
        listener,
        ServerConfig::default(),
        security,
        cancel.clone(),
    ));
    format!("localhost:{port}")
}

fn client_tls(pki: &Pki) -> ClientTlsConfig {
    ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(&pki.ca))
        .domain_name("localhost")
}

async fn robot(addr: &str, security: ClientSecurity) -> RobotControlClient<Conn> {
    RobotControlClient::new(security.connect(addr).await.unwrap())
}

async fn get_state(c: &mut RobotControlClient<Conn>) -> Result<(), tonic::Status> {
    c.get_state(v1::GetStateRequest {}).await.map(|_| ())
}

#[tokio::test]
async fn the_token_and_tls_guard_every_call_but_health() {
    let pki = pki();
    let cancel = CancellationToken::new();
    let tls = ServerTlsConfig::new().identity(Identity::from_pem(&pki.server.0, &pki.server.1));
    let addr = sim(Security::new(Some(TOKEN.into()), Some(tls)), &cancel).await;
    let over_tls = |token: Option<&str>| ClientSecurity {
        token: token.map(String::from),
        tls: Some(client_tls(&pki)),
        ..Default::default()
    };

    let mut anonymous = robot(&addr, over_tls(None)).await;
    let e = get_state(&mut anonymous).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
    assert!(e.message().contains("MILES_TOKEN"), "{}", e.message());
    let mut wrong = robot(&addr, over_tls(Some("a-long-random-token-0123456788"))).await;
    assert_eq!(
        get_state(&mut wrong).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let mut right = robot(&addr, over_tls(Some(TOKEN))).await;
    get_state(&mut right).await.unwrap();

    // Health answers without a token (a Kubernetes probe has none), over TLS.
    let channel = over_tls(None)
        .endpoint(&addr)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "miles.v1.RobotControl".into(),
        })
        .await
        .unwrap();
    assert_eq!(h.into_inner().status, 1, "SERVING");

    // Plaintext to a TLS server gets nowhere.
    let plain = ClientSecurity {
        token: Some(TOKEN.into()),
        ..Default::default()
    };
    let reached = match plain.connect(&addr).await {
        Ok(conn) => get_state(&mut RobotControlClient::new(conn)).await.is_ok(),
        Err(_) => false,
    };
    assert!(!reached, "a plaintext client reached a TLS server");
    cancel.cancel();
}

#[tokio::test]
async fn mutual_tls_asks_for_a_client_certificate_from_the_ca() {
    let pki = pki();
    let cancel = CancellationToken::new();
    let tls = ServerTlsConfig::new()
        .identity(Identity::from_pem(&pki.server.0, &pki.server.1))
        .client_ca_root(Certificate::from_pem(&pki.ca));
    let addr = sim(Security::new(None, Some(tls)), &cancel).await;
    let without = ClientSecurity {
        tls: Some(client_tls(&pki)),
        ..Default::default()
    };
    let reached = match without.connect(&addr).await {
        Ok(conn) => get_state(&mut RobotControlClient::new(conn)).await.is_ok(),
        Err(_) => false,
    };
    assert!(!reached, "a client without a certificate was served");
    let with = ClientSecurity {
        tls: Some(client_tls(&pki).identity(Identity::from_pem(&pki.client.0, &pki.client.1))),
        ..Default::default()
    };
    get_state(&mut robot(&addr, with).await).await.unwrap();
    cancel.cancel();
}

fn lease_id(c: char) -> String {
    std::iter::repeat_n(c, 24).collect()
}

#[tokio::test]
async fn one_driver_per_arm_while_a_lease_is_held() {
    let cancel = CancellationToken::new();
    let addr = sim(Security::default(), &cancel).await;
    let holder = ClientSecurity::default().with_lease(lease_id('a'));
    let mut a = robot(&addr, holder.clone()).await;
    let mut a_sim = SimControlClient::new(holder.connect(&addr).await.unwrap());
    let other = ClientSecurity::default().connect(&addr).await.unwrap();
    let mut b = RobotControlClient::new(other.clone());
    let mut b_sim = SimControlClient::new(other);

    let info = b
        .get_info(v1::GetInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert!(!info.boot_id.is_empty());
    assert!(info.lease_holder.is_empty());
    let l = a
        .acquire_lease(v1::AcquireLeaseRequest {
            lease_id: lease_id('a'),
            holder: "daemon-a".into(),
            ttl_s: 30.0,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(l.ttl_s, 30.0);
    let info = b
        .get_info(v1::GetInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.lease_holder, "daemon-a");
    assert!(info.lease_remaining_s > 25.0);

    let here = get_pose(&mut b).await;
    let e = b.move_to(move_to(here)).await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("daemon-a"), "{}", e.message());
    let reset = v1::ResetRequest {
        task: "usb_insertion".into(),
        ..Default::default()
    };
    let e = b_sim.reset(reset.clone()).await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    let e = b
        .acquire_lease(v1::AcquireLeaseRequest {
            lease_id: lease_id('b'),
            holder: "script-b".into(),
            ttl_s: 0.0,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    // Reads and Stop stay open to everyone.
    get_state(&mut b).await.unwrap();
    b.stop(v1::StopRequest {}).await.unwrap();
    // The holder drives.
    a.move_to(move_to(here)).await.unwrap();
    a_sim.reset(reset).await.unwrap();

    let released = a
        .release_lease(v1::ReleaseLeaseRequest {
            lease_id: lease_id('a'),
        })
        .await
        .unwrap();
    assert!(released.into_inner().released);
    let here = get_pose(&mut b).await;
    b.move_to(move_to(here)).await.unwrap();
    // A short id is refused outright.
    let e = b
        .acquire_lease(v1::AcquireLeaseRequest {
            lease_id: "short".into(),
            holder: "x".into(),
            ttl_s: 1.0,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    cancel.cancel();
}

async fn get_pose(c: &mut RobotControlClient<Conn>) -> v1::Pose {
    let s = c.get_state(v1::GetStateRequest {}).await.unwrap();
    s.into_inner().ee_pose.unwrap()
}

fn move_to(target: v1::Pose) -> v1::MoveToRequest {
    v1::MoveToRequest {
        target: Some(target),
        ..Default::default()
    }
}

#[tokio::test]
async fn a_reader_that_stops_reading_does_not_stall_the_simulator() {
    let cancel = CancellationToken::new();
    let addr = sim(Security::default(), &cancel).await;
    let conn = ClientSecurity::default().connect(&addr).await.unwrap();
    let mut sim_client = SimControlClient::new(conn.clone());
    let mut robot = RobotControlClient::new(conn);
    // Ask for frames at 60 Hz and never read them.
    let _stalled = sim_client
        .run_demonstrator(v1::RunDemonstratorRequest {
            record_hz: 60.0,
            image: Some(v1::ImageRequest {
                size: 224,
                encoding: v1::ImageEncoding::Rgb8 as i32,
            }),
        })
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let within = Duration::from_secs(5);
    tokio::time::timeout(within, robot.get_state(v1::GetStateRequest {}))
        .await
        .expect("GetState answered while the reader is stalled")
        .unwrap();
    let stop = tokio::time::timeout(within, robot.stop(v1::StopRequest {}))
        .await
        .expect("Stop answered while the reader is stalled")
        .unwrap();
    assert!(
        stop.into_inner().interrupted,
        "Stop ended the demonstration"
    );
    cancel.cancel();
}

#[tokio::test]
async fn health_turns_not_serving_when_a_worker_dies() {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let (die, died) = tokio::sync::oneshot::channel::<()>();
    let worker: miles_proto::server::Worker = Box::pin(async move {
        let _ = died.await;
    });
    let cancel = CancellationToken::new();
    let shutdown = cancel.clone().cancelled_owned();
    tokio::spawn(async move {
        miles_proto::server::serve(
            listener,
            tonic::service::Routes::default(),
            &["miles.v1.RobotControl"],
            &Security::default(),
            vec![worker],
            shutdown,
        )
        .await
    });
    let channel = ClientSecurity::default()
        .endpoint(&addr)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let status = |mut h: tonic_health::pb::health_client::HealthClient<_>| async move {
        h.check(tonic_health::pb::HealthCheckRequest {
            service: "miles.v1.RobotControl".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status
    };
    assert_eq!(status(health.clone()).await, 1, "SERVING");
    die.send(()).unwrap();
    let mut now = 0;
    for _ in 0..50 {
        now = status(health.clone()).await;
        if now == 2 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(now, 2, "NOT_SERVING");
    let _ = &mut health;
    cancel.cancel();
}
