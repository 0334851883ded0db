//! Properties of the windowing core on simulator data: order independence,
//! gaps, shapes, non-finite values, duplicates and lateness, missing
//! modalities, the pre-contact reference, normalization.

mod common;

use std::collections::BTreeMap;

use common::*;
use proptest::prelude::*;
use temu_schemas::window::{
    DType, decode_window, encode_window, ContactRule, FtInput, ImageInput, Normalization, ReferenceRule, Window, WindowSpec, FT_DIM,
    PROPRIO_DIM,
};
use temu_schemas::{ForceTorque, GripperState, Header, JointState, Message, Stream};
use temu_window::{Assembler, Push, Reference, Streamer};

/// One of each contact rule, with thresholds the fixture's grasp crosses.
fn contact_rules() -> [ContactRule; 3] {
    [ContactRule::Force, ContactRule::Width { closing_m: 0.005 }, ContactRule::Tactile { change: 0.02 }]
}

fn config() -> ProptestConfig {
    ProptestConfig { cases: 48, ..ProptestConfig::default() }
}

fn baseline(spec: &WindowSpec) -> Vec<Window> {
    let a = assembled(spec, messages());
    ends().into_iter().map(|e| a.window(e)).collect()
}

/// Every sensor stream (the events stream feeds no input).
fn used_streams() -> Vec<Stream> {
    Stream::ALL.into_iter().filter(|s| *s != Stream::Events).collect()
}

/// The sample data of the fixture must exercise what the tests claim.
#[test]
fn fixture_covers_every_stream_and_windows_have_data() {
    for s in used_streams() {
        assert!(messages().iter().any(|m| m.stream() == s), "no {s} messages");
    }
    let a = assembled(&test_spec(), messages());
    let total = a.counters().total();
    assert_eq!(total.too_late + total.duplicates + total.non_finite + total.undecodable, 0, "{total:?}");
    assert!(total.unused > 0, "events are unused");
    let w = a.window(4 * S);
    assert!(w.reference_found);
    for i in &w.inputs {
        assert!(i.mask.iter().all(|&m| m == 1), "{} has gaps at 4 s", i.name);
    }
}

// 1 ------------------------------------------------------------------------

proptest! {
    #![proptest_config(config())]

    /// Arrival permutations within the lateness bound change no window offline;
    /// those that also keep each stream's stamp order (give or take `skew_ns`)
    /// change none live either (streaming, evicting, emitting as soon as final).
    #[test]
    fn permutations_within_lateness_change_nothing(seed in any::<u64>(), with_offset in any::<bool>(), rule in 0usize..3, skewed in any::<bool>()) {
        let mut spec = test_spec();
        spec.reference.contact = contact_rules()[rule];
        if skewed {
            spec.skew_ns = 30 * MS;
        }
        if with_offset {
            // A clock offset reorders streams relative to each other.
            spec.clock_offsets_ns.insert("ft".into(), 3 * MS + 7);
            spec.clock_offsets_ns.insert("rgb".into(), -40 * MS);
        }
        let want = baseline(&spec);
        let arrivals = permuted(&spec, messages(), spec.lateness_ns, seed);
        let inversions = arrivals.windows(2).filter(|p| adjusted(&spec, &p[0]) > adjusted(&spec, &p[1])).count();
        prop_assert!(inversions > 100, "only {} inversions", inversions);
        let a = assembled(&spec, &arrivals);
        prop_assert_eq!(a.counters().total().too_late, 0);
        for (w, e) in want.iter().zip(ends()) {
            assert_same(&a.window(e), w, "offline, permuted");
        }

        let arrivals = permuted_streams(&spec, messages(), spec.lateness_ns, spec.skew_ns, seed);
        let inversions = arrivals.windows(2).filter(|p| adjusted(&spec, &p[0]) > adjusted(&spec, &p[1])).count();
        prop_assert!(inversions > 100, "only {} inversions", inversions);
        let mut live = Streamer::new(spec.clone()).unwrap();
        let mut got = Vec::new();
        for m in &arrivals {
            live.push(m, &mut got);
        }
        live.flush(&mut got);
        prop_assert_eq!(live.assembler().counters().total().too_late, 0);
        prop_assert_eq!(live.assembler().counters().total().after_emit, 0);
        prop_assert!(got.len() >= 20, "only {} windows streamed", got.len());
        let by_end: BTreeMap<i64, &Window> = want.iter().map(|w| (w.end_ns, w)).collect();
        for pair in got.windows(2) {
            prop_assert!(pair[0].end_ns < pair[1].end_ns);
        }
        for w in &got {
            let reference = match by_end.get(&w.end_ns) {
                Some(r) => (*r).clone(),
                None => a.window(w.end_ns),
            };
            assert_same(w, &reference, "live, permuted, evicting");
        }
        // The live assembler evicted as it went.
        prop_assert!(live.assembler().buffered() < a.buffered());
    }
}

