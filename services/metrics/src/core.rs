//! Online scoring: predictions and alerts joined with episode ground truth.
//!
//! Pure (no I/O), fed by the service in arrival order.
//!
//! # What is scored
//!
//! An episode is known from its events (`temu/v1/<robot>/episode/events`)
//! and **finalised** once its ground truth (or `done` phase) has arrived and
//! a prediction of the same robot ends at or after the episode's end (or
//! belongs to a later episode), or at shutdown. Then:
//!
//! - **decision point** (the seeds' protocol): the prediction of the last
//!   window ending at or before the stability phase's start, scored at
//!   `decision_threshold` (0.5, as the seeds' accuracy) against the
//!   episode's label (stability outcome slip/drop = unstable);
//! - **sliding windows**: every prediction whose window ends in the pose or
//!   stability phase, each scored against the episode's label;
//! - **alerts**: an episode is alerted when at least one slip alert names
//!   it; alerted vs unstable gives the alert-level confusion;
//! - **lead time**: for unstable episodes with a slip onset, onset − the
//!   first alert's window end (sensor time; positive = the alert came before
//!   the slip);
//! - **slip onset** (the slip-onset model's `slipping` alerts,
//!   [`OnsetScores`]): per unstable episode with a ground-truth onset, the
//!   first slipping alert at a frame stamped in `[onset, end of stability)`
//!   detects it; its latency is onset → alert at this subscriber: the sensor
//!   time from the onset to the sample that completed the alerting window,
//!   plus the wall-clock pipeline part from that sample's arrival at the
//!   windower to the alert's arrival here (with a replay at `--rate r` the
//!   two clocks differ, and the first part is sensor time); alerts at frames
//!   before the onset are early; every slipping alert of a stable episode is
//!   a false alarm;
//! - **ρ per modality** (R3 eq. 1–2) from the probe outputs at the decision
//!   point: s^u = mean probability of the true class, ρ^u = s^u / mean of the
//!   other modalities' s.
//!
//! Episodes without a label (ended before stability) are counted, not
//! scored; predictions without an episode (robot publishes no events) are
//! counted as unscored.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use temu_schemas::episodes::EpisodeRecord;
use temu_schemas::inference::{Prediction, SlipAlert, SlippingAlert};
use temu_runtime::histogram::Histogram;
use temu_schemas::messages::{EpisodeEvent, EventKind, Phase};

/// A confusion matrix and the seeds' scores.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Scores {
    pub n: u64,
    pub tp: u64,
    pub fp: u64,
    pub tn: u64,
    #[serde(rename = "fn")]
    pub fn_: u64,
    pub accuracy: Option<f64>,
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    pub f1: Option<f64>,
}

impl Scores {
    pub fn add(&mut self, predicted: bool, actual: bool) {
        match (predicted, actual) {
            (true, true) => self.tp += 1,
            (true, false) => self.fp += 1,
            (false, false) => self.tn += 1,
            (false, true) => self.fn_ += 1,
        }
        self.n += 1;
        self.refresh();
    }

    fn refresh(&mut self) {
        let r = |a: u64, b: u64| if b == 0 { None } else { Some(a as f64 / b as f64) };
        self.accuracy = r(self.tp + self.tn, self.n);
        self.precision = r(self.tp, self.tp + self.fp);
        self.recall = r(self.tp, self.tp + self.fn_);
        self.f1 = match (self.precision, self.recall) {
            (Some(p), Some(r)) if p + r > 0.0 => Some(2.0 * p * r / (p + r)),
            (Some(_), Some(_)) => Some(0.0),
            _ => None,
        };
    }
}

/// Summary statistics of a sample: the shared histogram's summary type
/// (latencies come from HDR histograms; lead times, which can be negative
/// and are few, from [`Stats::exact`]).
pub use temu_runtime::histogram::Summary as Stats;

/// Latency stages, ms, computed from a prediction's timing.
/// `sensor_wait` is in sensor time: the completing sample's stamp − the
/// window's end (until the window's last stream passes its final point, at
/// most the lateness bound); the others are wall clock.
pub const STAGES: [&str; 9] =
    ["sensor_wait", "window", "transport", "queue", "inference", "publish", "prediction_e2e", "alert_e2e", "slipping_e2e"];

