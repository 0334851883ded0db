//! The simulator's physics behaves like grasping does: what users of the
//! simulated data (and its labels) rely on.

use temu_schemas::{EventKind, Message, Outcome, Phase, Stream};
use temu_sim::catalog::{self, OBJECTS};
use temu_sim::physics::{self, Hidden, Shake};
use temu_sim::rng::Rng;
use temu_sim::{LabelStats, SimConfig, Simulator};

mod common;
use common::episodes;

/// Physics-only outcomes of many planned episodes: (force, mass, lever, outcome).
fn physics_outcomes(n: usize, seed: u64) -> Vec<(f64, f64, f64, Option<Outcome>)> {
    physics_outcomes_of(SimConfig::default(), n, seed)
}

fn physics_outcomes_of(cfg: SimConfig, n: usize, seed: u64) -> Vec<(f64, f64, f64, Option<Outcome>)> {
    let sim = Simulator::new(cfg.clone(), seed, 0).unwrap();
    sim.plans()
        .take(n)
        .map(|plan| {
            let (h, shake) = sim.hidden(&plan);
            let traj = physics::simulate(&h, &cfg, &plan.timing, shake);
            (plan.force_level_n, h.object.mass_kg, h.lever_arm_m(), traj.tallies[2].outcome(&cfg.physics))
        })
        .collect()
}

fn unstable_rate<'a>(rows: impl Iterator<Item = &'a (f64, f64, f64, Option<Outcome>)>) -> (f64, usize) {
    let labelled: Vec<bool> = rows.filter_map(|r| r.3.map(|o| o.is_unstable())).collect();
    (labelled.iter().filter(|u| **u).count() as f64 / labelled.len() as f64, labelled.len())
}

#[test]
fn label_balance_and_losses_before_the_shake_are_poseits() {
    // PoseIt: 62.4 % of labelled episodes pass the shake; ~9 % of episodes
    // lose the object before it.
    let rows = physics_outcomes(1600, 13);
    let (unstable, labelled) = unstable_rate(rows.iter());
    let lost = (rows.len() - labelled) as f64 / rows.len() as f64;
    assert!((0.56..0.69).contains(&(1.0 - unstable)), "pass share {}", 1.0 - unstable);
    assert!((0.06..0.13).contains(&lost), "lost before the shake {lost}");
}

/// The candidate simulator of issue 17 (`services/sim/configs/by-weight.toml`).
fn by_weight_config() -> SimConfig {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/by-weight.toml");
    let cfg: SimConfig = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    cfg.validate().unwrap();
    cfg
}

/// How much of the label the command alone decides.
fn command_alone_accuracy(rows: &[(f64, f64, f64, Option<Outcome>)]) -> f64 {
    let labelled: Vec<(u64, bool)> = rows.iter().filter_map(|r| r.3.map(|o| (r.0.to_bits(), o.is_unstable()))).collect();
    temu_sim::leave_one_out_majority(&labelled)
}

#[test]
fn by_weight_commands_follow_the_objects_weight_within_the_grippers_range() {
    let gf = by_weight_config().grasp_force;
    let mut by_mass: Vec<_> = OBJECTS.iter().collect();
    by_mass.sort_by(|a, b| a.mass_kg.total_cmp(&b.mass_kg));
    for level in 0..4 {
        let commands: Vec<f64> = by_mass.iter().map(|o| gf.command_n(level, o.mass_kg)).collect();
        assert!(commands.windows(2).all(|w| w[0] <= w[1]), "level {level}: heavier objects get no less force: {commands:?}");
        assert!(commands.iter().all(|c| (5.0..=80.0).contains(c) && c.fract() == 0.0), "level {level}: {commands:?}");
    }
    // The heaviest object's top level is over 10x the lightest's lowest;
    // a 236 g bottle's weakest grasp is not the 23 g cup's.
    assert!(gf.command_n(3, 0.236) >= 10.0 * gf.command_n(0, 0.023));
    assert!(gf.command_n(0, 0.236) > gf.command_n(0, 0.023));
    // The fixed protocol gives every object the same four levels.
    let fixed = temu_sim::GraspForce::default();
    assert_eq!(fixed.protocol, temu_sim::ForceProtocol::Fixed);
    assert_eq!([0, 1, 2, 3].map(|l| fixed.command_n(l, 0.023)), [0, 1, 2, 3].map(|l| fixed.command_n(l, 0.236)));
}

