//! glibc's malloc, tuned for a service that runs for days.
//!
//! By default each thread that allocates gets its own arena (up to 8 per
//! core), and large blocks freed back into an arena are rarely returned to the
//! OS; glibc also raises its mmap threshold each time a large mapped block is
//! freed, so later large blocks land in the arenas too. A service whose large
//! allocations come and go in bursts — the metrics service's Rerun file footer
//! at each rotation, the recorder's conversions of each rotation's logs — then
//! keeps the high-water mark resident, or creeps up by a few MB per burst while
//! its heap stays flat (heaptrack; RELIABILITY.md).

/// Two arenas, and every block from 256 KiB up in its own mapping (the
/// threshold fixed, not raised by glibc as large blocks are freed), so what a
/// burst allocated goes back to the OS when it is freed. Call it first thing
/// in the service's `main`, before its threads start. A no-op off glibc.
pub fn tune_for_long_runs() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: `mallopt` only sets allocator parameters; called before the service's threads start.
    unsafe {
        nix::libc::mallopt(nix::libc::M_ARENA_MAX, 2);
        nix::libc::mallopt(nix::libc::M_MMAP_THRESHOLD, 256 << 10);
    }
}

/// Hands the pages of freed memory back to the OS (glibc's `malloc_trim`,
/// which also releases free pages inside the arenas, not only at their top).
/// For a service after a burst it has freed — a Rerun file closed at
/// rotation, a conversion finished, a router's backlog drained — so that its
/// resident set shows what it holds, not its high-water mark. It walks the
/// free lists, so it is called after a burst or on a slow timer, never per
/// message. A no-op off glibc.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: `malloc_trim` only returns free pages to the OS; it is thread-safe.
    unsafe {
        nix::libc::malloc_trim(0);
    }
}
