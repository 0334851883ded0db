//! Zenoh shared memory for large outputs (windows) between services on one
//! host.
//!
//! A [`ShmPool`] is one POSIX shared-memory segment (Zenoh's default
//! provider backend) that a publisher allocates its payloads from and writes
//! them into in place; a put of such a payload crosses to a subscriber on the
//! same host — through a router on that host too — as a reference to the
//! segment, not as bytes over the socket, and the subscriber reads it where it
//! lies (`ZBytes::to_bytes` borrows it). A chunk returns to the pool when the
//! last holder (the subscribers' queues, the router) drops it.
//!
//! Zenoh decides per link: a subscriber in another process of this host with
//! shared memory on (the default, `[zenoh] shared_memory`) gets the
//! reference; one on another host, or with it off, gets the same bytes over
//! TCP/TLS/QUIC as any payload. Nothing in the payload says which path it took,
//! so both paths deliver identical windows (`tests/tests/shm.rs` checks it).
//!
//! Never blocking, never losing: when the pool has no chunk free (more
//! payloads in flight than it was sized for), the chunks no one holds any more
//! are reclaimed and the allocation retried once; if that fails too, the
//! payload goes out from the heap, as without shared memory, and the fallback
//! is counted ([`ShmPool::fallbacks`]) so an undersized pool shows.
//!
//! Segments of a process killed by a signal stay in `/dev/shm` until a Zenoh
//! process of the host creates its first segment, which removes the orphans
//! (Zenoh's own cleanup, `zenoh::shm::cleanup_orphaned_shm_segments`).

use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{anyhow, Result};
use zenoh::bytes::ZBytes;
use zenoh::shm::{GarbageCollect, PosixShmProviderBackend, ShmProvider, ShmProviderBuilder};
use zenoh::Wait;

/// A shared-memory segment to allocate payloads from.
pub struct ShmPool {
    provider: ShmProvider<PosixShmProviderBackend>,
    bytes: usize,
    fallbacks: AtomicU64,
    allocated: AtomicU64,
}

impl std::fmt::Debug for ShmPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmPool").field("bytes", &self.bytes).field("fallbacks", &self.fallbacks()).finish()
    }
}

impl ShmPool {
    /// A pool of `bytes` (at least one page). Fails with the OS's reason when
    /// the segment cannot be made (`/dev/shm` full or absent).
    pub fn new(bytes: usize) -> Result<ShmPool> {
        let bytes = bytes.max(4096);
        let provider = ShmProviderBuilder::default_backend(bytes)
            .wait()
            .map_err(|e| anyhow!("making a {bytes}-byte shared-memory pool (is /dev/shm large enough?): {e}"))?;
        Ok(ShmPool { provider, bytes, fallbacks: AtomicU64::new(0), allocated: AtomicU64::new(0) })
    }

    /// The pool's size, bytes.
    pub fn size(&self) -> usize {
        self.bytes
    }

    /// A payload of `len` bytes written by `fill`: in the pool when it has
    /// room (after reclaiming chunks no one holds), else on the heap (counted).
    /// The second value says which.
    pub fn payload(&self, len: usize, fill: impl FnOnce(&mut [u8])) -> (ZBytes, bool) {
        if len > 0 {
            if let Ok(mut buf) = self.provider.alloc(len).with_policy::<GarbageCollect>().wait() {
                fill(&mut buf[..]);
                self.allocated.fetch_add(1, Ordering::Relaxed);
                return (ZBytes::from(buf), true);
            }
        }
        self.fallbacks.fetch_add(1, Ordering::Relaxed);
        let mut v = vec![0u8; len];
        fill(&mut v);
        (ZBytes::from(v), false)
    }

    /// Payloads that went out from the heap because the pool was full.
    pub fn fallbacks(&self) -> u64 {
        self.fallbacks.load(Ordering::Relaxed)
    }

    /// Payloads allocated in the pool.
    pub fn allocated(&self) -> u64 {
        self.allocated.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payloads_come_from_the_pool_until_it_is_full_then_from_the_heap() {
        let pool = ShmPool::new(64 * 1024).unwrap();
        let (a, in_shm) = pool.payload(1000, |b| b.fill(7));
        assert!(in_shm);
        assert!(a.as_shm().is_some());
        assert_eq!(a.to_bytes().as_ref(), &[7u8; 1000][..]);
        // Hold more than the pool: the rest fall back, counted, with the same content.
        let held: Vec<ZBytes> = (0..100).map(|i| pool.payload(4096, |b| b.fill(i as u8)).0).collect();
        assert!(pool.fallbacks() > 0);
        for (i, p) in held.iter().enumerate() {
            assert_eq!(p.len(), 4096);
            assert!(p.to_bytes().iter().all(|&x| x == i as u8));
        }
        // Dropped chunks are reclaimed: the pool serves again.
        drop(held);
        drop(a);
        let before = pool.fallbacks();
        let again: Vec<ZBytes> = (0..8).map(|_| pool.payload(4096, |b| b.fill(1)).0).collect();
        assert!(again.iter().all(|p| p.as_shm().is_some()), "a reclaimed pool serves");
        assert_eq!(pool.fallbacks(), before);
        assert_eq!(pool.allocated() + pool.fallbacks(), 1 + 100 + 8, "every payload counted once");
    }
}