#[test]
fn the_default_config_serialises_as_before_the_grasp_force_section_and_by_weight_round_trips() {
    // Archives record their simulator config, datasets hash it: the default
    // simulator's must not change with the section's arrival.
    let default = serde_json::to_value(SimConfig::default()).unwrap();
    assert!(default.get("grasp_force").is_none(), "{default}");
    assert!(default.get("physics").is_some());
    let weighed = by_weight_config();
    let json = serde_json::to_value(&weighed).unwrap();
    assert_eq!(json["grasp_force"]["protocol"], "by_weight");
    assert_eq!(serde_json::from_value::<SimConfig>(json).unwrap(), weighed);
}

#[test]
fn by_weight_keeps_poseits_label_balance_and_the_command_alone_tells_less() {
    let rows = physics_outcomes_of(by_weight_config(), 1600, 13);
    let (unstable, labelled) = unstable_rate(rows.iter());
    let lost = (rows.len() - labelled) as f64 / rows.len() as f64;
    assert!((0.56..0.69).contains(&(1.0 - unstable)), "pass share {}", 1.0 - unstable);
    assert!((0.05..0.13).contains(&lost), "lost before the shake {lost}");
    // Issue 17: with one set of forces for all objects the command alone
    // predicts most outcomes (≈ 73 % against a 62 % majority); weighed
    // objects' forces leave the outcome to the pose and the grasp.
    let fixed = command_alone_accuracy(&physics_outcomes(1600, 13));
    let weighed = command_alone_accuracy(&rows);
    assert!(weighed < fixed - 0.05, "command-alone accuracy: by weight {weighed:.3}, fixed {fixed:.3}");
}

#[test]
fn unstable_rate_rises_as_grasp_force_falls() {
    let rows = physics_outcomes(1600, 11);
    let rates: Vec<f64> = temu_sim::GraspForce::default()
        .levels_n
        .iter()
        .map(|f| unstable_rate(rows.iter().filter(|r| r.0 == *f)).0)
        .collect();
    for w in rates.windows(2) {
        assert!(w[0] > w[1] + 0.05, "unstable rate by force 5/15/40/80 N should fall: {rates:?}");
    }
}

#[test]
fn unstable_rate_rises_with_mass_and_lever_arm() {
    let rows = physics_outcomes(1600, 12);
    let tercile = |key: fn(&(f64, f64, f64, Option<Outcome>)) -> f64| {
        let mut v: Vec<f64> = rows.iter().map(key).collect();
        v.sort_by(f64::total_cmp);
        (v[v.len() / 3], v[2 * v.len() / 3])
    };
    let (m_lo, m_hi) = tercile(|r| r.1);
    let (light, _) = unstable_rate(rows.iter().filter(|r| r.1 <= m_lo));
    let (heavy, _) = unstable_rate(rows.iter().filter(|r| r.1 >= m_hi));
    assert!(heavy > light + 0.05, "heavy {heavy} vs light {light}");
    let (l_lo, l_hi) = tercile(|r| r.2);
    let (short, _) = unstable_rate(rows.iter().filter(|r| r.2 <= l_lo));
    let (long, _) = unstable_rate(rows.iter().filter(|r| r.2 >= l_hi));
    assert!(long > short + 0.05, "long lever {long} vs short {short}");
}

#[test]
fn controlled_changes_move_the_load_ratio_the_right_way() {
    // Same object, pose and shake: more mass or a longer lever loads the pads
    // more; more grip force loads them less.
    let cfg = SimConfig::default();
    let sim = Simulator::new(cfg.clone(), 3, 0).unwrap();
    let plan = sim.plans().next().unwrap();
    let mut base = Hidden::draw(OBJECTS[7], catalog::pose(3).unwrap(), 40.0, &cfg.physics, &mut Rng::new(5));
    base.actual_force_n = 40.0;
    let shake = Shake::draw(&cfg.physics, &mut Rng::new(6));
    let peak = |h: &Hidden| {
        let t = physics::simulate(h, &cfg, &plan.timing, shake);
        t.tallies[1].max_ratio.max(t.tallies[2].max_ratio)
    };
    let mut heavy = base;
    heavy.object.mass_kg *= 1.5;
    heavy.inertia_x *= 1.5;
    let mut long = base;
    long.lever[2] *= 1.5;
    let mut firm = base;
    firm.actual_force_n = 80.0;
    let b = peak(&base);
    assert!(peak(&heavy) > b, "mass");
    assert!(peak(&long) > b, "lever arm");
    assert!(peak(&firm) < b, "grip force");
}