// 2 ------------------------------------------------------------------------

proptest! {
    #![proptest_config(config())]

    /// Removing a stream's samples in a time range masks the timesteps left
    /// empty (zeros) and leaves timesteps outside the range untouched.
    #[test]
    fn gaps_are_masked_not_invented(
        stream in prop::sample::select(used_streams()),
        gap_start in 1_500i64..5_000,
        gap_len in 0i64..2_000,
    ) {
        let spec = test_spec();
        let (ga, gb) = (gap_start * MS, (gap_start + gap_len) * MS);
        let kept: Vec<Message> = messages()
            .iter()
            .filter(|m| !(m.stream() == stream && (ga..gb).contains(&m.header().stamp_ns)))
            .cloned()
            .collect();
        let gapped = assembled(&spec, &kept);
        let target = input_of(stream);
        let ts = spec.timestep_ns;
        for (want, e) in baseline(&spec).iter().zip(ends()) {
            let got = gapped.window(e);
            prop_assert_eq!(got.reference_found, want.reference_found);
            for (g, w) in got.inputs.iter().zip(&want.inputs) {
                if g.name != target {
                    prop_assert!(bits(&g.values()) == bits(&w.values()) && g.mask == w.mask, "{} changed", g.name);
                    continue;
                }
                let (gr, wr) = (rows(g), rows(w));
                for t in 0..g.mask.len() {
                    let lo = e - spec.span_ns() + t as i64 * ts;
                    let hi = lo + ts;
                    if ga <= lo && hi <= gb {
                        prop_assert_eq!(g.mask[t], 0, "{} timestep {} inside the gap", g.name, t);
                    }
                    if hi <= ga || gb <= lo {
                        prop_assert_eq!(g.mask[t], w.mask[t]);
                        prop_assert!(bits(&gr[t]) == bits(&wr[t]), "{} timestep {} outside the gap changed", g.name, t);
                    }
                    if g.mask[t] == 0 {
                        prop_assert!(gr[t].iter().all(|v| v.to_bits() == 0), "masked timestep holds data");
                    }
                }
            }
        }
    }
}

// 3 ------------------------------------------------------------------------

fn image_input() -> impl Strategy<Value = ImageInput> {
    (1u32..4, 1u32..20, 1u32..20).prop_map(|(frames, width, height)| ImageInput { frames, width, height })
}

fn normalization() -> impl Strategy<Value = Normalization> {
    (
        prop::array::uniform6(-5.0f32..5.0),
        prop::array::uniform6(0.01f32..10.0),
        prop::collection::vec(-5.0f32..5.0, PROPRIO_DIM),
        prop::collection::vec(0.01f32..10.0, PROPRIO_DIM),
    )
        .prop_map(|(ft_mean, ft_std, pm, ps)| {
            let mut proprio_mean = [0.0; PROPRIO_DIM];
            let mut proprio_std = [1.0; PROPRIO_DIM];
            proprio_mean.copy_from_slice(&pm);
            proprio_std.copy_from_slice(&ps);
            Normalization { ft_mean, ft_std, proprio_mean, proprio_std }
        })
}

