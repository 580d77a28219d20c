//! Margin growth (paper II-E). Start with the analysed shell = the 26-connected ring around
//! the tumor. Repeat: compute the overall risk r (II-C); stop when its one-sided 95 % upper
//! bound is ≤ α (default; or r itself ≤ α); otherwise move the top fraction f = f_max·(r − α)/(1 − α) (at least one
//! voxel) of the shell, ranked by point risk (II-D; variable margin) or by Euclidean distance
//! (uniform margin), into the margin and update the shell incrementally.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::MarginError;
use crate::margin::bricks::{Bricks, HitTest, Memo, Misses};
use crate::margin::risk::{upper_bound_95, Criterion, NearestRule, RiskModel};
use crate::margin::{neighbours26, Roi};
use crate::math::Point3;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Ranked by point risk (Mahalanobis distance under the ensemble).
    Variable,
    /// Ranked by Euclidean distance to the tumor.
    Uniform,
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Method::Variable => "variable",
            Method::Uniform => "uniform",
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GrowOptions {
    /// Risk tolerance α: the accepted probability of a positive margin.
    pub alpha: f64,
    /// f_max, the largest fraction of the shell moved in one iteration.
    pub f_max: f64,
    /// Stop when the one-sided 95 % Clopper–Pearson upper bound of the risk is ≤ α (default),
    /// instead of the estimate itself.
    pub stop_on_upper_bound: bool,
    /// What counts as leaving tumor behind (default: the physical, surface criterion).
    pub criterion: Criterion,
    /// Tumor point used for the Mahalanobis distance.
    pub nearest_rule: NearestRule,
    pub max_iterations: usize,
    /// What the transfer fraction f is a fraction of.
    pub transfer_base: TransferBase,
}

/// The set whose size, times f, gives the number of voxels moved per iteration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransferBase {
    /// The whole analysed shell (the paper). While r = 1 this moves f_max of the shell per
    /// iteration wherever the risk is, thickening the margin where the error is small.
    Shell,
    /// The shell voxels at risk: those that land inside the tumor under at least one of the
    /// first 1024 members, plus each hitting member's first hit. The voxels moved are still
    /// the riskiest of the whole shell; only their number changes.
    AtRisk,
}

impl Default for GrowOptions {
    fn default() -> Self {
        Self { alpha: 0.01, f_max: 0.8, stop_on_upper_bound: true, criterion: Criterion::Surface, nearest_rule: NearestRule::Mahalanobis, max_iterations: 5000, transfer_base: TransferBase::AtRisk }
    }
}

/// One row of `iterations.csv`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IterationLog {
    pub iteration: usize,
    pub shell_voxels: usize,
    pub margin_voxels: usize,
    pub risk: f64,
    pub risk_upper: f64,
    pub moved: usize,
}

/// The grown margin and how it was grown.
#[derive(Debug, Clone)]
pub struct GrowResult {
    pub method: Method,
    /// Margin voxels (1) on the ROI grid (tumor excluded).
    pub margin: Vec<u8>,
    /// The final analysed shell (linear ROI indices).
    pub shell: Vec<u32>,
    pub log: Vec<IterationLog>,
    pub hits: usize,
    pub n_members: usize,
    pub risk: f64,
    pub risk_upper: f64,
    /// Mahalanobis distance (not squared) of every final-shell voxel.
    pub shell_mahalanobis: Vec<f64>,
    pub seconds: f64,
}

const FREE: u8 = 0;
const TUMOR: u8 = 1;
const MARGIN: u8 = 2;
const SHELL: u8 = 3;

/// Overall risk of a shell (fast path), as the number of hitting members.
pub fn overall_hits(roi: &Roi, model: &RiskModel, shell: &[u32], criterion: Criterion) -> usize {
    let (centre, _) = roi.bounding_ball();
    let bricks = bricks_of(roi, shell);
    let lookup = roi.tumor_lookup();
    let test = HitTest::new(&lookup, criterion, &model.affines).with_fields(&model.fields);
    let bounds = test.displacement_bounds(&centre, bricks.enclosing_radius(&centre) + test.offset_radius);
    let slack = test.slack;
    (0..model.len()).into_par_iter().filter(|&i| test.first_hit(&bricks, i, bounds[i] + slack).is_some()).count()
}

/// Per-member displacement bounds over a ball around the ROI centre, recomputed (with 1 mm
/// to spare) only when the shell outgrows the ball.
struct Reach {
    centre: Point3,
    radius: f64,
    bounds: Vec<f64>,
}

impl Reach {
    fn cover(&mut self, test: &HitTest, needed: f64) {
        if needed > self.radius {
            self.radius = needed + 1.0;
            self.bounds = test.displacement_bounds(&self.centre, self.radius);
        }
    }
}

fn bricks_of(roi: &Roi, voxels: &[u32]) -> Bricks {
    let mut b = Bricks::new(roi.spacing_mm, roi.bounding_ball().0);
    for &v in voxels {
        b.insert(roi.geometry.unlinear(v as usize), v, roi.geometry.world_of(v as usize), roi.dist_mm[v as usize]);
    }
    b.refresh();
    b
}

/// Members used to estimate which shell voxels are at risk (see [`TransferBase::AtRisk`]).
pub const AT_RISK_SAMPLE: usize = 1024;

/// Initial analysed shell: voxels 26-adjacent to `solid` (tumor ∪ margin) and not in it, in
/// index order. Only the solid's bounding box grown by one voxel is visited, slice by slice in
/// parallel.
pub fn shell_of(roi: &Roi, solid: &[u8]) -> Result<Vec<u32>, MarginError> {
    let nb = neighbours26();
    let dims = roi.geometry.dims;
    let (mut lo, mut hi) = (dims, [0usize; 3]);
    for (idx, _) in solid.iter().enumerate().filter(|(_, &s)| s != 0) {
        let c = roi.geometry.unlinear(idx);
        for a in 0..3 {
            lo[a] = lo[a].min(c[a]);
            hi[a] = hi[a].max(c[a]);
        }
    }
    if lo[0] > hi[0] {
        return Ok(Vec::new());
    }
    for a in 0..3 {
        lo[a] = lo[a].saturating_sub(1);
        hi[a] = (hi[a] + 1).min(dims[a] - 1);
    }
    let slices: Vec<Result<Vec<u32>, MarginError>> = (lo[2]..=hi[2])
        .into_par_iter()
        .map(|k| {
            let mut out = Vec::new();
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    let idx = roi.geometry.linear(i, j, k);
                    if solid[idx] != 0 {
                        continue;
                    }
                    let touches = nb.iter().any(|o| {
                        let (a, b, c) = (i as i64 + o[0], j as i64 + o[1], k as i64 + o[2]);
                        a >= 0 && b >= 0 && c >= 0 && (a as usize) < dims[0] && (b as usize) < dims[1] && (c as usize) < dims[2]
                            && solid[roi.geometry.linear(a as usize, b as usize, c as usize)] != 0
                    });
                    if touches {
                        if roi.on_border(idx) {
                            return Err(MarginError::RoiExhausted { iterations: 0, risk: f64::NAN, padding_mm: roi.padding_mm });
                        }
                        out.push(idx as u32);
                    }
                }
            }
            Ok(out)
        })
        .collect();
    let mut out = Vec::new();
    for s in slices {
        out.extend(s?);
    }
    Ok(out)
}

