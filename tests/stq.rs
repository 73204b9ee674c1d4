//! Search-Then-Query against an O(N²) brute force on 2,000 points.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use unitedvln::stq::{search_then_query, StqParams};

fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

#[test]
fn stq_matches_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    // Clustered surfaces plus scattered outliers, so both the search and the densities matter.
    let mut pts: Vec<[f32; 3]> = Vec::new();
    for c in 0..8 {
        let centre = [rng.random_range(-2.0..2.0), rng.random_range(0.0..2.0), rng.random_range(-2.0..2.0)];
        let spread = 0.05 + 0.05 * c as f32;
        for _ in 0..230 {
            pts.push([0, 1, 2].map(|k| centre[k] + spread * (rng.random::<f32>() - 0.5)));
        }
    }
    while pts.len() < 2000 {
        pts.push([rng.random_range(-3.0..3.0), rng.random_range(-1.0..3.0), rng.random_range(-3.0..3.0)]);
    }
    let params = StqParams::default();
    let got = search_then_query(&pts, &params);

    // Occupancy: voxel counts, centres of voxels with enough points.
    let s = params.voxel;
    let key = |p: &[f32; 3]| [0, 1, 2].map(|k| (p[k] as f64 / s).floor() as i64);
    let mut keys: Vec<[i64; 3]> = pts.iter().map(key).collect();
    keys.sort();
    let mut centres = Vec::new();
    let mut i = 0;
    while i < keys.len() {
        let mut j = i;
        while j < keys.len() && keys[j] == keys[i] {
            j += 1;
        }
        if (j - i) as u32 >= params.occupancy_min_points {
            centres.push(keys[i].map(|v| ((v as f64 + 0.5) * s) as f32));
        }
        i = j;
    }
    let eps2 = (params.epsilon * params.epsilon) as f32;
    let searched: Vec<usize> = (0..pts.len())
        .filter(|&i| centres.iter().map(|c| d2(&pts[i], c)).fold(f32::INFINITY, f32::min) < eps2)
        .collect();
    assert!(searched.len() > 1000 && searched.len() < 2000, "the search drops the outliers: {}", searched.len());
    assert_eq!(got.searched, searched.len());

    // K nearest among the searched points, by brute force.
    let k = params.k;
    let mut dens = vec![0f32; searched.len()];
    let mut nbrs = vec![Vec::new(); searched.len()];
    for (a, &i) in searched.iter().enumerate() {
        let mut d: Vec<(f32, usize)> =
            searched.iter().enumerate().filter(|&(b, _)| b != a).map(|(b, &j)| (d2(&pts[i], &pts[j]), b)).collect();
        d.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        d.truncate(k);
        dens[a] = (1.0 / d.iter().map(|&(q, _)| (q as f64).sqrt()).sum::<f64>()) as f32;
        nbrs[a] = d.iter().map(|&(_, b)| b).collect();
    }
    let mut sorted = dens.clone();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let threshold = sorted[((params.density_quantile) * (sorted.len() - 1) as f64).floor() as usize];
    assert!((got.threshold - threshold).abs() <= 1e-5 * threshold);
    let mut want = Vec::new();
    for (a, &i) in searched.iter().enumerate() {
        let dense = dens[a] >= threshold;
        let peak = nbrs[a].iter().all(|&b| dens[a] >= dens[b]);
        if dense || peak {
            want.push((i, dens[a], dense, peak));
        }
    }
    assert_eq!(got.keep, want.iter().map(|w| w.0).collect::<Vec<_>>());
    for (n, w) in want.iter().enumerate() {
        assert!((got.density[n] - w.1).abs() <= 1e-5 * w.1, "density of point {}", w.0);
        assert_eq!((got.dense[n], got.peak[n]), (w.2, w.3), "flags of point {}", w.0);
    }
    let (nd, np) = (want.iter().filter(|w| w.2).count(), want.iter().filter(|w| w.3).count());
    assert!(nd > 100 && np > 10, "both selections are exercised: {nd} dense, {np} peaks");
}
