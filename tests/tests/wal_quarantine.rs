//! A write-ahead log with a frame that can never convert — corrupt on disk inside the log, or a poison
//! message — converts everything else and keeps that frame aside, verbatim, in `part-<N>.quarantine`;
//! a torn tail (what a crash leaves) is still cut off as before.

use std::path::{Path, PathBuf};

use temu_archive::wal::{convert_wal, quarantine_path, read_wal, WalWriter};
use temu_schemas::archive::wal_segment_name;
use temu_schemas::{wire, Message, Stream};

/// Tactile messages of a short simulated episode, and a log of them in `dir` (returns the log and each
/// frame's byte offset in it).
fn log_of(dir: &Path, extra: Option<(usize, &[u8])>) -> (PathBuf, Vec<Message>, Vec<u64>) {
    let robot = temu_tests::robot("r0");
    let msgs: Vec<Message> =
        temu_tests::simulate(&temu_tests::short_sim(), 3, 0, 1).into_iter().filter(|m| m.stream() == Stream::Tactile).take(40).collect();
    let path = dir.join(wal_segment_name(0));
    let mut w = WalWriter::create(&path, &robot, Stream::Tactile).unwrap();
    let mut offsets = Vec::new();
    for (i, m) in msgs.iter().enumerate() {
        if let Some((at, bytes)) = extra {
            if at == i {
                offsets.push(w.bytes());
                w.append(bytes).unwrap();
            }
        }
        offsets.push(w.bytes());
        w.append(&wire::encode(m)).unwrap();
    }
    (w.finish().map_err(|(_, e)| e).unwrap(), msgs, offsets)
}

fn segment_messages(dir: &Path) -> Vec<Message> {
    let seg = dir.join(temu_schemas::archive::segment_name(0));
    let mut out = Vec::new();
    let file = std::fs::File::open(seg).unwrap();
    for b in parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap() {
        out.extend(temu_schemas::batches::from_record_batch(Stream::Tactile, &b.unwrap()).unwrap());
    }
    out
}

#[test]
fn a_corrupt_frame_inside_a_log_is_kept_aside_and_the_rest_converts() {
    let dir = tempfile::tempdir().unwrap();
    let (wal, msgs, offsets) = log_of(dir.path(), None);
    // Flip one byte in the payload of frame 17 (its CRC now fails; frame 18 after it is whole).
    let mut bytes = std::fs::read(&wal).unwrap();
    let at = offsets[17] as usize + 8 + 100;
    bytes[at] ^= 0x5a;
    let bad_frame = bytes[offsets[17] as usize..offsets[18] as usize].to_vec();
    std::fs::write(&wal, &bytes).unwrap();

    let props = temu_archive::writer_properties(1, 8192).unwrap();
    let (scan, segment) = convert_wal(&wal, &props).unwrap();
    assert!(segment.is_some() && !wal.exists());
    assert_eq!((scan.frames, scan.quarantined, scan.tail_bytes), (39, 1, 0), "{scan:?}");
    assert!(scan.quarantine_problem.as_deref().unwrap().contains("CRC"));
    assert_eq!(scan.quarantine_file, Some(quarantine_path(dir.path(), 0)));
    let mut want = msgs.clone();
    want.remove(17);
    assert_eq!(segment_messages(dir.path()), want, "every other message, in order");
    // The side file: the log's header, then the corrupt frame exactly as it was on disk.
    let side = std::fs::read(quarantine_path(dir.path(), 0)).unwrap();
    let header = offsets[0] as usize;
    assert_eq!(&side[..header], &bytes[..header]);
    assert_eq!(&side[header..], &bad_frame[..]);
}

#[test]
fn a_poison_message_is_kept_aside_instead_of_failing_the_log_forever() {
    let dir = tempfile::tempdir().unwrap();
    // A frame whose CRC holds but whose bytes are no TEMU message.
    let poison = b"not a wire message at all".to_vec();
    let (wal, msgs, _) = log_of(dir.path(), Some((5, &poison)));
    let scan = read_wal(&wal, |_, _| Ok(())).unwrap();
    assert_eq!((scan.frames, scan.quarantined), (40, 1));
    let props = temu_archive::writer_properties(1, 8192).unwrap();
    let (scan, _) = convert_wal(&wal, &props).unwrap();
    assert_eq!((scan.frames, scan.quarantined, scan.tail_bytes), (40, 1, 0));
    assert!(scan.quarantine_problem.as_deref().unwrap().contains("does not decode"), "{scan:?}");
    assert_eq!(segment_messages(dir.path()), msgs);
    let side = std::fs::read(quarantine_path(dir.path(), 0)).unwrap();
    assert!(side.ends_with(&poison));
}

