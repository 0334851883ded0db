//! Shared fixture: one short simulated episode (generated once per test
//! binary), a test spec that exercises every resize path, and bit-exact
//! window comparison.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::sync::OnceLock;

use temu_schemas::window::{FtInput, ImageInput, ReferenceRule, Sampling, Window, WindowSpec};
use temu_schemas::{Message, Stream};
use temu_sim::config::ImageSize;
use temu_sim::{Episode, SimConfig, Simulator};
use temu_window::Assembler;

pub const MS: i64 = 1_000_000;
pub const S: i64 = 1_000_000_000;

/// A 6 s episode: grasping 2 s, pose 1 s, stability 2 s, retract and release
/// 0.5 s; tactile 16x16, cameras 8x6; default rates.
pub fn episode() -> &'static Episode {
    static EP: OnceLock<Episode> = OnceLock::new();
    EP.get_or_init(|| {
        let mut cfg = SimConfig::default();
        cfg.phases.grasping_s = 2.0;
        cfg.phases.pose_s = 1.0;
        cfg.phases.stability_s = 2.0;
        cfg.phases.retract_s = 0.5;
        cfg.phases.release_s = 0.5;
        cfg.phases.jitter_s = 0.0;
        cfg.oracle_rollouts = 1;
        cfg.resolutions.tactile = ImageSize { width: 16, height: 16 };
        for r in [&mut cfg.resolutions.rgb, &mut cfg.resolutions.side_cam, &mut cfg.resolutions.top_cam] {
            *r = ImageSize { width: 8, height: 6 };
        }
        let sim = Simulator::new(cfg, 7, 0).expect("valid sim config");
        let plan = sim.plans().next().expect("plans are infinite");
        sim.generate(&plan)
    })
}

/// The episode's messages, sorted by stamp (as the simulator emits them).
pub fn messages() -> &'static [Message] {
    &episode().messages
}

/// End of the episode, ns.
pub fn episode_end() -> i64 {
    episode().plan.timing.end_ns()
}

/// 4 timesteps of 500 ms; tactile 16x16 -> 8x8 (area), rgb 8x6 (identity),
/// side_cam 8x6 -> 5x4 (bilinear), top_cam 8x6 -> 12x9 (bilinear upscale).
pub fn test_spec() -> WindowSpec {
    let mut images = BTreeMap::new();
    images.insert("tactile".to_string(), ImageInput { frames: 2, width: 8, height: 8 });
    images.insert("rgb".to_string(), ImageInput { frames: 2, width: 8, height: 6 });
    images.insert("side_cam".to_string(), ImageInput { frames: 3, width: 5, height: 4 });
    images.insert("top_cam".to_string(), ImageInput { frames: 1, width: 12, height: 9 });
    WindowSpec {
        timestep_ns: 500 * MS,
        timesteps: 4,
        hop_ns: 250 * MS,
        lateness_ns: 200 * MS,
        history_ns: 10 * S,
        images,
        ft: Some(FtInput { readings: 5 }),
        proprio: true,
        sampling: Sampling::Nearest,
        reference: ReferenceRule { contact_force_n: 1.0, subtract: true, contact: Default::default() },
        ..WindowSpec::seeds_default()
    }
}

/// Window ends every 250 ms over the episode and a little past it.
pub fn ends() -> Vec<i64> {
    temu_window::hop_ends(0, episode_end() + 2 * S, 250 * MS).collect()
}

/// An assembler that got `msgs` in order.
pub fn assembled(spec: &WindowSpec, msgs: &[Message]) -> Assembler {
    let mut a = Assembler::new(spec.clone()).expect("valid spec");
    for m in msgs {
        a.push(m);
    }
    a
}

