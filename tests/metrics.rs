//! A server's Prometheus endpoint, end to end: miles-sim as a process with `--metrics-listen`,
//! real gRPC calls that succeed, fail and are cancelled, then a plain HTTP scrape of the text
//! format.

use std::io::{Read, Write};
use std::time::Duration;

use miles_e2e::Service;
use miles_proto::v1::{self, robot_control_client::RobotControlClient};
use tokio_stream::StreamExt;

/// A port nobody listens on now (bound and released), for the metrics listener.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// GET `/metrics` over HTTP/1.1 (retrying while the listener comes up); the body.
fn scrape(addr: &str) -> String {
    for _ in 0..50 {
        if let Ok(mut conn) = std::net::TcpStream::connect(addr) {
            let request =
                format!("GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
            conn.write_all(request.as_bytes()).unwrap();
            let mut answer = String::new();
            conn.read_to_string(&mut answer).unwrap();
            assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
            return answer;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("nothing listens on {addr}");
}

fn image(size: u32) -> Option<v1::ImageRequest> {
    Some(v1::ImageRequest {
        size,
        encoding: v1::ImageEncoding::Rgb8 as i32,
    })
}

#[tokio::test]
async fn every_call_is_counted_by_method_and_code() {
    let metrics = format!("127.0.0.1:{}", free_port());
    let sim = Service::start(
        "miles-sim",
        &["--listen", "127.0.0.1:0", "--metrics-listen", &metrics],
        &[],
        None,
    );
    let mut robot = RobotControlClient::connect(format!("http://{}", sim.addr))
        .await
        .unwrap();
    for _ in 0..3 {
        robot
            .capture(v1::CaptureRequest {
                image: image(64),
                depth: false,
            })
            .await
            .unwrap();
    }
    let refused = robot
        .capture(v1::CaptureRequest {
            image: image(7),
            depth: false,
        })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), tonic::Code::InvalidArgument);
    // A stream the client leaves after one frame.
    let mut frames = robot
        .stream_observations(v1::StreamObservationsRequest {
            rate_hz: 10.0,
            image: image(64),
            max_frames: 0,
        })
        .await
        .unwrap()
        .into_inner();
    frames.next().await.unwrap().unwrap();
    drop(frames);
    tokio::time::sleep(Duration::from_millis(300)).await;

    let text = tokio::task::spawn_blocking(move || scrape(&metrics))
        .await
        .unwrap();
    let value = |series: &str| -> f64 {
        text.lines()
            .find_map(|l| l.strip_prefix(series)?.trim().parse().ok())
            .unwrap_or_else(|| panic!("{series} missing from:\n{text}"))
    };
    let capture = r#"grpc_service="miles.v1.RobotControl",grpc_method="Capture""#;
    let handled = |code: &str| {
        value(&format!(
            "grpc_server_handled_total{{{capture},grpc_code=\"{code}\"}}"
        ))
    };
    assert_eq!(handled("OK"), 3.0);
    assert_eq!(handled("InvalidArgument"), 1.0);
    assert_eq!(
        value(&format!("grpc_server_started_total{{{capture}}}")),
        4.0
    );
    assert_eq!(
        value(&format!("grpc_server_handling_seconds_count{{{capture}}}")),
        4.0
    );
    assert!(text.contains(&format!(
        "grpc_server_handling_seconds_bucket{{{capture},le=\"0.5\"}}"
    )));
    let stream = r#"grpc_service="miles.v1.RobotControl",grpc_method="StreamObservations",grpc_code="Canceled""#;
    assert_eq!(
        value(&format!("grpc_server_handled_total{{{stream}}}")),
        1.0
    );
    // The simulator actor's mailbox: the three captures and the subscription went through it
    // (the refused capture did not), and nothing waits in it now.
    let actor = r#"{actor="miles-sim"}"#;
    assert!(
        value(&format!("miles_actor_requests_total{actor}")) >= 4.0,
        "{text}"
    );
    assert_eq!(value(&format!("miles_actor_queue_depth{actor}")), 0.0);
}
