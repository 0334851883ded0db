//! A receive queue bounded in messages *and* payload bytes, filled by Zenoh
//! subscriber callbacks that wait when it is full (backpressure, never a
//! drop), emptied by one async consumer.
//!
//! A queue that counts only messages does not bound memory: 16384 frames of
//! 1280×720 rgb8 are ~44 GB. Here an item holds its bytes until the consumer
//! asks for the next one (so the item being processed counts too), and a
//! single item larger than the byte bound still passes when the queue is
//! empty (it cannot wait for room that will never come).

use std::sync::{Arc, Condvar, Mutex};

/// How much an [`Inbox`] may hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bounds {
    pub messages: usize,
    pub bytes: u64,
}

impl Bounds {
    /// The byte bound when a service sets only a message count.
    pub const DEFAULT_BYTES: u64 = 256 << 20;

    pub fn messages(messages: usize) -> Bounds {
        Bounds { messages, bytes: Bounds::DEFAULT_BYTES }
    }
}

#[derive(Debug, Default)]
struct Held {
    messages: usize,
    bytes: u64,
    closed: bool,
}

/// The shared count of what is queued; callbacks wait on it.
#[derive(Debug)]
pub struct Gate {
    bounds: Bounds,
    held: Mutex<Held>,
    room: Condvar,
}

impl Gate {
    /// Waits for room for one item of `bytes`; `false` once closed.
    pub(crate) fn acquire(&self, bytes: u64) -> bool {
        let mut h = self.held.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if h.closed {
                return false;
            }
            let fits = h.messages < self.bounds.messages.max(1) && (h.messages == 0 || h.bytes + bytes <= self.bounds.bytes);
            if fits {
                h.messages += 1;
                h.bytes += bytes;
                return true;
            }
            h = self.room.wait(h).unwrap_or_else(|p| p.into_inner());
        }
    }

    pub(crate) fn release(&self, bytes: u64) {
        let mut h = self.held.lock().unwrap_or_else(|p| p.into_inner());
        h.messages = h.messages.saturating_sub(1);
        h.bytes = h.bytes.saturating_sub(bytes);
        drop(h);
        self.room.notify_all();
    }

    /// Wakes and refuses every waiting and later callback.
    pub(crate) fn close(&self) {
        self.held.lock().unwrap_or_else(|p| p.into_inner()).closed = true;
        self.room.notify_all();
    }

    /// (messages, bytes) held now.
    pub fn held(&self) -> (usize, u64) {
        let h = self.held.lock().unwrap_or_else(|p| p.into_inner());
        (h.messages, h.bytes)
    }
}

/// The consumer's end.
pub struct Inbox<T> {
    gate: Arc<Gate>,
    rx: tokio::sync::mpsc::UnboundedReceiver<(T, u64)>,
    /// Bytes of the item handed out last, released on the next receive.
    current: u64,
    has_current: bool,
}

pub(crate) type Sender<T> = tokio::sync::mpsc::UnboundedSender<(T, u64)>;

pub(crate) fn channel<T>(bounds: Bounds) -> (Arc<Gate>, Sender<T>, Inbox<T>) {
    let gate = Arc::new(Gate { bounds, held: Mutex::new(Held::default()), room: Condvar::new() });
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    (gate.clone(), tx, Inbox { gate, rx, current: 0, has_current: false })
}

impl<T> Inbox<T> {
    fn release_current(&mut self) {
        if std::mem::take(&mut self.has_current) {
            self.gate.release(std::mem::take(&mut self.current));
        }
    }

    /// The next item (the previous one no longer counts); `None` once every
    /// subscriber is gone. Cancel-safe.
    pub async fn recv(&mut self) -> Option<T> {
        self.release_current();
        let (item, bytes) = self.rx.recv().await?;
        self.current = bytes;
        self.has_current = true;
        Some(item)
    }

    /// (messages, bytes) queued or being processed now.
    pub fn held(&self) -> (usize, u64) {
        self.gate.held()
    }
}

