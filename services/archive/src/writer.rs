//! Archive writer: buffered per (robot, stream), rotated by size, crash-safe
//! publication of each segment.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use temu_schemas::archive::{self, Manifest, StreamCount};
use temu_schemas::batches;
use temu_schemas::episodes::{self, EpisodeRecord};
use temu_schemas::keys::RobotId;
use temu_schemas::{wire, Message, Stream};

use crate::{io_err, ArchiveError, Result};

/// Knobs of the writer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WriterOptions {
    /// A segment is closed and a new one started once its file reaches this size.
    pub max_segment_bytes: u64,
    /// Messages buffered per stream before they are encoded into a batch.
    pub batch_rows: usize,
    /// Bytes of payload buffered per stream before a batch is encoded.
    pub batch_bytes: usize,
    /// Rows per Parquet row group (bounds reader and writer memory).
    pub row_group_rows: usize,
    /// zstd level (1 = fastest).
    pub zstd_level: i32,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            max_segment_bytes: 256 << 20,
            batch_rows: 2048,
            batch_bytes: 8 << 20,
            row_group_rows: 8192,
            zstd_level: 1,
        }
    }
}

/// One open segment: a Parquet file under its temporary name.
struct OpenSegment {
    writer: ArrowWriter<File>,
    payload_bytes: u64,
    temp: PathBuf,
    final_path: PathBuf,
}

/// Writer state of one (robot, stream).
struct StreamState {
    dir: PathBuf,
    stream: Stream,
    next_index: u32,
    open: Option<OpenSegment>,
    buffer: Vec<Message>,
    buffered_bytes: usize,
    count: StreamCount,
}

/// Parquet settings of every segment TEMU writes.
pub fn writer_properties(zstd_level: i32, row_group_rows: usize) -> Result<WriterProperties> {
    let level = ZstdLevel::try_new(zstd_level).map_err(|cause| ArchiveError::Parquet { path: PathBuf::new(), cause })?;
    Ok(WriterProperties::builder()
        .set_compression(Compression::ZSTD(level))
        .set_max_row_group_row_count(Some(row_group_rows.max(1)))
        .set_created_by(format!("temu {}", env!("CARGO_PKG_VERSION")))
        // Image blobs never repeat: a dictionary only costs time.
        .set_column_dictionary_enabled("data".into(), false)
        .build())
}

/// Smallest segment index not used by any final or temporary segment in `dir`,
/// so a writer never reuses (and so never overwrites) a name.
pub fn next_free_index(dir: &Path) -> Result<u32> {
    let mut next = 0u32;
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(io_err(dir)(e)),
    };
    for entry in rd {
        let entry = entry.map_err(io_err(dir))?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if let Some(i) = archive::parse_segment_name(&name)
            .or_else(|| archive::parse_temp_segment_name(&name))
            .or_else(|| archive::parse_wal_segment_name(&name))
        {
            next = next.max(i.saturating_add(1));
        }
    }
    Ok(next)
}

/// Moves a closed temporary file to its final name without ever replacing an
/// existing file (a hard link fails if the target exists), then syncs the folder.
pub(crate) fn publish(temp: &Path, final_path: &Path) -> Result<()> {
    match std::fs::hard_link(temp, final_path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            return Err(ArchiveError::SegmentExists(final_path.to_path_buf()))
        }
        Err(e) => return Err(io_err(final_path)(e)),
    }
    std::fs::remove_file(temp).map_err(io_err(temp))?;
    if let Some(dir) = final_path.parent() {
        File::open(dir).and_then(|d| d.sync_all()).map_err(io_err(dir))?;
    }
    Ok(())
}

