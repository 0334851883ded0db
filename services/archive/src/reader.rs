//! Archive reader: the manifest, robots, streams and their segments in order.

use std::fs::File;
use std::path::{Path, PathBuf};

use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};
use temu_schemas::archive::{self, Manifest};
use temu_schemas::batches;
use temu_schemas::episodes::{self, EpisodeRecord};
use temu_schemas::keys::RobotId;
use temu_schemas::{Message, Stream};

use crate::{io_err, ArchiveError, Result};

/// An archive opened for reading.
#[derive(Debug, Clone)]
pub struct Archive {
    root: PathBuf,
    manifest: Manifest,
}

/// Final segment files of a folder, in segment order (temporary files skipped).
pub fn list_segments(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io_err(dir)(e)),
    };
    let mut segs = Vec::new();
    for entry in rd {
        let entry = entry.map_err(io_err(dir))?;
        if let Some(i) = archive::parse_segment_name(&entry.file_name().to_string_lossy()) {
            segs.push((i, entry.path()));
        }
    }
    segs.sort();
    Ok(segs.into_iter().map(|(_, p)| p).collect())
}

fn open_parquet(path: &Path, batch_size: usize) -> Result<ParquetRecordBatchReader> {
    // Without a time slice every row group is read, so there is always a reader.
    open_segment(path, batch_size, None)?
        .ok_or_else(|| ArchiveError::Layout { path: path.to_path_buf(), detail: "no row group to read".into() })
}

/// Bytes a decoded batch aims at: large enough to amortise per-batch work,
/// small enough that its buffers come from the allocator's heap rather than
/// fresh zeroed pages each time (at PoseIt's resolutions 1024 rows of frames
/// are ~1 GB raw; page faults then cost more than decoding).
const BATCH_BYTES: u64 = 1 << 20;

/// … and for time slices ([`Archive::stream_reader_between`]), which the
/// dataset builder reads on several threads at once: smaller (the sliding
/// build of the default dataset: 4,738–5,185 windows/s in three runs with
/// it, 4,088–4,785 in five with 1 MB; the VM's noise is about ±5 %).
const SLICE_BATCH_BYTES: u64 = 256 << 10;

/// Rows per batch for a file: at most `max_rows`, about `bytes` of decoded
/// data by the first row group's size per row, at least 16.
fn batch_rows_for(meta: &parquet::file::metadata::ParquetMetaData, max_rows: usize, bytes: u64) -> usize {
    match meta.row_groups().first() {
        Some(rg) if rg.num_rows() > 0 => {
            let per_row = (rg.total_byte_size().max(1) as u64).div_ceil(rg.num_rows() as u64).max(1);
            ((bytes / per_row) as usize).clamp(16, max_rows.max(16))
        }
        _ => max_rows,
    }
}

/// A segment opened for reading in batches of about [`BATCH_BYTES`]; with a
/// time slice `[from, to)`, only the row groups that can hold a stamp in it
/// (by the `stamp_ns` column's statistics; a row group without them is read),
/// in batches of about [`SLICE_BATCH_BYTES`]. `None`: no row group can.
fn open_segment(path: &Path, batch_size: usize, slice: Option<(i64, i64)>) -> Result<Option<ParquetRecordBatchReader>> {
    use parquet::file::statistics::Statistics;
    let file = File::open(path).map_err(io_err(path))?;
    let err = |cause| ArchiveError::Parquet { path: path.to_path_buf(), cause };
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(err)?;
    let Some((from, to)) = slice else {
        let rows = batch_rows_for(builder.metadata(), batch_size, BATCH_BYTES);
        return builder.with_batch_size(rows).build().map(Some).map_err(err);
    };
    let stamp_col = builder.metadata().file_metadata().schema_descr().columns().iter().position(|c| c.name() == "stamp_ns");
    let groups: Vec<usize> = builder
        .metadata()
        .row_groups()
        .iter()
        .enumerate()
        .filter(|(_, rg)| match stamp_col.and_then(|c| rg.column(c).statistics()) {
            Some(Statistics::Int64(st)) => match (st.min_opt(), st.max_opt()) {
                (Some(&lo), Some(&hi)) => lo < to && hi >= from,
                _ => true,
            },
            _ => true,
        })
        .map(|(i, _)| i)
        .collect();
    if groups.is_empty() {
        return Ok(None);
    }
    let rows = batch_rows_for(builder.metadata(), batch_size, SLICE_BATCH_BYTES);
    builder.with_row_groups(groups).with_batch_size(rows).build().map(Some).map_err(err)
}