/// How the slip-onset model's `slipping` alerts did (see the module docs).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct OnsetScores {
    /// Labelled unstable episodes with a ground-truth slip onset.
    pub unstable_episodes: u64,
    /// … of them with a slipping alert during the slip (onset to the end of
    /// the stability phase).
    pub detected: u64,
    pub detection_rate: Option<f64>,
    /// Slipping alerts at frames before the onset of an unstable episode.
    pub before_onset: u64,
    pub stable_episodes: u64,
    /// Slipping alerts in stable episodes …
    pub false_alarms: u64,
    /// … per stable episode …
    pub false_alarms_per_stable_episode: Option<f64>,
    /// Stable episodes with at least one …
    pub stable_episodes_with_alarm: u64,
    /// … and their share.
    pub stable_episodes_alerted: Option<f64>,
    /// Onset → first slipping alert at this subscriber, ms (sensor time to
    /// the completing sample, then wall clock; detected episodes).
    pub onset_to_alert_ms: Stats,
    /// Of that, the sensor-time part (onset → the completing sample), ms.
    pub onset_to_sample_ms: Stats,
}

/// What the metrics service reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Summary {
    /// Robots being scored.
    pub robots: u64,
    /// Distinct (robot, episode) pairs seen in events.
    pub episodes_seen: u64,
    /// Episodes finalised (ended, timed out, restarted or evicted).
    pub episodes_finalised: u64,
    /// Finalised episodes with a label.
    pub episodes_labelled: u64,
    /// … of them unstable.
    pub episodes_unstable: u64,
    /// Labelled episodes without a decision-point prediction.
    pub episodes_without_decision: u64,
    /// Predictions received.
    pub predictions: u64,
    /// Predictions of episodes never labelled.
    pub predictions_unscored: u64,
    /// Predictions with an imputed modality.
    pub degraded_predictions: u64,
    /// Slip alerts received.
    pub alerts: u64,
    /// Threshold on p_slip of the decision-point and sliding scores.
    pub decision_threshold: f32,
    /// At the seeds' decision point (the last window ending at or before the stability phase).
    pub decision: Scores,
    /// Over sliding windows (pose and stability phases).
    pub sliding: Scores,
    /// Episodes by whether an alert was raised.
    pub alert_episodes: Scores,
    /// Oracle accuracy (P(unstable | hidden physics) ≥ 0.5 vs label) of the
    /// scored episodes, when the source reports it.
    pub oracle_accuracy: Option<f64>,
    /// The same for the observable oracle (friction and actual grip force
    /// redrawn from their priors: what the sensors could know).
    pub observable_oracle_accuracy: Option<f64>,
    /// Slip onset − first alert, sensor seconds.
    pub lead_time_s: Stats,
    /// Slipping alerts received (the slip-onset model).
    pub slipping_alerts: u64,
    /// The slip-onset scores; present once a slipping alert has arrived (a
    /// fleet without the onset model has nothing to score).
    pub onset: Option<OnsetScores>,
    /// Mean probe confidence per modality at the decision point.
    pub confidence: BTreeMap<String, f64>,
    /// Discrepancy ratio per modality (R3 eq. 2) at the decision point.
    pub rho: BTreeMap<String, f64>,
    /// Latency per pipeline stage, ms (`sensor_wait` in sensor time, the others wall clock).
    pub latency_ms: BTreeMap<String, Stats>,
    /// Messages that could not be read (counted and logged by the service).
    pub malformed: u64,
    /// Episodes finalised after `episode_timeout_s` without ground truth or
    /// their end (a real robot sends no ground truth): counted as seen, not scored.
    pub episodes_timed_out: u64,
    /// Robots whose episode events jumped back in time (a restarted stream):
    /// their pending episodes were finalised and their episode ids may repeat.
    pub stream_restarts: u64,
    /// Robots forgotten after `idle_evict_s` without a message.
    pub robots_evicted: u64,
}

#[derive(Debug, Default)]
struct EpisodeState {
    /// Receive clock of the episode's latest message.
    last_rx_ns: i64,
    events: Vec<EpisodeEvent>,
    ended: bool,
    /// (window_end_ns, p_slip, probes, phase)
    preds: Vec<(i64, f32, BTreeMap<String, f32>, Option<Phase>)>,
    alerts: Vec<i64>,
    /// Slipping alerts: (frame stamp, completing sample's stamp, ms from that sample at the windower to here).
    slipping: Vec<(i64, Option<i64>, Option<f64>)>,
}

/// Finalised episodes remembered (to ignore their late messages) per scorer;
/// older ones are forgotten, so memory stays bounded on long runs.
const FINALISED_MEMORY: usize = 16_384;

/// How many of the most recent lead times are kept for their statistics.
const MAX_LEAD_TIMES: usize = 10_000;

/// An episode's first phase starting this long (sensor time) before the
/// robot's newest event is a restarted stream (its clock started again).
const RESTART_BACK_NS: i64 = 2_000_000_000;

