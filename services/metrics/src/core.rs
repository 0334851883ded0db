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
use temu_schemas::inference::{Prediction, SlipAlert};
use temu_schemas::messages::{EpisodeEvent, EventKind, Phase};

/// A confusion matrix and the seeds' scores.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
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

/// Summary statistics of a sample.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub n: u64,
    pub mean: Option<f64>,
    pub p50: Option<f64>,
    pub p99: Option<f64>,
    pub min: Option<f64>,
    pub max: Option<f64>,
}

impl Stats {
    pub fn of(values: &[f64]) -> Stats {
        if values.is_empty() {
            return Stats::default();
        }
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((p * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
        Stats {
            n: v.len() as u64,
            mean: Some(v.iter().sum::<f64>() / v.len() as f64),
            p50: Some(q(0.5)),
            p99: Some(q(0.99)),
            min: Some(v[0]),
            max: Some(v[v.len() - 1]),
        }
    }
}

/// Latency stages, ms, computed from a prediction's timing.
pub const STAGES: [&str; 7] = ["window", "transport", "queue", "inference", "publish", "prediction_e2e", "alert_e2e"];

/// What the metrics service reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub robots: u64,
    /// Distinct (robot, episode) pairs seen in events.
    pub episodes_seen: u64,
    pub episodes_finalised: u64,
    pub episodes_labelled: u64,
    pub episodes_unstable: u64,
    /// Labelled episodes without a decision-point prediction.
    pub episodes_without_decision: u64,
    pub predictions: u64,
    pub predictions_unscored: u64,
    pub degraded_predictions: u64,
    pub alerts: u64,
    pub decision_threshold: f32,
    pub decision: Scores,
    pub sliding: Scores,
    pub alert_episodes: Scores,
    /// Oracle accuracy (P(unstable | hidden physics) ≥ 0.5 vs label) of the
    /// scored episodes, when the source reports it.
    pub oracle_accuracy: Option<f64>,
    pub lead_time_s: Stats,
    pub confidence: BTreeMap<String, f64>,
    pub rho: BTreeMap<String, f64>,
    pub latency_ms: BTreeMap<String, Stats>,
    /// Messages that could not be read (counted and logged by the service).
    pub malformed: u64,
}

#[derive(Debug, Default)]
struct EpisodeState {
    events: Vec<EpisodeEvent>,
    ended: bool,
    /// (window_end_ns, p_slip, probes, phase)
    preds: Vec<(i64, f32, BTreeMap<String, f32>, Option<Phase>)>,
    alerts: Vec<i64>,
    finalised: bool,
}

/// Upper bound on samples kept per latency stage (the oldest are replaced
/// round-robin beyond it, so memory stays bounded on long runs).
const MAX_LATENCY_SAMPLES: usize = 200_000;

#[derive(Debug, Default)]
pub struct Scorer {
    pub decision_threshold: f32,
    episodes: BTreeMap<(String, u64), EpisodeState>,
    newest_pred: BTreeMap<String, (u64, i64)>,
    summary: Summary,
    oracle: Scores,
    lead: Vec<f64>,
    conf_sum: BTreeMap<String, f64>,
    conf_n: u64,
    latency: BTreeMap<&'static str, (Vec<f64>, usize)>,
    robots: std::collections::BTreeSet<String>,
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
        let (vals, next) = self.latency.entry(stage).or_default();
        if vals.len() < MAX_LATENCY_SAMPLES {
            vals.push(v);
        } else {
            vals[*next] = v;
            *next = (*next + 1) % MAX_LATENCY_SAMPLES;
        }
    }

    pub fn malformed(&mut self) {
        self.summary.malformed += 1;
    }

    /// Returns episodes finalised by this event's arrival (none: events do
    /// not finalise alone).
    pub fn event(&mut self, robot: &str, ev: &EpisodeEvent) {
        self.robots.insert(robot.to_owned());
        let st = self.episodes.entry((robot.to_owned(), ev.episode)).or_default();
        if st.finalised {
            return;
        }
        if matches!(ev.kind, EventKind::GroundTruth { .. } | EventKind::PhaseStart { phase: Phase::Done }) {
            st.ended = true;
        }
        st.events.push(ev.clone());
    }

