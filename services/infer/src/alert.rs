//! The slip-alert policy: threshold, k consecutive windows, hysteresis,
//! cooldown, arming — per robot; and the slip-onset model's
//! ([`SlippingSettings`]): the same machine with one window, no cooldown.
//!
//! A robot's policy sees its predictions in window order and fires when
//!
//! 1. the window is **armed**: with episode events known for the robot, the
//!    phase at the window's end is one of `arm_phases` (default: pose — the
//!    grasp is held and the arm moves it into the pose where it will be
//!    shaken; the predictive model was trained on windows ending where the
//!    shake starts, and its p separates the outcomes in pose and no longer
//!    once the shake is in its window, where the slip-onset model's
//!    `alert/slipping` watches; before the grasp or after retract there is
//!    nothing to re-grip); without events (`arm_without_events`), whenever
//!    the window found the pre-contact reference (a grasp is established) —
//!    robots without events get their own defaults
//!    ([`without_events_default`]: p must clear a higher bar there);
//! 2. `p_slip ≥ threshold` for `consecutive` armed windows in a row;
//! 3. the policy is not latched: after firing it stays latched until
//!    `p_slip < threshold − hysteresis` (one alert per excursion, not one
//!    per window);
//! 4. at least `cooldown_ms` of sensor time passed since the robot's last
//!    alert.
//!
//! A new episode resets the robot's state (streak, latch, cooldown).
//! Windows older than the newest one seen are ignored (counted by the
//! service) — unless they end more than `restart_back_ms` before it: then
//! the robot's stream restarted (its clock started again, as a restarted
//! driver's or simulator's does), and its state resets onto the new clock
//! (counted in [`AlertState::restarts`]) instead of ignoring the robot until
//! its new clock catches up with the old one.

use std::collections::BTreeMap;

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use temu_schemas::messages::Phase;

/// Settings of one robot's policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicySettings {
    pub threshold: f32,
    pub consecutive: u32,
    pub hysteresis: f32,
    pub cooldown_ms: u64,
    pub arm_phases: Vec<Phase>,
    pub arm_without_events: bool,
    /// A window ending this long (sensor ms) before the newest one seen is a
    /// stream restart: the state resets. Closer ones are out of order.
    pub restart_back_ms: u64,
}

impl Default for PolicySettings {
    /// Chosen on validation episodes that no reported figure comes from
    /// (`temu sim --robots 8 --episodes 72 --seed 7 --out VAL`, every sliding window of
    /// the shipped model; `models/tools/alert_policy.py`): the most unstable
    /// episodes alerted with at most 10 % of the stable ones — for the model
    /// shipped on 2026-12-23, armed in pose, threshold 0.25 and 3 windows
    /// alert on 150 of 197 unstable episodes and 29 of 323 stable; armed in
    /// pose and stability the best was 114 of 197 (0.65 × 2, 29 stable): the
    /// model's p separates the outcomes in the last windows before the shake
    /// (AUC 0.92–0.93) and not once the shake is in its window (0.81 at the
    /// first, 0.62–0.69 after). The policy is re-chosen with every shipped
    /// model.
    fn default() -> Self {
        PolicySettings {
            threshold: 0.25,
            consecutive: 3,
            hysteresis: 0.1,
            cooldown_ms: 5_000,
            arm_phases: vec![Phase::Pose],
            arm_without_events: true,
            restart_back_ms: 2_000,
        }
    }
}

impl PolicySettings {
    pub fn validate(&self, what: &str) -> Result<()> {
        if !(self.threshold > 0.0 && self.threshold < 1.0) {
            bail!("{what}: `threshold` must be in (0, 1), got {}", self.threshold);
        }
        if self.consecutive == 0 {
            bail!("{what}: `consecutive` must be at least 1");
        }
        if !(0.0..self.threshold).contains(&self.hysteresis) {
            bail!("{what}: `hysteresis` must be in [0, threshold), got {}", self.hysteresis);
        }
        Ok(())
    }
}

/// The slip-onset model's policy (`[slipping]` in the config): one window
/// over the threshold is enough (no streak), no cooldown, armed whenever the
/// object is held — with episode events, in `arm_phases` (default pose,
/// stability and retract: from the lift to the put-down); without, once
/// the window found the pre-contact reference (a grasp is established).
/// After firing it is latched until `p < threshold − hysteresis`: one alert
/// per slip excursion, and the next excursion alerts at once.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlippingSettings {
    /// `None`: the threshold chosen with the model (its
    /// `temu.alert_threshold`), else 0.5.
    pub threshold: Option<f32>,
    pub hysteresis: f32,
    pub arm_phases: Vec<Phase>,
    pub arm_without_events: bool,
    pub restart_back_ms: u64,
}