#[derive(Debug, Default)]
pub struct Scorer {
    pub decision_threshold: f32,
    episodes: BTreeMap<(String, u64), EpisodeState>,
    newest_pred: BTreeMap<String, (u64, i64)>,
    summary: Summary,
    oracle: Scores,
    observable_oracle: Scores,
    lead: std::collections::VecDeque<f64>,
    onset: OnsetScores,
    onset_latency: std::collections::VecDeque<(f64, f64)>,
    conf_sum: BTreeMap<String, f64>,
    conf_n: u64,
    /// Per stage, fixed memory (HDR histograms), so nothing grows or sorts on long runs.
    latency: BTreeMap<&'static str, Histogram>,
    /// Robots active now: when each was last heard (receive clock) and its newest event stamp.
    active: BTreeMap<String, (i64, Option<i64>)>,
    /// The receive clock of the latest message.
    now_ns: i64,
    /// Recently finalised (robot, episode), oldest first, and as a set.
    finalised_order: std::collections::VecDeque<(String, u64)>,
    finalised: std::collections::HashSet<(String, u64)>,
}

fn ms(a: Option<i64>, b: Option<i64>) -> Option<f64> {
    Some((b? - a?) as f64 / 1e6)
}

impl Scorer {
    pub fn new(decision_threshold: f32) -> Scorer {
        Scorer { decision_threshold, ..Default::default() }
    }

    fn latency(&mut self, stage: &'static str, v: Option<f64>) {
        let Some(v) = v else { return };
        self.latency.entry(stage).or_insert_with(Histogram::millis).record(v);
    }

    /// The receive clock of the message about to be given (the service
    /// calls it before each one): idle robots and stale episodes are judged on it.
    pub fn tick(&mut self, rx_unix_ns: i64) {
        self.now_ns = self.now_ns.max(rx_unix_ns);
    }

    fn heard(&mut self, robot: &str) {
        let now = self.now_ns;
        match self.active.get_mut(robot) {
            Some(a) => a.0 = now,
            None => {
                self.active.insert(robot.to_owned(), (now, None));
                self.summary.robots += 1;
            }
        }
    }

    /// Finalises episodes with no message for `episode_timeout_ns` (they
    /// never got ground truth, or their end) and forgets robots with none for
    /// `idle_ns` (receive clock). Returns the episodes finalised.
    pub fn expire(&mut self, episode_timeout_ns: i64, idle_ns: i64) -> Vec<FinalisedEpisode> {
        let now = i128::from(self.now_ns);
        let stale: Vec<(String, u64)> = self
            .episodes
            .iter()
            .filter(|(_, st)| now - i128::from(st.last_rx_ns) >= i128::from(episode_timeout_ns))
            .map(|(k, _)| k.clone())
            .collect();
        let mut out = Vec::new();
        for k in stale {
            let ended = self.episodes.get(&k).is_some_and(|st| st.ended);
            if let Some(f) = self.finalise(&k) {
                if !ended {
                    self.summary.episodes_timed_out += 1;
                }
                out.push(f);
            }
        }
        let idle: Vec<String> =
            self.active.iter().filter(|(_, a)| now - i128::from(a.0) >= i128::from(idle_ns)).map(|(r, _)| r.clone()).collect();
        for r in idle {
            if self.episodes.keys().any(|(er, _)| *er == r) {
                continue; // pending episodes first (they expire above)
            }
            self.active.remove(&r);
            self.newest_pred.remove(&r);
            self.summary.robots_evicted += 1;
        }
        out
    }

    /// A robot's events jumped back: finalise what it has pending and forget
    /// which of its episode ids were finalised (the new clock reuses them).
    fn restarted(&mut self, robot: &str) -> Vec<FinalisedEpisode> {
        self.summary.stream_restarts += 1;
        let pending: Vec<(String, u64)> = self.episodes.keys().filter(|(r, _)| r == robot).cloned().collect();
        let out = pending.iter().filter_map(|k| self.finalise(k)).collect();
        self.finalised.retain(|(r, _)| r != robot);
        self.finalised_order.retain(|(r, _)| r != robot);
        self.newest_pred.remove(robot);
        out
    }

    pub fn malformed(&mut self) {
        self.summary.malformed += 1;
    }

    /// An episode event. Events never finalise an episode alone: that waits
    /// for a prediction past the episode's end ([`Scorer::prediction`]).
    pub fn event(&mut self, robot: &str, ev: &EpisodeEvent) -> Vec<FinalisedEpisode> {
        self.heard(robot);
        let t = ev.header.stamp_ns;
        let newest = self.active.get(robot).and_then(|a| a.1);
        let mut out = Vec::new();
        let starts_episode = matches!(ev.kind, EventKind::PhaseStart { phase: Phase::Grasping });
        if starts_episode && newest.is_some_and(|n| i128::from(n) - i128::from(t) > i128::from(RESTART_BACK_NS)) {
            out = self.restarted(robot);
            self.active.get_mut(robot).expect("heard").1 = Some(t);
        } else if newest.is_none_or(|n| t > n) {
            self.active.get_mut(robot).expect("heard").1 = Some(t);
        }
        let key = (robot.to_owned(), ev.episode);
        if self.finalised.contains(&key) {
            return out;
        }
        let now = self.now_ns;
        let st = self.episodes.entry(key).or_default();
        st.last_rx_ns = now;
        if matches!(ev.kind, EventKind::GroundTruth { .. } | EventKind::PhaseStart { phase: Phase::Done }) {
            st.ended = true;
        }
        st.events.push(ev.clone());
        out
    }

