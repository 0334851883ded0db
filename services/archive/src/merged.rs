//! All streams of one robot as one time-ordered sequence.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use temu_schemas::keys::RobotId;
use temu_schemas::{Message, Stream};

use crate::{Archive, Result, SegmentReader};

/// Iterates the messages of some streams of one robot in `(stamp_ns, stream
/// tag, seq)` order — the order a consumer sees live, up to transport jitter.
/// Memory: one decoded batch per stream.
pub struct MergedReader {
    readers: Vec<(Stream, SegmentReader, std::vec::IntoIter<Message>)>,
    heap: BinaryHeap<Reverse<(i64, u8, u64, usize)>>,
    heads: Vec<Option<Message>>,
}

impl MergedReader {
    pub fn new(archive: &Archive, robot: &RobotId, streams: &[Stream]) -> Result<MergedReader> {
        let readers = streams.iter().map(|&s| archive.stream_reader(robot, s)).collect::<Result<Vec<_>>>()?;
        MergedReader::of(streams, readers)
    }

    /// [`MergedReader::new`] over the messages stamped in `[from_ns, to_ns)`
    /// only (see [`Archive::stream_reader_between`]).
    pub fn between(archive: &Archive, robot: &RobotId, streams: &[Stream], from_ns: i64, to_ns: i64) -> Result<MergedReader> {
        let readers =
            streams.iter().map(|&s| archive.stream_reader_between(robot, s, from_ns, to_ns)).collect::<Result<Vec<_>>>()?;
        MergedReader::of(streams, readers)
    }

    fn of(streams: &[Stream], readers: Vec<SegmentReader>) -> Result<MergedReader> {
        let mut m = MergedReader { readers: Vec::new(), heap: BinaryHeap::new(), heads: Vec::new() };
        for (&s, r) in streams.iter().zip(readers) {
            m.readers.push((s, r, Vec::new().into_iter()));
            m.heads.push(None);
        }
        for i in 0..m.readers.len() {
            m.refill(i)?;
        }
        Ok(m)
    }

    fn refill(&mut self, i: usize) -> Result<()> {
        let (_, reader, buf) = &mut self.readers[i];
        loop {
            if let Some(msg) = buf.next() {
                let h = *msg.header();
                self.heap.push(Reverse((h.stamp_ns, msg.stream().tag(), h.seq, i)));
                self.heads[i] = Some(msg);
                return Ok(());
            }
            match reader.next() {
                Some(batch) => *buf = batch?.into_iter(),
                None => return Ok(()),
            }
        }
    }
}

impl Iterator for MergedReader {
    type Item = Result<Message>;

    fn next(&mut self) -> Option<Self::Item> {
        let Reverse((_, _, _, i)) = self.heap.pop()?;
        let msg = self.heads[i].take().expect("a heap entry has its head");
        if let Err(e) = self.refill(i) {
            return Some(Err(e));
        }
        Some(Ok(msg))
    }
}