impl StreamState {
    fn flush_buffer(&mut self, props: &WriterProperties, opts: &WriterOptions) -> Result<()> {
        if self.buffer.is_empty() {
            return Ok(());
        }
        let payload = self.buffered_bytes as u64;
        let batch = batches::to_record_batch(self.stream, &self.buffer)
            .map_err(|cause| ArchiveError::Batch { path: self.dir.clone(), cause })?;
        self.buffer.clear();
        self.buffered_bytes = 0;
        if self.open.is_none() {
            std::fs::create_dir_all(&self.dir).map_err(io_err(&self.dir))?;
            let index = self.next_index.max(next_free_index(&self.dir)?);
            self.next_index = index + 1;
            let temp = self.dir.join(archive::temp_segment_name(index));
            let final_path = self.dir.join(archive::segment_name(index));
            if final_path.exists() {
                return Err(ArchiveError::SegmentExists(final_path));
            }
            let file = File::options().write(true).create_new(true).open(&temp).map_err(io_err(&temp))?;
            let writer = ArrowWriter::try_new(file, batches::arrow_schema(self.stream), Some(props.clone()))
                .map_err(|cause| ArchiveError::Parquet { path: temp.clone(), cause })?;
            self.open = Some(OpenSegment { writer, temp, final_path, payload_bytes: 0 });
            self.count.segments += 1;
        }
        let seg = self.open.as_mut().expect("opened above");
        seg.payload_bytes += payload;
        seg.writer.write(&batch).map_err(|cause| ArchiveError::Parquet { path: seg.temp.clone(), cause })?;
        if seg.writer.in_progress_size() > 64 << 20 {
            seg.writer.flush().map_err(|cause| ArchiveError::Parquet { path: seg.temp.clone(), cause })?;
        }
        let size = seg.writer.bytes_written() as u64 + seg.writer.in_progress_size() as u64;
        if size >= opts.max_segment_bytes {
            self.close_segment()?;
        }
        Ok(())
    }

    fn close_segment(&mut self) -> Result<()> {
        if let Some(mut seg) = self.open.take() {
            seg.writer.append_key_value_metadata(KeyValue::new(
                archive::PAYLOAD_BYTES_KEY.to_string(),
                seg.payload_bytes.to_string(),
            ));
            let file = seg
                .writer
                .into_inner()
                .map_err(|cause| ArchiveError::Parquet { path: seg.temp.clone(), cause })?;
            file.sync_all().map_err(io_err(&seg.temp))?;
            drop(file);
            publish(&seg.temp, &seg.final_path)?;
        }
        Ok(())
    }
}

/// Writes a new archive.
pub struct ArchiveWriter {
    root: PathBuf,
    opts: WriterOptions,
    props: WriterProperties,
    manifest: Manifest,
    streams: BTreeMap<(RobotId, Stream), StreamState>,
    episodes: BTreeMap<RobotId, Vec<EpisodeRecord>>,
}