impl<T> Drop for Inbox<T> {
    fn drop(&mut self) {
        self.gate.close();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn bounded_in_messages_and_bytes_and_lossless() {
        let (gate, tx, mut inbox) = channel::<u32>(Bounds { messages: 3, bytes: 100 });
        let producer = {
            let gate = gate.clone();
            std::thread::spawn(move || {
                for i in 0..50u32 {
                    let bytes = if i % 5 == 0 { 250 } else { 40 };
                    assert!(gate.acquire(bytes));
                    let (m, b) = gate.held();
                    assert!(m <= 3, "{m} messages held");
                    assert!(b <= 100 || m == 1, "{b} bytes held with {m} messages");
                    tx.send((i, bytes)).unwrap();
                }
            })
        };
        let mut got = Vec::new();
        while got.len() < 50 {
            got.push(inbox.recv().await.unwrap());
            tokio::task::yield_now().await;
        }
        producer.join().unwrap();
        assert_eq!(got, (0..50).collect::<Vec<_>>(), "nothing dropped, order kept");
    }

    #[test]
    fn closing_releases_a_waiting_callback() {
        let (gate, _tx, inbox) = channel::<u32>(Bounds { messages: 1, bytes: 10 });
        assert!(gate.acquire(5));
        let g = gate.clone();
        let waiter = std::thread::spawn(move || g.acquire(5));
        drop(inbox);
        assert!(!waiter.join().unwrap(), "refused once closed");
    }
}

/// Bounds of a [`FairInbox`]: each lane's, and all lanes' bytes together.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FairBounds {
    pub per_lane: Bounds,
    pub total_bytes: u64,
}

struct FairItem<T> {
    item: T,
    bytes: u64,
    key: String,
}

struct FairState<T> {
    lanes: std::collections::BTreeMap<String, (std::collections::VecDeque<FairItem<T>>, u64)>,
    total_bytes: u64,
    /// The lane served last; the next receive starts after it.
    cursor: Option<String>,
    closed: bool,
    dropped: std::collections::BTreeMap<String, u64>,
}

pub(crate) struct FairShared<T> {
    state: Mutex<FairState<T>>,
    ready: tokio::sync::Notify,
    bounds: FairBounds,
    log: crate::telemetry::DropCounter,
}

impl<T> FairShared<T> {
    fn lock(&self) -> std::sync::MutexGuard<'_, FairState<T>> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues an item in its lane; drops (and counts, per key) what does not fit:
    /// the newest of a full lane, or, over the total, the oldest of the lane holding the most.
    pub(crate) fn push(&self, lane: &str, key: &str, item: T, bytes: u64) {
        let mut g = self.lock();
        if g.closed {
            return;
        }
        let b = self.bounds;
        let (len, lane_bytes) = g.lanes.get(lane).map_or((0, 0), |(q, n)| (q.len(), *n));
        if len >= b.per_lane.messages.max(1) || (len > 0 && lane_bytes + bytes > b.per_lane.bytes) {
            *g.dropped.entry(key.to_owned()).or_default() += 1;
            drop(g);
            self.log.record(&format_args!("{key}: the robot's input lane is full ({len} messages, {lane_bytes} bytes): sample dropped"));
            return;
        }
        while g.total_bytes + bytes > b.total_bytes && g.total_bytes > 0 {
            let heaviest = g.lanes.iter().max_by_key(|(_, (_, n))| *n).map(|(l, _)| l.clone()).expect("bytes held");
            let Some(old) = pop_lane(&mut g, &heaviest) else { break };
            *g.dropped.entry(old.key.clone()).or_default() += 1;
            self.log.record(&format_args!("{}: input over its total bound: the oldest sample of the busiest robot dropped", old.key));
        }
        g.total_bytes += bytes;
        let e = g.lanes.entry(lane.to_owned()).or_default();
        e.1 += bytes;
        e.0.push_back(FairItem { item, bytes, key: key.to_owned() });
        drop(g);
        self.ready.notify_one();
    }

    pub(crate) fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_one();
    }
}

fn pop_lane<T>(g: &mut FairState<T>, lane: &str) -> Option<FairItem<T>> {
    let (q, n) = g.lanes.get_mut(lane)?;
    let it = q.pop_front()?;
    *n -= it.bytes;
    if q.is_empty() {
        g.lanes.remove(lane);
    }
    g.total_bytes -= it.bytes;
    Some(it)
}

/// The consumer's end of per-lane (per-robot) queues served one item per lane
/// in turn, so that a lane that floods loses its own items — dropped and
/// counted per key — and never delays or costs another lane anything. Unlike
/// [`Inbox`] it never blocks the subscriber (for services where one robot
/// must not hold back the others: windowing).
pub struct FairInbox<T> {
    shared: Arc<FairShared<T>>,
}

pub(crate) fn fair_channel<T>(bounds: FairBounds, what: &'static str) -> (Arc<FairShared<T>>, FairInbox<T>) {
    let shared = Arc::new(FairShared {
        state: Mutex::new(FairState {
            lanes: Default::default(),
            total_bytes: 0,
            cursor: None,
            closed: false,
            dropped: Default::default(),
        }),
        ready: tokio::sync::Notify::new(),
        bounds,
        log: crate::telemetry::DropCounter::new(what),
    });
    (shared.clone(), FairInbox { shared })
}

