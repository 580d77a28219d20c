//! Structures at risk: the probability that the cut enters a structure the surgeon must
//! spare (the collecting system, a vessel).
//!
//! The surgeon removes what is displayed as tumor ∪ margin (the *solid*). Under member i the
//! tissue displayed at x truly lies at A_i x (+ u_i(x) with a deformation source), so the
//! tissue removed is the solid's voxel cubes moved by the member. The member **enters the
//! structure** when one of those moved cubes meets a structure voxel's cube: the tumor's
//! physical criterion ([`crate::margin::bricks::HitTest`], exact and never optimistic) with the
//! structure in the tumor's place and the solid in the shell's. Every voxel of the solid is
//! tested, not only its outer layer, so a structure the margin would enclose whole counts too;
//! voxels farther from the structure than any member can move them cost nothing (the bricks'
//! bounds skip them).
//!
//! The structure is known on the working grid only. When it reaches the grid's edge it may
//! go on beyond, where nothing is known: a member whose displacement bound could carry a
//! voxel of the solid off the grid then counts as entering it (`beyond_grid`), so the risk is
//! never below the truth.

use rayon::prelude::*;

use crate::margin::bricks::{Bricks, HitTest};
use crate::margin::edt::edt_with_features;
use crate::margin::risk::{upper_bound_95, Criterion, RiskModel, TumorLookup};
use crate::margin::Roi;
use crate::math::Point3;

/// How a structure fares under a margin.
#[derive(Debug, Clone, PartialEq)]
pub struct StructureHits {
    /// Members scored.
    pub members: usize,
    /// Members under which the removed tissue meets the structure (including `beyond_grid`).
    pub hits: usize,
    /// Members counted as entering because they could move the solid off the working grid,
    /// where the structure (which reaches the grid's edge) is not known.
    pub beyond_grid: usize,
    /// Where: (voxel of the solid, the members under which its moved cube meets the
    /// structure), for the voxels met at least once among the first `located` hitting
    /// members; empty unless asked for.
    pub voxel_hits: Vec<(u32, u32)>,
    /// The hitting members the voxel counts are over (≤ `hits`).
    pub located: usize,
    /// Smallest displayed distance (mm) between a voxel centre of the solid and one of the
    /// structure (0: the displayed solid already contains structure voxels; infinite: no
    /// structure on the grid).
    pub clearance_mm: f64,
    /// Voxels of the displayed solid that are structure voxels.
    pub displayed_overlap: usize,
    /// Structure voxels on the working grid.
    pub structure_voxels: usize,
}

impl StructureHits {
    pub fn risk(&self) -> f64 {
        if self.members == 0 {
            f64::NAN
        } else {
            self.hits as f64 / self.members as f64
        }
    }

    /// The one-sided 95 % upper bound of the risk ([`upper_bound_95`]).
    pub fn upper_95(&self) -> f64 {
        upper_bound_95(self.hits, self.members)
    }
}

/// At most this many hitting members are searched for every voxel they meet (the conflict
/// map); the risk itself counts every member.
pub const LOCATE_MEMBERS: usize = 2000;

