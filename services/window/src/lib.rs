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
//! 3. **Lateness.** The watermark is the largest adjusted stamp of an accepted
//!    sample over all used streams. A sample stamped before `watermark -
//!    lateness_ns` is [`Push::TooLate`]: counted and dropped. So any arrival
//!    permutation in which no sample comes more than `lateness_ns` (in sensor
//!    time) behind the newest one changes nothing, and the window ending at
//!    `end` is final once [`Assembler::ready`]`(end)`: `watermark >= end +
//!    lateness_ns`. (The [`Assembler`] accepts any stamp: a single sample
//!    stamped far in the future would move its watermark. The streaming
//!    [`Streamer`] refuses such samples and resets a robot whose clock jumps,
//!    by its [`ClockPolicy`]; align steady offsets with `clock_offsets_ns`.)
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
//! Messages that cannot be used are [`Push::Undecodable`] (JPEG frames — not
//! decoded yet —, empty frames, wrong data lengths, a stamp overflowing with
//! its clock offset); streams the spec does not use are [`Push::Unused`].
//!
//! [`Streamer`] adds the streaming policy (hop grid, emit when final, evict)
//! that the service and an offline replay share; [`windows_at`] is the plain
//! offline form.
//!
//! Memory: buffered image frames are stored already resized (`3*W*H` `f32`
//! each); tactile frames are kept for `history_ns`, so a 30 Hz tactile input
//! of 32x32 with 30 s of history holds ~11 MB.

#![forbid(unsafe_code)]

pub mod core;
pub mod image;
pub mod stream;

pub use crate::core::{Assembler, Counters, Push, Reference, StreamCounters, Undecodable};
pub use crate::image::ImageError;
pub use crate::stream::{grid_ceil, hop_ends, windows_at, ClockCounters, ClockPolicy, HopEnds, Jump, Streamer};
pub use temu_schemas::window::{SpecError, Window, WindowInput, WindowSpec};
