//! What each simulated sensor observes, and how noisily: the properties the
//! sensor docs in `temu_sim::sensors` promise.

use temu_schemas::{Header, Message, Phase, Stream};
use temu_sim::catalog::{self, Surface, OBJECTS};
use temu_sim::config::{GelTwist, ImageSize};
use temu_sim::physics::{self, Hidden};
use temu_sim::rng::Rng;
use temu_sim::sensors::{self, EpisodeBias, SensorRig};
use temu_sim::{SimConfig, Simulator};

mod common;
use common::episodes as records;

fn object(name: &str) -> catalog::ObjectSpec {
    *OBJECTS.iter().find(|o| o.name == name).unwrap()
}

/// A grasp of `name` at exactly `force` N, mid-pose-phase sample.
fn held(name: &str, force: f64) -> (Hidden, physics::Sample, physics::Timing) {
    let cfg = SimConfig::default();
    let sim = Simulator::new(cfg.clone(), 5, 0).unwrap();
    let plan = sim.plans().next().unwrap();
    let mut h = Hidden::draw(object(name), catalog::pose(0).unwrap(), force, &cfg.physics, &mut Rng::new(9));
    h.actual_force_n = force;
    h.gel_modulus_pa = cfg.physics.gel_modulus_pa;
    let shake = physics::Shake::draw(&cfg.physics, &mut Rng::new(3));
    let traj = physics::simulate(&h, &cfg, &plan.timing, shake);
    let t = plan.timing.phase_start_ns(1) + 2_000_000_000;
    (h, *traj.at(&plan.timing, t), plan.timing)
}

/// Pixels of a tactile frame that differ from the same pad untouched by more
/// than the pixel noise could explain.
fn contact_pixels(name: &str, force: f64) -> usize {
    let size = ImageSize { width: 64, height: 64 };
    let rig = SensorRig::new(&mut Rng::new(1));
    let bias = EpisodeBias::draw(&mut Rng::new(2));
    let (h, s, _) = held(name, force);
    let frame = sensors::tactile(&rig, &bias, &h, &s, size, GelTwist::Fixed, Header::default(), &mut Rng::new(4));
    let mut free = s;
    free.kin.closure = 0.0;
    let bg = sensors::tactile(&rig, &bias, &h, &free, size, GelTwist::Fixed, Header::default(), &mut Rng::new(4));
    frame.data.chunks(3).zip(bg.data.chunks(3)).filter(|(a, b)| a.iter().zip(*b).any(|(x, y)| x.abs_diff(*y) > 12)).count()
}

#[test]
fn tactile_contact_follows_object_geometry_at_a_fixed_force() {
    // The contact patch itself.
    let ball = held("tennisBall", 15.0).0.contact(15.0);
    let block = held("woodenBlock", 15.0).0.contact(15.0);
    let pen = held("markerPen", 15.0).0.contact(15.0);
    assert!(matches!(object("tennisBall").surface, Surface::Sphere(_)));
    assert!(block.half[0] * block.half[1] > 1.5 * ball.half[0] * ball.half[1], "a flat face fills more of the pad: {block:?} vs {ball:?}");
    assert!(pen.half[1] > 2.0 * pen.half[0], "a cylinder makes a strip: {pen:?}");
    // Hertz: a disc grows as N^(1/3) (until it fills the pad), a flat face barely grows.
    let ball40 = held("tennisBall", 40.0).0.contact(40.0);
    let r = ball40.half[0] / ball.half[0];
    assert!((r - (40.0f64 / 15.0).cbrt()).abs() < 0.02, "disc radius ratio {r}");
    let block80 = held("woodenBlock", 80.0).0.contact(80.0);
    assert!(block80.half[0] / block.half[0] < 1.1);
    // And the rendered frame shows it: same force, different patches.
    let (ball_px, block_px) = (contact_pixels("tennisBall", 15.0), contact_pixels("woodenBlock", 15.0));
    assert!(ball_px > 20 && block_px > 20, "{ball_px} {block_px}");
    assert!(ball_px.abs_diff(block_px) as f64 > 0.2 * ball_px.max(block_px) as f64, "ball {ball_px} px vs block {block_px} px");
    assert!(contact_pixels("tennisBall", 40.0) > ball_px, "a harder press on a ball shows a larger patch");
}


