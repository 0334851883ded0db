//! Emission without a fixed wait: a window leaves the [`Streamer`] on the
//! arrival that makes its last stream pass its final point, a silent stream is
//! masked at the deadline, and a sample that comes after its window counts
//! for later windows only (and is counted).

mod common;

use std::collections::BTreeMap;

use common::*;
use temu_schemas::window::{Window, WindowSpec};
use temu_schemas::{Message, Stream};
use temu_window::{Assembler, Streamer};

/// The used streams' newest stamps, kept by the test as messages arrive.
#[derive(Default, Clone)]
struct Seen(BTreeMap<u8, i64>);

impl Seen {
    fn add(&mut self, spec: &WindowSpec, m: &Message) {
        let s = adjusted(spec, m);
        let e = self.0.entry(m.stream().tag()).or_insert(s);
        *e = (*e).max(s);
    }

    fn get(&self, s: Stream) -> Option<i64> {
        self.0.get(&s.tag()).copied()
    }

    fn newest(&self) -> Option<i64> {
        self.0.values().copied().max()
    }
}

/// Streams every message in order through a fresh streamer; the windows with
/// the index of the message whose arrival emitted them.
fn stream(spec: &WindowSpec, msgs: &[Message]) -> (Streamer, Vec<(usize, Window)>) {
    let mut s = Streamer::new(spec.clone()).unwrap();
    let mut out = Vec::new();
    for (i, m) in msgs.iter().enumerate() {
        let mut got = Vec::new();
        s.push(m, &mut got);
        out.extend(got.into_iter().map(|w| (i, w)));
    }
    (s, out)
}

/// Whether every stream the spec uses had passed its final point for `end`.
fn all_final(asm: &Assembler, seen: &Seen, end: i64) -> bool {
    asm.used_streams().all(|s| {
        let point = asm.final_point(s, end).unwrap();
        seen.get(s).is_some_and(|got| i128::from(got) >= point)
    })
}

#[test]
fn final_points_are_the_window_ends_for_streams_read_to_the_end_and_the_last_slot_for_the_rest() {
    let spec = test_spec();
    let a = Assembler::new(spec.clone()).unwrap();
    let e = 3 * S;
    // 500 ms timesteps: rgb 2 slots (targets +125, +375 ms), side_cam 3 (+83, +250, +416), top_cam 1
    // (+250), ft 5 (+50 .. +450).
    assert_eq!(a.final_point(Stream::Rgb, e), Some(i128::from(e - 125 * MS)));
    assert_eq!(a.final_point(Stream::SideCam, e), Some(i128::from(e - 500 * MS + 416_666_666)));
    assert_eq!(a.final_point(Stream::TopCam, e), Some(i128::from(e - 250 * MS)));
    assert_eq!(a.final_point(Stream::ForceTorque, e), Some(i128::from(e - 50 * MS)));
    for s in [Stream::Tactile, Stream::Gripper, Stream::Joints] {
        assert_eq!(a.final_point(s, e), Some(i128::from(e - 1)), "{s}");
    }
    assert_eq!(a.final_point(Stream::Events, e), None);
    let mut no_proprio = spec;
    no_proprio.proprio = false;
    let b = Assembler::new(no_proprio).unwrap();
    assert_eq!(b.final_point(Stream::Joints, e), None, "joints unused without proprio");
    assert!(b.final_point(Stream::Gripper, e).is_some(), "the tactile reference still reads the gripper");
}

/// What the final points promise: once a stream has delivered a sample at or
/// after its final point, none of its later samples changes the window.
#[test]
fn samples_after_a_streams_final_point_change_nothing() {
    let spec = test_spec();
    let full = assembled(&spec, messages());
    let a = Assembler::new(spec.clone()).unwrap();
    let mut checked = 0;
    for e in ends().into_iter().filter(|e| (2 * S..episode_end()).contains(e)) {
        for s in a.used_streams() {
            let point = a.final_point(s, e).unwrap();
            // Keep the stream's samples up to its first one at or after the final point, drop the rest.
            let first_after = messages()
                .iter()
                .filter(|m| m.stream() == s && i128::from(adjusted(&spec, m)) >= point)
                .map(|m| adjusted(&spec, m))
                .min()
                .unwrap();
            let kept: Vec<Message> = messages()
                .iter()
                .filter(|m| m.stream() != s || adjusted(&spec, m) <= first_after)
                .cloned()
                .collect();
            assert_same(&assembled(&spec, &kept).window(e), &full.window(e), &format!("{s} cut after {first_after}"));
            checked += 1;
        }
    }
    assert!(checked > 50, "{checked}");
}