impl Default for SlippingSettings {
    fn default() -> Self {
        SlippingSettings {
            threshold: None,
            hysteresis: 0.1,
            arm_phases: vec![Phase::Pose, Phase::Stability, Phase::Retract],
            arm_without_events: true,
            restart_back_ms: 2_000,
        }
    }
}

impl SlippingSettings {
    /// The policy settings for a model whose chosen threshold is `model_threshold`.
    pub fn settings(&self, model_threshold: Option<f32>) -> PolicySettings {
        let threshold = self.threshold.or(model_threshold).unwrap_or(0.5);
        PolicySettings {
            threshold,
            consecutive: 1,
            // Below the threshold, whatever it is, so the latch can open.
            hysteresis: self.hysteresis.min(threshold / 2.0),
            cooldown_ms: 0,
            arm_phases: self.arm_phases.clone(),
            arm_without_events: self.arm_without_events,
            restart_back_ms: self.restart_back_ms,
        }
    }

    pub fn validate(&self) -> Result<()> {
        if let Some(t) = self.threshold {
            if !(t > 0.0 && t < 1.0) {
                bail!("slipping: `threshold` must be in (0, 1), got {t}");
            }
        }
        if !(self.hysteresis >= 0.0 && self.hysteresis < 1.0) {
            bail!("slipping: `hysteresis` must be in [0, 1), got {}", self.hysteresis);
        }
        Ok(())
    }
}

/// The defaults for robots that publish no episode events (`[alert_without_events]`; ROS 2 robots among them):
/// armed wherever the window found its pre-contact reference — from the first grasp on, the shake and release
/// included, where the predictive model's p separates the outcomes much less than in pose — so they need a
/// stricter rule than [`PolicySettings::default`]: chosen by the same tool on the same validation episodes (its
/// "without events" rows, replayed per episode: a lower bound on the false alarms of a stream no episode
/// resets), threshold 0.65 and 2 windows alert on 114 of 197 unstable episodes and 30 of 323 stable; the
/// robots-with-events defaults, applied without events, would alert on 127 of the 323 stable ones.
pub fn without_events_default() -> PolicySettings {
    PolicySettings { threshold: 0.65, consecutive: 2, ..PolicySettings::default() }
}

/// `[alert_without_events]` as the config holds it: the keys a block sets replace
/// [`without_events_default`]'s, the others keep it (a block that sets only
/// `consecutive` keeps the without-events threshold, not `[alert]`'s).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(transparent)]
pub struct WithoutEventsSettings(pub PolicySettings);

impl Default for WithoutEventsSettings {
    fn default() -> Self {
        WithoutEventsSettings(without_events_default())
    }
}

impl<'de> Deserialize<'de> for WithoutEventsSettings {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        use serde::de::Error;
        let given = serde_json::Value::deserialize(d)?;
        let serde_json::Value::Object(given) = given else {
            return Err(D::Error::custom("alert_without_events: expected a table of policy settings"));
        };
        let mut merged = serde_json::to_value(without_events_default()).map_err(D::Error::custom)?;
        let serde_json::Value::Object(m) = &mut merged else { unreachable!("settings serialise to a map") };
        m.extend(given);
        serde_json::from_value(merged).map(WithoutEventsSettings).map_err(D::Error::custom)
    }
}

/// The policy of the fleet: defaults for robots with episode events, defaults for robots without, and per-robot
/// overrides (whole settings blocks: `[alert]`, `[alert_without_events]` and `[alert_robots.r3]` in the TOML
/// config).
#[derive(Debug, Clone, PartialEq)]
pub struct AlertPolicy {
    pub default: PolicySettings,
    pub without_events: PolicySettings,
    pub robots: BTreeMap<String, PolicySettings>,
}

impl Default for AlertPolicy {
    fn default() -> Self {
        AlertPolicy { default: PolicySettings::default(), without_events: without_events_default(), robots: BTreeMap::new() }
    }
}