#[test]
fn slip_onsets_only_in_unstable_episodes_and_within_the_shake() {
    let eps = episodes(60, 21);
    let mut unstable = 0;
    for e in &eps {
        let r = &e.record;
        match r.unstable {
            Some(true) => {
                unstable += 1;
                let onset = r.slip_onset_ns.expect("an unstable episode has an onset");
                let start = r.phase_start(Phase::Stability).unwrap();
                let end = r.phase_start(Phase::Retract).unwrap();
                assert!(onset >= start && onset < end, "onset {onset} outside the stability phase [{start}, {end})");
            }
            _ => assert_eq!(r.slip_onset_ns, None, "episode {} has an onset but is not unstable", r.episode),
        }
        assert_eq!(r.unstable, r.outcome(Phase::Stability).map(|o| o.is_unstable()));
    }
    assert!(unstable > 5, "expected some unstable episodes in 60, got {unstable}");
}

#[test]
fn slip_state_events_give_the_slip_intervals_and_the_onset() {
    let eps = episodes(60, 21);
    let (mut unstable_slipping_ms, mut stable_slipping_ms, mut stable) = (0i64, 0i64, 0);
    for e in &eps {
        let r = &e.record;
        let slips = r.slips.as_ref().expect("the simulator reports the slip state");
        let first = e.messages.iter().find_map(|m| match m {
            temu_schemas::Message::Event(ev) if matches!(ev.kind, EventKind::SlipState { .. }) => Some(ev),
            _ => None,
        });
        let first = first.expect("a slip_state event");
        assert_eq!((first.header.stamp_ns, first.kind), (r.start_ns, EventKind::SlipState { slipping: false }));
        let Some(start) = r.phase_start(Phase::Stability) else { continue };
        let end = r.phase_start(Phase::Retract).unwrap();
        let in_shake: i64 = slips.iter().map(|i| (i.end_ns.min(end) - i.start_ns.max(start)).max(0)).sum::<i64>() / 1_000_000;
        match r.unstable {
            Some(true) => {
                // The onset is the first slip of the shake.
                let onset = r.slip_onset_ns.unwrap();
                // (A slip carried over from the pose phase counts from the shake's start when no new one begins.)
                let first_in_shake = slips.iter().find(|i| i.start_ns >= start).map_or(start, |i| i.start_ns);
                assert_eq!(first_in_shake, onset, "episode {}", r.episode);
                assert_eq!(r.slipping_at(onset), Some(true));
                unstable_slipping_ms += in_shake;
            }
            Some(false) => {
                stable += 1;
                stable_slipping_ms += in_shake;
            }
            None => {}
        }
    }
    // Unstable grasps slip for a good part of the shake (stick–slip), stable ones hardly ever.
    assert!(unstable_slipping_ms > 20 * stable_slipping_ms.max(1), "{unstable_slipping_ms} vs {stable_slipping_ms} ms");
    assert!(stable > 20);
}

#[test]
fn oracle_accuracy_is_informative_but_not_perfect() {
    let eps = episodes(150, 31);
    let stats = LabelStats::of(&eps.iter().map(|e| e.record.clone()).collect::<Vec<_>>());
    assert!(stats.labelled() > 100);
    assert!(stats.oracle_accuracy > 0.5 && stats.oracle_accuracy < 1.0, "oracle accuracy {}", stats.oracle_accuracy);
    // Label balance near PoseIt's (62 % pass of labelled).
    let pass = stats.stability_pass as f64 / stats.labelled() as f64;
    assert!((0.45..0.8).contains(&pass), "pass share {pass}");
}

#[test]
fn same_seed_same_bytes_other_seed_other_data() {
    let a = episodes(3, 7);
    let b = episodes(3, 7);
    let c = episodes(3, 8);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.messages, y.messages);
        assert_eq!(x.record, y.record);
    }
    assert_ne!(a[0].messages, c[0].messages);
}

#[test]
fn episodes_follow_poseit_phases_and_rates() {
    let cfg = SimConfig::default();
    let eps = episodes(2, 41);
    let e = &eps[0];
    let t = &e.plan.timing;
    let secs = t.duration_ns() as f64 * 1e-9;
    let count = |s: Stream| e.messages.iter().filter(|m| m.stream() == s).count() as f64;
    for (s, hz) in [
        (Stream::Tactile, cfg.rates.tactile_hz),
        (Stream::Rgb, cfg.rates.rgb_hz),
        (Stream::ForceTorque, cfg.rates.ft_hz),
        (Stream::Gripper, cfg.rates.gripper_hz),
        (Stream::Joints, cfg.rates.joints_hz),
    ] {
        assert!((count(s) - hz * secs).abs() <= 1.0, "{s}: {} messages in {secs} s at {hz} Hz", count(s));
    }
    let phases: Vec<Phase> = e
        .messages
        .iter()
        .filter_map(|m| match m {
            Message::Event(ev) => match ev.kind {
                EventKind::PhaseStart { phase } => Some(phase),
                _ => None,
            },
            _ => None,
        })
        .collect();
    assert_eq!(phases, vec![Phase::Grasping, Phase::Pose, Phase::Stability, Phase::Retract, Phase::Release, Phase::Done]);
    // Messages are time-ordered, within the episode, with sensor seq = grid index.
    assert!(e.messages.windows(2).all(|w| w[0].header().stamp_ns <= w[1].header().stamp_ns));
    assert!(e.messages.iter().all(|m| m.header().stamp_ns >= t.start_ns && m.header().stamp_ns < t.end_ns()));
    // Episodes are back to back.
    assert_eq!(eps[1].plan.timing.start_ns, t.end_ns());
}

