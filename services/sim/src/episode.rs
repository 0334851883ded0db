//! Episodes: planning (what and when), physics, and the messages every sensor
//! publishes.
//!
//! Determinism: every random draw comes from a stream derived from
//! (seed, robot, episode, purpose), so an episode's messages do not depend on
//! which thread generated it or on which other episodes were generated.
//! Sensor samples lie on a fixed per-stream grid of the robot's clock
//! (`k · period`), and episodes follow each other without gaps, so a sensor
//! message's `seq` is its grid index `k`. Event sequence numbers depend on
//! earlier episodes' outcomes and are assigned in order by [`EventSeq`].

use temu_schemas::episodes::{EpisodeRecord, HiddenPhysics};
use temu_schemas::{EpisodeEvent, EventKind, Header, Message, Phase, Stream};

use crate::catalog::{pose, NUM_POSES, OBJECTS};
use crate::config::{ConfigError, SimConfig};
use crate::physics::{self, Hidden, Shake, Timing, Trajectory};
use crate::rng::Rng;
use crate::sensors::{self, EpisodeBias, SensorRig, View};

const PURPOSE_PLAN: u64 = 1;
const PURPOSE_HIDDEN: u64 = 2;
const PURPOSE_SHAKE: u64 = 3;
const PURPOSE_ORACLE: u64 = 4;
const PURPOSE_BIAS: u64 = 5;
const PURPOSE_RIG: u64 = 6;
const PURPOSE_OBSERVABLE_ORACLE: u64 = 7;
const PURPOSE_UNSEEN_OBJECT_ORACLE: u64 = 8;
const PURPOSE_LEVER_BLIND_ORACLE: u64 = 9;
const PURPOSE_SENSOR: u64 = 100;

/// What an episode is and when it runs, decided before any physics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodePlan {
    pub index: u64,
    pub timing: Timing,
    /// Index into [`OBJECTS`].
    pub object: usize,
    pub force_level_n: f64,
    pub pose: u8,
}

/// A simulated episode: its summary row and every message, sorted by sensor
/// time (ties by stream tag, then production order).
#[derive(Debug, Clone)]
pub struct Episode {
    pub plan: EpisodePlan,
    pub record: EpisodeRecord,
    pub messages: Vec<Message>,
}

/// Assigns event sequence numbers across consecutive episodes of a robot.
#[derive(Debug, Clone, Default)]
pub struct EventSeq {
    next: u64,
}

impl EventSeq {
    /// Numbers the episode's events; episodes must be given in order.
    pub fn assign(&mut self, episode: &mut Episode) {
        for m in &mut episode.messages {
            if let Message::Event(e) = m {
                e.header.seq = self.next;
                self.next += 1;
            }
        }
    }
}

/// Period of a rate on the nanosecond clock.
pub fn period_ns(rate_hz: f64) -> i64 {
    (1e9 / rate_hz).round() as i64
}

/// The simulator of one robot.
#[derive(Debug, Clone)]
pub struct Simulator {
    cfg: SimConfig,
    seed: u64,
    robot: u64,
    rig: SensorRig,
}

impl Simulator {
    /// A robot's simulator. Robots with different `robot` indices under one
    /// seed are independent.
    pub fn new(cfg: SimConfig, seed: u64, robot: u64) -> Result<Simulator, ConfigError> {
        cfg.validate()?;
        let rig = SensorRig::new(&mut Rng::derive(seed, &[robot, PURPOSE_RIG]));
        Ok(Simulator { cfg, seed, robot, rig })
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    fn rng(&self, episode: u64, purpose: u64) -> Rng {
        Rng::derive(self.seed, &[self.robot, episode, purpose])
    }

    /// The plan of episode `index` given when it starts.
    fn plan_at(&self, index: u64, start_ns: i64) -> EpisodePlan {
        let mut rng = self.rng(index, PURPOSE_PLAN);
        let p = &self.cfg.phases;
        let mut durations_ns = [0i64; 5];
        for (d, nominal) in durations_ns.iter_mut().zip([p.grasping_s, p.pose_s, p.stability_s, p.retract_s, p.release_s]) {
            let s = nominal + rng.range(-p.jitter_s, p.jitter_s);
            *d = (s * 1e3).round() as i64 * physics::DT_NS;
        }
        // Draw order (object, level, pose) is part of every archive's bytes.
        let object = rng.below(OBJECTS.len() as u64) as usize;
        let level = rng.below(self.cfg.grasp_force.levels_n.len() as u64) as usize;
        EpisodePlan {
            index,
            timing: Timing { start_ns, durations_ns },
            object,
            force_level_n: self.cfg.grasp_force.command_n(level, OBJECTS[object].mass_kg),
            pose: rng.below(NUM_POSES as u64) as u8,
        }
    }

    /// Plans of episodes 0, 1, 2, …, back to back from time 0. Cheap: no physics.
    pub fn plans(&self) -> impl Iterator<Item = EpisodePlan> + '_ {
        let mut start = 0i64;
        (0u64..).map(move |i| {
            let plan = self.plan_at(i, start);
            start = plan.timing.end_ns();
            plan
        })
    }

