//! The on-disk archive layout: what `temu sim --out`, the recorder and the
//! PoseIt importer write, and what replay and the dataset builder read.
//!
//! ```text
//! DIR/
//!   manifest.json                                   format and schema versions, source, counts
//!   robot=<id>/stream=<stream>/part-<NNNNNN>.parquet  messages of one stream of one robot
//!   episodes/robot=<id>/part-<NNNNNN>.parquet         the episodes table (crate::episodes)
//! ```
//!
//! Invariants:
//! - Directories are hive partitions, so `pyarrow.dataset.dataset(DIR/"robot=r0"/"stream=ft",
//!   partitioning="hive")`, `polars.scan_parquet("DIR/robot=*/stream=ft/*.parquet", hive_partitioning=True)`
//!   and DuckDB's `read_parquet('DIR/*/stream=ft/*.parquet', hive_partitioning=true)` read
//!   an archive with no TEMU code. Column layouts are in [`crate::batches`] and
//!   [`crate::episodes`]; files are Parquet with zstd compression.
//! - Within one (robot, stream), segment numbers increase with time and rows are
//!   in source order (increasing `seq`); reading the parts in name order gives
//!   the stream as it was produced.
//! - A segment is written under a temporary dot-name ([`temp_segment_name`]) and
//!   renamed to its final name only once complete, so every file with a final
//!   name is a whole Parquet file. Readers (TEMU's, pyarrow's, DuckDB's defaults)
//!   skip dot-files. A writer never replaces an existing final segment.
//! - `manifest.json` is written last (also via a temporary name), so an archive
//!   with a manifest is complete; [`Manifest::format_version`] changes with any
//!   layout change. Its counts are derived from the segment files themselves
//!   (row counts from the Parquet footers, payload bytes from each segment's
//!   `temu.payload_bytes` key-value metadata), so it can always be rebuilt.
//!
//! ## Live recording: write-ahead segments
//!
//! The recorder appends each (robot, stream)'s messages to a write-ahead log
//! `.part-<NNNNNN>.wal` ([`wal_segment_name`]) and converts it to the Parquet
//! segment of the same number when the segment rotates (by time or size):
//! Parquet is built under `.part-<NNNNNN>.parquet.inprogress`, published, and
//! only then is the log deleted. A killed recorder therefore leaves at most
//! the open logs (and perhaps a half-built `.inprogress` file); `temu archive
//! recover` converts every log's valid prefix into its segment and removes the
//! leftovers. Log format, little-endian:
//!
//! ```text
//! header: "TEMUWAL" 0x01 | schema version u16 | stream tag u8 | robot id length u8 | robot id
//! frame*: payload length u32 | CRC-32 (IEEE) of payload u32 | payload = one wire-encoded message
//! ```
//!
//! A frame that is truncated, fails its CRC or does not decode ends the valid
//! prefix (a crash can only tear the last frame).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::keys::RobotId;
use crate::messages::Stream;

/// Version of this layout.
pub const ARCHIVE_FORMAT_VERSION: u32 = 1;
/// Name of the manifest file at the archive root.
pub const MANIFEST_FILE: &str = "manifest.json";
/// Folder of the episodes table.
pub const EPISODES_DIR: &str = "episodes";
/// Extension of final segment files.
pub const SEGMENT_EXT: &str = "parquet";
/// Extension of segments still being written.
pub const TEMP_EXT: &str = "inprogress";
/// Extension of the recorder's write-ahead logs.
pub const WAL_EXT: &str = "wal";

/// `DIR/robot=<id>`
pub fn robot_dir(root: &Path, robot: &RobotId) -> PathBuf {
    root.join(format!("robot={robot}"))
}

/// `DIR/robot=<id>/stream=<stream>`
pub fn stream_dir(root: &Path, robot: &RobotId, stream: Stream) -> PathBuf {
    robot_dir(root, robot).join(format!("stream={}", stream.name()))
}

/// `DIR/episodes/robot=<id>`
pub fn episodes_dir(root: &Path, robot: &RobotId) -> PathBuf {
    root.join(EPISODES_DIR).join(format!("robot={robot}"))
}

/// `part-<NNNNNN>.parquet`
pub fn segment_name(index: u32) -> String {
    format!("part-{index:06}.{SEGMENT_EXT}")
}

/// `.part-<NNNNNN>.parquet.inprogress`: the name a segment has while written.
pub fn temp_segment_name(index: u32) -> String {
    format!(".{}.{TEMP_EXT}", segment_name(index))
}

/// `.part-<NNNNNN>.wal`: the recorder's write-ahead log of a segment.
pub fn wal_segment_name(index: u32) -> String {
    format!(".part-{index:06}.{WAL_EXT}")
}

/// Segment index of a write-ahead log file name.
pub fn parse_wal_segment_name(name: &str) -> Option<u32> {
    parse_segment_name(&format!("{}.{SEGMENT_EXT}", name.strip_prefix('.')?.strip_suffix(&format!(".{WAL_EXT}"))?))
}

/// Magic bytes that open a write-ahead log.
pub const WAL_MAGIC: [u8; 8] = *b"TEMUWAL\x01";
/// Key-value metadata key of a segment's payload bytes (wire-encoding size).
pub const PAYLOAD_BYTES_KEY: &str = "temu.payload_bytes";

/// Segment index of a final segment file name, `None` for anything else.
pub fn parse_segment_name(name: &str) -> Option<u32> {
    let digits = name.strip_prefix("part-")?.strip_suffix(&format!(".{SEGMENT_EXT}"))?;
    if digits.len() < 6 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// Segment index of a temporary segment file name, `None` for anything else.
pub fn parse_temp_segment_name(name: &str) -> Option<u32> {
    parse_segment_name(name.strip_prefix('.')?.strip_suffix(&format!(".{TEMP_EXT}"))?)
}

/// Parses a `key=value` hive partition folder name.
pub fn parse_partition<'a>(dir_name: &'a str, key: &str) -> Option<&'a str> {
    dir_name.strip_prefix(key)?.strip_prefix('=')
}

/// Message and segment counts of one (robot, stream).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamCount {
    pub messages: u64,
    pub segments: u32,
    /// Payload bytes (the wire encoding's size), for throughput figures.
    pub payload_bytes: u64,
}

/// What an archive holds, per robot.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSummary {
    pub episodes: u64,
    pub streams: BTreeMap<String, StreamCount>,
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always `"temu-archive"`.
    pub format: String,
    pub format_version: u32,
    /// [`crate::messages::SCHEMA_VERSION`] of the message tables.
    pub schema_version: u16,
    /// [`crate::episodes::EPISODES_SCHEMA_VERSION`].
    pub episodes_schema_version: u16,
    /// Program and version that wrote it, e.g. `temu 0.1.0`.
    pub created_by: String,
    /// Where the data came from: `{"kind": "sim", "seed": …, "config": {…}}`,
    /// `{"kind": "record", …}` or `{"kind": "poseit", …}`.
    pub source: serde_json::Value,
    /// Per robot id.
    pub robots: BTreeMap<String, RobotSummary>,
}

impl Manifest {
    pub const FORMAT: &'static str = "temu-archive";

    pub fn new(created_by: impl Into<String>, source: serde_json::Value) -> Manifest {
        Manifest {
            format: Manifest::FORMAT.into(),
            format_version: ARCHIVE_FORMAT_VERSION,
            schema_version: crate::messages::SCHEMA_VERSION,
            episodes_schema_version: crate::episodes::EPISODES_SCHEMA_VERSION,
            created_by: created_by.into(),
            source,
            robots: BTreeMap::new(),
        }
    }
}
