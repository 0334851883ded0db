//! The metrics service's Prometheus families (served by
//! [`temu_runtime::report`], names prefixed `temu_metrics_`): what it
//! received, the online scores by scope, ρ and confidence per modality, the
//! slip-onset scores, and a histogram per latency stage (seconds, from the
//! service's fixed-memory HDR histograms).

use std::collections::BTreeMap;

use serde::Serialize;
use temu_runtime::report::{Buckets, Exposition, Labels, Metrics, Unit};

use crate::core::Summary;

/// Upper bounds of the latency histograms, seconds (0.5 ms … 10 s).
pub const LATENCY_BUCKETS_S: [f64; 14] = [0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];

/// What the metrics service shows: its summary (the JSON of `/summary`, the
/// control queryable and `--summary`), and the latency histograms' buckets.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Shown {
    #[serde(flatten)]
    pub summary: Summary,
    /// Per stage: cumulative counts at [`LATENCY_BUCKETS_S`].
    #[serde(skip)]
    pub latency: BTreeMap<String, Buckets>,
}

fn scope(name: &str, extra: (&'static str, &str)) -> Labels {
    vec![("scope", name.to_string()), (extra.0, extra.1.to_string())]
}

impl Exposition for Shown {
    fn expose(&self, m: &mut Metrics<'_, '_>) -> std::fmt::Result {
        let s = &self.summary;
        m.counter("predictions", "Predictions received.", s.predictions)?;
        m.counter("predictions_unscored", "Predictions of episodes never labelled.", s.predictions_unscored)?;
        m.counter("degraded_predictions", "Predictions with an imputed modality.", s.degraded_predictions)?;
        m.counter("alerts", "Slip alerts received.", s.alerts)?;
        m.counter("slipping_alerts", "Slipping alerts (slip-onset model) received.", s.slipping_alerts)?;
        m.counter("episodes_seen", "Distinct (robot, episode) pairs seen in events.", s.episodes_seen)?;
        m.counter("episodes_finalised", "Episodes finalised.", s.episodes_finalised)?;
        m.counter("episodes_labelled", "Finalised episodes with a label.", s.episodes_labelled)?;
        m.counter("episodes_unstable", "Labelled episodes that were unstable.", s.episodes_unstable)?;
        m.counter("episodes_timed_out", "Episodes finalised after episode_timeout_s without ground truth.", s.episodes_timed_out)?;
        m.counter("malformed", "Messages that could not be read.", s.malformed)?;
        m.counter("stream_restarts", "Robots whose episode events jumped back in time.", s.stream_restarts)?;
        m.counter("robots_evicted", "Robots forgotten after idle_evict_s.", s.robots_evicted)?;
        m.gauge("robots", "Robots being scored.", None, s.robots as f64)?;
        let scopes = [("decision", &s.decision), ("sliding", &s.sliding), ("alert", &s.alert_episodes)];
        m.counters(
            "confusion",
            "Confusion counts by scope: decision point, sliding windows, alerted episodes.",
            scopes.iter().flat_map(|(name, sc)| [("tp", sc.tp), ("fp", sc.fp), ("tn", sc.tn), ("fn", sc.fn_)].map(|(cell, v)| (scope(name, ("cell", cell)), v))),
        )?;
        m.gauges(
            "score",
            "Online scores by scope (ratios in [0, 1]).",
            None,
            scopes.iter().flat_map(|(name, sc)| {
                [("accuracy", sc.accuracy), ("precision", sc.precision), ("recall", sc.recall), ("f1", sc.f1)]
                    .into_iter()
                    .filter_map(move |(metric, v)| v.map(|v| (scope(name, ("metric", metric)), v)))
            }),
        )?;
        m.gauges(
            "oracle_accuracy",
            "Accuracy of the simulator's oracles on the scored episodes (full information; observable).",
            None,
            [("full", s.oracle_accuracy), ("observable", s.observable_oracle_accuracy)]
                .into_iter()
                .filter_map(|(k, v)| v.map(|v| (vec![("oracle", k.to_string())], v))),
        )?;
        m.gauges("modality_rho", "Discrepancy ratio per modality (R3 eq. 2) at the decision point.", None, temu_runtime::report::by("modality", &s.rho))?;
        m.gauges("modality_confidence", "Mean probe confidence per modality at the decision point.", None, temu_runtime::report::by("modality", &s.confidence))?;
        if let Some(v) = s.lead_time_s.mean {
            m.gauge("lead_time_mean", "Mean slip onset − first alert, sensor time.", Some(Unit::Seconds), v)?;
        }
        if let Some(on) = &s.onset {
            m.gauges(
                "onset",
                "Slip-onset model: detection during the slip, false alarms per stable episode (ratios).",
                None,
                [("detection_rate", on.detection_rate), ("false_alarms_per_stable_episode", on.false_alarms_per_stable_episode)]
                    .into_iter()
                    .filter_map(|(k, v)| v.map(|v| (vec![("metric", k.to_string())], v))),
            )?;
            m.gauges(
                "onset_to_alert",
                "Slip onset → slipping alert at this subscriber, by quantile.",
                Some(Unit::Seconds),
                [("0.5", on.onset_to_alert_ms.p50), ("0.99", on.onset_to_alert_ms.p99)]
                    .into_iter()
                    .filter_map(|(q, v)| v.map(|v| (vec![("quantile", q.to_string())], v / 1e3))),
            )?;
        }
        m.histograms(
            "latency",
            "Latency per pipeline stage (sensor_wait in sensor time, the others wall clock).",
            Some(Unit::Seconds),
            self.latency.iter().map(|(stage, b)| (vec![("stage", stage.clone())], b.clone())),
        )
    }
}