/// Pops the next item of the lane after the cursor (wrapping), one lane after another.
fn next_in_turn<T>(g: &mut FairState<T>) -> Option<T> {
    let lane = match &g.cursor {
        Some(c) => g.lanes.range::<String, _>((std::ops::Bound::Excluded(c), std::ops::Bound::Unbounded)).next(),
        None => None,
    }
    .or_else(|| g.lanes.iter().next())
    .map(|(l, _)| l.clone())?;
    let it = pop_lane(g, &lane).expect("lanes are never empty");
    g.cursor = Some(lane);
    Some(it.item)
}

impl<T> FairInbox<T> {
    /// The next item, one lane after another; `None` once closed and empty.
    pub async fn recv(&mut self) -> Option<T> {
        loop {
            let ready = self.shared.ready.notified();
            {
                let mut g = self.shared.lock();
                if let Some(it) = next_in_turn(&mut g) {
                    return Some(it);
                }
                if g.closed {
                    return None;
                }
            }
            ready.await;
        }
    }

    /// The next item if one is queued now (the same turn as [`recv`](Self::recv)), without waiting: what a
    /// service drains at shutdown once its subscriptions have stopped.
    pub fn try_recv(&mut self) -> Option<T> {
        next_in_turn(&mut self.shared.lock())
    }

    /// (messages, bytes) queued now, over all lanes.
    pub fn held(&self) -> (usize, u64) {
        let g = self.shared.lock();
        (g.lanes.values().map(|(q, _)| q.len()).sum(), g.total_bytes)
    }

    /// Items dropped so far, per key.
    pub fn dropped(&self) -> std::collections::BTreeMap<String, u64> {
        self.shared.lock().dropped.clone()
    }
}

impl<T> Drop for FairInbox<T> {
    fn drop(&mut self) {
        self.shared.close();
    }
}

#[cfg(test)]
mod fair_tests {
    use super::*;

    #[tokio::test]
    async fn a_flooding_lane_loses_its_own_items_and_the_others_none() {
        let (shared, mut inbox) = fair_channel::<(String, u32)>(
            FairBounds { per_lane: Bounds { messages: 4, bytes: 1 << 20 }, total_bytes: 1 << 20 },
            "test drop",
        );
        for i in 0..100 {
            shared.push("flood", "temu/v1/flood/sensor/ft", ("flood".into(), i), 10);
            if i % 10 == 0 {
                shared.push("calm", "temu/v1/calm/sensor/ft", ("calm".into(), i), 10);
            }
        }
        let mut got = Vec::new();
        while got.len() < 8 {
            got.push(inbox.recv().await.unwrap());
        }
        let calm: Vec<u32> = got.iter().filter(|g| g.0 == "calm").map(|g| g.1).collect();
        assert_eq!(calm, vec![0, 10, 20, 30], "the calm lane's first four, in turn with the flood");
        let dropped = inbox.dropped();
        assert_eq!(dropped.get("temu/v1/flood/sensor/ft"), Some(&96));
        assert_eq!(dropped.get("temu/v1/calm/sensor/ft"), Some(&6), "its own lane bound, not the flood's");
        // The total bound takes from the lane holding the most.
        let (shared, mut inbox) = fair_channel::<u32>(FairBounds { per_lane: Bounds { messages: 100, bytes: 1000 }, total_bytes: 100 }, "test drop");
        for i in 0..10 {
            shared.push("flood", "f", i, 10);
        }
        shared.push("calm", "c", 99, 10);
        let mut all = Vec::new();
        while all.len() < 10 {
            all.push(inbox.recv().await.unwrap());
        }
        assert!(all.contains(&99));
        assert_eq!(inbox.dropped().get("f"), Some(&1));
        drop(shared);
    }

    /// `try_recv` serves the same turn as `recv` and returns `None` at once when nothing is queued (the shutdown
    /// drain), leaving nothing behind.
    #[test]
    fn try_recv_drains_what_is_queued_in_turn_without_waiting() {
        let (shared, mut inbox) = fair_channel::<u32>(FairBounds { per_lane: Bounds { messages: 10, bytes: 1000 }, total_bytes: 1000 }, "test drop");
        assert_eq!(inbox.try_recv(), None);
        for i in 0..3 {
            shared.push("a", "a", i, 1);
            shared.push("b", "b", 10 + i, 1);
        }
        let mut got = Vec::new();
        while let Some(x) = inbox.try_recv() {
            got.push(x);
        }
        assert_eq!(got, vec![0, 10, 1, 11, 2, 12]);
        assert_eq!(inbox.held(), (0, 0));
        assert_eq!(inbox.try_recv(), None);
    }
}