#[test]
fn object_friction_share_blends_each_objects_friction_toward_the_catalogs_mean() {
    let by_name = |n: &str| *OBJECTS.iter().find(|o| o.name == n).unwrap();
    let (sponge, soap) = (by_name("spongeBlock"), by_name("soapBar"));
    let draw = |o: &catalog::ObjectSpec, share: f64| {
        let mut p = SimConfig::default().physics;
        p.object_friction_share = share;
        Hidden::draw_friction(o, &p, &mut Rng::new(9))
    };
    let mean = physics::catalog_friction_mean();
    assert!(mean > soap.friction && mean < sponge.friction, "{mean}");
    let scale = SimConfig::default().physics.friction_scale;
    // 1 (the default): each object's own median, exactly as before the knob.
    let spread = Rng::new(9).lognormal(sponge.friction_spread);
    assert_eq!(draw(&sponge, 1.0), scale * sponge.friction * spread);
    // 0: one surface — the same draw gives the catalog's mean whatever the object (its own spread stays).
    assert!((draw(&sponge, 0.0) - scale * mean * spread).abs() < 1e-12);
    let soap_spread = Rng::new(9).lognormal(soap.friction_spread);
    assert!((draw(&soap, 0.0) - scale * mean * soap_spread).abs() < 1e-12);
    // In between, geometrically between the two.
    let half = draw(&sponge, 0.5) / (scale * spread);
    assert!((half - (sponge.friction * mean).sqrt()).abs() < 1e-12, "{half}");
    let mut cfg = SimConfig::default();
    cfg.physics.object_friction_share = 1.5;
    assert_eq!(cfg.validate().unwrap_err().field, "physics.object_friction_share");
    // Archives record their simulator config and datasets hash it: at 1 the knob is not written (the default
    // dataset keeps its sha256), any other share is, and reads back.
    let default = serde_json::to_value(SimConfig::default()).unwrap();
    assert!(default["physics"].get("object_friction_share").is_none(), "{default}");
    let mut shared = SimConfig::default();
    shared.physics.object_friction_share = 0.25;
    let json = serde_json::to_value(&shared).unwrap();
    assert_eq!(json["physics"]["object_friction_share"], 0.25);
    assert_eq!(serde_json::from_value::<SimConfig>(json).unwrap(), shared);
}

#[test]
fn bad_configs_are_rejected_with_the_field_named() {
    let mut cfg = SimConfig::default();
    cfg.rates.ft_hz = -100.0;
    let err = Simulator::new(cfg, 0, 0).unwrap_err();
    assert_eq!(err.field, "rates.ft_hz");
    let mut cfg = SimConfig::default();
    cfg.resolutions.tactile.width = 0;
    assert_eq!(cfg.validate().unwrap_err().field, "resolutions.tactile");
    let mut cfg = SimConfig::default();
    cfg.phases.stability_s = f64::NAN;
    assert_eq!(cfg.validate().unwrap_err().field, "phases.stability_s");
    let mut cfg = SimConfig::default();
    cfg.physics.drop_threshold_m = cfg.physics.slip_threshold_m / 2.0;
    assert_eq!(cfg.validate().unwrap_err().field, "physics.drop_threshold_m");
    let mut cfg = SimConfig::default();
    cfg.grasp_force.max_n = cfg.grasp_force.min_n;
    assert_eq!(cfg.validate().unwrap_err().field, "grasp_force.min_n");
    let mut cfg = SimConfig::default();
    cfg.grasp_force.weight_factors[2] = -1.0;
    assert_eq!(cfg.validate().unwrap_err().field, "grasp_force.weight_factors");
    let err = toml::from_str::<SimConfig>("[grasp_force]\nprotocol = \"by_guess\"\n").unwrap_err();
    assert!(err.to_string().contains("by_weight"), "{err}");
}
