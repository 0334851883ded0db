//! What every TEMU source publisher shares (replay here, the live sources of
//! `temu-ingest`): pacing messages against their sensor stamps, and putting
//! one message on its publisher with the error policy of the sources.
//!
//! Error policy: a failed put is logged (rate-limited) and counted in a
//! [`DropCounter`], and publishing goes on — unless the session is closed,
//! which ends the service with an error.

use std::time::Duration;

use anyhow::{bail, Result};
use temu_runtime::telemetry::DropCounter;
use temu_schemas::{wire, Message};
use tokio::time::Instant;
use zenoh::pubsub::Publisher;
use zenoh::Session;

/// Longest wait a pacer ever computes (about 31 years): keeps `Instant`
/// arithmetic from overflowing with absurd stamps or tiny rates.
const MAX_WAIT_S: f64 = 1e9;

/// Maps sensor stamps to wall-clock publication times.
///
/// The first stamp seen is published at once, at wall time `t0`; a message
/// stamped `s` is due at `t0 + (s − s_first) / rate`. Deadlines are absolute,
/// so a publisher that falls behind (a slow network under `Block`) catches up
/// instead of accumulating the delay. With `fast`, nothing is ever due later
/// than now.
#[derive(Debug, Clone)]
pub struct Pacer {
    rate: f64,
    fast: bool,
    origin: Option<(Instant, i64)>,
}

impl Pacer {
    /// `rate` must be finite and positive (the configs check it); `fast`
    /// ignores it.
    pub fn new(rate: f64, fast: bool) -> Pacer {
        Pacer { rate, fast, origin: None }
    }

    /// When the message stamped `stamp_ns` is due; `None` means now.
    pub fn due(&mut self, stamp_ns: i64) -> Option<Instant> {
        if self.fast {
            return None;
        }
        let (t0, s0) = *self.origin.get_or_insert_with(|| (Instant::now(), stamp_ns));
        // Stamps before the first one (a stream whose stamps go backwards) are due at once.
        let dt_ns = stamp_ns.saturating_sub(s0).max(0) as f64;
        let wait = (dt_ns / 1e9 / self.rate).min(MAX_WAIT_S);
        let due = t0 + Duration::from_secs_f64(wait);
        (due > Instant::now()).then_some(due)
    }
}

/// Encodes `msg` into a buffer of its own and puts it: Zenoh takes the
/// buffer as it is (a borrowed slice would be copied into a new one). Returns
/// the payload size, or `None` when the put failed and was counted in
/// `drops`; an error only when the session is closed.
pub async fn put_message(session: &Session, publisher: &Publisher<'_>, msg: &Message, drops: &DropCounter) -> Result<Option<usize>> {
    let mut buf = Vec::with_capacity(wire::encoded_len(msg));
    wire::encode_into(msg, &mut buf);
    let n = buf.len();
    match publisher.put(buf).await {
        Ok(()) => Ok(Some(n)),
        Err(e) => {
            if session.is_closed() {
                bail!("zenoh session closed while publishing on {}: {e}", publisher.key_expr());
            }
            drops.record(&format_args!("publishing on {} failed: {e}", publisher.key_expr()));
            Ok(None)
        }
    }
}

/// Waits until every publisher has a matching subscriber, at most `timeout`
/// (or until shutdown), so a recording started just before a source misses
/// nothing. Returns whether all matched; a timeout is logged, not an error:
/// a source publishes whether or not anyone listens.
pub async fn await_subscribers(publishers: &[Publisher<'_>], timeout: Duration, shutdown: &temu_runtime::Shutdown) -> bool {
    let deadline = Instant::now() + timeout;
    for p in publishers {
        loop {
            if p.matching_status().await.map(|m| m.matching()).unwrap_or(false) {
                break;
            }
            if Instant::now() >= deadline || shutdown.is_triggered() {
                tracing::warn!(key = %p.key_expr(), waited_s = timeout.as_secs_f64(), "no subscriber yet; publishing anyway");
                return false;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn deadlines_follow_stamps_over_rate() {
        let mut p = Pacer::new(2.0, false);
        assert_eq!(p.due(5_000_000_000), None, "the first message is due at once");
        let due = p.due(6_000_000_000).expect("1 s of sensor time later, at rate 2");
        let wait = due - Instant::now();
        assert!(wait > Duration::from_millis(400) && wait <= Duration::from_millis(500), "{wait:?}");
        assert_eq!(p.due(4_000_000_000), None, "stamps before the first are due at once");
        assert!(p.due(i64::MAX).is_some(), "huge stamps do not overflow");
        let mut fast = Pacer::new(1.0, true);
        assert_eq!(fast.due(0), None);
        assert_eq!(fast.due(10_000_000_000), None);
    }
}