impl AlertPolicy {
    /// One settings block for every robot, with or without events (the slip-onset model's policy).
    pub fn uniform(settings: PolicySettings) -> Self {
        AlertPolicy { without_events: settings.clone(), default: settings, robots: BTreeMap::new() }
    }

    pub fn validate(&self) -> Result<()> {
        self.default.validate("alert")?;
        self.without_events.validate("alert_without_events")?;
        for (r, s) in &self.robots {
            s.validate(&format!("alert_robots.{r}"))?;
        }
        Ok(())
    }

    /// The robot's own block if it has one, else the defaults for robots with or without episode events.
    pub fn for_robot(&self, robot: &str, events_known: bool) -> &PolicySettings {
        self.robots.get(robot).unwrap_or(if events_known { &self.default } else { &self.without_events })
    }
}

/// What the policy needs of one prediction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub episode: Option<u64>,
    pub phase: Option<Phase>,
    /// Whether the robot publishes episode events at all.
    pub events_known: bool,
    pub reference_found: bool,
    pub window_end_ns: i64,
    pub p_slip: f32,
}

/// What happened to an observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    /// Fire an alert; the streak length.
    Fire { consecutive: u32 },
    /// No alert.
    Quiet,
    /// Older than the newest window seen: ignored.
    OutOfOrder,
}

/// One robot's policy state.
#[derive(Debug, Clone, Default)]
pub struct AlertState {
    episode: Option<u64>,
    streak: u32,
    latched: bool,
    last_alert_ns: Option<i64>,
    newest_ns: Option<i64>,
    restarts: u64,
}