    /// A prediction; `rx_unix_ns` is when it arrived here. Returns the
    /// episodes it finalised.
    pub fn prediction(&mut self, p: &Prediction, rx_unix_ns: i64) -> Vec<FinalisedEpisode> {
        self.tick(rx_unix_ns);
        self.heard(&p.robot);
        self.summary.predictions += 1;
        if !p.degraded.is_empty() {
            self.summary.degraded_predictions += 1;
        }
        let t = &p.timing;
        self.latency("sensor_wait", t.sample_stamp_ns.map(|s| (s - p.window_end_ns) as f64 / 1e6));
        self.latency("window", ms(t.sample_rx_unix_ns, t.window_tx_unix_ns));
        self.latency("transport", ms(t.window_tx_unix_ns, Some(t.window_rx_unix_ns)));
        self.latency("queue", ms(Some(t.window_rx_unix_ns), Some(t.infer_start_unix_ns)));
        self.latency("inference", ms(Some(t.infer_start_unix_ns), Some(t.infer_end_unix_ns)));
        self.latency("publish", ms(Some(t.infer_end_unix_ns), Some(p.published_unix_ns)));
        self.latency("prediction_e2e", ms(t.sample_rx_unix_ns, Some(rx_unix_ns)));
        match p.episode {
            Some(ep) => {
                let key = (p.robot.clone(), ep);
                if !self.finalised.contains(&key) {
                    let now = self.now_ns;
                    let st = self.episodes.entry(key).or_default();
                    st.last_rx_ns = now;
                    st.preds.push((p.window_end_ns, p.p_slip, p.probes.clone(), p.phase));
                }
                let newest = self.newest_pred.entry(p.robot.clone()).or_insert((ep, p.window_end_ns));
                if (ep, p.window_end_ns) > *newest {
                    *newest = (ep, p.window_end_ns);
                }
            }
            None => self.summary.predictions_unscored += 1,
        }
        self.finalise_ready(&p.robot)
    }

    pub fn alert(&mut self, a: &SlipAlert, rx_unix_ns: i64) {
        self.tick(rx_unix_ns);
        self.heard(&a.robot);
        self.summary.alerts += 1;
        self.latency("alert_e2e", ms(a.timing.sample_rx_unix_ns, Some(rx_unix_ns)));
        if let Some(ep) = a.episode {
            let key = (a.robot.clone(), ep);
            if !self.finalised.contains(&key) {
                let now = self.now_ns;
                let st = self.episodes.entry(key).or_default();
                st.last_rx_ns = now;
                st.alerts.push(a.window_end_ns);
            }
        }
    }

    /// A slipping alert of the slip-onset model; `rx_unix_ns` is when it arrived here.
    pub fn slipping(&mut self, a: &SlippingAlert, rx_unix_ns: i64) {
        self.tick(rx_unix_ns);
        self.heard(&a.robot);
        self.summary.slipping_alerts += 1;
        let pipeline = ms(a.timing.sample_rx_unix_ns, Some(rx_unix_ns));
        self.latency("slipping_e2e", pipeline);
        if let Some(ep) = a.episode {
            let key = (a.robot.clone(), ep);
            if !self.finalised.contains(&key) {
                let now = self.now_ns;
                let st = self.episodes.entry(key).or_default();
                st.last_rx_ns = now;
                st.slipping.push((a.frame_stamp_ns, a.timing.sample_stamp_ns, pipeline));
            }
        }
    }

    fn finalise_ready(&mut self, robot: &str) -> Vec<FinalisedEpisode> {
        let Some(&(newest_ep, newest_end)) = self.newest_pred.get(robot) else { return Vec::new() };
        let ready: Vec<(String, u64)> = self
            .episodes
            .iter()
            .filter(|((r, ep), st)| {
                r == robot && st.ended && {
                    let end = st.events.iter().map(|e| e.header.stamp_ns).max().unwrap_or(i64::MIN);
                    *ep < newest_ep || newest_end >= end
                }
            })
            .map(|(k, _)| k.clone())
            .collect();
        ready.into_iter().filter_map(|k| self.finalise(&k)).collect()
    }