/// A shell voxel with its ranking key.
#[derive(Clone, Copy)]
struct Entry {
    key: f64,
    idx: u32,
    at_risk: bool,
}

/// Grow a margin by `method` until the overall risk under `model` is at most α. `progress`
/// sees each iteration's overall risk; a `Break` stops the growth with
/// [`MarginError::Cancelled`].
///
/// The overall risk is evaluated incrementally and exactly: a member that hit a shell voxel
/// still hits while that voxel stays in the shell; a member that hit nothing can only hit
/// the voxels added since; only members whose hit voxel moved into the margin rescan the
/// whole shell (sorted by distance to the tumor, stopping at the member's reach).
pub fn grow(roi: &Roi, model: &RiskModel, method: Method, opts: &GrowOptions, progress: Option<&(dyn Fn(f64) -> ControlFlow<()> + Sync)>) -> Result<GrowResult, MarginError> {
    grow_with(roi, model, method, opts, progress, &GrowCache::new(roi, opts))
}

const UNKNOWN: u8 = 0;
const AT_RISK: u8 = 1;
const NOT_AT_RISK: u8 = 2;

/// What growths on one working grid under one ensemble share: whether each voxel is at risk
/// ([`TransferBase::AtRisk`]: it lands inside the tumor under one of the first
/// [`AT_RISK_SAMPLE`] members) and its squared Mahalanobis distance (the variable ranking key,
/// and the point risk of every final-shell voxel, whichever the method). Both are properties
/// of the voxel, the ensemble, the nearest rule and the criterion alone, so margins grown for
/// several α or both methods compute each once. Under deformed members it also keeps, per
/// member, the voxels its test proved misses (a pure function of the member and the voxel: a
/// member whose hit moves into the margin is searched again without testing them again, in
/// this growth or the next). Use a cache with one model only.
pub struct GrowCache {
    at_risk: Vec<AtomicU8>,
    /// Per member (made by the first growth under deformed members): its proven misses.
    misses: std::sync::OnceLock<Vec<std::sync::Mutex<Misses>>>,
    /// f64 bits of the squared Mahalanobis key; NaN bits: not yet known.
    keys: Vec<AtomicU64>,
    rule: NearestRule,
    criterion: Criterion,
}

impl GrowCache {
    pub fn new(roi: &Roi, opts: &GrowOptions) -> Self {
        let n = roi.tumor.len();
        Self {
            at_risk: (0..n).map(|_| AtomicU8::new(UNKNOWN)).collect(),
            misses: std::sync::OnceLock::new(),
            keys: (0..n).map(|_| AtomicU64::new(f64::NAN.to_bits())).collect(),
            rule: opts.nearest_rule,
            criterion: opts.criterion,
        }
    }
}