#[test]
fn the_same_command_gives_different_actual_forces_lower_on_soft_objects() {
    let cfg = SimConfig::default();
    let sim = Simulator::new(cfg.clone(), 17, 0).unwrap();
    let plans: Vec<_> = sim.plans().take(400).filter(|p| p.force_level_n == 40.0).collect();
    let actual: Vec<(f64, f64)> = plans
        .iter()
        .map(|p| {
            let (h, _) = sim.hidden(p);
            (h.actual_force_n, h.object.softness)
        })
        .collect();
    assert!(actual.len() > 50);
    let mut forces: Vec<f64> = actual.iter().map(|a| a.0).collect();
    forces.sort_by(f64::total_cmp);
    forces.dedup();
    assert_eq!(forces.len(), actual.len(), "every episode its own actual force");
    assert!(actual.iter().all(|a| a.0 != 40.0));
    let mean = |soft: bool| {
        let v: Vec<f64> = actual.iter().filter(|a| (a.1 >= 0.3) == soft).map(|a| a.0).collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    assert!(mean(true) < 0.9 * mean(false), "soft {} vs rigid {}", mean(true), mean(false));
    // The gripper reports the actual force (noisily), not the command.
    let eps = records(6, 17);
    for e in &eps {
        let hidden = e.record.hidden.unwrap();
        let actual = hidden.actual_force_n.unwrap() as f64;
        let pose = e.record.phase_start(Phase::Pose).unwrap();
        let stab = e.record.phase_start(Phase::Stability).unwrap();
        let readings: Vec<f64> = e
            .messages
            .iter()
            .filter_map(|m| match m {
                Message::Gripper(g) if g.header.stamp_ns >= pose && g.header.stamp_ns < stab => Some(g.force_n as f64),
                _ => None,
            })
            .collect();
        let mean = readings.iter().sum::<f64>() / readings.len() as f64;
        // Within the per-episode gain error (log-normal σ 0.25: 3σ ≈ ×2.1) of the actual force.
        assert!(mean > actual / 2.2 - 1.0 && mean < actual * 2.2 + 1.0, "episode {}: gripper {mean} vs actual {actual}", e.record.episode);
    }
}

#[test]
fn gripper_width_has_the_sensor_resolution() {
    let eps = records(2, 23);
    let widths: Vec<f32> = eps
        .iter()
        .flat_map(|e| e.messages.iter())
        .filter_map(|m| match m {
            Message::Gripper(g) => Some(g.width_m),
            _ => None,
        })
        .collect();
    assert!(widths.len() > 100);
    for w in widths {
        let steps = w as f64 / 1e-4;
        assert!((steps - steps.round()).abs() < 1e-3, "width {w} m is not a multiple of 0.1 mm");
    }
}

fn std(v: &[f64]) -> f64 {
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
}

#[test]
fn force_torque_noise_bias_and_drift_as_documented() {
    let rig = SensorRig::new(&mut Rng::new(1));
    let (h, s, _) = held("woodenBlock", 40.0);
    // White noise: one sample repeated at one instant of the episode.
    let bias = EpisodeBias::draw(&mut Rng::new(2));
    let mut rng = Rng::new(3);
    let reads: Vec<_> =
        (0..4000).map(|_| sensors::force_torque(&rig, &h, &s, &bias, 1.0, 1.0, Header::default(), &mut rng)).collect();
    for i in 0..3 {
        let f: Vec<f64> = reads.iter().map(|r| r.force[i] as f64).collect();
        let t: Vec<f64> = reads.iter().map(|r| r.torque[i] as f64).collect();
        assert!((std(&f) - 0.2).abs() < 0.02, "force noise {}", std(&f));
        assert!((std(&t) - 0.01).abs() < 0.001, "torque noise {}", std(&t));
    }
    // Bias: per episode, 1 N standard deviation across episodes.
    let offsets: Vec<f64> = (0..2000)
        .map(|i| {
            let b = EpisodeBias::draw(&mut Rng::new(100 + i));
            let r = sensors::force_torque(&rig, &h, &s, &b, 1.0, 0.0, Header::default(), &mut Rng::new(7));
            r.force[2] as f64
        })
        .collect();
    assert!((std(&offsets) - 1.0).abs() < 0.1, "bias spread {}", std(&offsets));
    // Drift: the same episode 20 s later reads a different offset, linear in time.
    let mean_at = |t: f64| {
        let mut rng = Rng::new(5);
        let v: Vec<f64> = (0..4000)
            .map(|_| sensors::force_torque(&rig, &h, &s, &bias, 1.0, t, Header::default(), &mut rng).force[0] as f64)
            .collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    let (m0, m10, m20) = (mean_at(0.0), mean_at(10.0), mean_at(20.0));
    let expect = bias.ft_force_drift[0] * 10.0;
    assert!((m10 - m0 - expect).abs() < 0.02 && (m20 - m10 - expect).abs() < 0.02, "{m0} {m10} {m20} vs {expect}/10 s");
}

#[test]
fn images_carry_pixel_noise() {
    let eps = records(1, 29);
    for stream in [Stream::Tactile, Stream::Rgb] {
        let frames: Vec<&Vec<u8>> = eps[0]
            .messages
            .iter()
            .filter(|m| m.stream() == stream)
            .filter_map(|m| match m {
                Message::Tactile(f) | Message::Rgb(f) => Some(&f.data),
                _ => None,
            })
            .take(2)
            .collect();
        // The first frames of an episode see the same still scene; noise makes them differ.
        let differ = frames[0].iter().zip(frames[1]).filter(|(a, b)| a != b).count();
        assert!(differ as f64 > 0.3 * frames[0].len() as f64, "{stream}: {differ} of {} bytes differ", frames[0].len());
    }
}

#[test]
fn both_oracles_are_reported_and_the_observable_one_knows_less() {
    let eps = records(80, 31);
    let mut differ = 0;
    let mut labelled = 0;
    for e in &eps {
        let r = &e.record;
        match r.unstable {
            Some(_) => {
                labelled += 1;
                let (full, obs) = (r.oracle_p_unstable.unwrap(), r.observable_oracle_p_unstable.unwrap());
                assert!((0.0..=1.0).contains(&full) && (0.0..=1.0).contains(&obs));
                differ += (full != obs) as usize;
            }
            None => assert_eq!((r.oracle_p_unstable, r.observable_oracle_p_unstable), (None, None)),
        }
    }
    assert!(labelled > 60);
    assert!(differ > labelled / 4, "redrawing friction and force changes the estimate: {differ} of {labelled}");
}

#[test]
fn the_unseen_object_oracle_draws_the_friction_from_the_other_objects_priors() {
    let cfg = SimConfig::default();
    let (h, _, timing) = held("woodenBlock", 80.0);
    // A catalogue of the block itself and one slippery object without spread.
    let mut slick = object("tennisBall");
    slick.friction = 0.02;
    slick.friction_spread = 0.0;
    let catalog = [h.object, slick];
    let mut rng = Rng::new(7);
    for _ in 0..20 {
        let r = h.redraw_unobservable_unseen(&cfg.physics, &catalog, &mut rng);
        assert_eq!(r.friction, cfg.physics.friction_scale * 0.02, "the other object's prior, never the block's own");
        assert_eq!(
            (r.object.name, r.lever, r.force_level_n, r.gel_modulus_pa),
            (h.object.name, h.lever, h.force_level_n, h.gel_modulus_pa),
            "what the sensors show stays the block's"
        );
    }
    let shake = physics::Shake::draw(&cfg.physics, &mut Rng::new(3));
    let at = physics::simulate(&h, &cfg, &timing, shake).at_stability;
    let own = physics::observable_oracle(&h, &cfg, &timing, at, &mut Rng::new(11)).unwrap();
    let unseen = physics::unseen_object_oracle(&h, &cfg, &timing, at, &catalog, &mut Rng::new(11)).unwrap();
    assert!(own < 0.5 && unseen > 0.9, "an 80 N grasp of the block holds with its own friction ({own}), not with the slick one's ({unseen})");
}

#[test]
fn the_lever_blind_oracle_redraws_where_the_grasp_sits_from_its_prior() {
    let cfg = SimConfig::default();
    let p = &cfg.physics;
    let (h, _, timing) = held("markerPen", 15.0);
    let mut rng = Rng::new(5);
    let draws: Vec<Hidden> = (0..4000).map(|_| h.redraw_unobservable_and_placement(p, &mut rng)).collect();
    for r in &draws {
        assert_eq!(
            (r.object.name, r.force_level_n, r.gel_modulus_pa, r.inertia_x),
            (h.object.name, h.force_level_n, h.gel_modulus_pa, h.inertia_x),
            "what the sensors show (and the object's own inertia) stays"
        );
        assert!((0.0..=h.object.length_m * 0.45).contains(&r.lever[2]));
        assert!((r.grasp_height_m - (r.lever[2] + h.object.length_m / 2.0)).abs() < 1e-12);
    }
    // The sideways offset is the prior's: mean 0, sd placement_sigma_m; friction and force redrawn as the
    // observable oracle's.
    let side: Vec<f64> = draws.iter().map(|r| r.lever[1]).collect();
    let mean = side.iter().sum::<f64>() / side.len() as f64;
    let sd = (side.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (side.len() - 1) as f64).sqrt();
    assert!(mean.abs() < 0.1 * p.placement_sigma_m && (sd / p.placement_sigma_m - 1.0).abs() < 0.05, "{mean} {sd}");
    assert!(draws.iter().filter(|r| r.lever != h.lever).count() == draws.len());
    assert!(draws.iter().filter(|r| r.friction != h.friction).count() > 3900);
    // A lever drawn near the centre of mass changes the verdict of a grasp whose lever is long: the oracle
    // without it is a rollout over placements, not the observable oracle's exact one.
    let long = Hidden { lever: [0.0, 0.0, h.object.length_m * 0.45], grasp_height_m: h.object.length_m * 0.95, ..h };
    let shake = physics::Shake::draw(p, &mut Rng::new(3));
    let at = physics::simulate(&long, &cfg, &timing, shake).at_stability;
    let exact = physics::observable_oracle(&long, &cfg, &timing, at, &mut Rng::new(11));
    let blind = physics::lever_blind_oracle(&long, &cfg, &timing, at, &mut Rng::new(11));
    assert!(exact.is_some() && blind.is_some());
    assert_ne!(exact, blind, "the lever arm is part of what the observable oracle knows");
}


/// The side camera's frame of `h` held as in `held`, rendered at
/// `samples` per pixel side, always with the same noise draws.
fn side_view(h: &Hidden, s: &physics::Sample, samples: u32) -> Vec<u8> {
    let bias = EpisodeBias::draw(&mut Rng::new(2));
    let size = ImageSize { width: 32, height: 24 };
    sensors::camera(sensors::View::Side, &bias, h, s, size, samples, Header::default(), &mut Rng::new(4)).data
}

fn moved(a: &[u8], b: &[u8]) -> u64 {
    a.iter().zip(b).map(|(x, y)| x.abs_diff(*y) as u64).sum()
}

#[test]
fn cameras_integrate_over_the_pixel_so_a_sub_pixel_grasp_placement_shows() {
    // The side view's pixel is 1.6 cm at 32 × 24; move where the fingers hold
    // the object by 1, 2, 3 mm along it (a tenth to a fifth of a pixel).
    let (h, s, _) = held("tvRemote", 40.0);
    let shifted = |mm: f64| Hidden { lever: [h.lever[0], h.lever[1], h.lever[2] + mm * 1e-3], ..h };
    let base = side_view(&h, &s, 8);
    let d: Vec<u64> = [1.0, 2.0, 3.0].iter().map(|&mm| moved(&base, &side_view(&shifted(mm), &s, 8))).collect();
    // Integrated pixels: every millimetre shows, and more shift shows more.
    assert!(0 < d[0] && d[0] < d[1] && d[1] < d[2], "area-sampled differences {d:?}");
    // Point-sampled pixels change whole or not at all: a pixel that changes
    // changes by most of the object-to-background contrast, never by a share.
    let point = side_view(&h, &s, 1);
    let one = side_view(&shifted(3.0), &s, 1);
    let small = point.iter().zip(&one).filter(|(a, b)| (1..20).contains(&a.abs_diff(**b))).count();
    assert_eq!(small, 0, "point sampling changed {small} channel values by a share of a pixel");
    // At the pixel centre the two renderings agree wherever no edge crosses a pixel.
    let agree = point.iter().zip(&base).filter(|(a, b)| a == b).count();
    assert!(agree as f64 > 0.8 * point.len() as f64, "{agree} of {} bytes agree", point.len());
}

#[test]
fn camera_samples_are_validated_and_left_out_of_the_default_config() {
    // Archives carry the serialised config: the default's stays as it was.
    let text = serde_json::to_string(&SimConfig::default()).unwrap();
    assert!(!text.contains("camera_samples"), "the default's serialised config changed: {text}");
    let mut cfg: SimConfig = toml::from_str("[resolutions]\ncamera_samples = 4\n").unwrap();
    assert_eq!(cfg.resolutions.camera_samples, 4);
    assert_eq!(cfg.resolutions.rgb, SimConfig::default().resolutions.rgb);
    assert!(serde_json::to_string(&cfg).unwrap().contains("\"camera_samples\":4"));
    cfg.validate().unwrap();
    for bad in [0, 17] {
        cfg.resolutions.camera_samples = bad;
        let e = cfg.validate().unwrap_err();
        assert_eq!(e.field, "resolutions.camera_samples", "{e}");
    }
}

/// A 64 × 64 tactile frame of `name` held at 5 N (as in `held`) with the
/// torque about the pad normal set to `torque` N·m, with noise draws `noise`.
fn twisted(name: &str, gel_twist: GelTwist, torque: f64, noise: u64) -> Vec<u8> {
    let size = ImageSize { width: 64, height: 64 };
    let rig = SensorRig::new(&mut Rng::new(1));
    let bias = EpisodeBias::draw(&mut Rng::new(2));
    let (h, mut s, _) = held(name, 5.0);
    assert!(!s.slip.slipping, "{name} slips in the held sample");
    s.loads.torque_x = torque;
    sensors::tactile(&rig, &bias, &h, &s, size, gel_twist, Header::default(), &mut Rng::new(noise)).data
}

#[test]
fn the_gel_twists_with_the_torque_as_stiffly_as_its_contact_patch_makes_it() {
    // 4 mN·m: a 4 mm sideways grasp placement under a 100 g object's weight.
    let torque = 0.004;
    let shown = |name: &str, mode: GelTwist, t: f64| moved(&twisted(name, mode, 0.0, 4), &twisted(name, mode, t, 4));
    let ball = shown("tennisBall", GelTwist::Contact, torque);
    let block = shown("woodenBlock", GelTwist::Contact, torque);
    let (ball_fixed, block_fixed) = (shown("tennisBall", GelTwist::Fixed, torque), shown("woodenBlock", GelTwist::Fixed, torque));
    // The fixed 0.4 N·m/rad is stiffer than either patch: k_s · J / A is
    // 0.03 N·m/rad on the ball's 4.8 mm disc at 5 N and 0.13 on the block's
    // face (8.8 mm half-sides), so the same torque moves the markers more,
    // and more so on the smaller patch.
    let (ball_k, block_k) = (ball as f64 / ball_fixed as f64, block as f64 / block_fixed as f64);
    assert!(ball_k > 5.0 && block_k > 2.0, "contact / fixed: ball {ball_k:.1}, block {block_k:.1}");
    assert!(ball_k > 2.0 * block_k, "a smaller patch twists more under the same torque: {ball_k:.1} vs {block_k:.1}");
    // And a larger torque twists it further.
    assert!(shown("tennisBall", GelTwist::Contact, 2.0 * torque) > ball);
    let c = held("tennisBall", 5.0).0.contact(5.0);
    assert!(c.hertzian && (c.half[0] - 4.8e-3).abs() < 0.3e-3, "{c:?}");
}

#[test]
fn gel_twist_is_left_out_of_the_default_config() {
    let text = serde_json::to_string(&SimConfig::default()).unwrap();
    assert!(!text.contains("gel_twist"), "the default's serialised config changed: {text}");
    let cfg: SimConfig = toml::from_str("[physics]\ngel_twist = \"contact\"\n").unwrap();
    assert_eq!(cfg.physics.gel_twist, GelTwist::Contact);
    assert!(serde_json::to_string(&cfg).unwrap().contains("\"gel_twist\":\"contact\""));
    let e = toml::from_str::<SimConfig>("[physics]\ngel_twist = \"soft\"\n").unwrap_err();
    assert!(e.to_string().contains("gel_twist") || e.to_string().contains("soft"), "{e}");
}