prop_compose! {
    fn valid_spec()(
        timesteps in 1u32..6,
        timestep_ms in 100i64..1000,
        hop_ms in 50i64..1000,
        lateness_frac in 0.0f64..0.99,
        history_extra_ms in 0i64..5000,
        images in prop::collection::btree_map(
            prop::sample::select(vec!["tactile", "rgb", "side_cam", "top_cam"]).prop_map(String::from),
            image_input(),
            0..=4,
        ),
        ft in prop::option::of((1u32..12).prop_map(|readings| FtInput { readings })),
        proprio in any::<bool>(),
        contact_force_n in 0.5f32..5.0,
        subtract in any::<bool>(),
        normalization in prop::option::of(normalization()),
    ) -> WindowSpec {
        let span = timestep_ms * MS * i64::from(timesteps);
        WindowSpec {
            timestep_ns: timestep_ms * MS,
            timesteps,
            hop_ns: hop_ms * MS,
            lateness_ns: (span as f64 * lateness_frac) as i64,
            history_ns: span + history_extra_ms * MS,
            proprio: proprio || (images.is_empty() && ft.is_none()),
            images,
            ft,
            reference: ReferenceRule { contact_force_n, subtract, contact: ContactRule::Force },
            normalization,
            ..WindowSpec::seeds_default()
        }
    }
}

proptest! {
    #![proptest_config(config())]

    /// Every window of every valid spec has exactly the spec's inputs and
    /// shapes; masks are 0/1 with zeros under 0; values are finite and images
    /// in range; windows survive the wire.
    #[test]
    fn window_shapes_match_the_spec(spec in valid_spec(), end_ms in prop::collection::vec(-1_000i64..9_000, 1..5)) {
        prop_assert_eq!(spec.validate(), Ok(()));
        let spec = WindowSpec::from_json(&spec.to_json()).unwrap();
        let a = assembled(&spec, messages());
        for e in end_ms {
            let w = a.window(e * MS);
            prop_assert_eq!(&w.spec_id, &spec.id());
            let names: Vec<&str> = w.inputs.iter().map(|i| i.name.as_str()).collect();
            prop_assert_eq!(names, spec.input_names());
            for i in &w.inputs {
                let shape = spec.input_shape(&i.name).unwrap();
                prop_assert_eq!(&i.shape, &shape);
                prop_assert_eq!(i.data.len(), shape.iter().map(|&d| d as usize).product::<usize>());
                prop_assert_eq!(i.mask.len(), spec.timesteps as usize);
                prop_assert!(i.values().iter().all(|v| v.is_finite()));
                for (m, row) in i.mask.iter().zip(rows(i)) {
                    prop_assert!(*m <= 1);
                    if *m == 0 {
                        prop_assert!(row.iter().all(|v| v.to_bits() == 0));
                    }
                }
                let lo = if i.name == "tactile" && spec.reference.subtract && w.reference_found { -1.0 } else { 0.0 };
                if spec.images.contains_key(&i.name) {
                    prop_assert!(i.values().iter().all(|v| (lo..=1.0).contains(v)), "{} out of range", i.name);
                }
            }
            let bytes = encode_window(&w);
            let back = decode_window(&bytes).unwrap();
            assert_same(&back, &w, "wire round trip");
            // Images travel as u8, with the raw reference where the spec subtracts one.
            for i in &w.inputs {
                prop_assert_eq!(i.data.dtype() == DType::U8, spec.images.contains_key(&i.name));
                prop_assert_eq!(i.reference.is_some(), i.name == "tactile" && spec.reference.subtract && w.reference_found);
            }
            let no_ref = match spec.images.get("tactile") {
                Some(t) if spec.reference.subtract && !w.reference_found => 3 * (t.width * t.height) as usize,
                _ => 0,
            };
            prop_assert_eq!(bytes.len() + no_ref, spec.encoded_window_len());
        }
    }
}

// 4 ------------------------------------------------------------------------

fn poisoned(stream: Stream, stamp_ns: i64, seq: u64, field: usize, bad: f32) -> Message {
    let header = Header { stamp_ns, seq };
    match stream {
        Stream::ForceTorque => {
            let mut v = [1.0f32; 6];
            v[field % 6] = bad;
            Message::ForceTorque(ForceTorque { header, force: [v[0], v[1], v[2]], torque: [v[3], v[4], v[5]] })
        }
        Stream::Gripper => {
            let mut v = [1.0f32; 3];
            v[field % 3] = bad;
            Message::Gripper(GripperState { header, width_m: v[0], force_n: v[1], command_force_n: v[2] })
        }
        _ => {
            let mut v = [0.5f32; 12];
            v[field % 12] = bad;
            let mut j = JointState { header, ..Default::default() };
            j.position.copy_from_slice(&v[..6]);
            j.velocity.copy_from_slice(&v[6..]);
            Message::Joints(j)
        }
    }
}