/// [`grow`] with a cache shared with other growths under the same model.
pub fn grow_with(roi: &Roi, model: &RiskModel, method: Method, opts: &GrowOptions, progress: Option<&(dyn Fn(f64) -> ControlFlow<()> + Sync)>, cache: &GrowCache) -> Result<GrowResult, MarginError> {
    if cache.rule != opts.nearest_rule || cache.criterion != opts.criterion || cache.keys.len() != roi.tumor.len() {
        return Err(MarginError::Invalid("a growth cache was made for another rule, criterion or grid".into()));
    }
    super::validate_alpha(opts.alpha)?;
    if model.is_empty() {
        return Err(MarginError::Invalid("the ensemble has no members".into()));
    }
    if !(opts.f_max > 0.0 && opts.f_max <= 1.0) {
        return Err(MarginError::Invalid(format!("f_max = {} must be in (0, 1]", opts.f_max)));
    }
    let start = Instant::now();
    let n = model.len();
    let lookup = roi.tumor_lookup();
    let need_at_risk = opts.transfer_base == TransferBase::AtRisk;
    let test = HitTest::new(&lookup, opts.criterion, &model.affines).with_fields(&model.fields);
    let slack = test.slack;
    let misses = test.deformed().then(|| cache.misses.get_or_init(|| (0..n).map(|_| std::sync::Mutex::new(Misses::default())).collect())).filter(|m| m.len() == n);
    // Member i's memo, locked (one member per task: never contended within a growth).
    let memo_of = |i: usize| misses.map(|m| m[i].lock().unwrap_or_else(|e| e.into_inner()));
    let grow_mm = roi.footprint_growth(opts.criterion);
    // A voxel's squared Mahalanobis key, computed once per cache (a function of the voxel,
    // the model, the rule and the criterion).
    let mahalanobis_d2 = |idx: u32| {
        let slot = &cache.keys[idx as usize];
        let known = f64::from_bits(slot.load(Ordering::Relaxed));
        if known.is_nan() {
            let k = roi.mahalanobis_d2(model, idx as usize, opts.nearest_rule, grow_mm);
            slot.store(k.to_bits(), Ordering::Relaxed);
            k
        } else {
            known
        }
    };
    let key_of = |idx: u32| match method {
        Method::Variable => mahalanobis_d2(idx),
        Method::Uniform => roi.dist_mm[idx as usize],
    };
    // Seconds spent on the at-risk sample, the ranking keys, the members' scans, the shell's
    // upkeep (logged at debug level).
    let mut spent = [0.0f64; 4];
    // Ranking keys and whether each voxel is at risk, for voxels the cache does not know.
    let entries_of = |voxels: &[u32], bricks: &Bricks, bounds: &[f64], spent: &mut [f64; 4]| -> Vec<Entry> {
        let t = Instant::now();
        if need_at_risk {
            let unknown: Vec<u32> = voxels.iter().copied().filter(|&v| cache.at_risk[v as usize].load(Ordering::Relaxed) == UNKNOWN).collect();
            if !unknown.is_empty() {
                let own;
                let search = if unknown.len() == voxels.len() {
                    bricks
                } else {
                    own = bricks_of(roi, &unknown);
                    &own
                };
                // A voxel another member already put at risk needs no test (the set is the
                // same whatever the order).
                let known = |v: u32| cache.at_risk[v as usize].load(Ordering::Relaxed) == AT_RISK;
                (0..n.min(AT_RISK_SAMPLE)).into_par_iter().for_each(|i| {
                    let mut lock = memo_of(i);
                    for v in test.hits_except_remembering(search, i, bounds[i] + slack, known, lock.as_deref_mut()) {
                        cache.at_risk[v as usize].store(AT_RISK, Ordering::Relaxed);
                    }
                });
                for &v in &unknown {
                    let _ = cache.at_risk[v as usize].compare_exchange(UNKNOWN, NOT_AT_RISK, Ordering::Relaxed, Ordering::Relaxed);
                }
            }
        }
        spent[0] += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut e: Vec<Entry> = voxels.par_iter().map(|&idx| Entry { key: key_of(idx), idx, at_risk: cache.at_risk[idx as usize].load(Ordering::Relaxed) == AT_RISK }).collect();
        sort_entries(&mut e);
        spent[1] += t.elapsed().as_secs_f64();
        e
    };

    let mut state: Vec<u8> = roi.tumor.iter().map(|&t| if t != 0 { TUMOR } else { FREE }).collect();
    let shell0 = shell_of(roi, &roi.tumor)?;
    for &s in &shell0 {
        state[s as usize] = SHELL;
    }
    let mut reach = Reach { centre: roi.bounding_ball().0, radius: -1.0, bounds: Vec::new() };
    let mut shell_bricks = bricks_of(roi, &shell0);
    reach.cover(&test, shell_bricks.enclosing_radius(&reach.centre) + test.offset_radius);
    // The voxels added since the last scan, in bricks; `None` in the first iteration, where
    // they are the whole shell (`shell_bricks`, not built twice).
    let mut fresh_bricks: Option<Bricks> = None;
    let mut shell: Vec<Entry> = entries_of(&shell0, &shell_bricks, &reach.bounds, &mut spent);
    let mut member_hit: Vec<Option<u32>> = vec![None; n];
    // Per member, the shell bricks its rescans proved free of hits (see `Memo`).
    let mut proven: Vec<Vec<u32>> = vec![Vec::new(); n];
    // hit_stamp[v] == iteration + 1: some member's recorded hit is v in this iteration.
    let mut hit_stamp: Vec<u32> = vec![0; state.len()];
    let mut margin_voxels = 0usize;
    let mut log = Vec::new();
    let nb = neighbours26();
    let mut iteration = 0usize;
    loop {
        // II-C: overall risk, incrementally.
        let bounds = &reach.bounds;
        // A scan remembers what the member's earlier scans proved (its shell bricks free of
        // hits, its deformed misses): the same first hit, found without testing again.
        let scan = |i: usize, bricks: &Bricks, proven: Option<&mut Vec<u32>>| {
            let mut lock = memo_of(i);
            test.first_hit_remembering(bricks, i, bounds[i] + slack, Memo { bricks: proven, voxels: lock.as_deref_mut() }).map(|h| h.1)
        };
        // A member whose reach falls short of every new voxel cannot hit one (the search
        // would stop at its first brick; skipping it here saves the call).
        let new_bricks = fresh_bricks.as_ref().unwrap_or(&shell_bricks);
        let fresh_min = new_bricks.min_d();
        let t = Instant::now();
        member_hit.par_iter_mut().zip(proven.par_iter_mut()).enumerate().for_each(|(i, (h, proven))| match *h {
            Some(v) if state[v as usize] == SHELL => {}
            Some(_) => *h = scan(i, &shell_bricks, Some(proven)),
            None if bounds[i] + slack < fresh_min => {}
            None => *h = scan(i, new_bricks, None),
        });
        spent[2] += t.elapsed().as_secs_f64();
        let hits = member_hit.iter().filter(|h| h.is_some()).count();
        let risk = hits as f64 / n as f64;
        let upper = upper_bound_95(hits, n);
        let mut row = IterationLog { iteration, shell_voxels: shell.len(), margin_voxels, risk, risk_upper: upper, moved: 0 };
        // The caller sees each iteration's risk and may stop the growth (a few ms each).
        if progress.is_some_and(|p| p(risk).is_break()) {
            return Err(MarginError::Cancelled { iterations: iteration });
        }
        let done = if opts.stop_on_upper_bound { upper <= opts.alpha } else { risk <= opts.alpha };
        if done {
            tracing::debug!("{method} growth: at-risk sample {:.3} s, keys {:.3} s, scans {:.3} s, upkeep {:.3} s over {iteration} iterations", spent[0], spent[1], spent[2], spent[3]);
            log.push(row);
            let margin: Vec<u8> = state.iter().map(|&s| (s == MARGIN) as u8).collect();
            let idx: Vec<u32> = shell.iter().map(|e| e.idx).collect();
            // The variable margin's keys are these distances already.
            let shell_mahalanobis = match method {
                Method::Variable => shell.iter().map(|e| e.key.sqrt()).collect(),
                Method::Uniform => idx.par_iter().map(|&i| mahalanobis_d2(i).sqrt()).collect(),
            };
            return Ok(GrowResult { method, margin, shell: idx, log, hits, n_members: n, risk, risk_upper: upper, shell_mahalanobis, seconds: start.elapsed().as_secs_f64() });
        }
        if iteration >= opts.max_iterations {
            return Err(MarginError::NoConvergence { iterations: iteration, risk, alpha: opts.alpha });
        }
        // II-E: move the riskiest voxels (II-D ranking).
        let t = Instant::now();
        let stamp = iteration as u32 + 1;
        for &v in member_hit.iter().flatten() {
            hit_stamp[v as usize] = stamp;
        }
        let is_hit = |v: u32| hit_stamp[v as usize] == stamp;
        // f decays linearly as the quantity the loop stops on (the upper bound, or the
        // estimate) nears α.
        let stop_on = if opts.stop_on_upper_bound { upper } else { risk };
        let f = opts.f_max * (stop_on - opts.alpha).max(0.0) / (1.0 - opts.alpha);
        let base = match opts.transfer_base {
            TransferBase::Shell => shell.len(),
            TransferBase::AtRisk => shell.iter().filter(|e| e.at_risk || is_hit(e.idx)).count(),
        };
        // `shell` is kept sorted riskiest first: smallest key, ties by index.
        // Progress guarantee: move at least down to the riskiest voxel that some hitting
        // member lands in the tumor, so every iteration covers a voxel that caused a hit.
        let deepest_needed = shell.iter().position(|e| is_hit(e.idx)).map_or(1, |p| p + 1);
        let mut m = ((f * base as f64).ceil() as usize).max(deepest_needed).clamp(1, shell.len());
        // Exact ties move together (whole distance layers for the uniform margin).
        while m < shell.len() && shell[m].key == shell[m - 1].key {
            m += 1;
        }
        let moved: Vec<u32> = shell[..m].iter().map(|e| e.idx).collect();
        shell.drain(..m);
        for &v in &moved {
            state[v as usize] = MARGIN;
        }
        margin_voxels += moved.len();
        let mut fresh = Vec::new();
        for &v in &moved {
            let [i, j, k] = roi.geometry.unlinear(v as usize);
            for o in &nb {
                // Moved voxels are never on the border (border shell voxels stop the growth),
                // so all neighbours are inside the grid.
                let u = roi.geometry.linear((i as i64 + o[0]) as usize, (j as i64 + o[1]) as usize, (k as i64 + o[2]) as usize);
                if state[u] == FREE {
                    if roi.on_border(u) {
                        return Err(MarginError::RoiExhausted { iterations: iteration + 1, risk, padding_mm: roi.padding_mm });
                    }
                    state[u] = SHELL;
                    fresh.push(u as u32);
                }
            }
        }
        shell_bricks.remove_where(moved.iter().map(|&v| roi.geometry.unlinear(v as usize)), |v| state[v as usize] == MARGIN);
        for &u in &fresh {
            shell_bricks.insert(roi.geometry.unlinear(u as usize), u, roi.geometry.world_of(u as usize), roi.dist_mm[u as usize]);
        }
        shell_bricks.refresh();
        reach.cover(&test, shell_bricks.enclosing_radius(&reach.centre) + test.offset_radius);
        let added_bricks = bricks_of(roi, &fresh);
        spent[3] += t.elapsed().as_secs_f64();
        let added = entries_of(&fresh, &added_bricks, &reach.bounds, &mut spent);
        fresh_bricks = Some(added_bricks);
        shell = merge_sorted(std::mem::take(&mut shell), added);
        row.moved = m;
        log.push(row);
        iteration += 1;
    }
}

