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