#[test]
fn a_torn_tail_is_cut_off_as_before_and_nothing_is_quarantined() {
    let dir = tempfile::tempdir().unwrap();
    let (wal, msgs, offsets) = log_of(dir.path(), None);
    // A crash in the middle of the last frame: it runs past the end.
    let bytes = std::fs::read(&wal).unwrap();
    std::fs::write(&wal, &bytes[..offsets[39] as usize + 20]).unwrap();
    let props = temu_archive::writer_properties(1, 8192).unwrap();
    let (scan, _) = convert_wal(&wal, &props).unwrap();
    assert_eq!((scan.frames, scan.quarantined, scan.tail_bytes), (39, 0, 20));
    assert_eq!(segment_messages(dir.path()), msgs[..39].to_vec());
    assert!(!quarantine_path(dir.path(), 0).exists() && scan.quarantine_file.is_none());
    // A last frame whose CRC fails with nothing after it is a torn tail too (unflushed blocks after a crash).
    let b = dir.path().join("b");
    std::fs::create_dir_all(&b).unwrap();
    let (wal, _, offsets) = log_of(&b, None);
    let mut bytes = std::fs::read(&wal).unwrap();
    let n = bytes.len();
    bytes[n - 3] ^= 1;
    std::fs::write(&wal, &bytes).unwrap();
    let (scan, _) = convert_wal(&wal, &props).unwrap();
    assert_eq!((scan.frames, scan.quarantined, scan.tail_bytes), (39, 0, n as u64 - offsets[39]));
}

/// A crash after a conversion published its segment and before it deleted the log leaves both; the next
/// conversion (the recorder's retry, or the salvage at its next start) finds the segment holds exactly the
/// log's frames and deletes the log. A log whose index holds a segment with other frames is kept, refused.
#[test]
fn a_log_whose_segment_was_published_before_a_crash_is_deleted_and_a_foreign_segment_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (wal, msgs, _) = log_of(dir.path(), None);
    let copy = std::fs::read(&wal).unwrap();
    let props = temu_archive::writer_properties(1, 8192).unwrap();
    convert_wal(&wal, &props).unwrap();
    let segment = dir.path().join(temu_schemas::archive::segment_name(0));
    let published = std::fs::read(&segment).unwrap();
    std::fs::write(&wal, &copy).unwrap(); // the log as the crash left it

    let (scan, seg) = convert_wal(&wal, &props).unwrap();
    assert_eq!((scan.frames, seg.as_deref()), (40, Some(segment.as_path())));
    assert!(!wal.exists(), "the converted log is deleted");
    assert_eq!(std::fs::read(&segment).unwrap(), published, "the segment is not rewritten");
    assert_eq!(segment_messages(dir.path()), msgs);

    // The same state salvaged by `recover` (what the recorder runs at start).
    let root = tempfile::tempdir().unwrap();
    let sdir = temu_schemas::archive::stream_dir(root.path(), &temu_tests::robot("r0"), Stream::Tactile);
    std::fs::create_dir_all(&sdir).unwrap();
    let (wal, _, offsets) = log_of(&sdir, None);
    let copy = std::fs::read(&wal).unwrap();
    convert_wal(&wal, &props).unwrap();
    std::fs::write(&wal, &copy).unwrap();
    let rep = temu_archive::repair::recover(root.path(), &props).unwrap();
    assert_eq!((rep.logs_converted, rep.messages_salvaged), (1, 40), "{rep:?}");
    assert!(!wal.exists());
    assert_eq!(segment_messages(&sdir), msgs);

    // A log with fewer frames than the segment at its index: not this log's segment; both kept.
    let mut short = copy;
    short.truncate(offsets[30] as usize);
    std::fs::write(&wal, &short).unwrap();
    let err = convert_wal(&wal, &props).unwrap_err();
    assert!(matches!(err, temu_archive::ArchiveError::SegmentExists(_)), "{err}");
    assert!(wal.exists(), "the log is kept");
    assert_eq!(segment_messages(&sdir), msgs, "the segment is untouched");
}