impl AlertState {
    /// How often the robot's stream restarted (windows jumped back by more
    /// than `restart_back_ms`).
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    pub fn update(&mut self, s: &PolicySettings, o: &Observation) -> Decision {
        if let Some(n) = self.newest_ns {
            let back = i128::from(n) - i128::from(o.window_end_ns);
            if back > i128::from(s.restart_back_ms) * 1_000_000 {
                *self = AlertState { restarts: self.restarts + 1, ..AlertState::default() };
            } else if back >= 0 {
                return Decision::OutOfOrder;
            }
        }
        self.newest_ns = Some(o.window_end_ns);
        if o.episode != self.episode {
            *self = AlertState { episode: o.episode, newest_ns: self.newest_ns, restarts: self.restarts, ..AlertState::default() };
        }
        let armed = if o.events_known {
            o.phase.is_some_and(|p| s.arm_phases.contains(&p))
        } else {
            s.arm_without_events && o.reference_found
        };
        if self.latched && o.p_slip < s.threshold - s.hysteresis {
            self.latched = false;
        }
        if !armed {
            self.streak = 0;
            return Decision::Quiet;
        }
        if o.p_slip >= s.threshold {
            self.streak += 1;
        } else {
            self.streak = 0;
        }
        let cooled = self.last_alert_ns.is_none_or(|t| o.window_end_ns - t >= (s.cooldown_ms as i64) * 1_000_000);
        if !self.latched && self.streak >= s.consecutive && cooled {
            self.latched = true;
            self.last_alert_ns = Some(o.window_end_ns);
            return Decision::Fire { consecutive: self.streak };
        }
        Decision::Quiet
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const HOP: i64 = 250_000_000;

    /// The policy these tests were written for (3 windows over 0.7, armed in pose and stability), whatever the
    /// shipped defaults are.
    fn base() -> PolicySettings {
        PolicySettings {
            threshold: 0.7,
            consecutive: 3,
            arm_phases: vec![Phase::Pose, Phase::Stability],
            ..PolicySettings::default()
        }
    }

    fn obs(i: i64, p: f32) -> Observation {
        Observation {
            episode: Some(1),
            phase: Some(Phase::Stability),
            events_known: true,
            reference_found: true,
            window_end_ns: i * HOP,
            p_slip: p,
        }
    }

    fn run(s: &PolicySettings, ps: &[f32]) -> Vec<usize> {
        let mut st = AlertState::default();
        ps.iter()
            .enumerate()
            .filter(|(i, &p)| matches!(st.update(s, &obs(*i as i64 + 1, p)), Decision::Fire { .. }))
            .map(|(i, _)| i)
            .collect()
    }

    #[test]
    fn fires_after_k_consecutive_windows_once_per_excursion() {
        let s = PolicySettings { cooldown_ms: 0, ..base() };
        assert_eq!(run(&s, &[0.8, 0.8, 0.1, 0.8, 0.8, 0.8, 0.9, 0.9]), vec![5], "streak broken at 2, fires at the 3rd of 3");
        // Hysteresis: 0.65 is below the threshold but not below 0.6: still latched.
        assert_eq!(run(&s, &[0.8, 0.8, 0.8, 0.65, 0.8, 0.8, 0.8]), vec![2]);
        // Dropping below threshold − hysteresis re-arms.
        assert_eq!(run(&s, &[0.8, 0.8, 0.8, 0.5, 0.8, 0.8, 0.8]), vec![2, 6]);
    }

    #[test]
    fn cooldown_is_sensor_time_between_alerts() {
        let s = PolicySettings { cooldown_ms: 2_000, consecutive: 1, ..base() };
        // Windows every 250 ms: re-armed at 3, but 2 s have not passed until window 8.
        assert_eq!(run(&s, &[0.9, 0.1, 0.9, 0.1, 0.9, 0.1, 0.9, 0.1, 0.9, 0.9]), vec![0, 8]);
    }

    #[test]
    fn arming_by_phase_or_by_reference() {
        let s = PolicySettings { consecutive: 1, ..base() };
        let mut st = AlertState::default();
        let mut o = obs(1, 0.99);
        o.phase = Some(Phase::Grasping);
        assert_eq!(st.update(&s, &o), Decision::Quiet, "grasping is not armed");
        o.window_end_ns += HOP;
        o.phase = Some(Phase::Pose);
        assert_eq!(st.update(&s, &o), Decision::Fire { consecutive: 1 });
        // A robot without events: armed by the reference.
        let mut st = AlertState::default();
        let mut o = obs(1, 0.99);
        o.events_known = false;
        o.phase = None;
        o.reference_found = false;
        assert_eq!(st.update(&s, &o), Decision::Quiet);
        o.window_end_ns += HOP;
        o.reference_found = true;
        assert_eq!(st.update(&s, &o), Decision::Fire { consecutive: 1 });
        let off = PolicySettings { arm_without_events: false, ..s.clone() };
        let mut st = AlertState::default();
        assert_eq!(st.update(&off, &o), Decision::Quiet);
    }

    #[test]
    fn a_new_episode_resets_and_old_windows_are_ignored() {
        let s = base();
        let mut st = AlertState::default();
        for i in 1..=3 {
            st.update(&s, &obs(i, 0.9));
        }
        let mut o = obs(4, 0.9);
        o.episode = Some(2);
        assert_eq!(st.update(&s, &o), Decision::Quiet, "the streak restarts with the episode");
        assert_eq!(st.update(&s, &obs(2, 0.9)), Decision::OutOfOrder);
    }

    #[test]
    fn a_restarted_stream_resets_instead_of_being_ignored() {
        let s = PolicySettings { cooldown_ms: 60_000, ..base() };
        let mut st = AlertState::default();
        for i in 100..103 {
            st.update(&s, &obs(i, 0.9));
        }
        assert_eq!(st.update(&s, &obs(101, 0.9)), Decision::OutOfOrder, "a window back by 0.5 s is out of order");
        assert_eq!(st.restarts(), 0);
        // The robot's clock starts again at 0: its windows are served, and the cooldown
        // of the old clock does not silence the new one.
        let got: Vec<Decision> = (1..=3).map(|i| st.update(&s, &obs(i, 0.9))).collect();
        assert_eq!(got, vec![Decision::Quiet, Decision::Quiet, Decision::Fire { consecutive: 3 }]);
        assert_eq!(st.restarts(), 1);
    }

    #[test]
    fn the_slipping_policy_fires_on_one_window_without_cooldown() {
        let s = SlippingSettings::default().settings(Some(0.6));
        assert_eq!((s.threshold, s.consecutive, s.cooldown_ms), (0.6, 1, 0));
        // Every excursion over the threshold alerts at its first window, however close together.
        assert_eq!(run(&s, &[0.1, 0.7, 0.8, 0.2, 0.65, 0.1, 0.1, 0.9]), vec![1, 4, 7]);
        // Within the hysteresis it stays latched: one alert per excursion.
        assert_eq!(run(&s, &[0.7, 0.55, 0.7, 0.55]), vec![0]);
        // Armed whenever the object is held: retract too, but not before the grasp or after release.
        let mut st = AlertState::default();
        for (i, (phase, fire)) in
            [(Phase::Grasping, false), (Phase::Retract, true), (Phase::Release, false)].into_iter().enumerate()
        {
            let mut o = obs(2 * i as i64 + 1, 0.9);
            o.phase = Some(phase);
            assert_eq!(matches!(st.update(&s, &o), Decision::Fire { .. }), fire, "{phase:?}");
            st.update(&s, &obs(2 * i as i64 + 2, 0.0));
        }
        // The configured threshold wins over the model's; without either, 0.5.
        let own = SlippingSettings { threshold: Some(0.9), ..Default::default() };
        assert_eq!(own.settings(Some(0.6)).threshold, 0.9);
        assert_eq!(SlippingSettings::default().settings(None).threshold, 0.5);
        assert!(SlippingSettings::default().settings(Some(0.1)).validate("slipping").is_ok(), "hysteresis below a low threshold");
        assert!(SlippingSettings { threshold: Some(1.5), ..Default::default() }.validate().is_err());
    }

    #[test]
    fn the_defaults_arm_in_pose_and_robots_without_events_get_their_own() {
        let p = AlertPolicy::default();
        p.validate().unwrap();
        let s = p.for_robot("r0", true);
        let mut st = AlertState::default();
        let mut fired = Vec::new();
        for (i, phase) in [Phase::Pose, Phase::Pose, Phase::Pose, Phase::Stability, Phase::Stability, Phase::Stability].into_iter().enumerate() {
            let mut o = obs(i as i64 + 1, 0.9);
            o.phase = Some(phase);
            fired.push(matches!(st.update(s, &o), Decision::Fire { .. }));
        }
        assert_eq!(fired, vec![false, false, true, false, false, false], "3 pose windows fire; latched after");
        let mut st = AlertState::default();
        let shake: Vec<bool> = (1..=6)
            .map(|i| matches!(st.update(s, &obs(i, 0.99)), Decision::Fire { .. }))
            .collect();
        assert!(shake.iter().all(|f| !f), "the shake is not armed by default");
        // Without events: the stricter block, armed by the reference.
        let bare = p.for_robot("r0", false);
        assert_eq!(bare, &without_events_default());
        assert!(bare.threshold > s.threshold && bare.arm_without_events);
        let mut st = AlertState::default();
        let got: Vec<bool> = [0.6, 0.6, 0.7, 0.7]
            .iter()
            .enumerate()
            .map(|(i, &p)| {
                let mut o = obs(i as i64 + 1, p);
                o.events_known = false;
                o.phase = None;
                o.episode = None;
                matches!(st.update(bare, &o), Decision::Fire { .. })
            })
            .collect();
        assert_eq!(got, vec![false, false, false, true], "0.6 is under its threshold; two windows of 0.7 fire");
        // A robot's own block wins, with or without events.
        let mut p = p;
        p.robots.insert("r3".into(), base());
        assert_eq!(p.for_robot("r3", false), &base());
        assert_eq!(p.for_robot("r3", true), &base());
    }

    #[test]
    fn a_partial_without_events_block_keeps_the_without_events_defaults() {
        #[derive(Deserialize)]
        struct Cfg {
            alert_without_events: WithoutEventsSettings,
        }
        let c: Cfg = toml::from_str("[alert_without_events]\nconsecutive = 4\n").unwrap();
        assert_eq!(c.alert_without_events.0, PolicySettings { consecutive: 4, ..without_events_default() });
        let e = toml::from_str::<Cfg>("[alert_without_events]\nthreshhold = 0.5\n").err().unwrap().to_string();
        assert!(e.contains("threshhold"), "{e}");
    }

    #[test]
    fn settings_are_validated() {
        assert!(PolicySettings { threshold: 1.0, ..base() }.validate("alert").is_err());
        assert!(PolicySettings { consecutive: 0, ..base() }.validate("alert").is_err());
        assert!(PolicySettings { hysteresis: 0.8, ..base() }.validate("alert").is_err());
        let mut p = AlertPolicy::default();
        p.robots.insert("r1".into(), PolicySettings { threshold: -1.0, ..Default::default() });
        let e = p.validate().unwrap_err().to_string();
        assert!(e.contains("alert_robots.r1"), "{e}");
        let p = AlertPolicy { without_events: PolicySettings { consecutive: 0, ..Default::default() }, ..Default::default() };
        assert!(p.validate().unwrap_err().to_string().contains("alert_without_events"));
    }
}
