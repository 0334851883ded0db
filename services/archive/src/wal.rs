//! The recorder's write-ahead segment logs (format: [`temu_schemas::archive`])
//! and their conversion into Parquet segments.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use parquet::arrow::ArrowWriter;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use temu_schemas::archive::{self, PAYLOAD_BYTES_KEY, WAL_MAGIC};
use temu_schemas::keys::RobotId;
use temu_schemas::{batches, wire, Message, Stream};

use crate::writer::publish;
use crate::{io_err, ArchiveError, Result};

/// Largest frame a log may hold: one wire message (image limit plus headers).
const MAX_FRAME: usize = wire::MAX_IMAGE_BYTES + 4096;

/// Appends messages of one (robot, stream) to `.part-<N>.wal`.
///
/// A failed write never leaves a torn frame behind a later one: a frame is
/// either wholly in the buffer or not at all (the buffer is flushed first
/// when it lacks room; when that fails the frame is not taken and
/// [`WalWriter::append`] can be called again with it), and a frame larger
/// than the buffer is written directly, resumed from where it stopped by the
/// next `append` or `flush`. So after a write error (a full disk) the caller
/// retries, and the log stays a valid prefix throughout.
pub struct WalWriter {
    path: PathBuf,
    out: BufWriter<File>,
    bytes: u64,
    frames: u64,
    /// A large frame taken but not yet wholly written, and how much of it was.
    pending: Option<(Vec<u8>, usize)>,
}

impl WalWriter {
    /// Creates the log (never replacing an existing file).
    pub fn create(path: impl Into<PathBuf>, robot: &RobotId, stream: Stream) -> Result<WalWriter> {
        let path = path.into();
        let file = File::options().write(true).create_new(true).open(&path).map_err(io_err(&path))?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
        let id = robot.as_str().as_bytes();
        let mut header = Vec::with_capacity(12 + id.len());
        header.extend_from_slice(&WAL_MAGIC);
        header.extend_from_slice(&temu_schemas::SCHEMA_VERSION.to_le_bytes());
        header.push(stream.tag());
        header.push(id.len() as u8);
        header.extend_from_slice(id);
        out.write_all(&header).map_err(io_err(&path))?;
        Ok(WalWriter { bytes: header.len() as u64, path, out, frames: 0, pending: None })
    }

    /// Appends one wire-encoded message. `Err` means it was not taken (a
    /// write failed before any of it was buffered): call again with it.
    pub fn append(&mut self, payload: &[u8]) -> Result<()> {
        self.resume()?;
        let head = frame_header(payload.len(), crc32fast::hash(payload));
        let len = head.len() + payload.len();
        if self.out.capacity() - self.out.buffer().len() < len {
            self.out.flush().map_err(io_err(&self.path))?;
        }
        if len <= self.out.capacity() {
            // Fits in the (flushed) buffer: these writes only copy.
            self.out.write_all(&head).and_then(|_| self.out.write_all(payload)).map_err(io_err(&self.path))?;
        } else {
            let mut frame = Vec::with_capacity(len);
            frame.extend_from_slice(&head);
            frame.extend_from_slice(payload);
            self.pending = Some((frame, 0));
            // Taken: a failure here is finished by the next append or flush.
            let _ = self.resume();
        }
        self.bytes += len as u64;
        self.frames += 1;
        Ok(())
    }

    /// Writes what is left of a large frame (the buffer is empty then).
    fn resume(&mut self) -> Result<()> {
        let Some((frame, done)) = &mut self.pending else { return Ok(()) };
        let file = self.out.get_mut();
        while *done < frame.len() {
            match file.write(&frame[*done..]) {
                Ok(0) => return Err(io_err(&self.path)(std::io::Error::from(std::io::ErrorKind::WriteZero))),
                Ok(n) => *done += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(io_err(&self.path)(e)),
            }
        }
        self.pending = None;
        Ok(())
    }

