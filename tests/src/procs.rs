//! Real `temu` processes for the cross-service tests: spawning with logs,
//! clean stops (SIGINT, as an operator would), and waiting for services'
//! liveliness tokens.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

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

/// Runs `temu args…` to completion; panics with its stderr on failure.
pub fn temu_ok(args: &[&str]) -> std::process::Output {
    let o = Command::new(temu_bin()).args(args).current_dir(repo_root()).env("RUST_LOG", "warn").output().unwrap();
    assert!(o.status.success(), "temu {args:?} failed: {}", String::from_utf8_lossy(&o.stderr));
    o
}

/// A running `temu` service, its output in `<logs>/<name>.log`.
pub struct Proc {
    pub name: String,
    pub child: Child,
    pub log: PathBuf,
}

impl Proc {
    pub fn spawn(name: &str, logs: &Path, args: &[String]) -> Proc {
        std::fs::create_dir_all(logs).unwrap();
        let log = logs.join(format!("{name}.log"));
        let f = std::fs::File::create(&log).unwrap();
        let child = Command::new(temu_bin())
            .args(args)
            .current_dir(repo_root())
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(f.try_clone().unwrap())
            .stderr(f)
            .spawn()
            .unwrap();
        Proc { name: name.to_string(), child, log }
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Whether it still runs.
    pub fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// SIGINT, then waits for a clean exit; returns the log.
    pub fn stop(mut self, timeout: Duration) -> String {
        let _ = Command::new("kill").args(["-INT", &self.child.id().to_string()]).status();
        self.wait(timeout)
    }

    /// Waits for exit 0 within `timeout`; returns the log.
    pub fn wait(&mut self, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                let log = self.log_text();
                assert!(st.success(), "{} exited with {st}:\n{log}", self.name);
                return log;
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!("{} did not exit within {timeout:?}:\n{}", self.name, self.log_text());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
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
