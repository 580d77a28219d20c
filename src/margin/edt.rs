//! Exact Euclidean distance transform with a nearest-point (feature) map, by the separable
//! lower-envelope algorithm of Felzenszwalb & Huttenlocher (2012), carrying the argmin
//! through the passes. Works with anisotropic spacing.

use rayon::prelude::*;

pub const NO_FEATURE: u32 = u32::MAX;

/// Squared distance (mm²) from every voxel centre to the nearest set voxel centre of `mask`,
/// and the linear index of that voxel (`NO_FEATURE` when the mask is empty).
pub fn edt_with_features(mask: &[u8], dims: [usize; 3], spacing_mm: [f64; 3]) -> (Vec<f64>, Vec<u32>) {
    let n = dims[0] * dims[1] * dims[2];
    assert_eq!(mask.len(), n, "mask size must match dims");
    let mut d2: Vec<f64> = mask.iter().map(|&m| if m != 0 { 0.0 } else { f64::INFINITY }).collect();
    let mut feat: Vec<u32> = (0..n).map(|i| if mask[i] != 0 { i as u32 } else { NO_FEATURE }).collect();
    let strides = [1usize, dims[0], dims[0] * dims[1]];
    for axis in 0..3 {
        let len = dims[axis];
        let s = strides[axis];
        let (o1, o2) = match axis {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        let lines: Vec<usize> = (0..dims[o1] * dims[o2])
            .map(|l| (l % dims[o1]) * strides[o1] + (l / dims[o1]) * strides[o2])
            .collect();
        let h2 = spacing_mm[axis] * spacing_mm[axis];
        let results: Vec<(Vec<f64>, Vec<u32>)> = lines
            .par_iter()
            .map(|&start| {
                let f: Vec<f64> = (0..len).map(|q| d2[start + q * s]).collect();
                let fe: Vec<u32> = (0..len).map(|q| feat[start + q * s]).collect();
                transform_1d(&f, &fe, h2)
            })
            .collect();
        for (&start, (df, ff)) in lines.iter().zip(results) {
            for q in 0..len {
                d2[start + q * s] = df[q];
                feat[start + q * s] = ff[q];
            }
        }
    }
    (d2, feat)
}

/// d[q] = min_p f[p] + h2 (q − p)², with the feature of the minimising p.
fn transform_1d(f: &[f64], fe: &[u32], h2: f64) -> (Vec<f64>, Vec<u32>) {
    let n = f.len();
    let mut d = vec![f64::INFINITY; n];
    let mut feat = vec![NO_FEATURE; n];
    let mut v: Vec<usize> = Vec::with_capacity(n);
    let mut z: Vec<f64> = Vec::with_capacity(n + 1);
    for q in 0..n {
        if !f[q].is_finite() {
            continue;
        }
        loop {
            match v.last() {
                None => {
                    v.push(q);
                    z.clear();
                    z.push(f64::NEG_INFINITY);
                    break;
                }
                Some(&p) => {
                    // Intersection of parabolas from p and q (in index units).
                    let sx = ((f[q] / h2 + (q * q) as f64) - (f[p] / h2 + (p * p) as f64)) / (2.0 * (q as f64 - p as f64));
                    if sx <= *z.last().unwrap_or(&f64::NEG_INFINITY) {
                        v.pop();
                        z.pop();
                        if v.is_empty() {
                            continue;
                        }
                    } else {
                        v.push(q);
                        z.push(sx);
                        break;
                    }
                }
            }
        }
    }
    if v.is_empty() {
        return (d, feat);
    }
    z.push(f64::INFINITY);
    let mut k = 0;
    for q in 0..n {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let p = v[k];
        let dq = q as f64 - p as f64;
        d[q] = f[p] + h2 * dq * dq;
        feat[q] = fe[p];
    }
    (d, feat)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn matches_brute_force_on_random_sparse_masks() {
        let dims = [13, 9, 7];
        let sp = [0.4, 0.7, 1.1];
        let n = dims[0] * dims[1] * dims[2];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..5 {
            let mask: Vec<u8> = (0..n).map(|_| (rng.random::<f64>() < 0.03) as u8).collect();
            let (d2, feat) = edt_with_features(&mask, dims, sp);
            let pos = |i: usize| {
                let x = i % dims[0];
                let y = (i / dims[0]) % dims[1];
                let z = i / (dims[0] * dims[1]);
                [x as f64 * sp[0], y as f64 * sp[1], z as f64 * sp[2]]
            };
            let dist2 = |a: [f64; 3], b: [f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>();
            for q in 0..n {
                let best = (0..n).filter(|&p| mask[p] != 0).map(|p| dist2(pos(p), pos(q))).fold(f64::INFINITY, f64::min);
                assert!((d2[q] - best).abs() < 1e-9, "voxel {q}: {} vs {best}", d2[q]);
                if best.is_finite() {
                    assert_eq!(mask[feat[q] as usize], 1);
                    assert!((dist2(pos(feat[q] as usize), pos(q)) - best).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn empty_mask_gives_infinite_distance() {
        let (d2, feat) = edt_with_features(&[0; 8], [2, 2, 2], [1.0; 3]);
        assert!(d2.iter().all(|d| d.is_infinite()));
        assert!(feat.iter().all(|&f| f == NO_FEATURE));
    }
}
