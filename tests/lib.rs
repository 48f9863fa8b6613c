//! What the end-to-end tests and examples share: the workspace's binaries as real processes
//! ([`Service`]). Everything else lives in the test files themselves.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// A binary cargo built for this workspace (target/<profile>/NAME), from a test or an example.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let bin = exe.parent().unwrap().parent().unwrap().join(name);
    assert!(
        bin.is_file(),
        "build the workspace's binaries first (cargo build --bins, --release for examples): {} missing",
        bin.display()
    );
    bin
}

/// A service running as a child process, and the address it announced. Killed on drop.
pub struct Service {
    pub child: Child,
    pub addr: String,
}

impl Service {
    /// Starts `name` with `args` and `env`, stderr to `log` (or discarded), and waits for
    /// its `… listening on ADDR` line.
    pub fn start(name: &str, args: &[&str], env: &[(&str, &str)], log: Option<&Path>) -> Service {
        let mut command = Command::new(bin(name));
        command.args(args).envs(env.iter().copied());
        Self::spawn(name, command, log)
    }

    /// The robosuite bridge (services/robosuite-bridge, Python) serving `task` on loopback,
    /// from the venv `scripts/robosuite-env.sh` makes (or `MILES_ROBOSUITE_PYTHON`).
    pub fn robosuite_bridge(task: &str, log: Option<&Path>) -> Service {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let python = std::env::var_os("MILES_ROBOSUITE_PYTHON")
            .map(PathBuf::from)
            .unwrap_or_else(|| root.join(".cache/robosuite-venv/bin/python"));
        assert!(
            python.is_file(),
            "run `bash scripts/robosuite-env.sh` first (the bridge's venv): {} missing",
            python.display()
        );
        let mut command = Command::new(python);
        command
            .args([
                "-m",
                "miles_bridge",
                "--listen",
                "127.0.0.1:0",
                "--task",
                task,
            ])
            .current_dir(root.join("services/robosuite-bridge"));
        Self::spawn("miles-robosuite-bridge", command, log)
    }

    fn spawn(name: &str, mut command: Command, log: Option<&Path>) -> Service {
        let stderr = match log {
            Some(p) => Stdio::from(std::fs::File::create(p).unwrap()),
            None => Stdio::null(),
        };
        let mut child = command
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let addr = loop {
            let line = lines
                .next()
                .unwrap_or_else(|| panic!("{name} exited (log: {log:?})"))
                .unwrap();
            if let Some(a) = line.split("listening on ").nth(1) {
                break a.trim().to_string();
            }
        };
        // Keep reading, so a later line on stdout never meets a closed pipe.
        std::thread::spawn(move || lines.for_each(drop));
        Service { child, addr }
    }

    /// SIGKILL, and reap.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Sends `sig` (e.g. `-STOP`) with kill(1).
    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill {sig}");
    }

    /// Resident set size now, MiB (`VmRSS` in /proc; NaN if unreadable).
    pub fn rss_mib(&self) -> f64 {
        std::fs::read_to_string(format!("/proc/{}/status", self.child.id()))
            .unwrap_or_default()
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
            .map_or(f64::NAN, |kb| kb / 1024.0)
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        self.kill();
    }
}