impl Archive {
    /// Opens an archive; it must have a manifest of a supported version.
    pub fn open(root: impl Into<PathBuf>) -> Result<Archive> {
        let root = root.into();
        let path = root.join(archive::MANIFEST_FILE);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(ArchiveError::NoManifest(root)),
            Err(e) => return Err(io_err(&path)(e)),
        };
        let manifest: Manifest = serde_json::from_slice(&bytes)
            .map_err(|e| ArchiveError::Manifest { path: path.clone(), detail: e.to_string() })?;
        if manifest.format != Manifest::FORMAT {
            return Err(ArchiveError::Manifest { path, detail: format!("format is `{}`, not `{}`", manifest.format, Manifest::FORMAT) });
        }
        if manifest.format_version != archive::ARCHIVE_FORMAT_VERSION {
            return Err(ArchiveError::Manifest {
                path,
                detail: format!(
                    "format version {} is not supported (this build reads {})",
                    manifest.format_version,
                    archive::ARCHIVE_FORMAT_VERSION
                ),
            });
        }
        if manifest.schema_version != temu_schemas::SCHEMA_VERSION {
            return Err(ArchiveError::Manifest {
                path,
                detail: format!(
                    "message schema version {} is not supported (this build reads {})",
                    manifest.schema_version,
                    temu_schemas::SCHEMA_VERSION
                ),
            });
        }
        Ok(Archive { root, manifest })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Robots with data, from the folders (sorted).
    pub fn robots(&self) -> Result<Vec<RobotId>> {
        let mut out = Vec::new();
        for entry in std::fs::read_dir(&self.root).map_err(io_err(&self.root))? {
            let entry = entry.map_err(io_err(&self.root))?;
            let name = entry.file_name();
            if let Some(id) = archive::parse_partition(&name.to_string_lossy(), "robot") {
                let id = RobotId::new(id).map_err(|e| ArchiveError::Layout { path: entry.path(), detail: e.to_string() })?;
                out.push(id);
            }
        }
        out.sort();
        Ok(out)
    }

    /// Streams a robot has folders for, in tag order.
    pub fn streams(&self, robot: &RobotId) -> Vec<Stream> {
        Stream::ALL.into_iter().filter(|s| archive::stream_dir(&self.root, robot, *s).is_dir()).collect()
    }

    /// Final segments of one (robot, stream), in order.
    pub fn segments(&self, robot: &RobotId, stream: Stream) -> Result<Vec<PathBuf>> {
        list_segments(&archive::stream_dir(&self.root, robot, stream))
    }

    /// Reads one (robot, stream) batch by batch.
    pub fn stream_reader(&self, robot: &RobotId, stream: Stream) -> Result<SegmentReader> {
        Ok(SegmentReader::whole(stream, self.segments(robot, stream)?))
    }

    /// Reads the messages of one (robot, stream) stamped in `[from_ns,
    /// to_ns)`, in archive order, batch by batch; row groups that cannot
    /// hold such a stamp are not read (a slice of a long recording costs
    /// about its share of it).
    pub fn stream_reader_between(&self, robot: &RobotId, stream: Stream, from_ns: i64, to_ns: i64) -> Result<SegmentReader> {
        Ok(SegmentReader {
            stream,
            segments: self.segments(robot, stream)?.into(),
            current: None,
            batch_rows: 1024,
            between: Some((from_ns, to_ns)),
            scanned: 0,
        })
    }

    /// The earliest stamp of one (robot, stream), `None` when it holds no
    /// message: from the `stamp_ns` column's statistics in the segments'
    /// footers, without decoding a row; a segment whose row groups lack them
    /// is read (its rows decoded) instead.
    pub fn first_stamp(&self, robot: &RobotId, stream: Stream) -> Result<Option<i64>> {
        use parquet::file::reader::FileReader;
        use parquet::file::statistics::Statistics;
        let mut first: Option<i64> = None;
        for path in self.segments(robot, stream)? {
            let file = File::open(&path).map_err(io_err(&path))?;
            let reader = parquet::file::serialized_reader::SerializedFileReader::new(file)
                .map_err(|cause| ArchiveError::Parquet { path: path.clone(), cause })?;
            let meta = reader.metadata();
            let col = meta.file_metadata().schema_descr().columns().iter().position(|c| c.name() == "stamp_ns");
            // Every non-empty row group's minimum, or `None` when one of them has no statistic.
            let mins: Option<Vec<i64>> = meta
                .row_groups()
                .iter()
                .filter(|rg| rg.num_rows() > 0)
                .map(|rg| match col.and_then(|c| rg.column(c).statistics()) {
                    Some(Statistics::Int64(st)) => st.min_opt().copied(),
                    _ => None,
                })
                .collect();
            let seg_min = match mins {
                Some(mins) => mins.into_iter().min(),
                None => {
                    let mut m: Option<i64> = None;
                    for batch in SegmentReader::whole(stream, vec![path.clone()]) {
                        for msg in batch? {
                            let t = msg.header().stamp_ns;
                            m = Some(m.map_or(t, |m| m.min(t)));
                        }
                    }
                    m
                }
            };
            if let Some(t) = seg_min {
                first = Some(first.map_or(t, |f| f.min(t)));
            }
        }
        Ok(first)
    }

