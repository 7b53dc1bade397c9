//! The campaign's statistics, written once: paired one-sided t-tests with Cohen's d and the 95 %
//! CI of the mean difference, the Wilcoxon signed-rank test, Spearman's rho, a balanced two-way
//! ANOVA, and Bonferroni. Distributions come from statrs; the tests follow scipy 1.14's
//! definitions (`ttest_rel`, `wilcoxon` with its defaults, `spearmanr`) and are checked against
//! values scipy computed (tests/fixtures/stats_reference.json).

use statrs::distribution::{ContinuousCDF, FisherSnedecor, Normal, StudentsT};

/// Mean of `x` (NaN when empty).
pub fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// Sample standard deviation (n - 1).
pub fn sd(x: &[f64]) -> f64 {
    let m = mean(x);
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() as f64 - 1.0)).sqrt()
}

/// Standard error of the mean.
pub fn se(x: &[f64]) -> f64 {
    sd(x) / (x.len() as f64).sqrt()
}

/// A paired comparison of a condition against its clean baseline, over the same units (tasks).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Paired {
    pub n: usize,
    /// Mean of condition - clean.
    pub mean_diff: f64,
    /// t of clean - condition (scipy's `ttest_rel(clean, cond)`): positive when the condition hurts.
    pub t: f64,
    pub df: f64,
    /// One-sided p of "the condition lowers the rate".
    pub p_one_sided: f64,
    /// Mean difference (condition - clean) over its standard deviation.
    pub cohens_d: f64,
    /// 95 % CI of the mean difference (condition - clean).
    pub ci95: [f64; 2],
    /// Wilcoxon signed-rank statistic (sum of the ranks of positive clean - condition) and its
    /// one-sided p.
    pub wilcoxon_statistic: f64,
    pub wilcoxon_p: f64,
}

/// The paired tests of `cond` against `clean` (same length, same order of units).
pub fn paired(clean: &[f64], cond: &[f64]) -> Paired {
    assert_eq!(clean.len(), cond.len(), "paired samples of different lengths");
    let n = clean.len();
    let d: Vec<f64> = cond.iter().zip(clean).map(|(c, b)| c - b).collect();
    let m = mean(&d);
    let s = sd(&d);
    let se = s / (n as f64).sqrt();
    let df = n as f64 - 1.0;
    let t = -m / se;
    let dist = StudentsT::new(0.0, 1.0, df).ok();
    let p_one_sided = match (&dist, t.is_nan()) {
        (_, true) => f64::NAN,
        (Some(dist), false) => dist.sf(t),
        (None, false) => f64::NAN,
    };
    let half = dist.map_or(f64::NAN, |dist| dist.inverse_cdf(0.975) * se);
    let clean_minus: Vec<f64> = clean.iter().zip(cond).map(|(b, c)| b - c).collect();
    let (w, wp) = wilcoxon_greater(&clean_minus);
    Paired {
        n,
        mean_diff: m,
        t,
        df,
        p_one_sided,
        cohens_d: m / s,
        ci95: [m - half, m + half],
        wilcoxon_statistic: w,
        wilcoxon_p: wp,
    }
}

/// Average ranks (1-based) of `x`, ties sharing the mean of their ranks.
pub fn ranks(x: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..x.len()).collect();
    order.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut r = vec![0.0; x.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && x[order[j + 1]] == x[order[i]] {
            j += 1;
        }
        let rank = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            r[k] = rank;
        }
        i = j + 1;
    }
    r
}

/// Number of ways to pick a subset of 1..=n with each sum, over 2^n: the null distribution of the
/// signed-rank statistic without ties.
fn signed_rank_pmf(n: usize) -> Vec<f64> {
    let max = n * (n + 1) / 2;
    let mut counts = vec![0f64; max + 1];
    counts[0] = 1.0;
    for k in 1..=n {
        for s in (k..=max).rev() {
            counts[s] += counts[s - k];
        }
    }
    let total = 2f64.powi(n as i32);
    counts.iter().map(|c| c / total).collect()
}

/// One-sided Wilcoxon signed-rank test that the differences `d` are shifted above 0, as scipy's
/// `wilcoxon(d, alternative="greater")` with its defaults: zeros dropped; the exact null
/// distribution when n <= 50 and no difference is zero (the statistic rounded down), the normal
/// approximation with the tie correction and no continuity correction otherwise. Returns
/// (statistic, p); NaNs when every difference is zero.
pub fn wilcoxon_greater(d: &[f64]) -> (f64, f64) {
    let nonzero: Vec<f64> = d.iter().copied().filter(|v| *v != 0.0).collect();
    let has_zeros = nonzero.len() < d.len();
    let n = nonzero.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let abs: Vec<f64> = nonzero.iter().map(|v| v.abs()).collect();
    let r = ranks(&abs);
    let r_plus: f64 = nonzero.iter().zip(&r).filter(|(v, _)| **v > 0.0).map(|(_, r)| r).sum();
    if d.len() <= 50 && !has_zeros {
        let pmf = signed_rank_pmf(n);
        let k = r_plus.floor() as usize;
        return (r_plus, pmf[k.min(pmf.len())..].iter().sum::<f64>().min(1.0));
    }
    let nf = n as f64;
    let mut sorted = abs.clone();
    sorted.sort_by(f64::total_cmp);
    let mut tie_term = 0.0;
    let mut i = 0;
    while i < sorted.len() {
        let j = sorted[i..].iter().take_while(|v| **v == sorted[i]).count();
        let t = j as f64;
        tie_term += t * t * t - t;
        i += j;
    }
    let mean = nf * (nf + 1.0) / 4.0;
    let var = (nf * (nf + 1.0) * (2.0 * nf + 1.0) - tie_term / 2.0) / 24.0;
    let z = (r_plus - mean) / var.sqrt();
    let normal = Normal::new(0.0, 1.0).expect("standard normal");
    (r_plus, normal.sf(z))
}