#[test]
fn a_window_is_emitted_on_the_arrival_that_makes_it_final_and_no_later() {
    let spec = test_spec();
    let full = assembled(&spec, messages());
    let (s, got) = stream(&spec, messages());
    assert!(got.len() > 15, "{}", got.len());
    let asm = s.assembler();
    let mut seen = Seen::default();
    let mut emitted = got.iter().peekable();
    let mut waits = Vec::new();
    for (i, m) in messages().iter().enumerate() {
        let before = seen.clone();
        seen.add(&spec, m);
        while let Some((at, w)) = emitted.next_if(|(at, _)| *at == i) {
            let e = w.end_ns;
            assert!(all_final(asm, &seen, e), "window {e} emitted at message {at} before every stream was final");
            assert!(
                !all_final(asm, &before, e) && before.newest().unwrap() < e + spec.lateness_ns,
                "window {e} was final before message {at} but not emitted"
            );
            assert!(seen.newest().unwrap() < e + spec.lateness_ns, "window {e} waited for the deadline");
            assert_same(w, &full.window(e), "emitted as soon as final");
            waits.push(adjusted(&spec, m) - e);
        }
    }
    assert!(emitted.next().is_none());
    // No fixed wait: the slowest stream read to the end is the 10 Hz gripper, so a window is out within one
    // gripper period of its end, far inside the 200 ms lateness bound the old rule always waited.
    let max = *waits.iter().max().unwrap();
    let mean = waits.iter().sum::<i64>() as f64 / waits.len() as f64;
    assert!(max <= 100 * MS, "max sensor wait {} ms", max as f64 / 1e6);
    assert!(mean < 0.5 * spec.lateness_ns as f64, "mean sensor wait {} ms", mean / 1e6);
    eprintln!("sensor wait over {} windows: mean {:.1} ms, max {:.1} ms", waits.len(), mean / 1e6, max as f64 / 1e6);
}

#[test]
fn a_silent_stream_is_masked_at_the_deadline() {
    let spec = test_spec();
    let dies = 3 * S;
    let kept: Vec<Message> =
        messages().iter().filter(|m| !(m.stream() == Stream::Rgb && m.header().stamp_ns >= dies)).cloned().collect();
    let last_rgb = kept.iter().filter(|m| m.stream() == Stream::Rgb).map(|m| m.header().stamp_ns).max().unwrap();
    let offline = assembled(&spec, &kept);
    let (_, got) = stream(&spec, &kept);
    let asm = Assembler::new(spec.clone()).unwrap();
    let mut at_deadline = 0;
    for (at, w) in &got {
        let e = w.end_ns;
        assert_same(w, &offline.window(e), "with a dead camera");
        let waits_for_rgb = asm.final_point(Stream::Rgb, e).unwrap() > i128::from(last_rgb);
        let stamp = adjusted(&spec, &kept[*at]);
        let newest_before = kept[..*at].iter().map(|m| adjusted(&spec, m)).max().unwrap();
        if waits_for_rgb && e < episode_end() {
            // Emitted by the message that took the newest stamp past end + lateness, not before, not later.
            assert!(stamp >= e + spec.lateness_ns && newest_before < e + spec.lateness_ns, "window {e} at {stamp}");
            let rgb = w.input("rgb").unwrap();
            let ts = spec.timestep_ns;
            for (t, m) in rgb.mask.iter().enumerate() {
                let lo = e - spec.span_ns() + t as i64 * ts;
                if lo > last_rgb {
                    assert_eq!(*m, 0, "rgb timestep {t} of window {e} after the camera died");
                }
            }
            at_deadline += 1;
        } else if !waits_for_rgb {
            assert!(stamp < e + spec.lateness_ns, "window {e} needs nothing from the dead camera but waited");
        }
    }
    assert!(at_deadline >= 8, "{at_deadline} windows waited for the deadline");
}

