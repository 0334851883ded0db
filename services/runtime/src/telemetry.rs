//! Logging set-up and counted, rate-limited reporting of dropped input.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The log filter without `RUST_LOG`: TEMU's own events, and only Zenoh's warnings — but not the warning
/// Zenoh 1.10's Unix-socket link logs at every client connection (a client's socket has no path name,
/// `zenoh-link-unixsock_stream` `unicast.rs`), after which it connects; its real failures are errors.
pub const DEFAULT_LOG: &str = "info,zenoh=warn,zenoh_link_unixsock_stream=error";

/// tracing to stderr, filtered by `RUST_LOG` (default [`DEFAULT_LOG`]). Safe to call twice.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| DEFAULT_LOG.into());
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

/// A counter of dropped or rejected input whose log lines are rate-limited:
/// the first occurrence is logged at once, then at most one line per
/// interval saying how many more happened.
#[derive(Debug)]
pub struct DropCounter {
    what: &'static str,
    total: AtomicU64,
    interval: Duration,
    last: Mutex<(Option<Instant>, u64)>,
}

impl DropCounter {
    pub const fn new(what: &'static str) -> DropCounter {
        DropCounter { what, total: AtomicU64::new(0), interval: Duration::from_secs(5), last: Mutex::new((None, 0)) }
    }

    /// Counts one drop; logs `detail` if the interval allows.
    pub fn record(&self, detail: &dyn std::fmt::Display) {
        let total = self.total.fetch_add(1, Ordering::Relaxed) + 1;
        let mut last = self.last.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        let due = last.0.is_none_or(|t| now.duration_since(t) >= self.interval);
        if due {
            let suppressed = last.1;
            tracing::warn!(what = self.what, total, suppressed, "{detail}");
            *last = (Some(now), 0);
        } else {
            last.1 += 1;
        }
    }

    pub fn total(&self) -> u64 {
        self.total.load(Ordering::Relaxed)
    }
}
