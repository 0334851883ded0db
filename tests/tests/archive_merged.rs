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

#[test]
fn a_time_slice_is_exactly_the_messages_stamped_in_it_and_skips_row_groups() {
    let dir = tempfile::tempdir().unwrap();
    // Small row groups so a slice can skip most of them.
    let opts = WriterOptions { batch_rows: 16, row_group_rows: 16, max_segment_bytes: 256 * 1024, ..Default::default() };
    let all = temu_tests::write_archive(&dir.path().join("a"), 1, 4, opts);
    let archive = Archive::open(dir.path().join("a")).unwrap();
    let robot = all.keys().next().unwrap();
    let streams = [Stream::Tactile, Stream::ForceTorque, Stream::Gripper, Stream::Joints];
    let key = |m: &temu_schemas::Message| (m.header().stamp_ns, m.stream().tag(), m.header().seq);
    let full: Vec<_> = MergedReader::new(&archive, robot, &streams).unwrap().map(|m| m.unwrap()).collect();
    let (first, last) = (full[0].header().stamp_ns, full[full.len() - 1].header().stamp_ns);
    let third = (last - first) / 3;
    for (from, to) in [(first + third, first + 2 * third), (i64::MIN, first + 1), (last, i64::MAX), (first + 7, first + 7), (last + 1, i64::MAX)] {
        let slice: Vec<_> = MergedReader::between(&archive, robot, &streams, from, to).unwrap().map(|m| m.unwrap()).collect();
        let want: Vec<_> = full.iter().filter(|m| (from..to).contains(&m.header().stamp_ns)).cloned().collect();
        assert!(slice.windows(2).all(|w| key(&w[0]) <= key(&w[1])));
        assert_eq!(slice, want, "slice [{from}, {to})");
    }
    // The middle third of a tactile stream decodes about a third of its rows (whole row groups), not all.
    let scanned = |mut r: temu_archive::SegmentReader| -> u64 {
        for b in r.by_ref() {
            b.unwrap();
        }
        r.rows_scanned()
    };
    let whole = scanned(archive.stream_reader(robot, Stream::Tactile).unwrap());
    let middle = scanned(archive.stream_reader_between(robot, Stream::Tactile, first + third, first + 2 * third).unwrap());
    assert!(middle > 0 && middle < whole / 2, "a third of the stream decoded {middle} of {whole} rows");
}

#[test]
fn a_streams_first_stamp_comes_from_the_footers_or_from_its_rows_where_they_have_no_statistics() {
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use parquet::arrow::ArrowWriter;
    use parquet::file::properties::{EnabledStatistics, WriterProperties};
    let dir = tempfile::tempdir().unwrap();
    let opts = WriterOptions { batch_rows: 16, row_group_rows: 16, max_segment_bytes: 64 * 1024, ..Default::default() };
    let all = temu_tests::write_archive(&dir.path().join("a"), 2, 2, opts);
    let archive = Archive::open(dir.path().join("a")).unwrap();
    let earliest = |robot: &temu_schemas::keys::RobotId, s: Stream| all[robot].iter().filter(|m| m.stream() == s).map(|m| m.header().stamp_ns).min();
    for robot in all.keys() {
        for s in Stream::ALL {
            assert_eq!(archive.first_stamp(robot, s).unwrap(), earliest(robot, s), "robot {robot}, stream {s}");
        }
    }
    // Rewrite the first tactile segment without statistics: its rows are read instead.
    let robot = all.keys().next().unwrap();
    let seg = archive.segments(robot, Stream::Tactile).unwrap().remove(0);
    let reader = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&seg).unwrap()).unwrap().build().unwrap();
    let batches: Vec<_> = reader.map(|b| b.unwrap()).collect();
    let props = WriterProperties::builder().set_statistics_enabled(EnabledStatistics::None).build();
    let tmp = seg.with_extension("rewritten");
    let mut w = ArrowWriter::try_new(std::fs::File::create(&tmp).unwrap(), batches[0].schema(), Some(props)).unwrap();
    for b in &batches {
        w.write(b).unwrap();
    }
    w.close().unwrap();
    std::fs::rename(&tmp, &seg).unwrap();
    let meta = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&seg).unwrap()).unwrap().metadata().clone();
    assert!(meta.row_groups().iter().all(|rg| rg.columns().iter().all(|c| c.statistics().is_none())), "the rewrite kept statistics");
    assert_eq!(archive.first_stamp(robot, Stream::Tactile).unwrap(), earliest(robot, Stream::Tactile));
}