    /// The hidden physics and the shake of a planned episode (what
    /// [`Simulator::generate`] simulates; cheap).
    pub fn hidden(&self, plan: &EpisodePlan) -> (Hidden, Shake) {
        let cfg = &self.cfg;
        let object = OBJECTS[plan.object];
        let pose_spec = pose(plan.pose).expect("plans draw poses below NUM_POSES");
        let hidden =
            Hidden::draw(object, pose_spec, plan.force_level_n, &cfg.physics, &mut self.rng(plan.index, PURPOSE_HIDDEN));
        let shake = Shake::draw(&cfg.physics, &mut self.rng(plan.index, PURPOSE_SHAKE));
        (hidden, shake)
    }

    /// Both oracles of an episode: (full-information, observable).
    pub fn oracles(&self, plan: &EpisodePlan, hidden: &Hidden, traj: &Trajectory) -> (Option<f64>, Option<f64>) {
        let (cfg, t) = (&self.cfg, &plan.timing);
        let full = physics::oracle(hidden, cfg, t, traj.at_stability, &mut self.rng(plan.index, PURPOSE_ORACLE));
        let observable = physics::observable_oracle(
            hidden,
            cfg,
            t,
            traj.at_stability,
            &mut self.rng(plan.index, PURPOSE_OBSERVABLE_ORACLE),
        );
        (full, observable)
    }

    /// The episode's observable oracle for a model that never saw its object
    /// ([`physics::unseen_object_oracle`], the others of [`OBJECTS`] as the
    /// friction prior); its own random stream, so the archive is unchanged.
    pub fn unseen_object_oracle(&self, plan: &EpisodePlan, hidden: &Hidden, traj: &Trajectory) -> Option<f64> {
        physics::unseen_object_oracle(
            hidden,
            &self.cfg,
            &plan.timing,
            traj.at_stability,
            &OBJECTS,
            &mut self.rng(plan.index, PURPOSE_UNSEEN_OBJECT_ORACLE),
        )
    }

    /// The episode's observable oracle without the lever arm
    /// ([`physics::lever_blind_oracle`]); its own random stream, so the
    /// archive is unchanged.
    pub fn lever_blind_oracle(&self, plan: &EpisodePlan, hidden: &Hidden, traj: &Trajectory) -> Option<f64> {
        physics::lever_blind_oracle(
            hidden,
            &self.cfg,
            &plan.timing,
            traj.at_stability,
            &mut self.rng(plan.index, PURPOSE_LEVER_BLIND_ORACLE),
        )
    }

    /// Simulates one planned episode. Event `seq`s are left at 0: see [`EventSeq`].
    pub fn generate(&self, plan: &EpisodePlan) -> Episode {
        let cfg = &self.cfg;
        let (hidden, shake) = self.hidden(plan);
        let object = hidden.object;
        let traj = physics::simulate(&hidden, cfg, &plan.timing, shake);
        let oracles = self.oracles(plan, &hidden, &traj);

        let mut messages = self.events(plan, &hidden, &traj, oracles);
        let events: Vec<EpisodeEvent> = messages
            .iter()
            .filter_map(|m| if let Message::Event(e) = m { Some(e.clone()) } else { None })
            .collect();
        let mut record = EpisodeRecord::from_events(&events).expect("an episode always has events");
        record.hidden = Some(HiddenPhysics {
            mass_kg: object.mass_kg as f32,
            friction: hidden.friction as f32,
            lever_arm_m: hidden.lever_arm_m() as f32,
            shake_accel_mps2: shake.accel_mps2 as f32,
            actual_force_n: Some(hidden.actual_force_n as f32),
        });
        self.sensor_messages(plan, &hidden, &traj, &mut messages);
        // Stable sort: events keep their production order at equal stamps.
        messages.sort_by_key(|m| (m.header().stamp_ns, m.stream().tag()));
        Episode { plan: *plan, record, messages }
    }