proptest! {
    #![proptest_config(config())]

    /// A sample with a non-finite value is dropped and counted, never written.
    #[test]
    fn non_finite_samples_are_dropped_and_counted(
        stream in prop::sample::select(vec![Stream::ForceTorque, Stream::Gripper, Stream::Joints]),
        stamp_ms in 500i64..5_500,
        field in 0usize..12,
        bad in prop::sample::select(vec![f32::NAN, -f32::NAN, f32::INFINITY, f32::NEG_INFINITY]),
    ) {
        let spec = test_spec();
        // Off the sensors' millisecond grids, so it collides with no stamp.
        let stamp = stamp_ms * MS + 1;
        let bad_msg = poisoned(stream, stamp, u64::MAX - 1, field, bad);
        let mut a = Assembler::new(spec.clone()).unwrap();
        let mut injected = false;
        for m in messages() {
            if !injected && m.header().stamp_ns > stamp {
                prop_assert_eq!(a.push(&bad_msg), Push::NonFinite);
                prop_assert_eq!(a.push(&bad_msg), Push::Duplicate);
                injected = true;
            }
            a.push(m);
        }
        prop_assert_eq!(a.counters().stream(stream).non_finite, 1);
        prop_assert_eq!(a.counters().stream(stream).duplicates, 1);
        prop_assert_eq!(a.counters().total().non_finite, 1);
        for (want, e) in baseline(&spec).iter().zip(ends()) {
            let mut want = want.clone();
            if (e - spec.span_ns()..e).contains(&stamp) {
                want.dropped_non_finite = 1;
            }
            assert_same(&a.window(e), &want, "with a non-finite sample");
        }
    }
}

// 5 ------------------------------------------------------------------------

proptest! {
    #![proptest_config(config())]

    /// Redeliveries, same-seq and same-stamp messages are duplicates; samples
    /// beyond the lateness bound are too late; neither changes a window.
    #[test]
    fn duplicates_and_late_samples_are_counted_and_ignored(seed in any::<u64>()) {
        let spec = test_spec();
        let mut rng = Lcg(seed);
        let mut a = Assembler::new(spec.clone()).unwrap();
        let mut dups = 0u64;
        for m in messages() {
            let first = a.push(m);
            if m.stream() == Stream::Events {
                prop_assert_eq!(first, Push::Unused);
                continue;
            }
            prop_assert_eq!(first, Push::Accepted);
            match rng.below(8) {
                0 => {
                    prop_assert_eq!(a.push(m), Push::Duplicate, "redelivery");
                    dups += 1;
                }
                1 => {
                    let mut same_seq = m.clone();
                    same_seq.header_mut().stamp_ns += 1;
                    prop_assert_eq!(a.push(&same_seq), Push::Duplicate, "same seq, other stamp");
                    dups += 1;
                }
                2 => {
                    let mut same_stamp = m.clone();
                    same_stamp.header_mut().seq += 1 << 40;
                    prop_assert_eq!(a.push(&same_stamp), Push::Duplicate, "same stamp, other seq");
                    dups += 1;
                }
                _ => {}
            }
        }
        prop_assert_eq!(a.counters().total().duplicates, dups);
        let wm = a.watermark().unwrap();
        prop_assert_eq!(wm, messages().iter().filter(|m| m.stream() != Stream::Events).map(|m| m.header().stamp_ns).max().unwrap());
        // Fresh samples (new seq, unused stamp) older than watermark - lateness.
        let mut late = 0u64;
        for m in messages().iter().filter(|m| m.stream() != Stream::Events) {
            if m.header().stamp_ns + 1 < wm - spec.lateness_ns && rng.below(20) == 0 {
                let mut old = m.clone();
                old.header_mut().stamp_ns += 1;
                old.header_mut().seq += 1 << 41;
                prop_assert_eq!(a.push(&old), Push::TooLate);
                late += 1;
            }
        }
        // Just inside the bound is still accepted (off any ft stamp).
        let inside = wm - spec.lateness_ns;
        let taken = messages().iter().any(|m| m.stream() == Stream::ForceTorque && m.header().stamp_ns == inside);
        let mut edge = poisoned(Stream::ForceTorque, inside + i64::from(taken), 1 << 42, 0, 0.0);
        if let Message::ForceTorque(f) = &mut edge {
            f.force = [0.0; 3];
        }
        prop_assert_eq!(a.push(&edge), Push::Accepted);
        prop_assert_eq!(a.counters().total().too_late, late);
        let with_edge = assembled(&spec, &[messages(), std::slice::from_ref(&edge)].concat());
        for e in ends() {
            assert_same(&a.window(e), &with_edge.window(e), "after duplicates and late samples");
        }
    }
}

