//! Real `temu` processes for the cross-service tests: spawning with logs,
//! clean stops (SIGINT, as an operator would), and waiting for services'
//! liveliness tokens.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use temu_runtime::supervise::Supervised;
use temu_schemas::keys;
use zenoh::Session;

/// The `temu` binary next to the test executable (`target/<profile>/temu`).
pub fn temu_bin() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().and_then(Path::parent).unwrap().join("temu")
}

/// The repository root (the tests crate's parent).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The shipped default model.
pub fn default_model() -> PathBuf {
    repo_root().join("models/default/temu-default.onnx")
}

/// The shipped slip-onset model.
pub fn onset_model() -> PathBuf {
    repo_root().join("models/onset/temu-onset.onnx")
}

/// Runs `temu args…` to completion; panics with its stderr on failure.
pub fn temu_ok(args: &[&str]) -> std::process::Output {
    let o = Command::new(temu_bin()).args(args).current_dir(repo_root()).env("RUST_LOG", "warn").output().unwrap();
    assert!(o.status.success(), "temu {args:?} failed: {}", String::from_utf8_lossy(&o.stderr));
    o
}

/// A running `temu` service, its output in `<logs>/<name>.log` (the one
/// supervisor, `temu_runtime::supervise`, with the test's panics on failure).
pub struct Proc(pub Supervised);

impl Proc {
    pub fn spawn(name: &str, logs: &Path, args: &[String]) -> Proc {
        Proc(Supervised::spawn(&temu_bin(), name, logs, args, Some(&repo_root()), "info").unwrap())
    }

    pub fn log_text(&self) -> String {
        self.0.log_text()
    }

    /// Whether it still runs.
    pub fn alive(&mut self) -> bool {
        self.0.alive()
    }

    /// SIGINT, then waits for a clean exit; returns the log.
    pub fn stop(self, timeout: Duration) -> String {
        self.0.stop(timeout).unwrap_or_else(|e| panic!("{e:#}"))
    }

    /// Waits for exit 0 within `timeout`; returns the log.
    pub fn wait(&mut self, timeout: Duration) -> String {
        self.0.wait(timeout).unwrap_or_else(|e| panic!("{e:#}"))
    }
}

/// Zenoh flags of a service joining the test's router as a client.
pub fn client_args(port: u16) -> Vec<String> {
    ["--mode", "client", "--connect", &format!("tcp/127.0.0.1:{port}"), "--no-multicast"].iter().map(|s| s.to_string()).collect()
}

/// `temu router` on a free port, and the port, once it accepts connections.
pub fn router(logs: &Path) -> (Proc, u16) {
    let port = temu_runtime::free_port().unwrap();
    let p = Proc::spawn("router", logs, &["router".into(), "--listen".into(), format!("tcp/127.0.0.1:{port}"), "--no-multicast".into()]);
    let deadline = Instant::now() + Duration::from_secs(10);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "router never listened");
        std::thread::sleep(Duration::from_millis(20));
    }
    (p, port)
}

/// Waits until every named service has a liveliness token.
pub async fn wait_services(session: &Session, wanted: &[&str], timeout: Duration) {
    let deadline = Instant::now() + timeout;
    let sel = keys::liveliness_selector(None).unwrap();
    loop {
        let replies = session.liveliness().get(sel.clone()).timeout(Duration::from_secs(1)).await.unwrap();
        let mut up = Vec::new();
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.result() {
                if let Ok((svc, _)) = keys::parse_liveliness(s.key_expr().as_str()) {
                    up.push(svc);
                }
            }
        }
        if wanted.iter().all(|w| up.iter().any(|u| u == w)) {
            return;
        }
        assert!(Instant::now() < deadline, "services {wanted:?} not up within {timeout:?}; up: {up:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}