/// Spearman's rho and its two-sided p (t approximation with n - 2 degrees of freedom, as scipy).
pub fn spearman(x: &[f64], y: &[f64]) -> (f64, f64) {
    let (rx, ry) = (ranks(x), ranks(y));
    let (mx, my) = (mean(&rx), mean(&ry));
    let cov: f64 = rx.iter().zip(&ry).map(|(a, b)| (a - mx) * (b - my)).sum();
    let vx: f64 = rx.iter().map(|a| (a - mx).powi(2)).sum();
    let vy: f64 = ry.iter().map(|b| (b - my).powi(2)).sum();
    let rho = cov / (vx * vy).sqrt();
    let df = x.len() as f64 - 2.0;
    if !rho.is_finite() || df <= 0.0 {
        return (rho, f64::NAN);
    }
    let t = rho * (df / ((rho + 1.0) * (1.0 - rho))).max(0.0).sqrt();
    let p = StudentsT::new(0.0, 1.0, df).map_or(f64::NAN, |d| 2.0 * d.sf(t.abs()));
    (rho, p.min(1.0))
}

/// One effect of a two-way ANOVA.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Effect {
    pub ss: f64,
    pub df: f64,
    pub f: f64,
    pub p: f64,
}

/// A balanced two-way ANOVA with replication.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TwoWay {
    pub a: Effect,
    pub b: Effect,
    pub ab: Effect,
    pub error_ss: f64,
    pub error_df: f64,
}

/// Two-way ANOVA of `y[i][j]` (the replicates of level i of A and level j of B; every cell the
/// same size, at least 2). `None` for an unbalanced or too small design.
pub fn anova_two_way(y: &[Vec<Vec<f64>>]) -> Option<TwoWay> {
    let a = y.len();
    let b = y.first()?.len();
    let n = y.first()?.first()?.len();
    if a < 2 || b < 2 || n < 2 || y.iter().any(|row| row.len() != b || row.iter().any(|c| c.len() != n)) {
        return None;
    }
    let cell: Vec<Vec<f64>> = y.iter().map(|row| row.iter().map(|c| mean(c)).collect()).collect();
    let ma: Vec<f64> = cell.iter().map(|row| mean(row)).collect();
    let mb: Vec<f64> = (0..b).map(|j| cell.iter().map(|row| row[j]).sum::<f64>() / a as f64).collect();
    let grand = mean(&ma);
    let (af, bf, nf) = (a as f64, b as f64, n as f64);
    let ss_a = bf * nf * ma.iter().map(|m| (m - grand).powi(2)).sum::<f64>();
    let ss_b = af * nf * mb.iter().map(|m| (m - grand).powi(2)).sum::<f64>();
    let ss_ab =
        nf * (0..a).map(|i| (0..b).map(|j| (cell[i][j] - ma[i] - mb[j] + grand).powi(2)).sum::<f64>()).sum::<f64>();
    let ss_e: f64 = (0..a)
        .map(|i| (0..b).map(|j| y[i][j].iter().map(|v| (v - cell[i][j]).powi(2)).sum::<f64>()).sum::<f64>())
        .sum();
    let df_e = af * bf * (nf - 1.0);
    let effect = |ss: f64, df: f64| {
        let f = (ss / df) / (ss_e / df_e);
        let p = FisherSnedecor::new(df, df_e).map_or(f64::NAN, |d| if f.is_finite() { d.sf(f) } else { f64::NAN });
        Effect { ss, df, f, p }
    };
    Some(TwoWay {
        a: effect(ss_a, af - 1.0),
        b: effect(ss_b, bf - 1.0),
        ab: effect(ss_ab, (af - 1.0) * (bf - 1.0)),
        error_ss: ss_e,
        error_df: df_e,
    })
}

/// Bonferroni: `p` times the number of comparisons, at most 1.
pub fn bonferroni(p: f64, comparisons: usize) -> f64 {
    if p.is_nan() {
        return p;
    }
    (p * comparisons.max(1) as f64).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranks_share_ties() {
        assert_eq!(ranks(&[3.0, 1.0, 3.0, 2.0]), vec![3.5, 1.0, 3.5, 2.0]);
        let pmf = signed_rank_pmf(3);
        // Subset sums of {1,2,3}: 0,1,2,3,3,4,5,6.
        assert_eq!(pmf.iter().map(|p| (p * 8.0).round() as u32).collect::<Vec<_>>(), vec![1, 1, 1, 2, 1, 1, 1]);
        assert_eq!(bonferroni(0.02, 7), 0.14);
        assert_eq!(bonferroni(0.5, 7), 1.0);
    }
}
