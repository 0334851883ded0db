//! Rerun logging.
//!
//! Entity paths: `robots/<r>/p_slip`, `robots/<r>/probe/<modality>`,
//! `robots/<r>/alerts` (text log, warning level, plus `robots/<r>/alert`
//! scalar 1 at each alert), `robots/<r>/degraded` (text log when the set of
//! imputed modalities changes), `robots/<r>/episodes` (one line per
//! finalised episode), `robots/<r>/tactile` (frames). Timelines:
//! `sensor_time` (the robot's clock, seconds) and Rerun's log time.
//!
//! A Rerun error (disk full, viewer gone) is logged once and turns logging
//! off; it never stops scoring.

use std::collections::BTreeMap;

use anyhow::{anyhow, Result};
use temu_schemas::inference::{Prediction, SlipAlert, SlippingAlert};
use temu_schemas::messages::{ImageEncoding, ImageFrame};

use crate::core::{FinalisedEpisode, Summary};
use crate::MetricsConfig;

pub struct Viz {
    rec: Option<rerun::RecordingStream>,
    last_image: BTreeMap<String, i64>,
    last_degraded: BTreeMap<String, Vec<String>>,
}

impl Viz {
    pub fn open(cfg: &MetricsConfig) -> Result<Viz> {
        let builder = rerun::RecordingStreamBuilder::new("temu");
        let rec = if let Some(url) = &cfg.rerun_connect {
            Some(builder.connect_grpc_opts(url.clone()).map_err(|e| anyhow!("connecting to the Rerun viewer at {url}: {e}"))?)
        } else if let Some(path) = &cfg.rrd {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir).map_err(|e| anyhow!("creating {}: {e}", dir.display()))?;
            }
            Some(builder.save(path).map_err(|e| anyhow!("opening the Rerun file {}: {e}", path.display()))?)
        } else {
            None
        };
        Ok(Viz { rec, last_image: BTreeMap::new(), last_degraded: BTreeMap::new() })
    }

    pub fn enabled(&self) -> bool {
        self.rec.is_some()
    }

    fn with(&mut self, f: impl FnOnce(&rerun::RecordingStream) -> rerun::RecordingStreamResult<()>) {
        if let Some(rec) = &self.rec {
            if let Err(e) = f(rec) {
                tracing::error!("Rerun logging failed, turning it off: {e}");
                self.rec = None;
            }
        }
    }

    pub fn prediction(&mut self, p: &Prediction) {
        let base = format!("robots/{}", p.robot);
        let changed = self.last_degraded.get(&p.robot) != Some(&p.degraded);
        if changed {
            self.last_degraded.insert(p.robot.clone(), p.degraded.clone());
        }
        self.with(|rec| {
            rec.set_duration_secs("sensor_time", p.window_end_ns as f64 / 1e9);
            rec.log(format!("{base}/p_slip"), &rerun::Scalars::single(f64::from(p.p_slip)))?;
            for (m, v) in &p.probes {
                rec.log(format!("{base}/probe/{m}"), &rerun::Scalars::single(f64::from(*v)))?;
            }
            if changed {
                let text = if p.degraded.is_empty() { "all modalities present".to_string() } else { format!("degraded: {}", p.degraded.join(", ")) };
                rec.log(format!("{base}/degraded"), &rerun::TextLog::new(text))?;
            }
            Ok(())
        });
    }

    pub fn alert(&mut self, a: &SlipAlert) {
        let base = format!("robots/{}", a.robot);
        self.with(|rec| {
            rec.set_duration_secs("sensor_time", a.window_end_ns as f64 / 1e9);
            rec.log(format!("{base}/alert"), &rerun::Scalars::single(1.0))?;
            let text = format!(
                "SLIP ALERT episode {:?} p_slip {:.3} ≥ {:.2} × {}{}",
                a.episode,
                a.p_slip,
                a.threshold,
                a.consecutive,
                if a.degraded.is_empty() { String::new() } else { format!(" degraded {}", a.degraded.join(",")) }
            );
            rec.log(format!("{base}/alerts"), &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::WARN))
        });
    }

    /// A slipping alert of the slip-onset model: a marker on its own series and a line in the alert log.
    pub fn slipping(&mut self, a: &SlippingAlert) {
        let base = format!("robots/{}", a.robot);
        self.with(|rec| {
            rec.set_duration_secs("sensor_time", a.frame_stamp_ns as f64 / 1e9);
            rec.log(format!("{base}/slipping"), &rerun::Scalars::single(1.0))?;
            let text = format!(
                "SLIPPING episode {} p_slipping {:.3} ≥ {:.2} at frame t={:.3} s{}",
                a.episode.map_or("-".to_string(), |e| e.to_string()),
                a.p_slipping,
                a.threshold,
                a.frame_stamp_ns as f64 / 1e9,
                if a.degraded.is_empty() { String::new() } else { format!(" degraded {}", a.degraded.join(",")) }
            );
            rec.log(format!("{base}/alerts"), &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::WARN))
        });
    }

    pub fn episode(&mut self, e: &FinalisedEpisode) {
        let base = format!("robots/{}", e.robot);
        let text = format!(
            "episode {} ({}): label {}, decision p {}, alerted {}, lead {}",
            e.episode,
            e.object,
            e.unstable.map_or("none", |u| if u { "unstable" } else { "stable" }),
            e.decision_p.map_or("-".into(), |p| format!("{p:.3}")),
            e.alerted,
            e.lead_time_s.map_or("-".into(), |l| format!("{l:.2} s"))
        );
        self.with(|rec| rec.log(format!("{base}/episodes"), &rerun::TextLog::new(text)));
    }

    pub fn tactile(&mut self, robot: &str, f: &ImageFrame, every_ms: u64) {
        if self.rec.is_none() || f.encoding != ImageEncoding::Rgb8 || f.expected_len() != Some(f.data.len()) {
            return;
        }
        let t = f.header.stamp_ns;
        if self.last_image.get(robot).is_some_and(|&l| t >= l && t - l < every_ms as i64 * 1_000_000) {
            return;
        }
        self.last_image.insert(robot.to_owned(), t);
        let (w, h) = (f.width, f.height);
        let data = f.data.clone();
        self.with(|rec| {
            rec.set_duration_secs("sensor_time", t as f64 / 1e9);
            rec.log(format!("robots/{robot}/tactile"), &rerun::Image::from_rgb24(data, [w, h]))
        });
    }

    pub fn summary(&mut self, s: &Summary) {
        let text = crate::format_summary(s);
        self.with(|rec| rec.log_static("summary", &rerun::TextDocument::from_markdown(text)));
    }

    pub fn close(&mut self) {
        if let Some(rec) = self.rec.take() {
            if let Err(e) = rec.flush_blocking() {
                tracing::error!("flushing the Rerun recording: {e}");
            }
        }
    }
}