// 6 ------------------------------------------------------------------------

/// A dead sensor masks only its own input (a dead gripper also loses the
/// tactile reference, which is then not subtracted).
#[test]
fn a_missing_modality_masks_only_that_modality() {
    let spec = test_spec();
    let want = baseline(&spec);
    let mut raw_spec = spec.clone();
    raw_spec.reference.subtract = false;
    let raw = baseline(&raw_spec);
    for dead in used_streams() {
        let kept: Vec<Message> = messages().iter().filter(|m| m.stream() != dead).cloned().collect();
        let a = assembled(&spec, &kept);
        let target = input_of(dead);
        for ((w, r), e) in want.iter().zip(&raw).zip(ends()) {
            let got = a.window(e);
            assert_eq!(got.inputs.len(), w.inputs.len());
            for ((g, w), r) in got.inputs.iter().zip(&w.inputs).zip(&r.inputs) {
                if g.name == target {
                    assert!(g.mask.iter().all(|&m| m == 0), "{dead} dead: {} not masked", g.name);
                    assert!(g.values().iter().all(|v| v.to_bits() == 0), "{dead} dead: {} holds data", g.name);
                } else if dead == Stream::Gripper && g.name == "tactile" {
                    assert!(!got.reference_found);
                    assert!(bits(&g.values()) == bits(&r.values()) && g.mask == r.mask, "tactile without reference");
                } else {
                    assert!(bits(&g.values()) == bits(&w.values()) && g.mask == w.mask, "{dead} dead: {} changed", g.name);
                }
            }
        }
    }
}

// 7 ------------------------------------------------------------------------

