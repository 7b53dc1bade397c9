//! Latency statistics shared by `cotbus run` (hop percentiles from real traffic) and `cotbus
//! bench` (the controlled sweep): percentile summaries of HDR histograms, and how well arrival
//! timing separates two paths (the stealth figure).

use hdrhistogram::Histogram;
use serde::Serialize;

/// An empty histogram for one-way latencies: 1 ns to 60 s at 3 significant digits.
pub fn latency_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid histogram bounds")
}

/// Percentiles of one latency distribution, in nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LatencySummary {
    pub samples: u64,
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub p9999_ns: u64,
    pub max_ns: u64,
    pub mean_ns: f64,
}

impl LatencySummary {
    /// The summary of `h` (all zeros for an empty one).
    pub fn of(h: &Histogram<u64>) -> Self {
        Self {
            samples: h.len(),
            p50_ns: h.value_at_quantile(0.5),
            p90_ns: h.value_at_quantile(0.9),
            p99_ns: h.value_at_quantile(0.99),
            p999_ns: h.value_at_quantile(0.999),
            p9999_ns: h.value_at_quantile(0.9999),
            max_ns: h.max(),
            mean_ns: if h.is_empty() { 0.0 } else { h.mean() },
        }
    }
}

/// How separable two latency samples are by a threshold on arrival time: the AUC (the chance
/// that a random draw of `b` is slower than one of `a`, ties counted half; 0.5 means the timing
/// tells nothing) and the balanced accuracy of the best single threshold.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Separability {
    pub auc: f64,
    pub best_threshold_ns: u64,
    pub best_accuracy: f64,
}

/// [`Separability`] of `b` (e.g. intercepted) against `a` (direct); `None` when either is empty.
pub fn separability(a: &[u64], b: &[u64]) -> Option<Separability> {
    if a.is_empty() || b.is_empty() {
        return None;
    }
    let mut all: Vec<(u64, bool)> = a.iter().map(|&v| (v, false)).chain(b.iter().map(|&v| (v, true))).collect();
    all.sort_unstable();
    let (na, nb) = (a.len() as f64, b.len() as f64);
    // Mann-Whitney U through ranks (ties share the mean rank), and a sweep of thresholds over
    // the distinct values: "slower than t" is called intercepted.
    let mut rank_sum_b = 0.0;
    let (mut below_a, mut below_b) = (0usize, 0usize);
    let mut best = (0.5, all[0].0);
    let mut i = 0;
    while i < all.len() {
        let v = all[i].0;
        let mut j = i;
        let (mut ta, mut tb) = (0usize, 0usize);
        while j < all.len() && all[j].0 == v {
            if all[j].1 {
                tb += 1;
            } else {
                ta += 1;
            }
            j += 1;
        }
        let mean_rank = (i + 1 + j) as f64 / 2.0;
        rank_sum_b += mean_rank * tb as f64;
        below_a += ta;
        below_b += tb;
        // Threshold just above v: a at or below is called direct, b above is called intercepted.
        let accuracy = (below_a as f64 / na + (nb - below_b as f64) / nb) / 2.0;
        let accuracy = accuracy.max(1.0 - accuracy);
        if accuracy > best.0 {
            best = (accuracy, v);
        }
        i = j;
    }
    let u = rank_sum_b - nb * (nb + 1.0) / 2.0;
    Some(Separability { auc: u / (na * nb), best_threshold_ns: best.1, best_accuracy: best.0 })
}

/// A histogram of `values` corrected for coordinated omission at the send interval.
pub fn corrected(values: &[u64], interval_ns: u64) -> Histogram<u64> {
    let mut h = latency_histogram();
    for &v in values {
        let _ = h.record_correct(v.max(1), interval_ns);
    }
    h
}

/// The median of `values`.
pub fn p50(values: &[u64]) -> u64 {
    let mut h = latency_histogram();
    for &v in values {
        h.saturating_record(v.max(1));
    }
    h.value_at_quantile(0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_read_from_a_known_histogram() {
        let mut h = latency_histogram();
        for v in 1..=1000u64 {
            h.record(v * 1000).unwrap();
        }
        let s = LatencySummary::of(&h);
        assert_eq!(s.samples, 1000);
        // 3 significant digits: values are exact to within 0.1 %.
        let close = |got: u64, want: u64| (got as f64 - want as f64).abs() <= want as f64 * 1e-3;
        assert!(close(s.p50_ns, 500_000), "{s:?}");
        assert!(close(s.p90_ns, 900_000), "{s:?}");
        assert!(close(s.p99_ns, 990_000), "{s:?}");
        assert!(close(s.p999_ns, 999_000), "{s:?}");
        assert!(close(s.max_ns, 1_000_000), "{s:?}");
        assert!((s.mean_ns - 500_500.0).abs() < 600.0, "{s:?}");
        assert_eq!(LatencySummary::of(&latency_histogram()).samples, 0);
    }

    #[test]
    fn separability_of_identical_disjoint_and_overlapping_samples() {
        let a: Vec<u64> = (0..100).collect();
        let same = separability(&a, &a).unwrap();
        assert!((same.auc - 0.5).abs() < 1e-12, "{same:?}");
        let later: Vec<u64> = (1000..1100).collect();
        let apart = separability(&a, &later).unwrap();
        assert_eq!(apart.auc, 1.0);
        assert_eq!(apart.best_accuracy, 1.0);
        assert!(apart.best_threshold_ns >= 99 && apart.best_threshold_ns < 1000, "{apart:?}");
        // Shifted by half the range: P(b > a) = 0.875 for uniform ranges overlapping by half.
        let half: Vec<u64> = (50..150).collect();
        let s = separability(&a, &half).unwrap();
        assert!((s.auc - 0.875).abs() < 0.01, "{s:?}");
        assert!((s.best_accuracy - 0.75).abs() < 0.02, "{s:?}");
        assert!(separability(&[], &a).is_none());
    }
}
