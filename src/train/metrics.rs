//! Evaluation metrics for trained models.

/// Area under the ROC curve for scores of positives and negatives (ties count one half),
/// via the rank-sum (Mann-Whitney) statistic.
pub fn roc_auc(positives: &[f32], negatives: &[f32]) -> f64 {
    if positives.is_empty() || negatives.is_empty() {
        return f64::NAN;
    }
    let mut all: Vec<(f32, bool)> =
        positives.iter().map(|&s| (s, true)).chain(negatives.iter().map(|&s| (s, false))).collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut rank_sum = 0.0f64;
    let mut i = 0;
    while i < all.len() {
        let mut j = i;
        while j + 1 < all.len() && all[j + 1].0 == all[i].0 {
            j += 1;
        }
        let average_rank = (i + j) as f64 / 2.0 + 1.0;
        rank_sum += all[i..=j].iter().filter(|(_, p)| *p).count() as f64 * average_rank;
        i = j + 1;
    }
    let (p, n) = (positives.len() as f64, negatives.len() as f64);
    (rank_sum - p * (p + 1.0) / 2.0) / (p * n)
}

/// The fraction of positives scored above the threshold that lets at most `fpr` of the
/// negatives through (strictly above: tied negatives never count as caught).
pub fn tpr_at_fpr(positives: &[f32], negatives: &[f32], fpr: f64) -> f64 {
    if positives.is_empty() || negatives.is_empty() {
        return f64::NAN;
    }
    let mut sorted = negatives.to_vec();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let allowed = ((fpr * sorted.len() as f64).floor() as usize).min(sorted.len() - 1);
    let threshold = sorted[allowed];
    positives.iter().filter(|&&p| p > threshold).count() as f64 / positives.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tpr_at_a_planted_false_positive_rate() {
        // 100 negatives 0..99; at 5 % FPR the threshold is the 6th largest (94): 95..99 pass.
        let negatives: Vec<f32> = (0..100).map(|v| v as f32).collect();
        let positives = [99.5f32, 96.0, 94.5, 94.0, 10.0];
        assert_eq!(tpr_at_fpr(&positives, &negatives, 0.05), 3.0 / 5.0);
        // At 1 %: threshold 98, only 99.5 is above it.
        assert_eq!(tpr_at_fpr(&positives, &negatives, 0.01), 1.0 / 5.0);
        assert_eq!(tpr_at_fpr(&[200.0], &negatives, 0.0), 1.0);
        assert_eq!(tpr_at_fpr(&[99.0], &negatives, 0.0), 0.0);
    }

    #[test]
    fn auc_of_perfect_random_and_inverted_rankings() {
        assert_eq!(roc_auc(&[0.9, 0.8], &[0.1, 0.2]), 1.0);
        assert_eq!(roc_auc(&[0.1, 0.2], &[0.9, 0.8]), 0.0);
        assert_eq!(roc_auc(&[0.5, 0.5], &[0.5, 0.5]), 0.5);
        assert!((roc_auc(&[0.3, 0.7], &[0.5]) - 0.5).abs() < 1e-12);
    }
}
