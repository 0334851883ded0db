//! # temu-archive: writing and reading TEMU archives
//!
//! The layout and its invariants are defined in [`temu_schemas::archive`];
//! this crate implements them with Parquet (zstd). In short: one folder per
//! (robot, stream) holding numbered segments, each written under a temporary
//! dot-name and published by a no-replace hard link once closed; an episodes
//! table per robot; `manifest.json` last.

mod merged;
mod reader;
pub mod repair;
pub mod wal;
mod writer;

pub use merged::MergedReader;
pub use reader::{list_segments, Archive, SegmentReader};
pub use writer::{next_free_index, write_manifest, writer_properties, ArchiveWriter, WriterOptions};

use std::path::PathBuf;

/// Everything that can go wrong with an archive, naming the file involved.
/// The underlying cause is part of the message (not a separate `source`), so
/// `{:#}` prints it once.
#[derive(Debug, thiserror::Error)]
pub enum ArchiveError {
    #[error("{path}: {cause}")]
    Io { path: PathBuf, cause: std::io::Error },
    #[error("{path}: parquet: {cause}")]
    Parquet { path: PathBuf, cause: parquet::errors::ParquetError },
    #[error("{path}: {cause}")]
    Batch { path: PathBuf, cause: temu_schemas::batches::BatchError },
    #[error("{path}: {cause}")]
    Episodes { path: PathBuf, cause: temu_schemas::batches::BatchError },
    #[error("{path}: arrow: {cause}")]
    Arrow { path: PathBuf, cause: arrow::error::ArrowError },
    #[error("{0}: output directory exists and is not empty; choose a new directory (nothing was overwritten)")]
    NotEmpty(PathBuf),
    #[error("{0}: segment already exists; refusing to overwrite it")]
    SegmentExists(PathBuf),
    #[error("{0}: no manifest.json: not a TEMU archive, or an incomplete one")]
    NoManifest(PathBuf),
    #[error("{path}: bad manifest: {detail}")]
    Manifest { path: PathBuf, detail: String },
    #[error("{path}: {detail}")]
    Layout { path: PathBuf, detail: String },
}

pub type Result<T> = std::result::Result<T, ArchiveError>;

pub(crate) fn io_err(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> ArchiveError {
    let path = path.into();
    move |cause| ArchiveError::Io { path, cause }
}
