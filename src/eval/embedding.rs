//! A 2-D t-SNE embedding of the features the classifier reads (the paper's Fig. 5).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// The embedded points and, for each, its row in the input.
pub struct Embedding {
    pub points: Vec<[f64; 2]>,
    pub rows: Vec<usize>,
}

/// The smallest sample count t-SNE is run on (perplexity must stay below a third of it).
pub const MIN_POINTS: usize = 10;

/// Embeds at most `max_points` of `features` (a class-stratified sample when there are more),
/// seeded so that the same features give the same picture. `None` when there are fewer than
/// [`MIN_POINTS`] rows, or when the features or the embedding are not all finite (a diverged
/// network): no picture rather than a wrong one.
pub fn tsne(
    features: &[Vec<f32>],
    labels: &[usize],
    max_points: usize,
    seed: u64,
) -> Option<Embedding> {
    let rows = stratified_sample(labels, max_points, seed);
    if rows.len() < MIN_POINTS
        || rows
            .iter()
            .any(|&r| features[r].iter().any(|v| !v.is_finite()))
    {
        return None;
    }
    let n = rows.len();
    let samples: Vec<&[f32]> = rows.iter().map(|&r| features[r].as_slice()).collect();
    // The usual 30, lowered so that 3 · perplexity < n as the method needs.
    let perplexity = 30.0f32.min(((n - 1) / 3) as f32 - 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let start: Vec<f32> = (0..2 * n)
        .map(|_| {
            let x: f32 = StandardNormal.sample(&mut rng);
            1e-4 * x
        })
        .collect();
    let mut tsne = bhtsne::tSNE::<f32, &[f32], 2>::new(&samples);
    tsne.perplexity(perplexity)
        .epochs(1000)
        .initial_embedding(start)
        .barnes_hut(0.5, |a, b| {
            a.iter()
                .zip(b.iter())
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f32>()
                .sqrt()
        });
    let points: Vec<[f64; 2]> = tsne
        .embedding()
        .chunks(2)
        .map(|p| [p[0] as f64, p[1] as f64])
        .collect();
    points
        .iter()
        .flatten()
        .all(|v| v.is_finite())
        .then_some(Embedding { points, rows })
}

/// Up to `max` row indices, every class keeping its share (at least one row each), in
/// ascending order.
fn stratified_sample(labels: &[usize], max: usize, seed: u64) -> Vec<usize> {
    if labels.len() <= max {
        return (0..labels.len()).collect();
    }
    let classes = labels.iter().max().map_or(0, |&m| m + 1);
    let mut by_class = vec![Vec::new(); classes];
    for (row, &l) in labels.iter().enumerate() {
        by_class[l].push(row);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(max);
    for mut rows in by_class {
        let keep = ((rows.len() * max) / labels.len()).max(1).min(rows.len());
        // A partial Fisher–Yates shuffle picks `keep` rows uniformly.
        for i in 0..keep {
            let j = rng.random_range(i..rows.len());
            rows.swap(i, j);
        }
        out.extend_from_slice(&rows[..keep]);
    }
    out.sort_unstable();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_keeps_every_class_and_the_budget() {
        let labels: Vec<usize> = (0..1000).map(|i| if i < 990 { 0 } else { 1 }).collect();
        let rows = stratified_sample(&labels, 100, 3);
        assert!(rows.len() <= 100);
        assert!(rows.iter().any(|&r| labels[r] == 1));
        assert_eq!(rows, stratified_sample(&labels, 100, 3));
        assert_eq!(stratified_sample(&labels[..50], 100, 3).len(), 50);
    }

    #[test]
    fn identical_or_non_finite_features_give_no_embedding_rather_than_garbage() {
        let labels: Vec<usize> = (0..30).map(|i| i % 3).collect();
        let same = vec![vec![1.0f32; 4]; 30];
        if let Some(e) = tsne(&same, &labels, 100, 1) {
            assert!(e.points.iter().flatten().all(|v| v.is_finite()));
        }
        let mut bad = same.clone();
        bad[3][1] = f32::NAN;
        assert!(tsne(&bad, &labels, 100, 1).is_none());
    }

    #[test]
    fn separated_clusters_stay_separated() {
        // Two tight clusters far apart in 8-D must land apart in 2-D.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (features, labels): (Vec<Vec<f32>>, Vec<usize>) = (0..60)
            .map(|i| {
                let class = i % 2;
                let row = (0..8)
                    .map(|_| 10.0 * class as f32 + rng.random_range(-0.5..0.5))
                    .collect();
                (row, class)
            })
            .unzip();
        let e = tsne(&features, &labels, 1000, 5).expect("enough points");
        let centre = |class: usize| {
            let pts: Vec<&[f64; 2]> = e
                .points
                .iter()
                .zip(&e.rows)
                .filter(|&(_, &r)| labels[r] == class)
                .map(|(p, _)| p)
                .collect();
            let n = pts.len() as f64;
            [
                pts.iter().map(|p| p[0]).sum::<f64>() / n,
                pts.iter().map(|p| p[1]).sum::<f64>() / n,
            ]
        };
        let spread = |class: usize| {
            let c = centre(class);
            e.points
                .iter()
                .zip(&e.rows)
                .filter(|&(_, &r)| labels[r] == class)
                .map(|(p, _)| ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt())
                .fold(0.0, f64::max)
        };
        let (a, b) = (centre(0), centre(1));
        let gap = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        assert!(gap > 2.0 * spread(0).max(spread(1)), "gap {gap}");
        assert!(tsne(&features[..5], &labels[..5], 1000, 5).is_none());
    }
}
