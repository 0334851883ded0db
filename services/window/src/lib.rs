//! # temu-window: the pure windowing core
//!
//! Sensor messages in, feature [`Window`]s out, under a [`WindowSpec`]. The
//! live windowing service and the offline dataset builder both call this
//! crate, so training and serving cannot skew. No I/O, no clocks, no threads,
//! no async: every output is a function of the inputs given.
//!
//! The tensor layout of a window is documented in
//! [`temu_schemas::window`] (what Python users read); the resize arithmetic in
//! [`image`].
//!
//! # Invariants
//!
//! 1. **Order independence.** [`Assembler::window`]`(end)` depends only on the
//!    *set* of accepted samples stamped in `[end - span, end)` (plus the
//!    gripper and tactile samples in `[end - history_ns, end)` for the
//!    reference), never on arrival order or on when it is called. Stamps are
//!    *adjusted* stamps: the message's sensor stamp plus the spec's clock
//!    offset for its stream, applied before anything else.
//! 2. **Duplicates.** A message with the same stream and `seq`, or the same
//!    adjusted stamp, as one already buffered (or already dropped as
//!    non-finite) is [`Push::Duplicate`]: counted and ignored. Exact
//!    redeliveries therefore never matter. Two *different* messages claiming
//!    the same seq or stamp are a source fault: the first to arrive wins
//!    (the one place arrival order can matter; it is counted).
//! 3. **Lateness and emission.** The watermark is the largest adjusted stamp
//!    of an accepted sample over all used streams. A sample stamped before
//!    `watermark - lateness_ns` is [`Push::TooLate`]: counted and dropped.
//!    Each stream also has its own watermark ([`Assembler::stream_watermark`]:
//!    the largest stamp it delivered). The window ending at `end` is final —
//!    [`Assembler::ready`] — as soon as **every used stream has got
//!    `skew_ns` past its [`Assembler::final_point`]** for that window (the
//!    last stamp at which a sample of that stream could still change it: the
//!    target of its last slot, or `end - 1` for the streams read up to the
//!    end — tactile and gripper for the reference, joints for `proprio`), or
//!    at the latest at the **deadline**, once the watermark is `lateness_ns`
//!    past `end`; a stream still short of its final point then (quiet, dead,
//!    lagging) is not waited for and what it did not deliver is masked. No
//!    fixed wait: with the simulator's rates and the seeds' spec a window is
//!    final when its slowest stream (the 10 Hz gripper) delivers its next
//!    sample. All of this is sensor time, never arrival order or wall clock.
//!    So a window is the same whatever the arrival order, as long as every
//!    sample arrives (a) before its own stream has delivered a sample stamped
//!    `skew_ns` or more after it, and (b) before any stream has delivered one
//!    stamped `lateness_ns` or more after it: every permutation in which each
//!    stream keeps its stamp order (give or take `skew_ns`) and lags the
//!    others by less than `lateness_ns`. A sample breaking (a) that is not
//!    too late still counts for later windows, and the [`Streamer`] counts it
//!    ([`StreamCounters::after_emit`]). (The [`Assembler`] accepts any stamp:
//!    a single sample stamped far in the future would move its watermark.
//!    The streaming [`Streamer`] refuses such samples and resets a robot
//!    whose clock jumps, by its [`ClockPolicy`]; align steady offsets with
//!    `clock_offsets_ns`.)
//! 4. **Gaps are masked, never interpolated.** A timestep with no sample of a
//!    stream has mask 0 (zeros) for the inputs using it. Samples are picked
//!    only from inside their timestep ([`temu_schemas::window::Sampling`]), so
//!    slots of a timestep with at least one sample take the nearest sample *of
//!    that timestep*. A stream never seen (a dead sensor) masks its input
//!    completely; the window is still produced.
//! 5. **Non-finite values.** An F/T, joint or gripper sample with any NaN or
//!    infinite value is dropped ([`Push::NonFinite`]), counted per stream and,
//!    per window, in [`Window::dropped_non_finite`] (distinct such samples
//!    stamped in the window's range); it never reaches a tensor and does not
//!    move the watermark.
//! 6. **Pre-contact reference** (Li et al. 2018; [`Assembler::reference`]),
//!    found by the spec's `reference.contact` rule over the samples stamped in
//!    `[end - history_ns, end)` only (so the answer is a function of that
//!    range alone):
//!    - `force` (the default, and what a spec without the key means): `t_edge`
//!      is the stamp of the latest gripper sample with `force_n >=
//!      contact_force_n` whose previous gripper sample (by stamp, among
//!      accepted ones) has `force_n < contact_force_n`;
//!    - `width` (grippers without a force reading): scanning forward, the
//!      widest width since the gripper last opened; `t_edge` is the latest
//!      sample whose width is `closing_m` below it (reopening to within
//!      `closing_m / 2` of it re-arms);
//!    - `tactile`: scanning the tactile frames forward, `t_edge` is the latest
//!      frame whose mean absolute difference from the baseline (the first
//!      frame since the last release) reaches `change`; falling below
//!      `change / 2` is a release and makes that frame the new baseline.
//!
//!    The reference is the latest tactile frame stamped in `[end -
//!    history_ns, t_edge]` (for `tactile`, the frame just before `t_edge`). With `reference.subtract` it is
//!    subtracted from every tactile frame of the window. None found →
//!    `reference_found = false` and **no subtraction** (values stay in
//!    `[0, 1]`). The gripper stream is used whenever the spec has a tactile
//!    input or `proprio`, so a dead gripper also means no reference.
//! 7. **`proprio`** needs both a joint and a gripper sample in a timestep
//!    (each the latest one in the timestep); otherwise the timestep is masked.
//! 8. **Eviction.** [`Assembler::evict`]`(before)` keeps exactly what windows
//!    ending at or after `before` need (`span`; `history_ns` for gripper and
//!    tactile), so a live assembler that evicts and an offline one that keeps
//!    everything produce bit-identical windows for those ends.
//! 9. **Determinism.** `f32` arithmetic in a fixed loop order, ordered maps
//!    only, no parallel reductions: the same samples give bit-identical
//!    windows on every run. Standardisation is `(v - mean) / std` in `f32`,
//!    applied to unmasked values only.
//!
//! Messages that cannot be used are [`Push::Undecodable`] (JPEG frames that
//! do not decode or decode to another size than they declare, empty frames,
//! wrong data lengths, a stamp overflowing with its clock offset): counted per
//! stream; the windows mask what they would have filled; streams the spec does not use are [`Push::Unused`].
//!
//! [`Streamer`] adds the streaming policy (hop grid, emit when final, evict)
//! that the service and an offline replay share; [`windows_at`] is the plain
//! offline form.
//!
//! JPEG frames are decoded (the `image` crate) and resized once, on push; see
//! [`image`].
//!
//! Memory: buffered image frames are stored already resized (`3*W*H` `u8`
//! each, the window's own pixels); tactile frames are kept for `history_ns`,
//! so a 30 Hz tactile input of 32x32 with 30 s of history holds ~2.8 MB.

#![forbid(unsafe_code)]

pub mod core;
pub mod image;
pub mod stream;

pub use crate::core::{Assembler, Counters, ImageRefs, Push, Reference, StreamCounters, Undecodable, WindowRefs};
pub use crate::image::ImageError;
pub use crate::stream::{grid_ceil, hop_ends, windows_at, ClockCounters, ClockPolicy, FrameEnds, HopEnds, Jump, Streamer};
pub use temu_schemas::window::{SpecError, Window, WindowInput, WindowSpec};
