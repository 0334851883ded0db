//! # temu-schemas: TEMU's contract crate
//!
//! The one place where TEMU defines what crosses a process or file boundary:
//!
//! - [`messages`]: the message type of every PoseIt stream;
//! - [`wire`]: their compact binary encoding on Zenoh (tagged with message type
//!   and schema version; decoding untrusted bytes never panics);
//! - [`keys`]: the Zenoh key-expression layout of a robot fleet, with builders
//!   and a parser — no other code writes a key string by hand;
//! - [`batches`]: the Arrow schema of each stream and message ↔ `RecordBatch`;
//! - [`episodes`]: the episodes table of an archive;
//! - [`archive`]: the on-disk archive layout and its manifest;
//! - [`window`]: the feature-window spec (versioned JSON) and the window
//!   message with its binary encoding;
//! - [`inference`]: predictions and slip alerts (JSON, with JSON Schemas in
//!   `schemas/json/`) and the timing attachment windows travel with.

pub mod archive;
pub mod batches;
pub mod episodes;
pub mod inference;
pub mod json_schemas;
pub mod keys;
pub mod messages;
pub mod window;
pub mod wire;

pub use messages::*;