/// The reference is the last tactile frame before the gripper force first
/// reaches the contact force, which is before the pads touch; subtracting it
/// zeroes pre-contact frames and leaves the contact signal.
#[test]
fn reference_is_the_pre_contact_frame() {
    let spec = test_spec();
    let ep = episode();
    let grippers: Vec<(i64, f32)> = messages()
        .iter()
        .filter_map(|m| match m {
            Message::Gripper(g) => Some((g.header.stamp_ns, g.force_n)),
            _ => None,
        })
        .collect();
    let c = spec.reference.contact_force_n;
    let edges: Vec<i64> = grippers.windows(2).filter(|p| p[0].1 < c && p[1].1 >= c).map(|p| p[1].0).collect();
    assert_eq!(edges.len(), 1, "one grasp, one rising edge: {edges:?}");
    let edge = edges[0];
    let frame = messages()
        .iter()
        .filter(|m| m.stream() == Stream::Tactile && m.header().stamp_ns <= edge)
        .map(|m| m.header().stamp_ns)
        .max()
        .unwrap();
    // The pads touch when the gripper has fully closed: 60 % into grasping.
    let timing = &ep.plan.timing;
    let closed = timing.start_ns + timing.durations_ns[0] * 6 / 10;
    assert!(frame < closed && edge < closed, "edge {edge} frame {frame} closed {closed}");

    let before_edge = grippers.iter().filter(|g| g.0 < edge).map(|g| g.0).max().unwrap();

    let a = assembled(&spec, messages());
    let want = Reference { edge_ns: edge, frame_ns: frame };
    assert_eq!(a.reference(edge), None, "the edge sample must be inside the window's past");
    assert_eq!(a.reference(edge + 1), Some(want));
    assert_eq!(a.reference(episode_end() + S), Some(want));
    // Both samples of the edge must lie in [end - history, end).
    assert_eq!(a.reference(before_edge + spec.history_ns), Some(want));
    assert_eq!(a.reference(before_edge + spec.history_ns + 1), None, "edge beyond the history");

    // A window whose last timestep's first tactile slot targets the frame:
    // that slot is the reference itself, exactly 0.
    let ts = spec.timestep_ns;
    let f = 2;
    let end = frame - ts / (2 * f) + ts;
    let w = a.window(end);
    assert!(w.reference_found);
    let t = w.input("tactile").unwrap();
    let plane = 3 * 8 * 8;
    let last = &rows(t)[3];
    assert!(last[..plane].iter().all(|v| *v == 0.0), "reference frame minus itself");
    // Pre-contact frames are ~0: the background is gone (only the sensor's
    // marker jitter and exposure noise remain), an order of magnitude below
    // the raw values.
    let mut raw_spec = spec.clone();
    raw_spec.reference.subtract = false;
    let raw_a = assembled(&raw_spec, messages());
    let raw_w = raw_a.window(end);
    let raw_t = raw_w.input("tactile").unwrap();
    let mean_abs = |v: &[f32]| v.iter().map(|x| x.abs()).sum::<f32>() / v.len() as f32;
    for i in 0..3 {
        let row_end = end - spec.span_ns() + (i as i64 + 1) * ts;
        assert!(row_end <= closed);
        if t.mask[i] == 1 {
            let (sub, raw) = (mean_abs(&rows(t)[i]), mean_abs(&rows(raw_t)[i]));
            assert!(sub < 0.03 && sub < raw / 10.0, "pre-contact timestep {i}: {sub} (raw {raw})");
        }
    }
    assert!(t.mask[1..].iter().all(|&m| m == 1));
    // In contact (pose phase), every tactile value is raw minus the raw
    // reference frame, exactly.
    let reference = &rows(raw_t)[3][..plane];
    let held_end = timing.phase_start_ns(1) + 800 * MS;
    let held = a.window(held_end);
    let raw_held = raw_a.window(held_end);
    assert!(held.reference_found && raw_held.reference_found);
    let (h, rh) = (held.input("tactile").unwrap(), raw_held.input("tactile").unwrap());
    assert!(h.mask.iter().all(|&m| m == 1));
    for (k, (x, y)) in h.values().iter().zip(&rh.values()).enumerate() {
        assert_eq!(x.to_bits(), (y - reference[k % plane]).to_bits());
    }
}

/// A gripper that reports its width only (PoseIt's files, many ROS grippers): the force rule finds no
/// contact, the width and tactile rules find it — before the pads close, from a frame that is still
/// pre-contact — and windows then carry a subtracted reference.
#[test]
fn contact_without_gripper_force() {
    let no_force: Vec<Message> = messages()
        .iter()
        .map(|m| match m {
            Message::Gripper(g) => Message::Gripper(GripperState { force_n: 0.0, ..*g }),
            other => other.clone(),
        })
        .collect();
    let timing = &episode().plan.timing;
    // The pads touch when the gripper has fully closed: 60 % into grasping.
    let closed = timing.start_ns + timing.durations_ns[0] * 6 / 10;
    let held_end = timing.phase_start_ns(1) + 800 * MS;
    let mut spec = test_spec();
    let force = assembled(&spec, &no_force);
    assert_eq!(force.reference(episode_end() + S), None, "no force, no force edge");
    assert!(!force.window(held_end).reference_found);

    spec.reference.contact = ContactRule::Width { closing_m: 0.005 };
    let width = assembled(&spec, &no_force);
    let r = width.reference(held_end).expect("the width closes");
    assert!(r.frame_ns <= r.edge_ns && r.edge_ns < closed, "{r:?}, closed at {closed}");
    let widths: Vec<(i64, f32)> = no_force
        .iter()
        .filter_map(|m| match m {
            Message::Gripper(g) => Some((g.header.stamp_ns, g.width_m)),
            _ => None,
        })
        .collect();
    let open = widths.iter().filter(|w| w.0 < r.edge_ns).map(|w| w.1).fold(f32::NEG_INFINITY, f32::max);
    let at_edge = widths.iter().find(|w| w.0 == r.edge_ns).expect("the edge is a gripper sample").1;
    assert!(open - at_edge >= 0.005, "closed by {} m at the edge", open - at_edge);
    assert!(widths.iter().filter(|w| w.0 < r.edge_ns).all(|w| open - w.1 < 0.005), "the first sample that closed 5 mm");
    let w = width.window(held_end);
    assert!(w.reference_found);

    spec.reference.contact = ContactRule::Tactile { change: 0.02 };
    let tactile = assembled(&spec, &no_force);
    let r = tactile.reference(held_end).expect("the tactile image changes on contact");
    assert!(r.frame_ns < r.edge_ns, "{r:?}");
    assert!(r.edge_ns > timing.start_ns && r.edge_ns < timing.phase_start_ns(1), "contact during grasping: {r:?}");
    assert!(tactile.window(held_end).reference_found);
    // The reference frame is a tactile frame, the last one before the change.
    let frames: Vec<i64> = no_force.iter().filter(|m| m.stream() == Stream::Tactile).map(|m| m.header().stamp_ns).collect();
    let i = frames.iter().position(|&f| f == r.frame_ns).expect("a tactile frame");
    assert_eq!(frames[i + 1], r.edge_ns);
}

