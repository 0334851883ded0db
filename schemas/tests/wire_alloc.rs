//! `wire::decode` never allocates more than its input's length.
//!
//! A separate test binary because it installs a global allocator that
//! records, per thread, the largest allocation made while tracking is on.
//! This is the only `unsafe` in the crate's tests: `GlobalAlloc` is an unsafe
//! trait; the implementation only forwards to `System`.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use proptest::prelude::*;
use temu_schemas::wire::{self, MAX_IMAGE_BYTES};
use temu_schemas::*;

struct Tracking;

thread_local! {
    static TRACK: Cell<bool> = const { Cell::new(false) };
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

fn note(size: usize) {
    // `try_with`: the allocator may run while thread-locals are torn down.
    if TRACK.try_with(Cell::get).unwrap_or(false) {
        let _ = LARGEST.try_with(|l| l.set(l.get().max(size)));
    }
}

// SAFETY: every call forwards to `System` with the caller's arguments.
unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: Tracking = Tracking;

/// The largest single allocation `decode(bytes)` makes.
fn largest_allocation(bytes: &[u8]) -> usize {
    LARGEST.with(|l| l.set(0));
    TRACK.with(|t| t.set(true));
    let r = wire::decode(bytes);
    TRACK.with(|t| t.set(false));
    drop(r);
    LARGEST.with(Cell::get)
}

fn header(stream: Stream) -> Vec<u8> {
    let mut b = wire::MAGIC.to_vec();
    b.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
    b.extend_from_slice(&[stream.tag(), 0]);
    b.extend_from_slice(&[0; 16]);
    b
}

#[test]
fn decode_allocates_at_most_the_input_length() {
    // Declared image lengths past the input (at, under and over the limit).
    for declared in [u32::MAX, MAX_IMAGE_BYTES as u32, MAX_IMAGE_BYTES as u32 + 1, 1 << 20, 100] {
        let mut b = header(Stream::Tactile);
        b.extend_from_slice(&[1, 0, 0, 0, 1, 0, 0, 0, 3]);
        b.extend_from_slice(&declared.to_le_bytes());
        b.extend_from_slice(&[0; 10]);
        assert!(wire::decode(&b).is_err());
        assert!(largest_allocation(&b) <= b.len(), "declared {declared}");
    }
    // A declared name length past the input.
    let mut b = header(Stream::Events);
    b.extend_from_slice(&[0; 8]);
    b.extend_from_slice(&[255, b'a', b'b']);
    assert!(wire::decode(&b).is_err());
    assert!(largest_allocation(&b) <= b.len());

    // Valid encodings and mutations of them. proptest's runner allocates, so
    // only the decode itself is tracked.
    let mut runner = proptest::test_runner::TestRunner::default();
    let strategy = (common::message(), any::<prop::sample::Index>(), any::<u8>());
    runner
        .run(&strategy, |(m, at, v)| {
            let mut b = wire::encode(&m);
            prop_assert!(largest_allocation(&b) <= b.len());
            let i = at.index(b.len());
            b[i] = v;
            prop_assert!(largest_allocation(&b) <= b.len());
            Ok(())
        })
        .unwrap();
}
