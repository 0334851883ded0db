//! The streamer's clock rules on simulator data: a restarted stream, a
//! clock set forward, one wild stamp, a lagging camera.

mod common;

use common::*;
use temu_schemas::{Message, Stream};
use temu_window::{ClockPolicy, Jump, Push, Streamer, Window};

/// The windows a fresh streamer emits for `msgs`, flushed at the end.
fn streamed(msgs: &[Message]) -> Vec<Window> {
    let mut s = Streamer::new(test_spec()).unwrap();
    let mut out = Vec::new();
    for m in msgs {
        s.push(m, &mut out);
    }
    s.flush(&mut out);
    out
}

fn shifted(msgs: &[Message], by_ns: i64) -> Vec<Message> {
    msgs.iter()
        .cloned()
        .map(|mut m| {
            m.header_mut().stamp_ns += by_ns;
            m
        })
        .collect()
}

fn assert_all_same(got: &[Window], want: &[Window], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: window count");
    for (g, w) in got.iter().zip(want) {
        assert_same(g, w, what);
    }
}

#[test]
fn a_restarted_stream_resets_and_loses_nothing() {
    let once = streamed(messages());
    assert!(once.len() > 20);
    // The same run twice in a row: the clock (and every seq) starts again at 0.
    let mut s = Streamer::new(test_spec()).unwrap();
    let mut out = Vec::new();
    let mut jumps = Vec::new();
    for m in messages().iter().chain(messages()) {
        s.push(m, &mut out);
        jumps.extend(s.jumped());
    }
    s.flush(&mut out);
    assert_eq!(jumps, vec![Jump::Backward]);
    assert_eq!(s.clock_counters().backward_resets, 1);
    assert_eq!(s.clock_counters().replayed, u64::from(ClockPolicy::default().confirm));
    // The old clock's last windows were emitted at the reset, the new clock's
    // windows are those of a fresh start.
    let (first, second) = out.split_at(once.len());
    assert_all_same(first, &once, "before the restart");
    assert_all_same(second, &once, "after the restart");
}

#[test]
fn one_sample_an_hour_ahead_is_refused_and_changes_nothing() {
    let want = streamed(messages());
    // A sensor sample half way through (events are not the windows' to refuse).
    let mid = (messages().len() / 2..).find(|&i| !matches!(messages()[i], Message::Event(_))).unwrap();
    let mut wild = messages()[mid].clone();
    let s_wild = wild.stream();
    wild.header_mut().stamp_ns += 3_600 * S;
    wild.header_mut().seq += 1_000_000;
    let mut s = Streamer::new(test_spec()).unwrap();
    let mut out = Vec::new();
    for (i, m) in messages().iter().enumerate() {
        if i == mid {
            assert_eq!(s.push(&wild, &mut out), Push::Ahead);
        }
        s.push(m, &mut out);
    }
    s.flush(&mut out);
    assert_all_same(&out, &want, "with a wild stamp");
    assert_eq!(s.assembler().counters().stream(s_wild).ahead, 1);
    assert_eq!(s.assembler().counters().total().too_late, 0);
    assert_eq!(*s.clock_counters(), Default::default(), "no reset");
}

#[test]
fn a_clock_set_forward_resets_onto_the_new_clock() {
    let once = streamed(messages());
    let hour = 3_600 * S; // a multiple of the hop: the same grid
    let later = shifted(messages(), hour);
    let mut s = Streamer::new(test_spec()).unwrap();
    let mut out = Vec::new();
    let mut refused_ahead = 0;
    for m in messages().iter().chain(&later) {
        if s.push(m, &mut out) == Push::Ahead {
            refused_ahead += 1;
        }
    }
    s.flush(&mut out);
    assert_eq!(s.clock_counters().forward_resets, 1);
    assert_eq!(refused_ahead, ClockPolicy::default().confirm - 1, "the last one confirms the jump and is accepted");
    let (first, second) = out.split_at(once.len());
    assert_all_same(first, &once, "before the jump");
    let want: Vec<Window> = once.iter().cloned().map(|mut w| {
        w.end_ns += hour;
        w
    }).collect();
    assert_all_same(second, &want, "after the jump");
}

#[test]
fn a_lagging_camera_is_too_late_but_never_a_restart() {
    // Every main-camera frame stamped 600 ms early (beyond the 200 ms lateness): each is too late,
    // but the other streams' accepted samples keep breaking the streak.
    let lagging: Vec<Message> = messages()
        .iter()
        .cloned()
        .map(|mut m| {
            if m.stream() == Stream::Rgb {
                m.header_mut().stamp_ns -= 600 * MS;
            }
            m
        })
        .collect();
    let mut s = Streamer::new(test_spec()).unwrap();
    let mut out = Vec::new();
    for m in &lagging {
        s.push(m, &mut out);
    }
    assert!(s.assembler().counters().stream(Stream::Rgb).too_late > 10);
    assert_eq!(*s.clock_counters(), Default::default());
}

#[test]
fn lagging_image_streams_delivered_in_a_burst_are_too_late_but_never_a_restart() {
    // What a loaded windowing service sees at a robot's start: the fast streams' samples first, then
    // the two cameras' frames in one burst, each in its own stamp order but more than the lateness
    // bound behind the others (both streams, well over 4 × confirm frames, no accepted sample between).
    let all = messages();
    let cut = all[all.len() / 3].header().stamp_ns;
    let is_image = |m: &Message| matches!(m.stream(), Stream::Tactile | Stream::Rgb);
    let early: Vec<Message> = all.iter().filter(|m| m.header().stamp_ns < cut).cloned().collect();
    let (mut frames, rest): (Vec<Message>, Vec<Message>) = early.into_iter().partition(|m| is_image(m) && m.header().stamp_ns > cut - 2_000 * MS);
    frames.sort_by_key(|m| (m.header().stamp_ns, m.stream().tag()));
    let frames_n = frames.len();
    assert!(frames_n > 4 * ClockPolicy::default().confirm as usize, "{frames_n} frames in the burst");
    let mut s = Streamer::new(test_spec()).unwrap();
    let mut out = Vec::new();
    let mut too_late = 0;
    for m in rest.iter().chain(all.iter().filter(|m| m.header().stamp_ns >= cut && !is_image(m)).take(2000)).chain(&frames) {
        if s.push(m, &mut out) == Push::TooLate && is_image(m) {
            too_late += 1;
        }
        assert_eq!(s.jumped(), None, "a lagging stream is not a clock jump");
    }
    assert!(too_late > 4 * ClockPolicy::default().confirm as usize, "{too_late} of {frames_n} frames too late");
    assert_eq!(*s.clock_counters(), Default::default());
    // The same frames stamped before what their own streams delivered (a restart) are a jump.
    let mut r = Streamer::new(test_spec()).unwrap();
    let mut out = Vec::new();
    let mut jumps = Vec::new();
    for m in all.iter().filter(|m| m.header().stamp_ns < cut).chain(all.iter().filter(|m| m.header().stamp_ns < cut)) {
        r.push(m, &mut out);
        jumps.extend(r.jumped());
    }
    assert_eq!(jumps, vec![Jump::Backward]);
}

#[test]
fn clock_policies_are_validated() {
    assert!(ClockPolicy::default().validate().is_ok());
    assert!(ClockPolicy { confirm: 1, ..Default::default() }.validate().is_err());
    assert!(ClockPolicy { max_ahead_ms: 0, ..Default::default() }.validate().is_err());
}
