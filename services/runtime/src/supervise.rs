//! Child processes of `temu` (the demo, the benchmark's pipeline) and of the
//! cross-service tests: one supervisor for all of them.
//!
//! A [`Supervised`] process writes stdout and stderr to `<logs>/<name>.log`;
//! it is stopped the way an operator stops a service — SIGINT (through
//! `nix`, no `kill` command), then a bounded wait for exit 0 — and killed if
//! it does not exit in time or is dropped while running. Failures carry the
//! tail of the log.

use std::path::{Path, PathBuf};
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use nix::sys::signal::kill;
pub use nix::sys::signal::Signal;
use nix::unistd::Pid;

/// Sends `signal` to process `pid` (a child started some other way).
pub fn send_signal(pid: u32, signal: Signal) -> Result<()> {
    kill(Pid::from_raw(pid as i32), signal).with_context(|| format!("sending {signal} to process {pid}"))
}

/// How many log lines an error quotes.
const TAIL_LINES: usize = 20;

/// A running child process with its log.
pub struct Supervised {
    pub name: String,
    pub child: Child,
    pub log: PathBuf,
}

impl Supervised {
    /// Starts `exe args…` in `cwd` (or the current folder) with `RUST_LOG` = `rust_log`.
    pub fn spawn(exe: &Path, name: &str, logs: &Path, args: &[String], cwd: Option<&Path>, rust_log: &str) -> Result<Supervised> {
        std::fs::create_dir_all(logs).with_context(|| format!("creating {}", logs.display()))?;
        let log = logs.join(format!("{name}.log"));
        let f = std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let mut cmd = Command::new(exe);
        cmd.args(args).env("RUST_LOG", rust_log).stdin(Stdio::null()).stdout(f.try_clone()?).stderr(f);
        if let Some(d) = cwd {
            cmd.current_dir(d);
        }
        // The child stops on SIGINT/SIGTERM whatever this process inherited: a shell starting a
        // background job without job control (`temu demo … &` in a script) ignores SIGINT in it, and
        // an ignored signal stays ignored across exec (a shell script cannot even trap it then).
        // SAFETY: between fork and exec only `sigaction` (async-signal-safe) runs.
        unsafe {
            cmd.pre_exec(|| {
                for sig in [Signal::SIGINT, Signal::SIGTERM] {
                    nix::sys::signal::signal(sig, nix::sys::signal::SigHandler::SigDfl).map_err(std::io::Error::from)?;
                }
                Ok(())
            });
        }
        let child = cmd.spawn().with_context(|| format!("starting {name} ({})", exe.display()))?;
        Ok(Supervised { name: name.to_string(), child, log })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends `signal` (SIGINT and SIGTERM stop a TEMU service cleanly).
    pub fn signal(&self, signal: Signal) -> Result<()> {
        send_signal(self.child.id(), signal).with_context(|| format!("stopping {}", self.name))
    }

    /// SIGINT, unless the process has already exited (once reaped, its pid may
    /// belong to another process).
    pub fn interrupt(&mut self) {
        if self.alive() {
            let _ = self.signal(Signal::SIGINT);
        }
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// The last `n` lines of the log.
    pub fn log_tail(&self, n: usize) -> String {
        let text = self.log_text();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(n)..].join("\n")
    }

    /// The exit status, if it has exited.
    pub fn exited(&mut self) -> Result<Option<ExitStatus>> {
        self.child.try_wait().with_context(|| format!("waiting for {}", self.name))
    }

    /// Whether it still runs.
    pub fn alive(&mut self) -> bool {
        matches!(self.exited(), Ok(None))
    }

    /// An error (with the log's tail) if it has exited, for whatever reason.
    pub fn check_alive(&mut self) -> Result<()> {
        if let Some(status) = self.exited()? {
            bail!("{} exited early with {status}:\n{}", self.name, self.log_tail(TAIL_LINES));
        }
        Ok(())
    }

    /// Waits for exit 0 within `timeout` and returns the log; kills it and
    /// fails (with the log's tail) on a timeout or another exit status.
    pub fn wait(&mut self, timeout: Duration) -> Result<String> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.exited()? {
                if status.success() {
                    return Ok(self.log_text());
                }
                bail!("{} exited with {status}; {}:\n{}", self.name, self.log.display(), self.log_tail(TAIL_LINES));
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                let _ = self.child.wait();
                bail!("{} did not exit within {timeout:?}; killed. {}:\n{}", self.name, self.log.display(), self.log_tail(TAIL_LINES));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// SIGINT, then [`Supervised::wait`].
    pub fn stop(mut self, timeout: Duration) -> Result<String> {
        self.interrupt();
        self.wait(timeout)
    }
}

impl Drop for Supervised {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_clean_stop_a_failure_and_a_timeout() {
        let dir = tempfile::tempdir().unwrap();
        let sh = Path::new("/bin/sh");
        // Exits 0 on SIGINT (as a service does), after saying so.
        // The signal must come after the script set its trap: it says "up" then.
        // It waits in the `wait` builtin, which a trapped signal interrupts at
        // once (POSIX); a loop of `sleep`s could miss one sent while it forks.
        let up = |p: &Supervised| {
            let deadline = Instant::now() + Duration::from_secs(10);
            while !p.log_text().contains("up") {
                assert!(Instant::now() < deadline, "{} never came up", p.name);
                std::thread::sleep(Duration::from_millis(20));
            }
        };
        let p = Supervised::spawn(sh, "svc", dir.path(), &["-c".into(), "sleep 600 & p=$!; trap 'kill $p; echo bye; exit 0' INT; echo up; wait $p".into()], None, "info").unwrap();
        up(&p);
        let log = p.stop(Duration::from_secs(10)).unwrap();
        assert!(log.contains("bye"), "{log}");
        // A failure quotes the log.
        let mut f = Supervised::spawn(sh, "bad", dir.path(), &["-c".into(), "echo broken; exit 3".into()], None, "info").unwrap();
        let e = f.wait(Duration::from_secs(10)).unwrap_err().to_string();
        assert!(e.contains("bad exited") && e.contains("broken"), "{e}");
        assert!(f.check_alive().is_err());
        // A process that ignores SIGINT is killed after the timeout.
        let s = Supervised::spawn(sh, "stuck", dir.path(), &["-c".into(), "trap '' INT; echo up; while :; do sleep 0.05; done".into()], None, "info").unwrap();
        up(&s);
        let e = s.stop(Duration::from_millis(300)).unwrap_err().to_string();
        assert!(e.contains("did not exit"), "{e}");
    }
}