#[test]
fn a_sample_arriving_after_its_window_counts_for_later_windows_and_is_counted() {
    let spec = test_spec();
    let full = assembled(&spec, messages());
    let (_, got) = stream(&spec, messages());
    // A window emitted mid-episode, and an F/T sample inside it that is not what made F/T final.
    let (at, w) = got.iter().find(|(_, w)| w.end_ns >= 3 * S).unwrap();
    let e = w.end_ns;
    let emitting = adjusted(&spec, &messages()[*at]);
    let asm = Assembler::new(spec.clone()).unwrap();
    let ft_point = asm.final_point(Stream::ForceTorque, e).unwrap();
    let late = messages()[..*at]
        .iter()
        .position(|m| {
            let s = i128::from(adjusted(&spec, m));
            m.stream() == Stream::ForceTorque && s < ft_point - i128::from(20 * MS) && s >= ft_point - i128::from(60 * MS)
        })
        .unwrap();
    assert!(adjusted(&spec, &messages()[late]) >= emitting - spec.lateness_ns, "still inside the lateness bound");
    let mut order: Vec<Message> = messages().to_vec();
    let m = order.remove(late);
    order.insert(*at, m); // right after the emitting message (which moved down by one)
    let (s, moved) = stream(&spec, &order);
    let c = s.assembler().counters().stream(Stream::ForceTorque);
    assert_eq!(c.after_emit, 1, "{c:?}");
    assert_eq!(c.too_late, 0);
    let pos = moved.iter().position(|(_, w)| w.end_ns == e).expect("the window is still emitted");
    for (_, w) in &moved[pos + 1..] {
        assert_same(w, &full.window(w.end_ns), "later windows hold the late sample");
    }
}

#[test]
fn a_stream_that_sends_only_bad_values_still_counts_as_having_got_there() {
    // F/T all NaN: nothing accepted, but the stream is not waited for until the deadline.
    let spec = test_spec();
    let msgs: Vec<Message> = messages()
        .iter()
        .map(|m| match m {
            Message::ForceTorque(f) => {
                let mut f = f.clone();
                f.force[0] = f32::NAN;
                Message::ForceTorque(f)
            }
            other => other.clone(),
        })
        .collect();
    let (s, got) = stream(&spec, &msgs);
    assert_eq!(s.assembler().counters().stream(Stream::ForceTorque).accepted, 0);
    assert!(got.len() > 15);
    for (at, w) in &got {
        if w.end_ns < episode_end() {
            assert!(adjusted(&spec, &msgs[*at]) < w.end_ns + spec.lateness_ns, "window {} waited", w.end_ns);
        }
        assert!(w.dropped_non_finite > 0 || w.input("ft").unwrap().mask.iter().all(|m| *m == 0));
    }
}

/// The slip-onset model's windows: 15 timesteps of one tactile frame period,
/// tactile (16x16, reference by the tactile rule) and F/T only.
fn onset_spec() -> WindowSpec {
    let mut images = BTreeMap::new();
    images.insert("tactile".to_string(), temu_schemas::window::ImageInput { frames: 1, width: 16, height: 16 });
    WindowSpec {
        timestep_ns: 33_333_333,
        timesteps: 15,
        hop_ns: 1,
        lateness_ns: 100 * MS,
        ends: temu_schemas::window::Ends::Frames { stream: Stream::Tactile },
        images,
        ft: Some(temu_schemas::window::FtInput { readings: 3 }),
        proprio: false,
        reference: temu_schemas::window::ReferenceRule {
            contact_force_n: 1.0,
            subtract: true,
            contact: temu_schemas::window::ContactRule::Tactile { change: 0.02 },
        },
        ..test_spec()
    }
}