    /// A prediction; `rx_unix_ns` is when it arrived here. Returns the
    /// episodes it finalised.
    pub fn prediction(&mut self, p: &Prediction, rx_unix_ns: i64) -> Vec<FinalisedEpisode> {
        self.robots.insert(p.robot.clone());
        self.summary.predictions += 1;
        if !p.degraded.is_empty() {
            self.summary.degraded_predictions += 1;
        }
        let t = &p.timing;
        self.latency("window", ms(t.sample_rx_unix_ns, t.window_tx_unix_ns));
        self.latency("transport", ms(t.window_tx_unix_ns, Some(t.window_rx_unix_ns)));
        self.latency("queue", ms(Some(t.window_rx_unix_ns), Some(t.infer_start_unix_ns)));
        self.latency("inference", ms(Some(t.infer_start_unix_ns), Some(t.infer_end_unix_ns)));
        self.latency("publish", ms(Some(t.infer_end_unix_ns), Some(p.published_unix_ns)));
        self.latency("prediction_e2e", ms(t.sample_rx_unix_ns, Some(rx_unix_ns)));
        match p.episode {
            Some(ep) => {
                let st = self.episodes.entry((p.robot.clone(), ep)).or_default();
                if !st.finalised {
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
        self.robots.insert(a.robot.clone());
        self.summary.alerts += 1;
        self.latency("alert_e2e", ms(a.timing.sample_rx_unix_ns, Some(rx_unix_ns)));
        if let Some(ep) = a.episode {
            let st = self.episodes.entry((a.robot.clone(), ep)).or_default();
            if !st.finalised {
                st.alerts.push(a.window_end_ns);
            }
        }
    }

    fn finalise_ready(&mut self, robot: &str) -> Vec<FinalisedEpisode> {
        let Some(&(newest_ep, newest_end)) = self.newest_pred.get(robot) else { return Vec::new() };
        let ready: Vec<(String, u64)> = self
            .episodes
            .iter()
            .filter(|((r, ep), st)| {
                r == robot && !st.finalised && st.ended && {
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
        let keys: Vec<(String, u64)> = self.episodes.iter().filter(|(_, s)| !s.finalised && !s.events.is_empty()).map(|(k, _)| k.clone()).collect();
        keys.into_iter().filter_map(|k| self.finalise(&k)).collect()
    }

    fn finalise(&mut self, key: &(String, u64)) -> Option<FinalisedEpisode> {
        let st = self.episodes.get_mut(key)?;
        st.finalised = true;
        let rec = EpisodeRecord::from_events(&st.events).ok()?;
        let preds = std::mem::take(&mut st.preds);
        let alerts = std::mem::take(&mut st.alerts);
        st.events = Vec::new();
        self.summary.episodes_finalised += 1;
        let mut out = FinalisedEpisode {
            robot: key.0.clone(),
            episode: key.1,
            object: rec.object.clone(),
            unstable: rec.unstable,
            decision_p: None,
            alerted: !alerts.is_empty(),
            lead_time_s: None,
        };
        let Some(unstable) = rec.unstable else { return Some(out) };
        self.summary.episodes_labelled += 1;
        if unstable {
            self.summary.episodes_unstable += 1;
        }
        let stab = rec.phase_start(Phase::Stability);
        let decision = stab.and_then(|s| preds.iter().filter(|p| p.0 <= s).max_by_key(|p| p.0));
        match decision {
            Some((_, p, probes, _)) => {
                out.decision_p = Some(*p);
                self.summary.decision.add(*p >= self.decision_threshold, unstable);
                if let Some(o) = rec.oracle_p_unstable {
                    self.oracle.add(o >= 0.5, unstable);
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
            self.lead.push(lead);
            out.lead_time_s = Some(lead);
        }
        Some(out)
    }

    pub fn summary(&self) -> Summary {
        let mut s = self.summary.clone();
        s.robots = self.robots.len() as u64;
        s.episodes_seen = self.episodes.values().filter(|e| e.finalised || !e.events.is_empty()).count() as u64;
        s.decision_threshold = self.decision_threshold;
        s.oracle_accuracy = self.oracle.accuracy;
        s.lead_time_s = Stats::of(&self.lead);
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
            if let Some((v, _)) = self.latency.get(stage) {
                s.latency_ms.insert(stage.to_string(), Stats::of(v));
            }
        }
        s
    }
}

/// One finalised episode (for the log and Rerun).
#[derive(Debug, Clone, PartialEq)]
pub struct FinalisedEpisode {
    pub robot: String,
    pub episode: u64,
    pub object: String,
    pub unstable: Option<bool>,
    pub decision_p: Option<f32>,
    pub alerted: bool,
    pub lead_time_s: Option<f64>,
}