    fn events(&self, plan: &EpisodePlan, h: &Hidden, traj: &Trajectory, oracles: (Option<f64>, Option<f64>)) -> Vec<Message> {
        let p = &self.cfg.physics;
        let t = &plan.timing;
        let mut out = Vec::with_capacity(12);
        let mut push = |stamp_ns: i64, kind: EventKind| {
            out.push(Message::Event(EpisodeEvent {
                header: Header { stamp_ns, seq: 0 },
                episode: plan.index,
                object: h.object.name.to_string(),
                force_level_n: plan.force_level_n as f32,
                pose: plan.pose,
                kind,
            }))
        };
        for (i, phase) in [Phase::Grasping, Phase::Pose, Phase::Stability, Phase::Retract, Phase::Release]
            .into_iter()
            .enumerate()
        {
            if i > 0 && i <= 4 {
                let prev = [Phase::Grasping, Phase::Pose, Phase::Stability, Phase::Retract][i - 1];
                if let Some(outcome) = traj.tallies[i - 1].outcome(p) {
                    push(t.phase_start_ns(i), EventKind::PhaseOutcome { phase: prev, outcome });
                }
            }
            push(t.phase_start_ns(i), EventKind::PhaseStart { phase });
        }
        // Slip ground truth: the state from the episode's start, then every
        // change, at the physics sample where it happens.
        let mut slipping = false;
        push(t.start_ns, EventKind::SlipState { slipping });
        for (i, s) in traj.samples.iter().enumerate() {
            let now = s.slip.slipping && !s.slip.dropped && !s.kin.released;
            if now != slipping {
                slipping = now;
                push(t.start_ns + i as i64 * physics::DT_NS, EventKind::SlipState { slipping });
            }
        }
        let last = t.end_ns() - physics::DT_NS;
        push(last, EventKind::PhaseStart { phase: Phase::Done });
        let stability = traj.tallies[2].outcome(p);
        let unstable = stability.map(|o| o.is_unstable());
        let slip_onset_ns = match unstable {
            Some(true) => Some(traj.tallies[2].first_slip_ns.unwrap_or(t.phase_start_ns(2))),
            _ => None,
        };
        push(
            last,
            EventKind::GroundTruth {
                unstable,
                slip_onset_ns,
                oracle_p_unstable: oracles.0.map(|p| p as f32),
                observable_oracle_p_unstable: oracles.1.map(|p| p as f32),
            },
        );
        out
    }

    fn sensor_messages(&self, plan: &EpisodePlan, h: &Hidden, traj: &Trajectory, out: &mut Vec<Message>) {
        let cfg = &self.cfg;
        let t = &plan.timing;
        let bias = EpisodeBias::draw(&mut self.rng(plan.index, PURPOSE_BIAS));
        let r = &cfg.rates;
        let res = &cfg.resolutions;
        for (stream, rate) in [
            (Stream::Tactile, r.tactile_hz),
            (Stream::Rgb, r.rgb_hz),
            (Stream::SideCam, r.side_cam_hz),
            (Stream::TopCam, r.top_cam_hz),
            (Stream::ForceTorque, r.ft_hz),
            (Stream::Gripper, r.gripper_hz),
            (Stream::Joints, r.joints_hz),
        ] {
            let mut rng = self.rng(plan.index, PURPOSE_SENSOR + stream.tag() as u64);
            let period = period_ns(rate);
            // Grid samples k with start <= k·period < end.
            let k0 = (t.start_ns + period - 1).div_euclid(period);
            let k1 = (t.end_ns() + period - 1).div_euclid(period);
            for k in k0..k1 {
                let stamp_ns = k * period;
                let header = Header { stamp_ns, seq: k as u64 };
                let s = traj.at(t, stamp_ns);
                let cam = |view, size, rng: &mut Rng| sensors::camera(view, &bias, h, s, size, res.camera_samples, header, rng);
                let msg = match stream {
                    Stream::Tactile => Message::Tactile(sensors::tactile(
                        &self.rig,
                        &bias,
                        h,
                        s,
                        res.tactile,
                        cfg.physics.gel_twist,
                        header,
                        &mut rng,
                    )),
                    Stream::Rgb => Message::Rgb(cam(View::Full, res.rgb, &mut rng)),
                    Stream::SideCam => Message::SideCam(cam(View::Side, res.side_cam, &mut rng)),
                    Stream::TopCam => Message::TopCam(cam(View::Top, res.top_cam, &mut rng)),
                    Stream::ForceTorque => Message::ForceTorque(sensors::force_torque(
                        &self.rig,
                        h,
                        s,
                        &bias,
                        stamp_ns as f64 * 1e-9,
                        (stamp_ns - t.start_ns) as f64 * 1e-9,
                        header,
                        &mut rng,
                    )),
                    Stream::Gripper => Message::Gripper(sensors::gripper(h, s, &bias, header, &mut rng)),
                    Stream::Joints => Message::Joints(sensors::joints(s, header, &mut rng)),
                    Stream::Events => unreachable!("events are not sampled"),
                };
                out.push(msg);
            }
        }
    }
}

