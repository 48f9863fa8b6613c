//! The `miles` command line as a script sees it, against a real daemon and simulator on
//! loopback: `--json` output that parses, and exit statuses that tell apart a usage error, an
//! unreachable daemon, a job that succeeded, one that failed and one that was cancelled.

use std::process::{Command, Output};

use miles_e2e::{Service, bin};

fn miles(addr: &str, args: &[&str]) -> Output {
    Command::new(bin("miles"))
        .arg("--addr")
        .arg(addr)
        .args(args)
        .output()
        .unwrap()
}

fn status(o: &Output) -> i32 {
    o.status.code().expect("exited, not killed")
}

fn json(o: &Output) -> serde_json::Value {
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not JSON ({e}): {}\nstderr: {}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        )
    })
}

#[test]
fn the_cli_prints_json_and_ends_with_a_status_that_says_how() {
    let root = std::env::temp_dir().join(format!("miles-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let sim = Service::start("miles-sim", &["--listen", "127.0.0.1:0"], &[], None);
    let data = root.join("data").to_string_lossy().to_string();
    let models = root.join("models").to_string_lossy().to_string();
    let daemon = Service::start(
        "miles-orchestrator",
        &[
            "--listen",
            "127.0.0.1:0",
            "--robot",
            &sim.addr,
            "--data",
            &data,
            "--models",
            &models,
            "--trainer",
            &bin("miles-trainer").to_string_lossy(),
        ],
        &[],
        None,
    );
    let addr = daemon.addr.as_str();

    // Usage errors: clap's own, and ours (an unknown job kind); a job the daemon does not know.
    assert_eq!(status(&miles(addr, &["start"])), 2);
    assert_eq!(status(&miles(addr, &["start", "bogus"])), 2);
    let missing = miles(addr, &["get", "no-such-job"]);
    assert_eq!(
        status(&missing),
        2,
        "{}",
        String::from_utf8_lossy(&missing.stderr)
    );
    // Nobody listening there.
    assert_eq!(status(&miles("127.0.0.1:1", &["list"])), 69);

    // A demonstration, watched: 0, and the finished job as JSON.
    let demo = miles(
        addr,
        &[
            "--json",
            "start",
            "demo",
            "--task",
            "usb_insertion",
            "--watch",
        ],
    );
    assert_eq!(
        status(&demo),
        0,
        "{}",
        String::from_utf8_lossy(&demo.stderr)
    );
    let job = json(&demo);
    assert_eq!(job["state"], "succeeded");
    assert_eq!(job["kind"], "JOB_KIND_DEMO");
    assert_eq!(job["task"], "usb_insertion");
    assert!(job["result"].is_object(), "{job}");
    let id = job["id"].as_str().unwrap().to_string();

    // A collection on a run with no demonstration: refused up front (FAILED_PRECONDITION), 1.
    let refused = miles(
        addr,
        &[
            "start",
            "collect",
            "--task",
            "usb_insertion",
            "--run",
            "no-demo-here",
        ],
    );
    assert_eq!(
        status(&refused),
        1,
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );
    // A demonstration of a task the robot does not have: the job runs and fails, 3.
    let failed = miles(
        addr,
        &[
            "--json",
            "start",
            "demo",
            "--task",
            "no_such_task",
            "--watch",
        ],
    );
    assert_eq!(
        status(&failed),
        3,
        "{}",
        String::from_utf8_lossy(&failed.stderr)
    );
    assert_eq!(json(&failed)["state"], "failed");
    assert!(
        json(&failed)["error"]
            .as_str()
            .unwrap()
            .contains("unknown task"),
        "{}",
        json(&failed)
    );

    // A pipeline cancelled straight away: watching it ends with 4.
    let started = miles(
        addr,
        &[
            "--json",
            "start",
            "pipeline",
            "--task",
            "usb_insertion",
            "--run",
            "cut",
        ],
    );
    assert_eq!(status(&started), 0);
    let cut = json(&started)["id"].as_str().unwrap().to_string();
    assert_eq!(status(&miles(addr, &["cancel", &cut])), 0);
    let watched = miles(addr, &["--json", "watch", &cut]);
    assert_eq!(
        status(&watched),
        4,
        "{}",
        String::from_utf8_lossy(&watched.stderr)
    );
    assert_eq!(json(&watched)["state"], "cancelled");

    // `list --json`: an array holding every job; `get --json` (the flag after the command).
    let list = miles(addr, &["--json", "list"]);
    assert_eq!(status(&list), 0);
    let ids: Vec<String> = json(&list)
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["id"].as_str().unwrap().to_string())
        .collect();
    assert!(ids.contains(&id) && ids.contains(&cut), "{ids:?}");
    let got = miles(addr, &["get", &id, "--json"]);
    assert_eq!(status(&got), 0);
    assert_eq!(json(&got)["id"], id.as_str());

    drop(daemon);
    drop(sim);
    let _ = std::fs::remove_dir_all(&root);
}