    /// Hands buffered frames to the OS: they survive the process being
    /// killed. After an error nothing is lost: call again.
    pub fn flush(&mut self) -> Result<()> {
        self.resume()?;
        self.out.flush().map_err(io_err(&self.path))
    }

    /// Flushes and fsyncs; returns the log's path. On an error the log is
    /// handed back, nothing lost, to try again.
    pub fn finish(mut self) -> std::result::Result<PathBuf, (WalWriter, ArchiveError)> {
        if let Err(e) = self.flush() {
            return Err((self, e));
        }
        if let Err(e) = self.out.get_ref().sync_all() {
            let e = io_err(&self.path)(e);
            return Err((self, e));
        }
        Ok(self.path)
    }

    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    pub fn frames(&self) -> u64 {
        self.frames
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// What reading a log found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WalScan {
    pub robot: RobotId,
    pub stream: Stream,
    /// Valid frames read (every one handed to the caller).
    pub frames: u64,
    /// Bytes after the last readable frame (a torn or corrupt tail), dropped on recovery.
    pub tail_bytes: u64,
    /// Why reading ended early, if it did.
    pub tail_problem: Option<String>,
    /// Frames skipped inside the log — a complete frame that fails its CRC
    /// with a valid frame right after it, or a frame whose CRC holds but whose
    /// message does not decode (a poison message) — each handed to the
    /// `quarantine` callback of [`read_wal_with`], never dropped silently.
    pub quarantined: u64,
    pub quarantined_bytes: u64,
    /// Why the first one was skipped.
    pub quarantine_problem: Option<String>,
    /// Where [`convert_wal`] kept them ([`quarantine_path`]), when it did.
    pub quarantine_file: Option<PathBuf>,
}

/// Reads a log: its header, then frames until the end or a torn tail.
/// `each` sees every valid message. Frames quarantined ([`WalScan::quarantined`]) are skipped.
pub fn read_wal(path: &Path, each: impl FnMut(Message, usize) -> Result<()>) -> Result<WalScan> {
    read_wal_with(path, each, |_, _| Ok(()))
}

/// The header of a log file as written ([`WalWriter::create`]).
fn read_header(r: &mut impl Read, path: &Path) -> Result<(RobotId, Stream, Vec<u8>)> {
    let bad = |detail: String| ArchiveError::Layout { path: path.to_path_buf(), detail };
    let mut head = [0u8; 12];
    r.read_exact(&mut head).map_err(|_| bad("write-ahead log shorter than its header".into()))?;
    if head[..8] != WAL_MAGIC {
        return Err(bad("not a TEMU write-ahead log (bad magic)".into()));
    }
    let version = u16::from_le_bytes([head[8], head[9]]);
    if version != temu_schemas::SCHEMA_VERSION {
        return Err(bad(format!("write-ahead log of schema version {version}, this build reads {}", temu_schemas::SCHEMA_VERSION)));
    }
    let stream = Stream::from_tag(head[10]).ok_or_else(|| bad(format!("unknown stream tag {}", head[10])))?;
    let mut id = vec![0u8; head[11] as usize];
    r.read_exact(&mut id).map_err(|_| bad("truncated robot id in header".into()))?;
    let robot = std::str::from_utf8(&id)
        .ok()
        .and_then(|s| RobotId::new(s).ok())
        .ok_or_else(|| bad("invalid robot id in header".into()))?;
    let mut raw = head.to_vec();
    raw.extend_from_slice(&id);
    Ok((robot, stream, raw))
}

/// A frame as read: its declared length and CRC, and its payload when it fits in the log.
enum Frame {
    End,
    Torn(String),
    Whole { crc: u32, payload: Vec<u8> },
}

/// A frame's 8-byte header: payload length and CRC-32, little-endian.
fn frame_header(len: usize, crc: u32) -> [u8; 8] {
    let mut head = [0u8; 8];
    head[..4].copy_from_slice(&(len as u32).to_le_bytes());
    head[4..].copy_from_slice(&crc.to_le_bytes());
    head
}

/// The next frame, its payload read into `buf` (reused across frames).
fn next_frame(r: &mut impl Read, pos: u64, total: u64, path: &Path, mut buf: Vec<u8>) -> Result<Frame> {
    let mut fh = [0u8; 8];
    match read_full(r, &mut fh) {
        Ok(0) => return Ok(Frame::End),
        Ok(8) => {}
        Ok(_) => return Ok(Frame::Torn("torn frame header".to_string())),
        Err(e) => return Err(io_err(path)(e)),
    }
    let len = u32::from_le_bytes([fh[0], fh[1], fh[2], fh[3]]) as usize;
    let crc = u32::from_le_bytes([fh[4], fh[5], fh[6], fh[7]]);
    if len > MAX_FRAME || pos + 8 + len as u64 > total {
        return Ok(Frame::Torn(format!("frame of {len} bytes runs past the end of the log")));
    }
    buf.resize(len, 0);
    r.read_exact(&mut buf).map_err(io_err(path))?;
    Ok(Frame::Whole { crc, payload: buf })
}

/// [`read_wal`], handing each quarantined frame to `quarantine` with the
/// log's header (`quarantine(header, frame)`; the frame's 8-byte header and
/// payload as found):
///
/// - a frame whose CRC holds but whose message does not decode, or is of
///   another stream (a poison message: it can never convert), is skipped;
/// - a complete frame that fails its CRC, followed by a frame that passes
///   its own, is corruption inside the log (the log goes on), and is skipped;
/// - anything else ends the read: a torn tail ([`WalScan::tail_bytes`]),
///   what a crash leaves after the last flush.
pub fn read_wal_with(
    path: &Path,
    mut each: impl FnMut(Message, usize) -> Result<()>,
    mut quarantine: impl FnMut(&[u8], &[u8]) -> Result<()>,
) -> Result<WalScan> {
    let file = File::open(path).map_err(io_err(path))?;
    let total = file.metadata().map_err(io_err(path))?.len();
    let mut r = BufReader::with_capacity(1 << 20, file);
    let (robot, stream, header) = read_header(&mut r, path)?;
    let mut scan = WalScan {
        robot,
        stream,
        frames: 0,
        tail_bytes: 0,
        tail_problem: None,
        quarantined: 0,
        quarantined_bytes: 0,
        quarantine_problem: None,
        quarantine_file: None,
    };
    let mut pos = header.len() as u64;
    let mut ahead: Option<Frame> = None;
    let mut spare = Vec::new();
    loop {
        let frame = match ahead.take() {
            Some(f) => f,
            None => next_frame(&mut r, pos, total, path, std::mem::take(&mut spare))?,
        };
        let (crc, payload) = match frame {
            Frame::End => break,
            Frame::Torn(why) => {
                scan.tail_problem = Some(why);
                break;
            }
            Frame::Whole { crc, payload } => (crc, payload),
        };
        let len = payload.len() as u64;
        let problem = if crc32fast::hash(&payload) != crc {
            // Inside the log only if the next frame is whole and passes its CRC; otherwise a torn tail.
            let next = next_frame(&mut r, pos + 8 + len, total, path, Vec::new())?;
            let resumes = matches!(&next, Frame::Whole { crc, payload } if crc32fast::hash(payload) == *crc);
            if !resumes {
                scan.tail_problem = Some("frame fails its CRC".to_string());
                break;
            }
            ahead = Some(next);
            "frame fails its CRC (the log goes on after it)".to_string()
        } else {
            match wire::decode(&payload) {
                Ok(m) if m.stream() == stream => {
                    each(m, payload.len())?;
                    pos += 8 + len;
                    scan.frames += 1;
                    spare = payload;
                    continue;
                }
                Ok(m) => format!("frame holds a {} message in a {stream} log", m.stream()),
                Err(e) => format!("frame does not decode: {e}"),
            }
        };
        let mut frame = frame_header(payload.len(), crc).to_vec();
        frame.extend_from_slice(&payload);
        quarantine(&header, &frame)?;
        scan.quarantined += 1;
        scan.quarantined_bytes += 8 + len;
        scan.quarantine_problem.get_or_insert(problem);
        pos += 8 + len;
    }
    scan.tail_bytes = total - pos;
    Ok(scan)
}

/// Where [`convert_wal`] keeps the quarantined frames of a log: beside its
/// segment, `part-<N>.quarantine` — a copy of the log's header, then the
/// frames verbatim (the log's format; no reader of the archive opens it).
pub fn quarantine_path(dir: &Path, index: u32) -> PathBuf {
    dir.join(format!("part-{index:06}.quarantine"))
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

/// A conversion decodes a log this many payload bytes at a time into a record batch...
const CONVERT_BATCH_BYTES: usize = 512 << 10;
/// ...and closes the segment's row group once it holds this much. The
/// recorder converts every (robot, stream) log of a rotation this way, a few at
/// a time, for days: what a conversion holds in memory is what it costs. A log
/// of a minute of 8-KiB tactile frames at ×4 is ~60 MB; held whole in one row
/// group (the 8192-row limit) it made the recorder's memory swing by twice that
/// (RELIABILITY.md). Row groups of a few MB cost little for image blobs
/// (a footer entry each; readers stream them one after another).
const CONVERT_ROW_GROUP_BYTES: usize = 2 << 20;

/// A log whose segment already exists: a conversion published it and was
/// stopped (a crash, a failed delete) before it deleted the log. When the
/// segment holds exactly the log's valid frames (rows and payload bytes, read
/// from its footer) the log is done and is deleted; anything else is a segment
/// this log did not make, and is refused with [`ArchiveError::SegmentExists`].
fn finish_converted(wal: &Path, index: u32, segment: &Path) -> Result<(WalScan, Option<PathBuf>)> {
    let dir = wal.parent().unwrap_or(Path::new("."));
    let mut payload = 0u64;
    let mut scan = read_wal(wal, |_, len| {
        payload += len as u64;
        Ok(())
    })?;
    let (rows, seg_payload) = crate::repair::footer_counts(segment)?;
    if rows != scan.frames || seg_payload != payload {
        tracing::error!(
            log = %wal.display(),
            segment = %segment.display(),
            log_frames = scan.frames,
            segment_rows = rows,
            "a segment with this log's index exists and does not hold the log's frames; the log is kept"
        );
        return Err(ArchiveError::SegmentExists(segment.to_path_buf()));
    }
    let qpath = quarantine_path(dir, index);
    if qpath.exists() {
        scan.quarantine_file = Some(qpath);
    }
    tracing::info!(log = %wal.display(), segment = %segment.display(), frames = rows, "the log's segment was already published; the log is deleted");
    std::fs::remove_file(wal).map_err(io_err(wal))?;
    File::open(dir).and_then(|d| d.sync_all()).map_err(io_err(dir))?;
    Ok((scan, Some(segment.to_path_buf())))
}

/// Converts a log into the Parquet segment of the same index in the same
/// folder, publishes it, then deletes the log. A log with no valid frame is
/// deleted without a segment. Returns the scan and the segment written.
pub fn convert_wal(wal: &Path, props: &WriterProperties) -> Result<(WalScan, Option<PathBuf>)> {
    let dir = wal.parent().unwrap_or(Path::new("."));
    let name = wal.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let index = archive::parse_wal_segment_name(&name)
        .ok_or_else(|| ArchiveError::Layout { path: wal.to_path_buf(), detail: "not a write-ahead log name".into() })?;
    let temp = dir.join(archive::temp_segment_name(index));
    let final_path = dir.join(archive::segment_name(index));
    if final_path.exists() {
        return finish_converted(wal, index, &final_path);
    }
    // A half-built conversion from an earlier crash: the log is the truth.
    if temp.exists() {
        std::fs::remove_file(&temp).map_err(io_err(&temp))?;
    }
    let mut writer: Option<ArrowWriter<File>> = None;
    let mut buf: Vec<Message> = Vec::new();
    let mut buf_bytes = 0usize;
    let mut payload_total = 0u64;
    let mut stream_of = None;
    let flush = |writer: &mut Option<ArrowWriter<File>>, buf: &mut Vec<Message>, stream: Stream| -> Result<()> {
        if buf.is_empty() {
            return Ok(());
        }
        let batch =
            batches::to_record_batch(stream, buf).map_err(|cause| ArchiveError::Batch { path: wal.to_path_buf(), cause })?;
        buf.clear();
        if writer.is_none() {
            let file = File::options().write(true).create_new(true).open(&temp).map_err(io_err(&temp))?;
            *writer = Some(
                ArrowWriter::try_new(file, batches::arrow_schema(stream), Some(props.clone()))
                    .map_err(|cause| ArchiveError::Parquet { path: temp.clone(), cause })?,
            );
        }
        let w = writer.as_mut().expect("created above");
        w.write(&batch).map_err(|cause| ArchiveError::Parquet { path: temp.clone(), cause })?;
        // The row group is held in memory until it closes: closed by size, not only by row count.
        if w.in_progress_size() >= CONVERT_ROW_GROUP_BYTES {
            w.flush().map_err(|cause| ArchiveError::Parquet { path: temp.clone(), cause })?;
        }
        Ok(())
    };
    // Quarantined frames go to a side file, created on the first, kept whatever else fails.
    let qpath = quarantine_path(dir, index);
    let mut qfile: Option<File> = None;
    let mut to_quarantine = |header: &[u8], frame: &[u8]| -> Result<()> {
        if qfile.is_none() {
            // Appends when an earlier attempt already wrote some (then the same frames come again: kept twice
            // rather than lost).
            let mut f = File::options().create(true).append(true).open(&qpath).map_err(io_err(&qpath))?;
            if f.metadata().map_err(io_err(&qpath))?.len() == 0 {
                f.write_all(header).map_err(io_err(&qpath))?;
            }
            qfile = Some(f);
        }
        qfile.as_mut().expect("opened above").write_all(frame).map_err(io_err(&qpath))
    };
    let mut scan = read_wal_with(wal, |msg, len| {
        let stream = msg.stream();
        stream_of = Some(stream);
        payload_total += len as u64;
        buf_bytes += len;
        buf.push(msg);
        if buf.len() >= 2048 || buf_bytes >= CONVERT_BATCH_BYTES {
            buf_bytes = 0;
            flush(&mut writer, &mut buf, stream)?;
        }
        Ok(())
    }, &mut to_quarantine)?;
    if let Some(f) = qfile {
        f.sync_all().map_err(io_err(&qpath))?;
        scan.quarantine_file = Some(qpath);
    }
    if let Some(stream) = stream_of {
        flush(&mut writer, &mut buf, stream)?;
    }
    let segment = match writer {
        Some(mut w) => {
            w.append_key_value_metadata(KeyValue::new(PAYLOAD_BYTES_KEY.to_string(), payload_total.to_string()));
            let file = w.into_inner().map_err(|cause| ArchiveError::Parquet { path: temp.clone(), cause })?;
            file.sync_all().map_err(io_err(&temp))?;
            drop(file);
            publish(&temp, &final_path)?;
            Some(final_path)
        }
        None => None,
    };
    std::fs::remove_file(wal).map_err(io_err(wal))?;
    File::open(dir).and_then(|d| d.sync_all()).map_err(io_err(dir))?;
    Ok((scan, segment))
}