/// Label statistics of a set of episodes, as PoseIt reports them.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct LabelStats {
    pub episodes: u64,
    /// Episodes whose object was lost before the stability phase (no label).
    pub failed_before_stability: u64,
    pub stability_pass: u64,
    pub stability_slip: u64,
    pub stability_drop: u64,
    /// Fraction of labelled episodes with an oracle estimate that the oracle
    /// (P ≥ 0.5) classifies right; NaN when no episode has one (not simulated).
    pub oracle_accuracy: f64,
    /// The same for the observable oracle (what the sensors could know).
    pub observable_oracle_accuracy: f64,
}

/// How much of the label a key alone decides: the accuracy of guessing each
/// episode's label (`true` = unstable) as the majority label of the other
/// episodes with the same key (ties and keys seen once: the overall
/// majority). The key of the command alone, or of object + command, shows how
/// far the grasp-force protocol decides the outcome (issue 17).
pub fn leave_one_out_majority<K: std::hash::Hash + Eq>(labels: &[(K, bool)]) -> f64 {
    let mut cells = std::collections::HashMap::<&K, (i64, i64)>::new();
    for (k, u) in labels {
        let c = cells.entry(k).or_default();
        c.0 += *u as i64;
        c.1 += 1;
    }
    let overall = labels.iter().filter(|r| r.1).count() * 2 > labels.len();
    let right = labels
        .iter()
        .filter(|(k, u)| {
            let (s, n) = cells[k];
            let (s, n) = (s - *u as i64, n - 1);
            (if n == 0 || 2 * s == n { overall } else { 2 * s > n }) == *u
        })
        .count();
    right as f64 / labels.len().max(1) as f64
}

impl LabelStats {
    pub fn of(records: &[EpisodeRecord]) -> LabelStats {
        use temu_schemas::Outcome;
        let mut s = LabelStats { episodes: records.len() as u64, ..Default::default() };
        let (mut right, mut judged) = (0u64, 0u64);
        let (mut obs_right, mut obs_judged) = (0u64, 0u64);
        for r in records {
            match r.outcome(Phase::Stability) {
                None => s.failed_before_stability += 1,
                Some(Outcome::Pass) => s.stability_pass += 1,
                Some(Outcome::Slip) => s.stability_slip += 1,
                Some(Outcome::Drop) => s.stability_drop += 1,
            }
            if let (Some(u), Some(p)) = (r.unstable, r.oracle_p_unstable) {
                judged += 1;
                right += ((p >= 0.5) == u) as u64;
            }
            if let (Some(u), Some(p)) = (r.unstable, r.observable_oracle_p_unstable) {
                obs_judged += 1;
                obs_right += ((p >= 0.5) == u) as u64;
            }
        }
        s.oracle_accuracy = if judged == 0 { f64::NAN } else { right as f64 / judged as f64 };
        s.observable_oracle_accuracy = if obs_judged == 0 { f64::NAN } else { obs_right as f64 / obs_judged as f64 };
        s
    }

    pub fn labelled(&self) -> u64 {
        self.stability_pass + self.stability_slip + self.stability_drop
    }

    pub fn unstable_rate(&self) -> f64 {
        (self.stability_slip + self.stability_drop) as f64 / self.labelled().max(1) as f64
    }
}