/// Score `solid` (tumor ∪ margin, nonzero on the ROI grid) against `structure` (nonzero on the
/// ROI grid) under every member of `model`. With `locate`, also the voxels of the solid that
/// meet the structure ([`StructureHits::voxel_hits`]).
pub fn structure_hits(roi: &Roi, model: &RiskModel, solid: &[u8], structure: &[u8], criterion: Criterion, locate: bool) -> StructureHits {
    let g = &roi.geometry;
    let dims = g.dims;
    let h = roi.spacing_mm;
    let n = model.len();
    let structure_voxels = structure.iter().filter(|&&s| s != 0).count();
    let solid_voxels: Vec<u32> = solid.iter().enumerate().filter(|(_, &s)| s != 0).map(|(i, _)| i as u32).collect();
    let empty = |clearance_mm| StructureHits { members: n, hits: 0, beyond_grid: 0, voxel_hits: Vec::new(), located: 0, clearance_mm, displayed_overlap: 0, structure_voxels };
    if structure_voxels == 0 || solid_voxels.is_empty() {
        return empty(f64::INFINITY);
    }
    let (d2, _) = edt_with_features(structure, dims, [h; 3]);
    let displayed_overlap = solid_voxels.iter().filter(|&&v| structure[v as usize] != 0).count();
    let clearance_mm = solid_voxels.iter().map(|&v| d2[v as usize]).fold(f64::INFINITY, f64::min).sqrt();

    let lookup = TumorLookup { origin: g.origin(), spacing_mm: h, dims, tumor: structure };
    let test = HitTest::new(&lookup, criterion, &model.affines).with_fields(&model.fields);
    let slack = test.slack;
    // The structure's centre orients the search (bricks moved towards it first).
    let focus = {
        let (mut c, mut k) = (Point3::origin().coords, 0.0);
        for (v, _) in structure.iter().enumerate().filter(|(_, &s)| s != 0) {
            c += g.world_of(v).coords;
            k += 1.0;
        }
        Point3::from(c / k)
    };
    let (centre, _) = roi.bounding_ball();
    // A ball around every voxel of the solid (their footprints included).
    let radius = solid_voxels.iter().map(|&v| (g.world_of(v as usize) - centre).norm()).fold(0.0, f64::max);
    let bounds = test.displacement_bounds(&centre, radius + test.offset_radius);
    // Only the voxels some member can carry to the structure take part.
    let far = bounds.iter().copied().fold(0.0, f64::max) + slack;
    let near: Vec<u32> = solid_voxels.iter().copied().filter(|&v| d2[v as usize].sqrt() <= far).collect();
    let bricks = {
        let mut b = Bricks::new(h, focus);
        for &v in &near {
            b.insert(g.unlinear(v as usize), v, g.world_of(v as usize), d2[v as usize].sqrt());
        }
        b.refresh();
        b
    };
    // Does the structure reach the grid's edge? Then the solid's clearance to that edge
    // bounds what is known.
    let on_edge = |v: usize| {
        let c = g.unlinear(v);
        (0..3).any(|a| c[a] == 0 || c[a] + 1 == dims[a])
    };
    let open = structure.iter().enumerate().any(|(v, &s)| s != 0 && on_edge(v));
    let edge_clearance = solid_voxels
        .iter()
        .map(|&v| {
            let c = g.unlinear(v as usize);
            (0..3).map(|a| c[a].min(dims[a] - 1 - c[a]) as f64 * h).fold(f64::INFINITY, f64::min)
        })
        .fold(f64::INFINITY, f64::min);
    let beyond: Vec<bool> = bounds.iter().map(|&b| open && b + slack >= edge_clearance).collect();
    let hit: Vec<bool> = (0..n).into_par_iter().map(|i| beyond[i] || (!near.is_empty() && test.first_hit(&bricks, i, bounds[i] + slack).is_some())).collect();
    let hits = hit.iter().filter(|&&x| x).count();
    let beyond_grid = beyond.iter().filter(|&&x| x).count();
    let (voxel_hits, located) = if locate && !near.is_empty() {
        let members: Vec<usize> = (0..n).filter(|&i| hit[i]).take(LOCATE_MEMBERS).collect();
        let lists: Vec<Vec<u32>> = members.par_iter().map(|&i| test.all_hits(&bricks, i, bounds[i] + slack)).collect();
        let mut count = std::collections::BTreeMap::<u32, u32>::new();
        for l in &lists {
            for &v in l {
                *count.entry(v).or_default() += 1;
            }
        }
        (count.into_iter().collect(), members.len())
    } else {
        (Vec::new(), 0)
    };
    StructureHits { members: n, hits, beyond_grid, voxel_hits, located, clearance_mm, displayed_overlap, structure_voxels }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Iso3;
    use crate::registration::ensemble::affine12;
    use crate::volume::Geometry;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// A 10 mm ball tumor at the origin and a slab structure whose near face lies `gap` mm
    /// from the tumor's surface (along +x), on a 0.5 mm grid.
    fn case(gap: f64) -> (Roi, Vec<u8>) {
        let (h, half) = (0.5, 30.0);
        let n = (2.0 * half / h) as usize + 1;
        let g = Geometry::axis_aligned([n, n, n], Point3::new(-half, -half, -half), h).unwrap();
        let tumor: Vec<u8> = (0..g.len()).map(|i| (g.world_of(i).coords.norm() <= 10.0) as u8).collect();
        let structure: Vec<u8> = (0..g.len()).map(|i| {
            let p = g.world_of(i);
            (p.x >= 10.0 + gap && p.x <= 14.0 + gap && p.y.abs() <= 6.0 && p.z.abs() <= 6.0) as u8
        }).collect();
        (Roi::from_grid(g, tumor, vec![1; n * n * n], 20.0), structure)
    }

    /// Members translated by N(0, σ²) per axis.
    fn members(n: usize, sd: f64, seed: u64) -> RiskModel {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let d = Normal::new(0.0, sd).unwrap();
        let aff = (0..n).map(|_| affine12(&Iso3::translation(d.sample(&mut rng), d.sample(&mut rng), d.sample(&mut rng)))).collect();
        RiskModel::new(aff, 1e-6)
    }

    /// A margin of `t` mm around the tumor (tumor excluded).
    fn solid_with_margin(roi: &Roi, t: f64) -> Vec<u8> {
        (0..roi.geometry.len()).map(|i| (roi.tumor[i] != 0 || roi.dist_mm[i] <= t) as u8).collect()
    }

    #[test]
    fn a_structure_touching_the_tumor_is_entered_and_one_10mm_away_is_not() {
        let model = members(400, 1.0, 7);
        // In contact with the tumor: its 3 mm margin overlaps it by 3 mm on the display, and
        // only a member that moves the solid 3 mm away (3σ) would spare it.
        let (roi, s) = case(0.0);
        let solid = solid_with_margin(&roi, 3.0);
        let r = structure_hits(&roi, &model, &solid, &s, Criterion::Surface, true);
        assert!(r.displayed_overlap > 0 && r.clearance_mm == 0.0);
        assert!(r.risk() > 0.99, "contact: {}", r.risk());
        // 10 mm away, 2 mm margin: 8 mm of clearance is 8σ per axis.
        let (roi, s) = case(10.0);
        let solid = solid_with_margin(&roi, 2.0);
        let r = structure_hits(&roi, &model, &solid, &s, Criterion::Surface, true);
        assert_eq!(r.displayed_overlap, 0);
        assert!((r.clearance_mm - 8.0).abs() < 0.8, "{}", r.clearance_mm);
        assert_eq!(r.hits, 0);
        assert!(r.upper_95() < 0.01);
        assert!(r.voxel_hits.is_empty());
    }

    /// The engine against a brute force: every member's moved voxel cubes of the solid
    /// against the structure's cubes, by the reference separating-axis test.
    #[test]
    fn the_count_matches_a_brute_force_over_every_voxel() {
        let (roi, s) = case(2.0);
        let solid = solid_with_margin(&roi, 1.0);
        let model = members(60, 1.0, 3);
        let r = structure_hits(&roi, &model, &solid, &s, Criterion::Surface, true);
        let lookup = TumorLookup { origin: roi.geometry.origin(), spacing_mm: roi.spacing_mm, dims: roi.geometry.dims, tumor: &s };
        let voxels: Vec<Point3> = solid.iter().enumerate().filter(|(_, &v)| v != 0).map(|(i, _)| roi.geometry.world_of(i)).collect();
        let brute = crate::margin::risk::count_hits_brute_force(&model, &voxels, Criterion::Surface, &lookup);
        assert_eq!(r.hits, brute);
        assert!(r.hits > 5 && r.hits < 55, "a test with both outcomes: {}", r.hits);
        assert_eq!(r.located, r.hits);
        // Every located voxel is within reach of the structure, and on the tumor's structure side.
        for &(v, k) in &r.voxel_hits {
            assert!(k >= 1 && k as usize <= r.hits);
            assert!(roi.geometry.world_of(v as usize).x > 5.0);
        }
    }

    /// A structure 1.5 mm from the tumor, and 1 mm members: the margin that keeps α = 0.05
    /// for the tumor reaches past it, so it enters the structure far more often than a 5 %
    /// tolerance: a conflict, located in the margin between the two.
    #[test]
    fn a_structure_the_tumors_margin_must_cross_is_a_conflict_and_says_where() {
        let (roi, s) = case(1.5);
        let model = members(400, 1.0, 11);
        let opts = crate::margin::GrowOptions { alpha: 0.05, ..Default::default() };
        let grown = crate::margin::grow(&roi, &model, crate::margin::Method::Variable, &opts, None).unwrap();
        assert!(grown.risk_upper <= 0.05);
        let solid: Vec<u8> = roi.tumor.iter().zip(&grown.margin).map(|(&t, &m)| (t != 0 || m != 0) as u8).collect();
        let r = structure_hits(&roi, &model, &solid, &s, Criterion::Surface, true);
        assert!(r.upper_95() > 0.05 && r.risk() > 0.5, "{}", r.risk());
        let in_margin: Vec<u32> = r.voxel_hits.iter().map(|&(v, _)| v).filter(|&v| roi.tumor[v as usize] == 0).collect();
        assert!(!in_margin.is_empty());
        for v in in_margin {
            let p = roi.geometry.world_of(v as usize);
            assert!(grown.margin[v as usize] != 0 || s[v as usize] != 0);
            assert!(p.x > 6.0, "a conflict voxel on the structure's side: {p}");
        }
        // The same tumor with the structure 10 mm away keeps its tolerance.
        let (roi, s) = case(10.0);
        let grown = crate::margin::grow(&roi, &model, crate::margin::Method::Variable, &opts, None).unwrap();
        let solid: Vec<u8> = roi.tumor.iter().zip(&grown.margin).map(|(&t, &m)| (t != 0 || m != 0) as u8).collect();
        let r = structure_hits(&roi, &model, &solid, &s, Criterion::Surface, true);
        assert!(r.upper_95() < 0.05, "{}", r.upper_95());
    }

    #[test]
    fn a_structure_that_leaves_the_grid_is_counted_where_the_solid_could_follow_it() {
        let (roi, _) = case(0.0);
        let g = &roi.geometry;
        // A structure along the whole +x edge of the grid, 8 mm of clearance from the margin.
        let s: Vec<u8> = (0..g.len()).map(|i| (g.world_of(i).x >= 29.0) as u8).collect();
        let solid = solid_with_margin(&roi, 1.0);
        let calm = structure_hits(&roi, &members(100, 0.5, 1), &solid, &s, Criterion::Surface, false);
        assert_eq!(calm.beyond_grid, 0, "bounds of 0.5 mm members stay on the grid");
        // A member translated 20 mm moves the solid past the edge (and into the structure).
        let far = RiskModel::new(vec![affine12(&Iso3::translation(20.0, 0.0, 0.0)), affine12(&Iso3::translation(0.0, 0.0, 0.0))], 1e-6);
        let r = structure_hits(&roi, &far, &solid, &s, Criterion::Surface, false);
        assert_eq!(r.beyond_grid, 1);
        assert_eq!(r.hits, 1);
    }
}