    /// Finalises every pending episode (shutdown).
    pub fn finish(&mut self) -> Vec<FinalisedEpisode> {
        let keys: Vec<(String, u64)> = self.episodes.iter().filter(|(_, s)| !s.events.is_empty()).map(|(k, _)| k.clone()).collect();
        keys.into_iter().filter_map(|k| self.finalise(&k)).collect()
    }

    fn finalise(&mut self, key: &(String, u64)) -> Option<FinalisedEpisode> {
        let st = self.episodes.remove(key)?;
        self.finalised.insert(key.clone());
        self.finalised_order.push_back(key.clone());
        if self.finalised_order.len() > FINALISED_MEMORY {
            if let Some(old) = self.finalised_order.pop_front() {
                self.finalised.remove(&old);
            }
        }
        self.summary.episodes_finalised += 1;
        let rec = EpisodeRecord::from_events(&st.events).ok()?;
        let (preds, alerts, slipping) = (st.preds, st.alerts, st.slipping);
        let mut out = FinalisedEpisode {
            robot: key.0.clone(),
            episode: key.1,
            object: rec.object.clone(),
            unstable: rec.unstable,
            decision_p: None,
            decision_end_ns: None,
            stability_start_ns: rec.phase_start(Phase::Stability),
            alerted: !alerts.is_empty(),
            lead_time_s: None,
            onset_to_alert_ms: None,
        };
        let Some(unstable) = rec.unstable else { return Some(out) };
        self.summary.episodes_labelled += 1;
        if unstable {
            self.summary.episodes_unstable += 1;
        }
        let stab = rec.phase_start(Phase::Stability);
        let decision = stab.and_then(|s| preds.iter().filter(|p| p.0 <= s).max_by_key(|p| p.0));
        match decision {
            Some((end, p, probes, _)) => {
                out.decision_p = Some(*p);
                out.decision_end_ns = Some(*end);
                self.summary.decision.add(*p >= self.decision_threshold, unstable);
                if let Some(o) = rec.oracle_p_unstable {
                    self.oracle.add(o >= 0.5, unstable);
                }
                if let Some(o) = rec.observable_oracle_p_unstable {
                    self.observable_oracle.add(o >= 0.5, unstable);
                }
                for (m, q) in probes {
                    let s = if unstable { f64::from(*q) } else { 1.0 - f64::from(*q) };
                    *self.conf_sum.entry(m.clone()).or_default() += s;
                }
                self.conf_n += 1;
            }
            None => self.summary.episodes_without_decision += 1,
        }
        for (_, p, _, phase) in &preds {
            if matches!(phase, Some(Phase::Pose | Phase::Stability)) {
                self.summary.sliding.add(*p >= self.decision_threshold, unstable);
            }
        }
        self.summary.alert_episodes.add(!alerts.is_empty(), unstable);
        if let (true, Some(onset), Some(first)) = (unstable, rec.slip_onset_ns, alerts.iter().min()) {
            let lead = (onset - first) as f64 / 1e9;
            self.lead.push_back(lead);
            if self.lead.len() > MAX_LEAD_TIMES {
                self.lead.pop_front();
            }
            out.lead_time_s = Some(lead);
        }
        self.score_onset(&rec, unstable, &slipping, &mut out);
        Some(out)
    }

    fn score_onset(&mut self, rec: &EpisodeRecord, unstable: bool, slipping: &[(i64, Option<i64>, Option<f64>)], out: &mut FinalisedEpisode) {
        let o = &mut self.onset;
        if !unstable {
            o.stable_episodes += 1;
            o.false_alarms += slipping.len() as u64;
            o.stable_episodes_with_alarm += u64::from(!slipping.is_empty());
            return;
        }
        let Some(onset) = rec.slip_onset_ns else { return };
        o.unstable_episodes += 1;
        let until = rec.phase_start(Phase::Retract).unwrap_or(rec.end_ns);
        o.before_onset += slipping.iter().filter(|a| a.0 < onset).count() as u64;
        let first = slipping.iter().filter(|a| a.0 >= onset && a.0 < until).min_by_key(|a| a.0);
        if let Some((frame, sample, pipeline)) = first {
            o.detected += 1;
            // The sensor part ends at the sample that completed the window (at least the frame itself).
            let sensor = (sample.unwrap_or(*frame).max(*frame) - onset) as f64 / 1e6;
            if let Some(p) = pipeline {
                self.onset_latency.push_back((sensor + p, sensor));
                if self.onset_latency.len() > MAX_LEAD_TIMES {
                    self.onset_latency.pop_front();
                }
                out.onset_to_alert_ms = Some(sensor + p);
            }
        }
    }