impl ArchiveWriter {
    /// Starts an archive in `root`, which must not exist or be an empty folder:
    /// an existing archive is never written into.
    pub fn create(root: impl Into<PathBuf>, opts: WriterOptions, source: serde_json::Value) -> Result<ArchiveWriter> {
        let root = root.into();
        match std::fs::read_dir(&root) {
            Ok(mut rd) => {
                if rd.next().is_some() {
                    return Err(ArchiveError::NotEmpty(root));
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                std::fs::create_dir_all(&root).map_err(io_err(&root))?;
            }
            Err(e) => return Err(io_err(&root)(e)),
        }
        let props = writer_properties(opts.zstd_level, opts.row_group_rows)?;
        let manifest = Manifest::new(format!("temu {}", env!("CARGO_PKG_VERSION")), source);
        Ok(ArchiveWriter { root, opts, props, manifest, streams: BTreeMap::new(), episodes: BTreeMap::new() })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Appends a message of `robot`. Messages of one (robot, stream) must come
    /// in source order.
    pub fn write(&mut self, robot: &RobotId, msg: Message) -> Result<()> {
        let stream = msg.stream();
        let key = (robot.clone(), stream);
        let st = self.streams.entry(key).or_insert_with(|| StreamState {
            dir: archive::stream_dir(&self.root, robot, stream),
            stream,
            next_index: 0,
            open: None,
            buffer: Vec::new(),
            buffered_bytes: 0,
            count: StreamCount::default(),
        });
        let len = wire::encoded_len(&msg);
        st.count.messages += 1;
        st.count.payload_bytes += len as u64;
        st.buffered_bytes += len;
        st.buffer.push(msg);
        if st.buffer.len() >= self.opts.batch_rows || st.buffered_bytes >= self.opts.batch_bytes {
            st.flush_buffer(&self.props, &self.opts)?;
        }
        Ok(())
    }

    /// Adds rows to a robot's episodes table (written at [`ArchiveWriter::finish`]).
    pub fn add_episode(&mut self, robot: &RobotId, record: EpisodeRecord) {
        self.episodes.entry(robot.clone()).or_default().push(record);
    }

    /// Payload bytes written so far (wire-encoding size of all messages).
    pub fn payload_bytes(&self) -> u64 {
        self.streams.values().map(|s| s.count.payload_bytes).sum()
    }

    /// Flushes everything, publishes the last segments, writes the episodes
    /// tables and then the manifest. Returns the manifest.
    pub fn finish(mut self) -> Result<Manifest> {
        for st in self.streams.values_mut() {
            st.flush_buffer(&self.props, &self.opts)?;
            st.close_segment()?;
        }
        for ((robot, stream), st) in &self.streams {
            let summary = self.manifest.robots.entry(robot.to_string()).or_default();
            summary.streams.insert(stream.name().to_string(), st.count);
        }
        for (robot, recs) in &self.episodes {
            let dir = archive::episodes_dir(&self.root, robot);
            std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
            let index = next_free_index(&dir)?;
            let temp = dir.join(archive::temp_segment_name(index));
            let final_path = dir.join(archive::segment_name(index));
            let batch = episodes::episodes_to_batch(recs).map_err(|cause| ArchiveError::Arrow { path: dir.clone(), cause })?;
            let file = File::options().write(true).create_new(true).open(&temp).map_err(io_err(&temp))?;
            let mut w = ArrowWriter::try_new(file, episodes::episodes_schema(), Some(self.props.clone()))
                .map_err(|cause| ArchiveError::Parquet { path: temp.clone(), cause })?;
            w.write(&batch).map_err(|cause| ArchiveError::Parquet { path: temp.clone(), cause })?;
            let file = w.into_inner().map_err(|cause| ArchiveError::Parquet { path: temp.clone(), cause })?;
            file.sync_all().map_err(io_err(&temp))?;
            drop(file);
            publish(&temp, &final_path)?;
            self.manifest.robots.entry(robot.to_string()).or_default().episodes += recs.len() as u64;
        }
        write_manifest(&self.root, &self.manifest)?;
        Ok(self.manifest)
    }
}

/// Writes `manifest.json` atomically (temporary name, fsync, rename). The
/// manifest is the one file TEMU replaces: it is derived from the segments.
pub fn write_manifest(root: &Path, manifest: &Manifest) -> Result<()> {
    let path = root.join(archive::MANIFEST_FILE);
    let temp = root.join(format!(".{}.{}", archive::MANIFEST_FILE, archive::TEMP_EXT));
    let json = serde_json::to_vec_pretty(manifest).map_err(|e| ArchiveError::Manifest { path: path.clone(), detail: e.to_string() })?;
    let mut f = File::create(&temp).map_err(io_err(&temp))?;
    f.write_all(&json).and_then(|_| f.write_all(b"\n")).and_then(|_| f.sync_all()).map_err(io_err(&temp))?;
    drop(f);
    std::fs::rename(&temp, &path).map_err(io_err(&path))?;
    File::open(root).and_then(|d| d.sync_all()).map_err(io_err(root))
}