#[test]
fn frame_ends_close_a_window_at_every_tactile_frame_on_its_arrival() {
    let spec = onset_spec();
    let asm = Assembler::new(spec.clone()).unwrap();
    assert_eq!(asm.used_streams().collect::<Vec<_>>(), vec![Stream::Tactile, Stream::ForceTorque], "the tactile rule reads no gripper");
    let frames: Vec<i64> = messages().iter().filter(|m| m.stream() == Stream::Tactile).map(|m| m.header().stamp_ns).collect();
    let (mut st, got) = stream(&spec, messages());
    // One window per frame, ending just after it (end-inclusive), in order; the last frame's at the end of
    // input (nothing after it took F/T past its last slot).
    let mut flushed = Vec::new();
    st.flush(&mut flushed);
    let all: Vec<i64> = got.iter().map(|(_, w)| w.end_ns - 1).chain(flushed.iter().map(|w| w.end_ns - 1)).collect();
    assert_eq!(all, frames);
    assert!(flushed.len() <= 1, "{} windows left for the flush", flushed.len());
    let full = assembled(&spec, messages());
    let mut seen = Seen::default();
    let mut emitted = got.iter().peekable();
    let (mut on_frame, mut waits) = (0, Vec::new());
    for (i, m) in messages().iter().enumerate() {
        let before = seen.clone();
        seen.add(&spec, m);
        while let Some((at, w)) = emitted.next_if(|(at, _)| *at == i) {
            let e = w.end_ns;
            assert!(all_final(&asm, &seen, e) && !all_final(&asm, &before, e), "window {e} emitted at message {at}, not when final");
            assert_same(w, &full.window(e), "a frame-ended window");
            assert!(w.input("tactile").unwrap().mask[14] == 1, "the window holds its frame in its last timestep");
            on_frame += usize::from(m.stream() == Stream::Tactile);
            waits.push(adjusted(&spec, m) - (e - 1));
        }
    }
    assert!(emitted.next().is_none());
    // Emitted on the frame itself when F/T (100 Hz) is already past the last slot's target, else on the next
    // F/T reading: never more than one F/T period after the frame.
    let max = *waits.iter().max().unwrap();
    assert!(max <= 10 * MS, "max wait after the frame {} ms", max as f64 / 1e6);
    assert!(on_frame > 0 && on_frame < got.len(), "{on_frame} of {} on the frame's own arrival", got.len());
    eprintln!("frame → window over {} frames: {on_frame} on the frame's arrival, max wait {:.1} ms", got.len(), max as f64 / 1e6);
}

#[test]
fn frame_ends_keep_the_hop_as_their_least_spacing_and_survive_a_dead_ft_sensor() {
    let mut spec = onset_spec();
    spec.hop_ns = 60 * MS;
    let frames: Vec<i64> = messages().iter().filter(|m| m.stream() == Stream::Tactile).map(|m| m.header().stamp_ns).collect();
    let (mut st, got) = stream(&spec, messages());
    let mut flushed = Vec::new();
    st.flush(&mut flushed);
    let ends: Vec<i64> = got.iter().map(|(_, w)| w.end_ns).chain(flushed.iter().map(|w| w.end_ns)).collect();
    let mut want = Vec::new();
    for f in &frames {
        if want.last().is_none_or(|l: &i64| f + 1 - l >= spec.hop_ns) {
            want.push(f + 1);
        }
    }
    assert_eq!(ends, want);
    assert!(ends.windows(2).all(|p| p[1] - p[0] >= 60 * MS) && ends.len() * 2 >= frames.len() - 1);
    // F/T dies at 3 s: later windows go out at the deadline (newest stamp 100 ms past their end), F/T masked.
    let spec = onset_spec();
    let kept: Vec<Message> =
        messages().iter().filter(|m| !(m.stream() == Stream::ForceTorque && m.header().stamp_ns >= 3 * S)).cloned().collect();
    let offline = assembled(&spec, &kept);
    let (_, got) = stream(&spec, &kept);
    let late: Vec<&Window> = got.iter().map(|(_, w)| w).filter(|w| w.end_ns > 3 * S + spec.span_ns()).collect();
    assert!(late.len() > 20, "{}", late.len());
    for w in late {
        assert_same(w, &offline.window(w.end_ns), "with a dead F/T sensor");
        assert!(w.input("ft").unwrap().mask.iter().all(|m| *m == 0));
    }
}
