//! Fixed-memory percentiles: one HDR histogram per figure (the
//! `hdrhistogram` crate, 3 significant digits), shared by the metrics
//! service and the benchmarks, so a service that runs for days holds a few
//! tens of KB per figure instead of every sample, and nothing is sorted on
//! a receive loop.
//!
//! Values are `f64` in the caller's unit, stored as integer multiples of a
//! fixed `resolution` up to `highest` (larger values saturate at `highest`
//! and are counted). Count, mean, min and max are exact; quantiles are
//! within 0.1 % of a recorded value (HDR's highest-equivalent value of the
//! bucket). Negative values (clocks of two hosts disagreeing) are not
//! recorded but counted in [`Histogram::negative`].

use serde::{Deserialize, Serialize};

/// A fixed-memory distribution of non-negative `f64` values.
#[derive(Debug, Clone)]
pub struct Histogram {
    h: hdrhistogram::Histogram<u64>,
    resolution: f64,
    highest: f64,
    sum: f64,
    min: f64,
    max: f64,
    negative: u64,
    saturated: u64,
}

/// What a [`Histogram`] says; every figure is `None` when nothing was recorded.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Summary {
    pub n: u64,
    pub mean: Option<f64>,
    pub p50: Option<f64>,
    pub p99: Option<f64>,
    pub min: Option<f64>,
    pub max: Option<f64>,
}

impl Summary {
    /// Exact figures of a small sample (sorted; any sign), for figures too
    /// few to need a histogram (e.g. one lead time per episode).
    pub fn exact(values: &[f64]) -> Summary {
        if values.is_empty() {
            return Summary::default();
        }
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((p * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
        Summary {
            n: v.len() as u64,
            mean: Some(v.iter().sum::<f64>() / v.len() as f64),
            p50: Some(q(0.5)),
            p99: Some(q(0.99)),
            min: Some(v[0]),
            max: Some(v[v.len() - 1]),
        }
    }
}

impl Histogram {
    /// Values from 0 to `highest`, stored at `resolution` (same unit).
    pub fn new(resolution: f64, highest: f64) -> Histogram {
        assert!(resolution > 0.0 && highest > resolution, "histogram range");
        let top = (highest / resolution).ceil().max(2.0) as u64;
        let h = hdrhistogram::Histogram::new_with_bounds(1, top, 3).expect("valid bounds");
        Histogram { h, resolution, highest, sum: 0.0, min: f64::INFINITY, max: f64::NEG_INFINITY, negative: 0, saturated: 0 }
    }

    /// Milliseconds at 1 µs resolution, up to one hour (latencies).
    pub fn millis() -> Histogram {
        Histogram::new(1e-3, 3.6e6)
    }

    /// Microseconds at 1 ns resolution, up to one minute (benchmarks).
    pub fn micros() -> Histogram {
        Histogram::new(1e-3, 6e7)
    }

    pub fn record(&mut self, v: f64) {
        if v.is_nan() {
            return;
        }
        if v < 0.0 {
            self.negative += 1;
            return;
        }
        let v = if v > self.highest {
            self.saturated += 1;
            self.highest
        } else {
            v
        };
        self.h.saturating_record((v / self.resolution).round() as u64);
        self.sum += v;
        self.min = self.min.min(v);
        self.max = self.max.max(v);
    }

    /// Values recorded (negative ones excluded).
    pub fn len(&self) -> u64 {
        self.h.len()
    }

    pub fn is_empty(&self) -> bool {
        self.h.is_empty()
    }

    /// Negative values offered (not recorded).
    pub fn negative(&self) -> u64 {
        self.negative
    }

    /// Values above `highest` (recorded as `highest`).
    pub fn saturated(&self) -> u64 {
        self.saturated
    }

    /// The value at quantile `q` in `[0, 1]`; `None` when empty.
    pub fn quantile(&self, q: f64) -> Option<f64> {
        if self.h.is_empty() {
            return None;
        }
        let v = self.h.value_at_quantile(q.clamp(0.0, 1.0)) as f64 * self.resolution;
        // Never outside what was recorded.
        Some(v.clamp(self.min, self.max))
    }

    pub fn summary(&self) -> Summary {
        if self.h.is_empty() {
            return Summary::default();
        }
        Summary {
            n: self.h.len(),
            mean: Some(self.sum / self.h.len() as f64),
            p50: self.quantile(0.5),
            p99: self.quantile(0.99),
            min: Some(self.min),
            max: Some(self.max),
        }
    }

    /// Cumulative counts at the upper bounds `le` (ascending, the
    /// histogram's unit), scaled by `scale` into the exposition's unit (e.g.
    /// 1e-3: ms recorded, seconds exposed), for a Prometheus histogram.
    /// HDR's bucket holding a bound counts wholly below it, so a value up to
    /// 0.1 % above a bound may count at or below it.
    pub fn buckets(&self, le: &[f64], scale: f64) -> crate::report::Buckets {
        let out = le
            .iter()
            .map(|&b| {
                let top = (b / self.resolution).floor();
                let n = if top < 0.0 { 0 } else { self.h.count_between(0, top as u64) };
                (b * scale, n)
            })
            .collect();
        crate::report::Buckets { le: out, sum: self.sum * scale, count: self.h.len() }
    }

    /// A histogram of `values` (benchmarks).
    pub fn of(values: impl IntoIterator<Item = f64>, mut h: Histogram) -> Histogram {
        for v in values {
            h.record(v);
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_within_a_tenth_of_a_percent_and_exact_extremes() {
        let mut h = Histogram::millis();
        for i in 1..=10_000 {
            h.record(f64::from(i) * 0.37);
        }
        let s = h.summary();
        assert_eq!(s.n, 10_000);
        assert_eq!(s.min, Some(0.37));
        assert!((s.max.unwrap() - 3700.0).abs() < 1e-9);
        assert!((s.mean.unwrap() - 0.37 * 5000.5).abs() < 1e-6);
        for (q, want) in [(0.5, 0.37 * 5000.0), (0.99, 0.37 * 9900.0)] {
            let got = h.quantile(q).unwrap();
            assert!((got - want).abs() / want < 1e-3, "q{q}: {got} vs {want}");
        }
    }

    #[test]
    fn empty_negative_and_huge_values_are_accounted_for() {
        let mut h = Histogram::millis();
        assert_eq!(h.summary(), Summary::default());
        h.record(-1.0);
        h.record(f64::NAN);
        assert!(h.is_empty());
        assert_eq!(h.negative(), 1);
        h.record(1e9);
        assert_eq!((h.len(), h.saturated()), (1, 1));
        assert_eq!(h.summary().max, Some(3.6e6));
    }

    #[test]
    fn buckets_are_cumulative_and_scaled() {
        let mut h = Histogram::millis();
        for v in [0.5, 1.5, 1.5, 7.0, 120.0] {
            h.record(v);
        }
        let b = h.buckets(&[1.0, 2.0, 10.0, 100.0], 1e-3);
        assert_eq!(b.le.iter().map(|x| x.1).collect::<Vec<_>>(), vec![1, 3, 4, 4]);
        assert!((b.le[0].0 - 0.001).abs() < 1e-12);
        assert_eq!(b.count, 5);
        assert!((b.sum - 0.1305).abs() < 1e-9);
    }

    #[test]
    fn memory_is_fixed() {
        let mut h = Histogram::millis();
        let before = h.h.distinct_values();
        for i in 0..1_000_000u32 {
            h.record(f64::from(i % 5000) * 0.01);
        }
        assert_eq!(h.len(), 1_000_000);
        assert_eq!(h.h.distinct_values(), before, "the counts array never grows");
    }
}