#[test]
fn a_spec_without_a_contact_rule_keeps_its_id() {
    let spec = WindowSpec::seeds_default();
    assert!(!spec.canonical_json().contains("contact\""), "the force rule is not written");
    let mut width = spec.clone();
    width.reference.contact = ContactRule::Width { closing_m: 0.004 };
    assert_ne!(width.id(), spec.id());
    let json = width.canonical_json();
    assert!(json.contains(r#""contact":{"rule":"width","closing_m":0.004}"#), "{json}");
    assert_eq!(WindowSpec::from_json(&json).unwrap(), width);
    width.reference.contact = ContactRule::Width { closing_m: -1.0 };
    assert!(WindowSpec::from_json(&width.canonical_json()).unwrap_err().to_string().contains("reference.contact.closing_m"));
}

// 8 ------------------------------------------------------------------------

proptest! {
    #![proptest_config(config())]

    /// With normalization set, ft and proprio are (raw - mean) / std per
    /// channel on unmasked timesteps (zeros stay zeros); images are untouched.
    #[test]
    fn normalization_is_applied(norm in normalization(), end_ms in 0i64..8_000) {
        let raw_spec = test_spec();
        let mut spec = raw_spec.clone();
        spec.normalization = Some(norm);
        let raw = assembled(&raw_spec, messages()).window(end_ms * MS);
        let got = assembled(&spec, messages()).window(end_ms * MS);
        for (g, r) in got.inputs.iter().zip(&raw.inputs) {
            prop_assert_eq!(&g.mask, &r.mask);
            let (mean, std, dim): (&[f32], &[f32], usize) = match g.name.as_str() {
                "ft" => (&norm.ft_mean, &norm.ft_std, FT_DIM),
                "proprio" => (&norm.proprio_mean, &norm.proprio_std, PROPRIO_DIM),
                _ => {
                    prop_assert!(bits(&g.values()) == bits(&r.values()));
                    continue;
                }
            };
            for ((gr, rr), m) in rows(g).iter().zip(rows(r)).zip(&g.mask) {
                for (i, (x, y)) in gr.iter().zip(rr).enumerate() {
                    let want = if *m == 1 { (y - mean[i % dim]) / std[i % dim] } else { 0.0 };
                    prop_assert_eq!(x.to_bits(), want.to_bits(), "{} value {}", g.name, i);
                }
            }
        }
    }
}

// Other pushes ----------------------------------------------------------------

#[test]
fn unusable_messages_are_typed_and_counted() {
    use temu_schemas::{ImageEncoding, ImageFrame};
    let mut spec = test_spec();
    spec.clock_offsets_ns.insert("joints".into(), i64::MAX);
    let mut a = Assembler::new(spec).unwrap();
    let frame = |encoding, data: Vec<u8>| ImageFrame {
        header: Header { stamp_ns: 5, seq: 1 },
        width: 2,
        height: 2,
        encoding,
        data,
    };
    let jpeg = Message::Tactile(frame(ImageEncoding::Jpeg, vec![0xFF, 0xD8]));
    assert!(matches!(a.push(&jpeg), Push::Undecodable(temu_window::Undecodable::Image(temu_window::ImageError::JpegInvalid))));
    let short = Message::Rgb(frame(ImageEncoding::Rgb8, vec![0; 11]));
    assert!(matches!(a.push(&short), Push::Undecodable(_)));
    let mono = Message::Rgb(frame(ImageEncoding::Mono8, vec![0; 4]));
    assert_eq!(a.push(&mono), Push::Accepted);
    let overflow = Message::Joints(JointState { header: Header { stamp_ns: 1, seq: 0 }, ..Default::default() });
    assert!(matches!(a.push(&overflow), Push::Undecodable(temu_window::Undecodable::StampOverflow { .. })));
    assert_eq!(a.counters().stream(Stream::Tactile).undecodable, 1);
    assert_eq!(a.counters().stream(Stream::Rgb).undecodable, 1);
    assert_eq!(a.counters().stream(Stream::Rgb).accepted, 1);
    assert_eq!(a.counters().stream(Stream::Joints).undecodable, 1);
    let w = a.window(10);
    assert_eq!(w.input("rgb").unwrap().mask.iter().map(|&m| m as u32).sum::<u32>(), 1);

    let mut no_images = test_spec();
    no_images.images.clear();
    no_images.proprio = false;
    let mut b = Assembler::new(no_images).unwrap();
    for s in [Stream::Tactile, Stream::Gripper, Stream::Joints, Stream::Events] {
        let m = messages().iter().find(|m| m.stream() == s).unwrap();
        assert_eq!(b.push(m), Push::Unused, "{s}");
    }
    assert!(b.watermark().is_none(), "unused streams do not move the watermark");
}

#[test]
fn eviction_keeps_what_later_windows_need() {
    let spec = test_spec();
    let all = assembled(&spec, messages());
    let mut a = Assembler::new(spec.clone()).unwrap();
    let mut next = ends().into_iter().peekable();
    for m in messages() {
        a.push(m);
        while let Some(&e) = next.peek() {
            if !a.ready(e) {
                break;
            }
            assert_same(&a.window(e), &all.window(e), "evicting");
            a.evict(e);
            next.next();
        }
    }
    for e in next {
        assert_same(&a.window(e), &all.window(e), "evicting, tail");
    }
    // Reference history survives eviction: tactile and gripper kept history_ns.
    assert!(a.window(episode_end() + S).reference_found);
    // A fresh sample older than what was evicted is too late.
    // A fresh sample within the lateness bound but older than what was
    // evicted is too late as well.
    let wm = a.watermark().unwrap();
    a.evict(wm + spec.span_ns() + 1);
    let fresh = poisoned(Stream::ForceTorque, wm - 1, 1 << 50, 0, 0.0);
    assert_eq!(a.push(&fresh), Push::TooLate);
    assert_eq!(a.counters().stream(Stream::ForceTorque).too_late, 1);
}

#[test]
fn images_use_the_nearest_frame_of_their_timestep() {
    // rgb runs at 5 Hz: a 500 ms timestep holds 2 or 3 frames. With 2 slots at
    // +125 ms and +375 ms, the window data must be those frames.
    let spec = test_spec();
    let a = assembled(&spec, messages());
    let end = 3 * S;
    let w = a.window(end);
    let rgb = w.input("rgb").unwrap();
    let frames: Vec<(i64, &temu_schemas::ImageFrame)> = messages()
        .iter()
        .filter_map(|m| match m {
            Message::Rgb(f) => Some((f.header.stamp_ns, f)),
            _ => None,
        })
        .collect();
    let plane = 3 * 8 * 6;
    for t in 0..4 {
        let lo = end - spec.span_ns() + t as i64 * spec.timestep_ns;
        for j in 0..2i64 {
            let target = lo + (2 * j + 1) * spec.timestep_ns / 4;
            let (_, f) = frames
                .iter()
                .filter(|(s, _)| (lo..lo + spec.timestep_ns).contains(s))
                .min_by_key(|(s, _)| ((s - target).abs(), *s))
                .unwrap();
            let slot = &rows(rgb)[t][j as usize * plane..(j as usize + 1) * plane];
            // Identity resize: planar pixel/255.
            for c in 0..3 {
                for p in 0..48 {
                    assert_eq!(slot[c * 48 + p], f.data[p * 3 + c] as f32 / 255.0);
                }
            }
        }
    }
}
