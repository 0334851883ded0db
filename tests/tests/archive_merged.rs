//! `MergedReader`: every message of the chosen streams, once, in (stamp, stream tag, seq) order.

use temu_archive::{Archive, MergedReader, WriterOptions};
use temu_schemas::Stream;

#[test]
fn merged_reader_yields_every_message_in_time_order() {
    let dir = tempfile::tempdir().unwrap();
    // Small batches so the merge crosses batch and segment boundaries.
    let opts = WriterOptions { batch_rows: 64, max_segment_bytes: 64 * 1024, ..Default::default() };
    let all = temu_tests::write_archive(&dir.path().join("a"), 1, 2, opts);
    let archive = Archive::open(dir.path().join("a")).unwrap();
    let robot = all.keys().next().unwrap();
    assert!(archive.segments(robot, Stream::Tactile).unwrap().len() > 1);
    let streams = [Stream::Tactile, Stream::ForceTorque, Stream::Events, Stream::Joints];
    let merged: Vec<_> = MergedReader::new(&archive, robot, &streams).unwrap().map(|m| m.unwrap()).collect();
    let key = |m: &temu_schemas::Message| (m.header().stamp_ns, m.stream().tag(), m.header().seq);
    assert!(merged.windows(2).all(|w| key(&w[0]) <= key(&w[1])), "not in (stamp, tag, seq) order");
    let mut want: Vec<_> = all[robot].iter().filter(|m| streams.contains(&m.stream())).cloned().collect();
    want.sort_by_key(key);
    assert_eq!(merged, want);
}