pub fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Bit-exact equality of two windows, with a readable failure.
pub fn assert_same(a: &Window, b: &Window, what: &str) {
    assert_eq!(a.end_ns, b.end_ns, "{what}: end");
    assert_eq!(a.spec_id, b.spec_id, "{what}: spec id");
    assert_eq!(a.reference_found, b.reference_found, "{what}: reference_found at {}", a.end_ns);
    assert_eq!(a.dropped_non_finite, b.dropped_non_finite, "{what}: dropped_non_finite at {}", a.end_ns);
    assert_eq!(a.inputs.len(), b.inputs.len(), "{what}: inputs");
    for (x, y) in a.inputs.iter().zip(&b.inputs) {
        assert_eq!(x.name, y.name, "{what}");
        assert_eq!(x.shape, y.shape, "{what}: {} shape", x.name);
        assert_eq!(x.mask, y.mask, "{what}: {} mask at end {}", x.name, a.end_ns);
        assert_eq!(x.data.dtype(), y.data.dtype(), "{what}: {} dtype", x.name);
        assert_eq!(x.reference, y.reference, "{what}: {} reference at end {}", x.name, a.end_ns);
        assert!(bits(&x.values()) == bits(&y.values()), "{what}: {} data differs at end {}", x.name, a.end_ns);
    }
}

/// The rows (timesteps) of an input's model values: split into `shape[0]` equal parts.
pub fn rows(i: &temu_schemas::window::WindowInput) -> Vec<Vec<f32>> {
    let t = i.shape[0] as usize;
    let per = i.data.len() / t.max(1);
    i.values().chunks(per.max(1)).map(<[f32]>::to_vec).collect()
}

/// Which input a stream feeds (gripper also feeds the tactile reference).
pub fn input_of(s: Stream) -> &'static str {
    match s {
        Stream::Joints | Stream::Gripper => "proprio",
        other => other.name(),
    }
}

/// A tiny deterministic generator for test-side shuffles (proptest gives the seed).
pub struct Lcg(pub u64);

impl Lcg {
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let mut z = self.0;
        z = (z ^ (z >> 33)).wrapping_mul(0xff51afd7ed558ccd);
        z ^ (z >> 33)
    }
    pub fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
}

/// Adjusted stamp of a message under a spec.
pub fn adjusted(spec: &WindowSpec, m: &Message) -> i64 {
    m.header().stamp_ns + spec.clock_offset_ns(m.stream())
}

/// `msgs` in an arrival order where each message is delayed by a random
/// amount in `[0, max_delay]` of sensor time: nothing arrives more than
/// `max_delay` behind the newest stamp seen.
pub fn permuted(spec: &WindowSpec, msgs: &[Message], max_delay: i64, seed: u64) -> Vec<Message> {
    let mut rng = Lcg(seed);
    let mut keyed: Vec<(i64, u64, Message)> = msgs
        .iter()
        .map(|m| (adjusted(spec, m) + rng.below(max_delay as u64 + 1) as i64, rng.next(), m.clone()))
        .collect();
    keyed.sort_by_key(|k| (k.0, k.1));
    keyed.into_iter().map(|k| k.2).collect()
}

/// `msgs` in an arrival order that keeps the emission guarantee of the
/// crate docs: each message is delayed by a random amount in
/// `[0, lateness)` of sensor time, and each stream keeps its stamp order
/// give or take `skew` (a message arrives before any message of its stream
/// stamped `skew` or more after it). Streams overtake each other freely.
pub fn permuted_streams(spec: &WindowSpec, msgs: &[Message], lateness: i64, skew: i64, seed: u64) -> Vec<Message> {
    let mut rng = Lcg(seed);
    let mut by_stream: BTreeMap<u8, Vec<(i64, i64, u64, Message)>> = BTreeMap::new();
    for m in msgs {
        let s = adjusted(spec, m);
        let key = s + rng.below(lateness.max(1) as u64) as i64;
        by_stream.entry(m.stream().tag()).or_default().push((key, s, rng.next(), m.clone()));
    }
    let mut all = Vec::new();
    for (_, mut v) in by_stream {
        v.sort_by_key(|k| k.1);
        // key'_i = max(key_i, key'_j for every j stamped <= stamp_i - skew): a running maximum over the
        // samples at least `skew` older.
        let mut fixed: Vec<i64> = Vec::with_capacity(v.len());
        let (mut j, mut best) = (0usize, i64::MIN);
        for i in 0..v.len() {
            while j < i && v[j].1 <= v[i].1 - skew {
                best = best.max(fixed[j]);
                j += 1;
            }
            fixed.push(v[i].0.max(best));
        }
        for (k, (_, s, r, m)) in fixed.into_iter().zip(v) {
            all.push((k, s, r, m));
        }
    }
    all.sort_by_key(|k| (k.0, k.1, k.2));
    all.into_iter().map(|k| k.3).collect()
}