    pub fn summary(&self) -> Summary {
        let mut s = self.summary.clone();
        s.episodes_seen = self.summary.episodes_finalised + self.episodes.values().filter(|e| !e.events.is_empty()).count() as u64;
        s.decision_threshold = self.decision_threshold;
        s.oracle_accuracy = self.oracle.accuracy;
        s.observable_oracle_accuracy = self.observable_oracle.accuracy;
        s.lead_time_s = Stats::exact(&self.lead.iter().copied().collect::<Vec<f64>>());
        if s.slipping_alerts > 0 {
            let mut o = self.onset.clone();
            let r = |a: u64, b: u64| (b > 0).then(|| a as f64 / b as f64);
            o.detection_rate = r(o.detected, o.unstable_episodes);
            o.false_alarms_per_stable_episode = r(o.false_alarms, o.stable_episodes);
            o.stable_episodes_alerted = r(o.stable_episodes_with_alarm, o.stable_episodes);
            o.onset_to_alert_ms = Stats::exact(&self.onset_latency.iter().map(|l| l.0).collect::<Vec<f64>>());
            o.onset_to_sample_ms = Stats::exact(&self.onset_latency.iter().map(|l| l.1).collect::<Vec<f64>>());
            s.onset = Some(o);
        }
        if self.conf_n > 0 {
            s.confidence = self.conf_sum.iter().map(|(m, v)| (m.clone(), v / self.conf_n as f64)).collect();
            if s.confidence.len() > 1 {
                for (m, v) in &s.confidence {
                    let others: Vec<f64> = s.confidence.iter().filter(|(k, _)| *k != m).map(|(_, v)| *v).collect();
                    let mean = others.iter().sum::<f64>() / others.len() as f64;
                    if mean > 0.0 {
                        s.rho.insert(m.clone(), v / mean);
                    }
                }
            }
        }
        for stage in STAGES {
            if let Some(h) = self.latency.get(stage) {
                s.latency_ms.insert(stage.to_string(), h.summary());
            }
        }
        s
    }
}

impl Scorer {
    /// Per latency stage, cumulative counts at `le_s` (seconds), for Prometheus.
    pub fn latency_buckets(&self, le_s: &[f64]) -> BTreeMap<String, temu_runtime::report::Buckets> {
        let le_ms: Vec<f64> = le_s.iter().map(|s| s * 1e3).collect();
        self.latency.iter().map(|(stage, h)| (stage.to_string(), h.buckets(&le_ms, 1e-3))).collect()
    }
}