fn entry_order(a: &Entry, b: &Entry) -> std::cmp::Ordering {
    a.key.total_cmp(&b.key).then(a.idx.cmp(&b.idx))
}

fn sort_entries(v: &mut [Entry]) {
    v.par_sort_unstable_by(entry_order);
}

fn merge_sorted(a: Vec<Entry>, b: Vec<Entry>) -> Vec<Entry> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        if entry_order(&a[i], &b[j]) != std::cmp::Ordering::Greater {
            out.push(a[i]);
            i += 1;
        } else {
            out.push(b[j]);
            j += 1;
        }
    }
    out.extend_from_slice(&a[i..]);
    out.extend_from_slice(&b[j..]);
    out
}

/// Overall risk of an existing margin (tumor ∪ margin on the ROI grid) under `model`.
pub fn risk_of_margin(roi: &Roi, model: &RiskModel, margin: &[u8], criterion: Criterion) -> Result<(usize, usize), MarginError> {
    let solid: Vec<u8> = roi.tumor.iter().zip(margin).map(|(&t, &m)| (t != 0 || m != 0) as u8).collect();
    let shell = shell_of(roi, &solid)?;
    Ok((overall_hits(roi, model, &shell, criterion), model.len()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::margin::risk::{count_hits_brute_force, voxel_hits_brute_force, TumorLookup};
    use crate::margin::bricks::displacement_bounds;
    use crate::math::{Iso3, Vector3};
    use crate::registration::ensemble::affine12;
    use crate::volume::Geometry;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// A ball tumor of `radius` mm centred in a cube grid.
    fn ball_roi(radius: f64, spacing: f64, pad: f64) -> Roi {
        let half = radius + pad;
        let n = (2.0 * half / spacing).ceil() as usize + 1;
        let g = Geometry::axis_aligned([n, n, n], Point3::new(-half, -half, -half), spacing).unwrap();
        let tumor: Vec<u8> = (0..g.len()).map(|i| (g.world_of(i).coords.norm() <= radius) as u8).collect();
        let kidney = vec![1u8; g.len()];
        Roi::from_grid(g, tumor, kidney, pad)
    }

    fn translations(ts: &[Vector3]) -> RiskModel {
        // E_i = translation by -t  => true = displayed + t.
        let aff = ts.iter().map(|t| affine12(&Iso3::translation(t.x, t.y, t.z))).collect();
        RiskModel::new(aff, 0.4f64.powi(2) / 12.0)
    }

    /// Translations of sd `xy` along x and y and `z` along z (n members, drawn from `seed`).
    fn anisotropic(n: usize, seed: u64, xy: f64, z: f64) -> RiskModel {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (a, b) = (Normal::new(0.0, xy).unwrap(), Normal::new(0.0, z).unwrap());
        let ts: Vec<Vector3> = (0..n).map(|_| Vector3::new(a.sample(&mut rng), a.sample(&mut rng), b.sample(&mut rng))).collect();
        translations(&ts)
    }

    /// Extent of tumor ∪ margin from the centre along a direction, minus the tumor's.
    fn thickness_along(roi: &Roi, margin: &[u8], dir: Vector3) -> f64 {
        let mut t_end = 0.0;
        let mut m_end = 0.0;
        let step = roi.spacing_mm / 4.0;
        let mut s = 0.0;
        while s < 40.0 {
            let p = Point3::origin() + dir * s;
            if let Some(i) = roi.geometry.nearest_voxel(&p) {
                if roi.tumor[i] != 0 {
                    t_end = s;
                }
                if roi.tumor[i] != 0 || margin[i] != 0 {
                    m_end = s;
                }
            }
            s += step;
        }
        m_end - t_end
    }

    #[test]
    fn translation_ensemble_gives_margin_of_that_thickness_along_its_axis_only() {
        let roi = ball_roi(6.0, 0.4, 6.0);
        let d = 2.4;
        let ts: Vec<Vector3> = (0..200).map(|i| Vector3::new(if i % 2 == 0 { d } else { -d }, 0.0, 0.0)).collect();
        let model = translations(&ts);
        let opts = GrowOptions { alpha: 0.05, ..Default::default() };
        let r = grow(&roi, &model, Method::Variable, &opts, None).unwrap();
        assert!(r.risk <= 0.05);
        let along = thickness_along(&roi, &r.margin, Vector3::x());
        let along_neg = thickness_along(&roi, &r.margin, -Vector3::x());
        let across = thickness_along(&roi, &r.margin, Vector3::y());
        let across_z = thickness_along(&roi, &r.margin, Vector3::z());
        assert!((along - d).abs() <= 0.8, "thickness along x {along} vs {d}");
        assert!((along_neg - d).abs() <= 0.8, "thickness along -x {along_neg} vs {d}");
        assert!(across <= 0.8 && across_z <= 0.8, "thickness across {across}, {across_z}");
    }

    #[test]
    fn anisotropic_error_gives_thicker_margin_along_noisy_axis_and_less_volume_than_uniform() {
        let roi = ball_roi(5.0, 0.4, 9.0);
        let model = anisotropic(1000, 11, 0.3, 2.0);
        let opts = GrowOptions { alpha: 0.05, ..Default::default() };
        let var = grow(&roi, &model, Method::Variable, &opts, None).unwrap();
        let uni = grow(&roi, &model, Method::Uniform, &opts, None).unwrap();
        assert!(var.risk <= 0.05 && uni.risk <= 0.05);
        // The incremental risk equals the brute-force risk of the final shell.
        for r in [&var, &uni] {
            let pts: Vec<Point3> = r.shell.iter().map(|&i| roi.geometry.world_of(i as usize)).collect();
            let brute = count_hits_brute_force(&model, &pts, Criterion::Surface, &roi.tumor_lookup());
            assert_eq!(r.hits, brute, "{}", r.method);
            let again = shell_of(&roi, &roi.tumor.iter().zip(&r.margin).map(|(&t, &m)| t | m).collect::<Vec<_>>()).unwrap();
            let mut a = again.clone();
            a.sort_unstable();
            let mut b = r.shell.clone();
            b.sort_unstable();
            assert_eq!(a, b, "incrementally maintained shell equals the recomputed shell");
        }
        let tz = thickness_along(&roi, &var.margin, Vector3::z());
        let tx = thickness_along(&roi, &var.margin, Vector3::x());
        assert!(tz > tx + 1.5, "z thickness {tz} should exceed x thickness {tx}");
        let (vv, vu) = (var.margin.iter().filter(|&&m| m != 0).count(), uni.margin.iter().filter(|&&m| m != 0).count());
        assert!((vv as f64) < 0.8 * vu as f64, "variable {vv} voxels vs uniform {vu}");
        // The uniform margin is (nearly) isotropic.
        let ux = thickness_along(&roi, &uni.margin, Vector3::x());
        let uz = thickness_along(&roi, &uni.margin, Vector3::z());
        assert!((ux - uz).abs() <= 0.8, "uniform {ux} vs {uz}");
    }

    #[test]
    fn growths_sharing_a_cache_in_either_order_equal_fresh_growths_bit_for_bit() {
        // The cache keeps the squared Mahalanobis distance of every voxel it has seen, put
        // there by the variable margin's ranking and by the uniform margin's final-shell point
        // risks alike: every result (margin, shell, risk, point risks) is that of a growth
        // with a cache of its own, whatever ran first, and the point risks are the direct
        // computation's.
        let roi = ball_roi(4.0, 0.5, 8.0);
        let model = anisotropic(400, 5, 0.4, 1.5);
        let at = |alpha| GrowOptions { alpha, ..Default::default() };
        let fresh = |m, a| grow(&roi, &model, m, &at(a), None).unwrap();
        let same = |a: &GrowResult, b: &GrowResult| {
            assert_eq!(a.margin, b.margin, "{}", a.method);
            assert_eq!(a.shell, b.shell, "{}", a.method);
            assert_eq!((a.hits, a.log.len()), (b.hits, b.log.len()), "{}", a.method);
            let bits = |r: &GrowResult| r.shell_mahalanobis.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(a), bits(b), "{}", a.method);
        };
        let runs = [(Method::Variable, 0.1), (Method::Variable, 0.05), (Method::Uniform, 0.1), (Method::Uniform, 0.05)];
        let expected: Vec<GrowResult> = runs.iter().map(|&(m, a)| fresh(m, a)).collect();
        for r in &expected {
            let direct: Vec<u64> = r.shell.iter().map(|&i| roi.mahalanobis_d2(&model, i as usize, NearestRule::Mahalanobis, roi.footprint_growth(Criterion::Surface)).sqrt().to_bits()).collect();
            assert_eq!(r.shell_mahalanobis.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), direct, "{}", r.method);
        }
        for order in [[0, 1, 2, 3], [3, 2, 1, 0]] {
            let cache = GrowCache::new(&roi, &at(0.1));
            for k in order {
                let (m, a) = runs[k];
                same(&grow_with(&roi, &model, m, &at(a), None, &cache).unwrap(), &expected[k]);
            }
        }
    }

    #[test]
    fn mahalanobis_nearest_rule_needs_less_margin_than_euclidean_nearest_under_anisotropic_error() {
        // The brief's synthetic case: error sd (0.5, 0.5, 2) mm, 8 mm tumor, alpha = 0.01.
        let roi = ball_roi(4.0, 0.4, 16.0);
        let model = anisotropic(2000, 21, 0.5, 2.0);
        let vol = |rule| {
            let r = grow(&roi, &model, Method::Variable, &GrowOptions { alpha: 0.01, nearest_rule: rule, ..Default::default() }, None).unwrap();
            assert!(r.risk <= 0.01);
            r.margin.iter().filter(|&&m| m != 0).count() as f64
        };
        let (m, e) = (vol(NearestRule::Mahalanobis), vol(NearestRule::Euclidean));
        eprintln!("synthetic anisotropic case: Mahalanobis-nearest {m} voxels, Euclidean-nearest {e} voxels ({:.0} % less)", 100.0 * (1.0 - m / e));
        assert!(m < 0.9 * e, "Mahalanobis-nearest {m} vs Euclidean-nearest {e}");
    }

    /// The Mahalanobis-nearest key, pruned by the Euclidean reach and by the box lower bound (`BoxBound`),
    /// is the minimum over every tumor boundary voxel, bit for bit: isotropic, strongly
    /// anisotropic (sd 0.3 / 0.3 / 4 mm) and rotating members, both footprints. It fails when
    /// the bound is not a lower bound (a boundary voxel that would win is skipped).
    #[test]
    fn pruned_mahalanobis_key_is_the_minimum_over_every_boundary_voxel() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(33);
        let nrm = Normal::new(0.0, 1.0).unwrap();
        // A small tumor (a few boundary cubes) and a larger one (hundreds).
        for (roi, step, sd, rot) in [
            (ball_roi(4.0, 0.4, 8.0), 97, [1.0, 1.0, 1.0], 0.0),
            (ball_roi(4.0, 0.4, 8.0), 97, [0.3, 0.3, 4.0], 0.0),
            (ball_roi(4.0, 0.4, 8.0), 97, [0.5, 2.0, 0.2], 0.05),
            (ball_roi(9.0, 0.5, 6.0), 1009, [0.3, 2.5, 0.6], 0.03),
        ] {
            let aff: Vec<[f64; 12]> = (0..500)
                .map(|_| {
                    let rv = Vector3::new(nrm.sample(&mut rng), nrm.sample(&mut rng), nrm.sample(&mut rng)) * rot;
                    let t = Vector3::new(sd[0] * nrm.sample(&mut rng), sd[1] * nrm.sample(&mut rng), sd[2] * nrm.sample(&mut rng));
                    affine12(&crate::math::rigid_about(&Point3::new(0.0, 5.0, 0.0), &rv, &t))
                })
                .collect();
            let model = RiskModel::new(aff, 0.4f64.powi(2) / 12.0);
            for grow_mm in [0.0, 0.4] {
                let mut pruned_away = 0usize;
                for idx in (0..roi.tumor.len()).filter(|&i| roi.tumor[i] == 0).step_by(step) {
                    let x = roi.geometry.world_of(idx);
                    let (mu, _, inv) = model.precision_at(&x);
                    let every = roi.boundary_points.iter().map(|t| crate::margin::box_mahalanobis_d2(&mu, &inv, t, grow_mm)).fold(f64::INFINITY, f64::min);
                    let key = roi.mahalanobis_d2(&model, idx, NearestRule::Mahalanobis, grow_mm);
                    assert_eq!(key.to_bits(), every.to_bits(), "voxel {idx}, sd {sd:?}, rot {rot}, g {grow_mm}: {key} vs {every}");
                    pruned_away += (key < roi.mahalanobis_d2(&model, idx, NearestRule::Euclidean, grow_mm)) as usize;
                }
                assert!(pruned_away > 0, "no voxel whose Mahalanobis-nearest voxel is not its Euclidean-nearest one: the test would not see a wrong prune");
            }
        }
    }

    #[test]
    fn fast_overall_risk_equals_brute_force() {
        let roi = ball_roi(4.0, 0.4, 5.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let nrm = Normal::new(0.0, 1.0).unwrap();
        // Small and large rotations, and a few non-rigid members (the bounds must hold for any
        // affine).
        let aff: Vec<[f64; 12]> = (0..400)
            .map(|k| {
                let rot = if k % 4 == 0 { 0.1 } else { 0.02 };
                let rv = Vector3::new(nrm.sample(&mut rng), nrm.sample(&mut rng), nrm.sample(&mut rng)) * rot;
                let t = Vector3::new(nrm.sample(&mut rng), nrm.sample(&mut rng), nrm.sample(&mut rng));
                let mut a = affine12(&crate::math::rigid_about(&Point3::new(3.0, 0.0, 0.0), &rv, &t));
                if k % 10 == 0 {
                    for r in 0..3 {
                        a[4 * r + r] *= 1.03;
                    }
                }
                a
            })
            .collect();
        let model = RiskModel::new(aff, 0.01);
        let lookup: TumorLookup = roi.tumor_lookup();
        for grow_by in [0.0, 0.8, 1.6, 2.4] {
            let solid: Vec<u8> = roi.dist_mm.iter().map(|&d| (d <= grow_by) as u8).collect();
            let shell = shell_of(&roi, &solid).unwrap();
            let pts: Vec<Point3> = shell.iter().map(|&i| roi.geometry.world_of(i as usize)).collect();
            for criterion in [Criterion::Surface, Criterion::Centre] {
                let fast = overall_hits(&roi, &model, &shell, criterion);
                let brute = count_hits_brute_force(&model, &pts, criterion, &lookup);
                assert_eq!(fast, brute, "grow_by {grow_by}, {criterion}");
                if grow_by == 0.0 {
                    assert!(brute > 100, "{brute}");
                }
                // Per member: the bricked search finds exactly the voxels that land inside.
                let bricks = bricks_of(&roi, &shell);
                let test = HitTest::new(&lookup, criterion, &model.affines);
                let (c, _) = roi.bounding_ball();
                let bounds = displacement_bounds(&model.affines, &test.lin, &c, bricks.enclosing_radius(&c) + test.offset_radius);
                for (i, a) in model.affines.iter().enumerate().step_by(7) {
                    let mut got = test.all_hits(&bricks, i, bounds[i] + test.slack);
                    got.sort_unstable();
                    let want: Vec<u32> = shell.iter().zip(&pts).filter(|(_, x)| voxel_hits_brute_force(a, x, criterion, &lookup)).map(|(&v, _)| v).collect();
                    assert_eq!(got, want, "member {i}, grow_by {grow_by}, {criterion}");
                    let first = test.first_hit(&bricks, i, bounds[i] + test.slack);
                    assert_eq!(first.is_some(), !want.is_empty());
                    assert!(first.is_none_or(|(_, v)| want.contains(&v)));
                }
                // The shift tables only skip bricks that cannot hit: every member's first hit
                // (what the growth records) and hit list equal the voxel-by-voxel search's.
                let mut plain = HitTest::new(&lookup, criterion, &model.affines);
                plain.use_shift_tables = false;
                for (i, b) in bounds.iter().enumerate() {
                    let reach = b + test.slack;
                    assert_eq!(test.first_hit(&bricks, i, reach), plain.first_hit(&bricks, i, reach), "member {i}, grow_by {grow_by}, {criterion}");
                    assert_eq!(test.all_hits(&bricks, i, reach), plain.all_hits(&bricks, i, reach), "member {i}");
                }
                let [misses, hits] = bricks.tabulated_shifts();
                assert!(misses > 0 && hits > 0, "the tables were consulted and decided both ways: {misses} misses, {hits} hits");
            }
        }
    }

    /// Deformed members (a smooth random field each): the engine reports a hit wherever some
    /// point of the voxel's cube, mapped by the member's true non-linear map, lies in a tumor
    /// voxel's cube (never optimistic), and only where such a point comes within a few
    /// hundredths of a millimetre of one (nearly exact). The reference samples each cube at
    /// 7³ points and maps every one; its slack is the image's gap between samples plus δ.
    #[test]
    fn deformed_members_are_never_optimistic_and_nearly_exact() {
        let roi = ball_roi(4.0, 0.4, 5.0);
        let aff = rigid_members(120, 21, 0.02, 0.5, Point3::new(2.0, 0.0, 0.0));
        // A strong, short field: 1 mm per axis over 5 mm (strain up to ~0.5).
        let prior = crate::margin::deform::Deformation { sd_mm: 1.0, length_mm: 5.0 };
        let model = RiskModel::new(aff, 0.01).with_deformation(&prior, 4);
        let lookup: TumorLookup = roi.tumor_lookup();
        let h = roi.spacing_mm;
        let tumor_cube_distance = |y: &Point3| -> f64 {
            let f = (y - lookup.origin) / h;
            let mut best = f64::INFINITY;
            for k in (f.z.floor() as i64 - 2)..=(f.z.ceil() as i64 + 2) {
                for j in (f.y.floor() as i64 - 2)..=(f.y.ceil() as i64 + 2) {
                    for i in (f.x.floor() as i64 - 2)..=(f.x.ceil() as i64 + 2) {
                        if i < 0 || j < 0 || k < 0 || i as usize >= lookup.dims[0] || j as usize >= lookup.dims[1] || k as usize >= lookup.dims[2] {
                            continue;
                        }
                        if lookup.tumor[i as usize + lookup.dims[0] * (j as usize + lookup.dims[1] * k as usize)] == 0 {
                            continue;
                        }
                        let d = Vector3::new((f.x - i as f64).abs() - 0.5, (f.y - j as f64).abs() - 0.5, (f.z - k as f64).abs() - 0.5).map(|v| v.max(0.0));
                        best = best.min(d.norm() * h);
                    }
                }
            }
            best
        };
        let n = 7;
        let mut checked = [0usize; 2];
        for grow_by in [0.0, 0.8, 2.0] {
            let solid: Vec<u8> = roi.dist_mm.iter().map(|&d| (d <= grow_by) as u8).collect();
            let shell = shell_of(&roi, &solid).unwrap();
            let pts: Vec<Point3> = shell.iter().map(|&i| roi.geometry.world_of(i as usize)).collect();
            let bricks = bricks_of(&roi, &shell);
            let test = HitTest::new(&lookup, Criterion::Surface, &model.affines).with_fields(&model.fields);
            let (c, _) = roi.bounding_ball();
            let bounds = test.displacement_bounds(&c, bricks.enclosing_radius(&c) + test.offset_radius);
            let mut plain = HitTest::new(&lookup, Criterion::Surface, &model.affines).with_fields(&model.fields);
            plain.use_shift_tables = false;
            for i in (0..model.len()).step_by(12) {
                let f = &model.fields[i];
                let got: std::collections::HashSet<u32> = test.all_hits(&bricks, i, bounds[i] + test.slack).into_iter().collect();
                assert_eq!(test.first_hit(&bricks, i, bounds[i] + test.slack), plain.first_hit(&bricks, i, bounds[i] + test.slack), "member {i}");
                // Sample spacing h/(n−1); the image's gap between samples is at most
                // ‖M‖ times half the sampling diagonal.
                let gap = (1.0 + 0.05 + f.gradient_bound) * h / (n - 1) as f64 * 3f64.sqrt() / 2.0;
                let delta = 0.5 * f.curvature_bound * (h * 3f64.sqrt() / 2.0).powi(2);
                for (&v, x) in shell.iter().zip(&pts) {
                    let mut nearest = f64::INFINITY;
                    for (a, b, cc) in itertools_grid(n) {
                        let xp = x + Vector3::new(a, b, cc) * h;
                        nearest = nearest.min(tumor_cube_distance(&model.true_position(i, &xp)));
                    }
                    if nearest <= 0.0 {
                        assert!(got.contains(&v), "member {i}: voxel {v} truly meets the tumor and was missed");
                        checked[0] += 1;
                    } else if got.contains(&v) {
                        assert!(nearest <= gap + delta + 2e-3, "member {i}: voxel {v} reported, but its image stays {nearest:.4} mm from the tumor (slack {:.4})", gap + delta);
                        checked[1] += 1;
                    }
                }
            }
        }
        eprintln!("deformed members: {} true contacts found, {} reported within the slack", checked[0], checked[1]);
        assert!(checked[0] > 50, "true contacts checked: {checked:?}");
    }

    /// A member's search that remembers what its earlier searches proved (its bricks free of
    /// hits, a deformed member's misses) finds the same first hit as a fresh search while the
    /// set loses and gains voxels as a growth's shell does; and it does remember.
    #[test]
    fn remembered_searches_find_the_same_first_hit_as_fresh_ones() {
        let roi = ball_roi(3.0, 0.4, 6.0);
        let aff = rigid_members(80, 5, 0.02, 0.5, Point3::new(1.0, 0.0, 0.0));
        let prior = crate::margin::deform::Deformation { sd_mm: 0.8, length_mm: 6.0 };
        for model in [RiskModel::new(aff.clone(), 0.01), RiskModel::new(aff, 0.01).with_deformation(&prior, 9)] {
            let lookup = roi.tumor_lookup();
            let test = HitTest::new(&lookup, Criterion::Surface, &model.affines).with_fields(&model.fields);
            let n = model.len();
            let (mut proven, mut misses) = (vec![Vec::new(); n], vec![Misses::default(); n]);
            let mut shell = shell_of(&roi, &roi.tumor).unwrap();
            let mut bricks = bricks_of(&roi, &shell);
            let (c, _) = roi.bounding_ball();
            let bounds = test.displacement_bounds(&c, roi.padding_mm + 6.0);
            let mut agreed = [0usize; 2];
            for g in [0.3, 0.8, 1.4, 2.0, 2.8, 3.6] {
                for i in 0..n {
                    let fresh = test.first_hit(&bricks, i, bounds[i] + test.slack);
                    let memo = Memo { bricks: Some(&mut proven[i]), voxels: Some(&mut misses[i]) };
                    assert_eq!(test.first_hit_remembering(&bricks, i, bounds[i] + test.slack, memo), fresh, "member {i}, layer {g}");
                    agreed[fresh.is_some() as usize] += 1;
                }
                // The next shell: voxels within g become margin, their free neighbours shell.
                let solid: Vec<u8> = roi.dist_mm.iter().zip(&roi.tumor).map(|(&d, &t)| (t != 0 || d <= g) as u8).collect();
                let next = shell_of(&roi, &solid).unwrap();
                let keep: std::collections::HashSet<u32> = next.iter().copied().collect();
                let had: std::collections::HashSet<u32> = shell.iter().copied().collect();
                bricks.remove_where(shell.iter().map(|&v| roi.geometry.unlinear(v as usize)), |v| !keep.contains(&v));
                for &u in next.iter().filter(|u| !had.contains(u)) {
                    bricks.insert(roi.geometry.unlinear(u as usize), u, roi.geometry.world_of(u as usize), roi.dist_mm[u as usize]);
                }
                bricks.refresh();
                shell = next;
            }
            assert!(agreed[0] > 20 && agreed[1] > 20, "both outcomes compared: {agreed:?}");
            assert!(proven.iter().flatten().any(|&p| p != 0), "bricks were proven free of hits");
            assert_eq!(misses.iter().any(|m| !m.is_empty()), !model.fields.is_empty(), "misses kept for deformed members only");
        }
    }

    /// The growth under deformed members: its incremental risk equals the risk of its final
    /// shell computed afresh, it meets α, and the fields make the margin thicker than the
    /// same members without them.
    #[test]
    fn growth_under_deformed_members_meets_alpha_and_is_thicker() {
        let roi = ball_roi(3.0, 0.5, 7.0);
        let aff = rigid_members(400, 10, 0.02, 0.4, Point3::new(8.0, 0.0, 0.0));
        let rigid = RiskModel::new(aff.clone(), 0.01);
        let deformed = RiskModel::new(aff, 0.01).with_deformation(&crate::margin::deform::Deformation { sd_mm: 0.6, length_mm: 8.0 }, 3);
        let opts = GrowOptions { alpha: 0.05, ..Default::default() };
        let volume = |r: &GrowResult| r.margin.iter().filter(|&&m| m != 0).count();
        let a = grow(&roi, &rigid, Method::Variable, &opts, None).unwrap();
        let b = grow(&roi, &deformed, Method::Variable, &opts, None).unwrap();
        assert!(b.risk <= 0.05, "risk {}", b.risk);
        assert_eq!(b.hits, overall_hits(&roi, &deformed, &b.shell, Criterion::Surface));
        assert!(volume(&b) as f64 > 1.3 * volume(&a) as f64, "deformed {} vs rigid {} voxels", volume(&b), volume(&a));
        // The rigid margin does not keep α under the deformed members.
        let (hits, n) = risk_of_margin(&roi, &deformed, &a.margin, Criterion::Surface).unwrap();
        assert!(hits as f64 / n as f64 > 0.05, "{hits}/{n}");
    }

    /// `n` rigid members about `about`: rotation vectors and translations with independent
    /// N(0, rot²) (rad) and N(0, mm²) components, from `seed`.
    fn rigid_members(n: usize, seed: u64, rot: f64, mm: f64, about: Point3) -> Vec<[f64; 12]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let nrm = Normal::new(0.0, 1.0).unwrap();
        let mut v = || Vector3::new(nrm.sample(&mut rng), nrm.sample(&mut rng), nrm.sample(&mut rng));
        (0..n)
            .map(|_| {
                let rv = v() * rot;
                let t = v() * mm;
                affine12(&crate::math::rigid_about(&about, &rv, &t))
            })
            .collect()
    }

    /// The n³ offsets (voxel units, −½ … ½) of a cube sampled at n points per axis.
    fn itertools_grid(n: usize) -> impl Iterator<Item = (f64, f64, f64)> {
        let t = move |s: usize| s as f64 / (n - 1) as f64 - 0.5;
        (0..n * n * n).map(move |q| (t(q % n), t(q / n % n), t(q / (n * n))))
    }

    #[test]
    fn grown_margin_risk_equals_brute_force_on_its_final_shell() {
        let roi = ball_roi(3.0, 0.5, 6.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let nrm = Normal::new(0.0, 1.0).unwrap();
        let aff: Vec<[f64; 12]> = (0..500)
            .map(|_| {
                let rv = Vector3::new(nrm.sample(&mut rng), nrm.sample(&mut rng), nrm.sample(&mut rng)) * 0.03;
                let t = Vector3::new(nrm.sample(&mut rng) * 1.2, nrm.sample(&mut rng) * 0.4, nrm.sample(&mut rng) * 0.4);
                affine12(&crate::math::rigid_about(&Point3::new(10.0, 0.0, 0.0), &rv, &t))
            })
            .collect();
        let model = RiskModel::new(aff, 0.01);
        for method in [Method::Variable, Method::Uniform] {
            let r = grow(&roi, &model, method, &GrowOptions { alpha: 0.02, ..Default::default() }, None).unwrap();
            let pts: Vec<Point3> = r.shell.iter().map(|&i| roi.geometry.world_of(i as usize)).collect();
            let brute = count_hits_brute_force(&model, &pts, Criterion::Surface, &roi.tumor_lookup());
            assert_eq!(r.hits, brute, "{method}");
            assert!(r.risk <= 0.02 && r.log.len() > 2, "{method}: {} iterations", r.log.len());
        }
    }

    #[test]
    fn bad_parameters_are_rejected() {
        let roi = ball_roi(3.0, 0.5, 3.0);
        let model = translations(&[Vector3::new(1.0, 0.0, 0.0)]);
        for alpha in [0.0, 1.0, -0.1, f64::NAN] {
            let e = grow(&roi, &model, Method::Variable, &GrowOptions { alpha, ..Default::default() }, None).unwrap_err();
            assert!(e.to_string().contains("alpha"), "{e}");
        }
        let empty = RiskModel::new(vec![], 0.01);
        assert!(grow(&roi, &empty, Method::Variable, &GrowOptions::default(), None).is_err());
    }

    #[test]
    fn roi_too_small_is_reported() {
        let roi = ball_roi(3.0, 0.5, 1.5);
        let model = translations(&[Vector3::new(5.0, 0.0, 0.0), Vector3::new(-5.0, 0.0, 0.0)]);
        let e = grow(&roi, &model, Method::Uniform, &GrowOptions::default(), None).unwrap_err();
        assert!(e.to_string().contains("roi_padding_mm"), "{e}");
    }
}