    /// Reads one (robot, stream) whole.
    pub fn read_stream(&self, robot: &RobotId, stream: Stream) -> Result<Vec<Message>> {
        read_stream_dir(&archive::stream_dir(&self.root, robot, stream), stream)
    }

    /// The robot's episodes table, in episode order.
    pub fn read_episodes(&self, robot: &RobotId) -> Result<Vec<EpisodeRecord>> {
        read_episodes_dir(&archive::episodes_dir(&self.root, robot))
    }
}

/// Every message of the final segments in a stream folder, in order (no
/// manifest needed: recovery reads archives that have none yet).
pub(crate) fn read_stream_dir(dir: &Path, stream: Stream) -> Result<Vec<Message>> {
    let mut out = Vec::new();
    let reader = SegmentReader::whole(stream, list_segments(dir)?);
    for batch in reader {
        out.extend(batch?);
    }
    Ok(out)
}

/// Every row of the final segments of an episodes folder, in episode order.
pub(crate) fn read_episodes_dir(dir: &Path) -> Result<Vec<EpisodeRecord>> {
    let mut out = Vec::new();
    for path in list_segments(dir)? {
        for batch in open_parquet(&path, 4096)? {
            let batch = batch.map_err(|cause| ArchiveError::Arrow { path: path.clone(), cause })?;
            out.extend(
                episodes::episodes_from_batch(&batch).map_err(|cause| ArchiveError::Episodes { path: path.clone(), cause })?,
            );
        }
    }
    out.sort_by_key(|r| r.episode);
    Ok(out)
}

/// Iterates the messages of one (robot, stream) a batch at a time, across
/// its segments in order. Memory stays at one batch.
pub struct SegmentReader {
    stream: Stream,
    segments: std::collections::VecDeque<PathBuf>,
    current: Option<(PathBuf, ParquetRecordBatchReader)>,
    batch_rows: usize,
    /// Only messages stamped in `[from, to)`.
    between: Option<(i64, i64)>,
    scanned: u64,
}

impl SegmentReader {
    /// Every row of `segments`, in order.
    fn whole(stream: Stream, segments: Vec<PathBuf>) -> SegmentReader {
        SegmentReader { stream, segments: segments.into(), current: None, batch_rows: 1024, between: None, scanned: 0 }
    }

    /// Rows decoded so far, before a time slice's filter: what reading cost.
    pub fn rows_scanned(&self) -> u64 {
        self.scanned
    }
}

impl Iterator for SegmentReader {
    type Item = Result<Vec<Message>>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some((path, reader)) = &mut self.current {
                match reader.next() {
                    Some(Ok(batch)) => {
                        self.scanned += batch.num_rows() as u64;
                        let msgs = batches::from_record_batch(self.stream, &batch)
                            .map_err(|cause| ArchiveError::Batch { path: path.clone(), cause });
                        return Some(match (msgs, self.between) {
                            (Ok(mut m), Some((from, to))) => {
                                m.retain(|m| (from..to).contains(&m.header().stamp_ns));
                                Ok(m)
                            }
                            (r, _) => r,
                        });
                    }
                    Some(Err(cause)) => return Some(Err(ArchiveError::Arrow { path: path.clone(), cause })),
                    None => self.current = None,
                }
            }
            let path = self.segments.pop_front()?;
            match open_segment(&path, self.batch_rows, self.between) {
                Ok(Some(r)) => self.current = Some((path, r)),
                Ok(None) => {}
                Err(e) => return Some(Err(e)),
            }
        }
    }
}