/// One finalised episode (for the log, Rerun and the episodes file).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FinalisedEpisode {
    pub robot: String,
    pub episode: u64,
    pub object: String,
    pub unstable: Option<bool>,
    pub decision_p: Option<f32>,
    /// End of the window that gave `decision_p` (the last at or before the
    /// stability phase's start), and that start, sensor ns.
    pub decision_end_ns: Option<i64>,
    pub stability_start_ns: Option<i64>,
    pub alerted: bool,
    pub lead_time_s: Option<f64>,
    /// Onset → first slipping alert during the slip, ms (unstable episodes the onset model detected).
    pub onset_to_alert_ms: Option<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use temu_schemas::inference::{Timing, PREDICTION_FORMAT, SLIP_ALERT_FORMAT};
    use temu_schemas::messages::{Header, Outcome};

    const S: i64 = 1_000_000_000;

    fn ev(t: i64, episode: u64, kind: EventKind) -> EpisodeEvent {
        EpisodeEvent { header: Header { stamp_ns: t, seq: 0 }, episode, object: "mug".into(), force_level_n: 5.0, pose: 1, kind }
    }

    /// Events of one episode: phases at start + 0, 5, 10, 19, 21 s, done at 22 s.
    fn episode(sc: &mut Scorer, robot: &str, ep: u64, start: i64, unstable: Option<bool>, onset: Option<i64>) {
        for (i, ph) in [Phase::Grasping, Phase::Pose, Phase::Stability, Phase::Retract, Phase::Release].into_iter().enumerate() {
            sc.event(robot, &ev(start + [0, 5, 10, 19, 21][i] * S, ep, EventKind::PhaseStart { phase: ph }));
        }
        if let Some(u) = unstable {
            let outcome = if u { Outcome::Slip } else { Outcome::Pass };
            sc.event(robot, &ev(start + 19 * S, ep, EventKind::PhaseOutcome { phase: Phase::Stability, outcome }));
        }
        sc.event(robot, &ev(start + 22 * S, ep, EventKind::GroundTruth { unstable, slip_onset_ns: onset, oracle_p_unstable: Some(0.9), observable_oracle_p_unstable: Some(0.2) }));
    }

    fn pred(robot: &str, ep: u64, end: i64, p: f32, phase: Phase) -> Prediction {
        Prediction {
            format: PREDICTION_FORMAT.into(),
            version: 1,
            robot: robot.into(),
            episode: Some(ep),
            phase: Some(phase),
            window_end_ns: end,
            spec_id: "x".into(),
            model: "m".into(),
            p_slip: p,
            probes: BTreeMap::from([("a".to_string(), p), ("b".to_string(), 0.5)]),
            degraded: vec![],
            reference_found: true,
            timing: Timing { sample_stamp_ns: Some(end + 200_000_000), sample_rx_unix_ns: Some(0), window_tx_unix_ns: Some(1_000_000), window_rx_unix_ns: 2_000_000, infer_start_unix_ns: 2_000_000, infer_end_unix_ns: 3_000_000, batch_size: 1 },
            published_unix_ns: 3_000_000,
        }
    }

    #[test]
    fn decision_point_sliding_alerts_lead_time_and_rho() {
        let mut sc = Scorer::new(0.5);
        episode(&mut sc, "r0", 0, 0, Some(true), Some(12 * S));
        episode(&mut sc, "r0", 1, 22 * S, Some(false), None);
        episode(&mut sc, "r0", 2, 44 * S, None, None); // unlabelled
        // Episode 0: high before stability; the decision window is the last ending ≤ 10 s (9.75 s).
        for (end, p, ph) in [(6 * S, 0.2, Phase::Pose), (9_750_000_000, 0.9, Phase::Pose), (10_250_000_000, 0.1, Phase::Stability)] {
            assert!(sc.prediction(&pred("r0", 0, end, p, ph), 4_000_000).is_empty());
        }
        let alert = SlipAlert {
            format: SLIP_ALERT_FORMAT.into(), version: 1, robot: "r0".into(), episode: Some(0), window_end_ns: 9_750_000_000,
            p_slip: 0.9, threshold: 0.7, consecutive: 3, model: "m".into(), degraded: vec![], latency_ms: Some(4.0),
            timing: pred("r0", 0, 0, 0.0, Phase::Pose).timing, published_unix_ns: 3_500_000,
        };
        sc.alert(&alert, 5_000_000);
        // Episode 1 (stable): its first prediction finalises episode 0.
        let fin = sc.prediction(&pred("r0", 1, 31_750_000_000, 0.3, Phase::Pose), 4_000_000);
        assert_eq!(fin.len(), 1);
        assert_eq!((fin[0].episode, fin[0].decision_p, fin[0].alerted), (0, Some(0.9), true));
        assert!((fin[0].lead_time_s.unwrap() - 2.25).abs() < 1e-9, "onset 12 s − alert at 9.75 s");
        sc.prediction(&pred("r0", 1, 40 * S, 0.8, Phase::Retract), 4_000_000); // not scored: retract
        let rest = sc.finish();
        assert_eq!(rest.len(), 2, "episode 1 and the unlabelled episode 2");
        let s = sc.summary();
        assert_eq!((s.episodes_seen, s.episodes_finalised, s.episodes_labelled, s.episodes_unstable), (3, 3, 2, 1));
        assert_eq!((s.decision.tp, s.decision.tn, s.decision.fp, s.decision.fn_), (1, 1, 0, 0));
        assert_eq!(s.decision.accuracy, Some(1.0));
        // Sliding: ep 0 → 0.2 (FN), 0.9 (TP), 0.1 (FN); ep 1 → 0.3 (TN); retract not scored.
        assert_eq!((s.sliding.n, s.sliding.tp, s.sliding.fn_, s.sliding.tn), (4, 1, 2, 1));
        assert_eq!((s.alert_episodes.tp, s.alert_episodes.tn), (1, 1));
        assert_eq!(s.oracle_accuracy, Some(0.5), "oracle 0.9 on both: right on the unstable one only");
        assert_eq!(s.observable_oracle_accuracy, Some(0.5), "observable oracle 0.2 on both: right on the stable one only");
        // ρ: s_a = mean(0.9, 1 − 0.3) = 0.8, s_b = 0.5 → ρ_a = 1.6, ρ_b = 0.625.
        assert!((s.confidence["a"] - 0.8).abs() < 1e-6 && (s.rho["a"] - 1.6).abs() < 1e-5 && (s.rho["b"] - 0.625).abs() < 1e-5, "{:?}", s.rho);
        assert_eq!(s.latency_ms["window"].p50, Some(1.0));
        assert_eq!(s.latency_ms["sensor_wait"].max, Some(200.0));
        assert_eq!(s.latency_ms["prediction_e2e"].max, Some(4.0));
        assert_eq!(s.latency_ms["alert_e2e"].n, 1);
        let d = s.decision;
        assert_eq!(d.tp + d.fp + d.tn + d.fn_, d.n);
        // Late messages of a finalised episode change nothing.
        sc.prediction(&pred("r0", 0, 9_500_000_000, 0.1, Phase::Pose), 4_000_000);
        sc.event("r0", &ev(3 * S, 0, EventKind::PhaseStart { phase: Phase::Pose }));
        assert!(sc.finish().is_empty());
        let s2 = sc.summary();
        assert_eq!((s2.episodes_seen, s2.decision, s2.sliding), (3, s.decision, s.sliding));
    }

    fn slipping(robot: &str, ep: u64, frame: i64, sample: i64) -> SlippingAlert {
        SlippingAlert {
            format: temu_schemas::inference::SLIPPING_ALERT_FORMAT.into(),
            version: 1,
            robot: robot.into(),
            episode: Some(ep),
            phase: Some(Phase::Stability),
            frame_stamp_ns: frame,
            window_end_ns: frame + 1,
            p_slipping: 0.9,
            threshold: 0.5,
            model: "onset".into(),
            degraded: vec![],
            latency_ms: None,
            timing: Timing {
                sample_stamp_ns: Some(sample),
                sample_rx_unix_ns: Some(1_000_000_000),
                window_tx_unix_ns: Some(1_001_000_000),
                window_rx_unix_ns: 1_002_000_000,
                infer_start_unix_ns: 1_002_000_000,
                infer_end_unix_ns: 1_003_000_000,
                batch_size: 1,
            },
            published_unix_ns: 1_003_500_000,
        }
    }

    #[test]
    fn slip_onset_detection_latency_and_false_alarms() {
        let mut sc = Scorer::new(0.5);
        episode(&mut sc, "r0", 0, 0, Some(true), Some(12 * S));
        episode(&mut sc, "r0", 1, 22 * S, Some(false), None);
        episode(&mut sc, "r0", 2, 44 * S, Some(true), Some(50 * S));
        assert_eq!(sc.summary().onset, None, "no slipping alert yet: nothing to score");
        // Episode 0: one early alert, then the first at the frame 20 ms after the onset, completed by a sample
        // 3 ms later, reaching us 4 ms after that sample reached the windower; a later one is not the first.
        let ms = 1_000_000;
        sc.slipping(&slipping("r0", 0, 11 * S, 11 * S), 2_000_000_000);
        sc.slipping(&slipping("r0", 0, 12 * S + 40 * ms, 12 * S + 40 * ms), 1_004_000_000);
        sc.slipping(&slipping("r0", 0, 12 * S + 20 * ms, 12 * S + 23 * ms), 1_004_000_000);
        // Episode 1 (stable): two false alarms. Episode 2: alerted only after the stability phase (retract at 63 s).
        sc.slipping(&slipping("r0", 1, 30 * S, 30 * S), 1_004_000_000);
        sc.slipping(&slipping("r0", 1, 31 * S, 31 * S), 1_004_000_000);
        sc.slipping(&slipping("r0", 2, 64 * S, 64 * S), 1_004_000_000);
        let fin = sc.finish();
        let ep0 = fin.iter().find(|f| f.episode == 0).unwrap();
        assert!((ep0.onset_to_alert_ms.unwrap() - 27.0).abs() < 1e-6, "{:?}", ep0.onset_to_alert_ms);
        let s = sc.summary();
        assert_eq!(s.slipping_alerts, 6);
        let on = s.onset.unwrap();
        assert_eq!((on.unstable_episodes, on.detected, on.before_onset), (2, 1, 1));
        assert_eq!(on.detection_rate, Some(0.5));
        assert_eq!((on.stable_episodes, on.false_alarms), (1, 2));
        assert_eq!((on.false_alarms_per_stable_episode, on.stable_episodes_alerted), (Some(2.0), Some(1.0)));
        assert_eq!((on.onset_to_alert_ms.n, on.onset_to_sample_ms.max), (1, Some(23.0)));
        assert_eq!(s.latency_ms["slipping_e2e"].n, 6);
        assert!(s.alerts == 0 && s.alert_episodes.tp == 0, "slipping alerts are not predictive alerts");
    }

    #[test]
    fn stats_and_scores_by_hand() {
        let st = Stats::exact(&[3.0, 1.0, 2.0, 10.0]);
        assert_eq!((st.n, st.min, st.max, st.mean), (4, Some(1.0), Some(10.0), Some(4.0)));
        assert_eq!(Stats::exact(&[]).n, 0);
        let mut sc = Scores::default();
        for (p, a) in [(true, true), (true, false), (false, false), (false, true), (true, true)] {
            sc.add(p, a);
        }
        assert_eq!((sc.tp, sc.fp, sc.tn, sc.fn_), (2, 1, 1, 1));
        assert_eq!(sc.precision, Some(2.0 / 3.0));
        assert_eq!(sc.recall, Some(2.0 / 3.0));
    }
}
