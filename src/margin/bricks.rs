//! Shell voxels grouped into spatial bricks, for the per-member search of the first shell
//! voxel that lands inside the tumor.
//!
//! For member A (x ↦ Lx + t) and a brick with centre c and radius r, every point x of a
//! voxel footprint in the brick (its centre, or its whole cube for the surface criterion, up
//! to ρ from the voxel centre) moves by at most |A c − c| + ‖L − I‖₂ (r + ρ). A voxel at
//! distance d from the tumor can reach it only if d ≤ that displacement + ρ + the half
//! diagonal of a tumor voxel. Whole bricks fail this test at the cost of one transform, so a
//! member's search touches only the few bricks near where it moves the tissue.
//!
//! Within a brick a member is a translation by its displacement at the brick centre, give or
//! take ‖L − I‖₂ r, a few hundredths of a millimetre. The shell and the tumor share one grid,
//! so every voxel of the brick can reach only the tumor voxels at its own grid position
//! shifted by the same few whole numbers of voxels per axis. Whether the brick's voxels
//! shifted by s fall on the tumor is a property of the brick alone, computed once per shift s
//! and brick (lazily, when a member first needs it): a member skips a brick unless one of its
//! candidate shifts hits. Proving that a member hits nothing thus costs one table lookup per
//! brick instead of one test per voxel.
//!
//! Both bounds only skip voxels that cannot hit, so whether a member hits is exact; which
//! hitting voxel it reports is the first in the search order: bricks the member moves towards
//! the tumor first (deterministic, thread-independent).

use std::collections::HashMap;

use rayon::prelude::*;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

use crate::margin::deform::Field;
use crate::margin::risk::{apply, Criterion, TumorLookup};
use crate::math::{Matrix3, Point3, Vector3};

/// Edge of a brick, mm (rounded to whole voxels, at least 2).
pub const BRICK_MM: f64 = 3.2;

struct Brick {
    key: [i64; 3],
    /// (distance to the tumor, voxel index, cell within the brick), grouped by cell.
    items: Vec<(f64, u32, u32)>,
    pos: Vec<Point3>,
    /// Grid coordinates of the items.
    ijk: Vec<[i32; 3]>,
    /// Per whole-voxel shift s (|s_a| ≤ the set's shift radius): unknown (0), the brick's voxels
    /// shifted by s miss the tumor (1) or hit it (2). Reset whenever the brick changes.
    shifts: OnceLock<Vec<AtomicU8>>,
    cells: Vec<Cell>,
    min_d: f64,
    centre: Point3,
    radius: f64,
    /// Unit direction from the focus (the tumor's centre) to the brick.
    outward: Vector3,
    dirty: bool,
    /// Voxels ever inserted: a brick whose count is unchanged holds a subset of what it held.
    inserts: u32,
}

/// A brick's bounds, as the search reads them.
#[derive(Clone, Copy)]
struct Hot {
    min_d: f64,
    centre: Point3,
    radius: f64,
    outward: Vector3,
    /// The brick's slot and [`Brick::inserts`].
    slot: u32,
    inserts: u32,
}

/// A range of a brick's items (2×2×2 voxels) with its nearest distance to the tumor.
#[derive(Clone, Copy)]
struct Cell {
    start: u32,
    end: u32,
    min_d: f64,
}

fn ball_of(pos: &[Point3]) -> (Point3, f64) {
    let Some(first) = pos.first() else { return (Point3::origin(), 0.0) };
    let (mut lo, mut hi) = (first.coords, first.coords);
    for p in pos {
        lo = lo.inf(&p.coords);
        hi = hi.sup(&p.coords);
    }
    let c = Point3::from((lo + hi) / 2.0);
    (c, pos.iter().map(|p| (p - c).norm()).fold(0.0, f64::max))
}

/// A mutable set of voxels in bricks. Insertions and removals touch only their bricks.
pub struct Bricks {
    voxels_per_brick: usize,
    slots: Vec<Brick>,
    by_key: HashMap<[i64; 3], usize>,
    /// Non-empty bricks by (min distance, key), rebuilt by [`Bricks::refresh`].
    order: Vec<usize>,
    /// What the search reads of every brick, in `order` (contiguous: the search walks every
    /// brick per member, and the full brick records are large).
    hot: Vec<Hot>,
    len: usize,
    focus: Point3,
    /// Largest whole-voxel shift per axis kept in a brick's shift table.
    shift_radius: i32,
}

const SHIFT_UNKNOWN: u8 = 0;
const SHIFT_MISSES: u8 = 1;
const SHIFT_HITS: u8 = 2;
/// Shifts up to this displacement (mm) per axis are tabulated; a member moving a brick
/// farther searches it voxel by voxel.
const SHIFT_TABLE_MM: f64 = 1.6;

/// The ‖L − I‖₂ of every member (spectral norm of its linear part minus identity).
pub fn linear_deviation_norms(affines: &[[f64; 12]]) -> Vec<f64> {
    affines
        .iter()
        .map(|a| {
            let m = nalgebra::Matrix3::new(a[0] - 1.0, a[1], a[2], a[4], a[5] - 1.0, a[6], a[8], a[9], a[10] - 1.0);
            let ev = (m.transpose() * m).symmetric_eigenvalues();
            ev.max().max(0.0).sqrt() * (1.0 + 1e-12) + 1e-12
        })
        .collect()
}

/// For every member, an upper bound on its displacement |A x − x| over the ball (centre,
/// radius): |A c − c| + ‖L − I‖₂ · radius.
pub fn displacement_bounds(affines: &[[f64; 12]], lin: &[f64], centre: &Point3, radius: f64) -> Vec<f64> {
    affines.iter().zip(lin).map(|(a, l)| (apply(a, centre) - centre).norm() + l * radius).collect()
}

impl Bricks {
    /// Bricks for a grid of `spacing_mm`; `focus` (the tumor's centre) orients the search.
    pub fn new(spacing_mm: f64, focus: Point3) -> Self {
        let voxels_per_brick = ((BRICK_MM / spacing_mm).round() as usize).max(2);
        let shift_radius = ((SHIFT_TABLE_MM / spacing_mm).ceil() as i32).clamp(2, 16);
        Self { voxels_per_brick, slots: Vec::new(), by_key: HashMap::new(), order: Vec::new(), hot: Vec::new(), len: 0, focus, shift_radius }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn key_of(&self, ijk: [usize; 3]) -> [i64; 3] {
        let b = self.voxels_per_brick;
        [(ijk[0] / b) as i64, (ijk[1] / b) as i64, (ijk[2] / b) as i64]
    }

    /// Add voxel `idx` at grid coordinates `ijk`, world point `p`, distance `d`.
    pub fn insert(&mut self, ijk: [usize; 3], idx: u32, p: Point3, d: f64) {
        let key = self.key_of(ijk);
        let slot = match self.by_key.get(&key) {
            Some(&s) => s,
            None => {
                self.slots.push(Brick {
                    key,
                    items: Vec::new(),
                    pos: Vec::new(),
                    ijk: Vec::new(),
                    shifts: OnceLock::new(),
                    cells: Vec::new(),
                    min_d: f64::INFINITY,
                    centre: p,
                    radius: 0.0,
                    outward: Vector3::zeros(),
                    dirty: true,
                    inserts: 0,
                });
                self.by_key.insert(key, self.slots.len() - 1);
                self.slots.len() - 1
            }
        };
        let bs = self.voxels_per_brick;
        let cell = ((ijk[0] % bs) / 2 + bs * ((ijk[1] % bs) / 2 + bs * ((ijk[2] % bs) / 2))) as u32;
        let b = &mut self.slots[slot];
        b.items.push((d, idx, cell));
        b.pos.push(p);
        b.ijk.push([ijk[0] as i32, ijk[1] as i32, ijk[2] as i32]);
        b.dirty = true;
        b.inserts = b.inserts.wrapping_add(1);
        self.len += 1;
    }

    /// Remove every voxel for which `gone(idx)` holds from the bricks at `ijks`.
    pub fn remove_where(&mut self, ijks: impl Iterator<Item = [usize; 3]>, gone: impl Fn(u32) -> bool) {
        let mut slots: Vec<usize> = ijks.filter_map(|c| self.by_key.get(&self.key_of(c)).copied()).collect();
        slots.sort_unstable();
        slots.dedup();
        for s in slots {
            let b = &mut self.slots[s];
            let before = b.items.len();
            let mut keep_pos = Vec::with_capacity(before);
            let mut keep_ijk = Vec::with_capacity(before);
            let mut keep = Vec::with_capacity(before);
            for ((it, p), c) in b.items.iter().zip(&b.pos).zip(&b.ijk) {
                if !gone(it.1) {
                    keep.push(*it);
                    keep_pos.push(*p);
                    keep_ijk.push(*c);
                }
            }
            self.len -= before - keep.len();
            b.items = keep;
            b.pos = keep_pos;
            b.ijk = keep_ijk;
            b.dirty = true;
        }
    }

    /// Re-sort changed bricks, recompute their cells and bounds, and the brick order.
    pub fn refresh(&mut self) {
        let focus = self.focus;
        for b in self.slots.iter_mut().filter(|b| b.dirty) {
            let mut perm: Vec<usize> = (0..b.items.len()).collect();
            perm.sort_unstable_by(|&x, &y| {
                let (p, q) = (b.items[x], b.items[y]);
                p.2.cmp(&q.2).then(p.0.total_cmp(&q.0)).then(p.1.cmp(&q.1))
            });
            b.items = perm.iter().map(|&i| b.items[i]).collect();
            b.pos = perm.iter().map(|&i| b.pos[i]).collect();
            b.ijk = perm.iter().map(|&i| b.ijk[i]).collect();
            b.shifts = OnceLock::new();
            b.cells.clear();
            let mut start = 0usize;
            while start < b.items.len() {
                let mut end = start + 1;
                while end < b.items.len() && b.items[end].2 == b.items[start].2 {
                    end += 1;
                }
                b.cells.push(Cell { start: start as u32, end: end as u32, min_d: b.items[start].0 });
                start = end;
            }
            b.cells.sort_unstable_by(|x, y| x.min_d.total_cmp(&y.min_d).then(x.start.cmp(&y.start)));
            b.min_d = b.cells.first().map_or(f64::INFINITY, |c| c.min_d);
            (b.centre, b.radius) = ball_of(&b.pos);
            b.outward = (b.centre - focus).try_normalize(1e-12).unwrap_or_else(Vector3::zeros);
            b.dirty = false;
        }
        let mut order: Vec<usize> = (0..self.slots.len()).filter(|&s| !self.slots[s].items.is_empty()).collect();
        order.sort_unstable_by(|&x, &y| self.slots[x].min_d.total_cmp(&self.slots[y].min_d).then(self.slots[x].key.cmp(&self.slots[y].key)));
        self.hot = order.iter().map(|&s| {
            let b = &self.slots[s];
            Hot { min_d: b.min_d, centre: b.centre, radius: b.radius, outward: b.outward, slot: s as u32, inserts: b.inserts }
        }).collect();
        self.order = order;
    }

    /// The smallest voxel distance to the tumor (infinite when empty).
    pub fn min_d(&self) -> f64 {
        self.order.first().map_or(f64::INFINITY, |&s| self.slots[s].min_d)
    }

    /// Radius of a ball around `centre` containing every voxel.
    pub fn enclosing_radius(&self, centre: &Point3) -> f64 {
        self.order.iter().map(|&s| (self.slots[s].centre - centre).norm() + self.slots[s].radius).fold(0.0, f64::max)
    }

    /// How many (brick, shift) entries are tabulated as missing and as hitting the tumor.
    #[cfg(test)]
    pub fn tabulated_shifts(&self) -> [usize; 2] {
        let mut n = [0; 2];
        for t in self.slots.iter().filter_map(|b| b.shifts.get()) {
            for e in t {
                match e.load(Ordering::Relaxed) {
                    SHIFT_MISSES => n[0] += 1,
                    SHIFT_HITS => n[1] += 1,
                    _ => {}
                }
            }
        }
        n
    }

    /// All voxel indices (any order).
    pub fn indices(&self) -> impl Iterator<Item = u32> + '_ {
        self.order.iter().flat_map(move |&s| self.slots[s].items.iter().map(|it| it.1))
    }
}

/// What a member's search needs besides the bricks.
pub struct HitTest<'a> {
    pub criterion: Criterion,
    /// The members (A_i = E_i⁻¹, 3×4 row-major), their ‖L − I‖₂, and their views.
    pub affines: &'a [[f64; 12]],
    pub lin: Vec<f64>,
    views: Vec<MemberView>,
    /// The tumor mask as bits (8× smaller than the byte mask, so it stays in cache).
    pub bits: Vec<u64>,
    /// The tumor dilated by one voxel (26-neighbourhood), as bits: under the surface
    /// criterion a voxel whose moved centre's nearest voxel is outside it cannot meet the
    /// tumor (one lookup decides most voxels).
    dilated: Vec<u64>,
    /// Farthest point of a voxel's footprint from its centre: 0 for the centre, the half
    /// diagonal h√3/2 for the cube.
    pub offset_radius: f64,
    /// How far from the nearest tumor voxel centre a footprint point may land and still
    /// meet the tumor: the tumor voxel's half diagonal, plus the footprint's own.
    pub slack: f64,
    pub tumor: &'a TumorLookup<'a>,
    /// Consult the bricks' shift tables (always on outside tests; a test turns it off to
    /// compare with the voxel-by-voxel search).
    pub use_shift_tables: bool,
    /// The members' deformation fields (empty: rigid members). Member i's true position of
    /// the displayed x is A_i x + u_i(x) ([`crate::margin::deform`]).
    fields: &'a [Field],
}

/// What searches of one member proved ([`HitTest::first_hit_remembering`]); either part is
/// optional, and neither changes what a search finds.
#[derive(Default)]
pub struct Memo<'m> {
    /// Per brick slot of one [`Bricks`]: the brick's [`Brick::inserts`] + 1 when it was
    /// proven free of hits (0: not). Removing voxels keeps a brick free of hits; inserting one
    /// makes the proof stale.
    pub bricks: Option<&'m mut Vec<u32>>,
    /// Voxels proven misses under a deformed member (none is kept for a rigid member, whose
    /// test costs less than the lookup). Valid in any [`Bricks`].
    pub voxels: Option<&'m mut Misses>,
}

/// Voxels (linear indices) proven not to land inside the tumor under one member: the test is
/// a pure function of the member and the voxel.
pub type Misses = std::collections::HashSet<u32, foldhash::fast::FixedState>;

/// Slack (voxel units) that makes every floating-point tie count as touching.
const TOUCH: f64 = 1e-9;

/// A member as the search uses it: g(x) = (A x − origin)/h + ½ (the nearest voxel of A x is
/// the floor of g(x)) and, for the surface criterion, the separating axes of a moved voxel
/// cube against a grid voxel with their projected radii (index units; constant per member).
struct MemberView {
    g: [f64; 12],
    /// Half extent per axis of a moved cube's bounding box, ½ Σ_j |L_aj| (+ TOUCH).
    half: [f64; 3],
    /// The 12 axes besides the grid's three: the moved cube's face normals and the 9 edge
    /// cross products (unit length; degenerate ones dropped, the first `n_axes` used), with
    /// r_moved + r_voxel + TOUCH.
    axes: [([f64; 3], f64); 12],
    n_axes: usize,
    /// Every candidate voxel lies within one voxel of the nearest one (half < 1), so the
    /// dilated tumor decides a miss in one lookup.
    local: bool,
}

impl MemberView {
    /// Member `a` on the grid of `tumor`.
    fn new(a: &[f64; 12], criterion: Criterion, tumor: &TumorLookup) -> Self {
        let inv = 1.0 / tumor.spacing_mm;
        let o = tumor.origin;
        let mut g = [0.0; 12];
        for r in 0..3 {
            for c in 0..3 {
                g[4 * r + c] = a[4 * r + c] * inv;
            }
            g[4 * r + 3] = (a[4 * r + 3] - o[r]) * inv + 0.5;
        }
        let mut half = [0.0; 3];
        let (mut axes, mut n_axes) = ([([0.0; 3], 0.0); 12], 0);
        if criterion == Criterion::Surface {
            // In index units the moved cube's edges are the columns of L.
            let col = |j: usize| Vector3::new(a[j], a[4 + j], a[8 + j]);
            let cols = [col(0), col(1), col(2)];
            for (r, h) in half.iter_mut().enumerate() {
                *h = 0.5 * (a[4 * r].abs() + a[4 * r + 1].abs() + a[4 * r + 2].abs()) + TOUCH;
            }
            (axes, n_axes) = sat_axes(&cols, 0.0);
        }
        let local = half.iter().all(|&h| h < 1.0);
        MemberView { g, half, axes, n_axes, local }
    }
}

/// The 12 separating axes besides the grid's three of a parallelepiped with edge vectors
/// `cols` (index units) against a grid voxel: its face normals and the 9 edge cross products
/// (unit length; degenerate ones dropped, the count returned), each with the sum of both
/// projected radii + TOUCH + `dilation` (a ball of that radius added to the parallelepiped).
fn sat_axes(cols: &[Vector3; 3], dilation: f64) -> ([([f64; 3], f64); 12], usize) {
    let mut axes = [([0.0; 3], 0.0); 12];
    let mut n_axes = 0;
    let world = [Vector3::x(), Vector3::y(), Vector3::z()];
    let faces = [cols[1].cross(&cols[2]), cols[2].cross(&cols[0]), cols[0].cross(&cols[1])];
    let edges = world.iter().flat_map(|e| cols.iter().map(move |c| e.cross(c)));
    for n in faces.into_iter().chain(edges) {
        let Some(n) = n.try_normalize(1e-12) else { continue };
        let r = 0.5 * cols.iter().map(|c| n.dot(c).abs()).sum::<f64>() + 0.5 * (n.x.abs() + n.y.abs() + n.z.abs()) + TOUCH + dilation;
        axes[n_axes] = ([n.x, n.y, n.z], r);
        n_axes += 1;
    }
    (axes, n_axes)
}

/// ⌊y⌋ without a libm call (baseline x86-64 has no rounding instruction).
#[inline]
fn ifloor(y: f64) -> i64 {
    let t = y as i64;
    t - ((t as f64) > y) as i64
}

impl<'a> HitTest<'a> {
    /// The test of `criterion` against `tumor` for the members `affines`.
    pub fn new(tumor: &'a TumorLookup<'a>, criterion: Criterion, affines: &'a [[f64; 12]]) -> Self {
        let half_diagonal = tumor.spacing_mm * 3f64.sqrt() / 2.0;
        let (offset_radius, slack) = match criterion {
            Criterion::Centre => (0.0, half_diagonal),
            Criterion::Surface => (half_diagonal, 2.0 * half_diagonal),
        };
        let bits = bitset(tumor.tumor);
        let dilated = match criterion {
            Criterion::Centre => Vec::new(),
            Criterion::Surface => bitset(&dilate26(tumor.tumor, tumor.dims)),
        };
        let lin = linear_deviation_norms(affines);
        let views = affines.par_iter().map(|a| MemberView::new(a, criterion, tumor)).collect();
        Self { criterion, affines, lin, views, bits, dilated, offset_radius, slack: slack + 1e-9, tumor, use_shift_tables: true, fields: &[] }
    }

    /// The same test for members that also carry a deformation field each (`fields[i]` for
    /// member i; an empty slice keeps them rigid).
    pub fn with_fields(mut self, fields: &'a [Field]) -> Self {
        self.fields = if fields.len() == self.affines.len() { fields } else { &[] };
        self
    }

    /// For every member, an upper bound on its displacement over the ball (centre, radius):
    /// [`displacement_bounds`] plus the field's bound sup |u|.
    pub fn displacement_bounds(&self, centre: &Point3, radius: f64) -> Vec<f64> {
        let mut b = displacement_bounds(self.affines, &self.lin, centre, radius);
        for (b, f) in b.iter_mut().zip(self.fields) {
            *b += f.sup_mm;
        }
        b
    }
}

/// What a deformed member adds, over a brick of radius r around c, to the bounds of its
/// affine part: its displacement at c, u(c), and how far the rest of the brick departs from
/// the member's affine part moved by u(c): |u(x) − u(c)| ≤ ‖∇u(c)‖ |x − c| + ½ K |x − c|².
#[derive(Clone, Copy)]
struct BrickField {
    u: Vector3,
    /// ∇u(c).
    jacobian: Matrix3,
    /// ‖∇u(c)‖ (Frobenius, ≥ the spectral norm).
    jac: f64,
    /// K, the field's second-derivative bound.
    curv: f64,
}

impl BrickField {
    fn at(f: &Field, c: &Point3) -> Self {
        let (u, j) = f.with_jacobian(c);
        Self { u, jacobian: j, jac: j.norm() * (1.0 + 1e-12), curv: f.curvature_bound }
    }

    /// Bound on |u(x) − u(c)| for |x − c| ≤ r.
    fn spread(&self, r: f64) -> f64 {
        self.jac * r + 0.5 * self.curv * r * r + 2.0 * crate::margin::deform::FIELD_ROUNDING_MM
    }
}

/// The mask as a bit set (bit v of word v/64).
pub fn bitset(mask: &[u8]) -> Vec<u64> {
    let mut bits = vec![0u64; mask.len().div_ceil(64)];
    for (v, &m) in mask.iter().enumerate() {
        if m != 0 {
            bits[v >> 6] |= 1 << (v & 63);
        }
    }
    bits
}

/// The mask dilated by its 26-neighbourhood (separably: one voxel along x, then y, then z).
pub fn dilate26(mask: &[u8], dims: [usize; 3]) -> Vec<u8> {
    let mut cur: Vec<u8> = mask.iter().map(|&m| (m != 0) as u8).collect();
    let strides = [1, dims[0], dims[0] * dims[1]];
    for a in 0..3 {
        let src = cur.clone();
        let s = strides[a];
        let mut v = 0;
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let c = [i, j, k][a];
                    if src[v] == 0 && ((c > 0 && src[v - s] != 0) || (c + 1 < dims[a] && src[v + s] != 0)) {
                        cur[v] = 1;
                    }
                    v += 1;
                }
            }
        }
    }
    cur
}

#[inline]
fn dot3(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

impl HitTest<'_> {
    #[inline]
    fn bit(bits: &[u64], v: usize) -> bool {
        bits[v >> 6] >> (v & 63) & 1 != 0
    }

    /// Does the voxel displayed at `x` leave tumor behind under the member `m`? Centre: its
    /// moved centre's nearest voxel is tumor (as [`TumorLookup::contains`] of A x but for an
    /// exact half-way point). Surface: its moved cube meets a tumor voxel's cube
    /// ([`crate::margin::risk::moved_cube_meets_cube`], the reference, decides the same).
    #[inline]
    fn lands_inside(&self, m: &MemberView, x: &Point3) -> bool {
        let t = self.tumor;
        let g = &m.g;
        let f = [
            g[0] * x.x + g[1] * x.y + g[2] * x.z + g[3],
            g[4] * x.x + g[5] * x.y + g[6] * x.z + g[7],
            g[8] * x.x + g[9] * x.y + g[10] * x.z + g[11],
        ];
        let dims = t.dims;
        // Nothing within reach off the grid (NaN fails too).
        if !(0..3).all(|a| f[a] > -1.0 - m.half[a] && f[a] < dims[a] as f64 + 1.0 + m.half[a]) {
            return false;
        }
        let inside = |i: i64, j: i64, k: i64| i >= 0 && j >= 0 && k >= 0 && (i as usize) < dims[0] && (j as usize) < dims[1] && (k as usize) < dims[2];
        let lin = |i: i64, j: i64, k: i64| i as usize + dims[0] * (j as usize + dims[1] * k as usize);
        let n = [ifloor(f[0]), ifloor(f[1]), ifloor(f[2])];
        if self.criterion == Criterion::Centre {
            return inside(n[0], n[1], n[2]) && Self::bit(&self.bits, lin(n[0], n[1], n[2]));
        }
        if inside(n[0], n[1], n[2]) {
            let v = lin(n[0], n[1], n[2]);
            // The moved centre lies in that voxel's cube.
            if Self::bit(&self.bits, v) {
                return true;
            }
            if m.local && !Self::bit(&self.dilated, v) {
                return false;
            }
        } else if m.local {
            // Outside the grid by more than a voxel: nothing within reach (the tumor never
            // touches the grid's edge).
            if (0..3).any(|a| n[a] < -1 || n[a] > dims[a] as i64) {
                return false;
            }
        }
        // Candidates: the voxels whose closed cube meets the moved cube's bounding box,
        // |k − F| ≤ ½ + half per axis with F = f − ½.
        let lo = [0, 1, 2].map(|a| -ifloor(1.0 + m.half[a] - f[a]));
        let hi = [0, 1, 2].map(|a| ifloor(f[a] + m.half[a]));
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    if !inside(i, j, k) || !Self::bit(&self.bits, lin(i, j, k)) {
                        continue;
                    }
                    let d = [f[0] - 0.5 - i as f64, f[1] - 0.5 - j as f64, f[2] - 0.5 - k as f64];
                    if m.axes[..m.n_axes].iter().all(|(ax, r)| dot3(ax, &d).abs() <= *r) {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// A proof, without evaluating the field at x, that [`HitTest::lands_inside_deformed`]
    /// reports a miss for the voxel x: `y_lin` = A x + u(c) + ∇u(c)(x − c) is the moved centre
    /// linearised at a point c at distance `r` = |x − c| (the brick's centre), `half` the
    /// moved cube's bounding-box half extent under L + ∇u(c) (index units), K the field's
    /// second-derivative bound. The true moved centre lies within ½ K r² of `y_lin`, and
    /// ‖∇u(x) − ∇u(c)‖₂ ≤ K r widens each half extent by at most ½ √3 K r, so the
    /// candidate box of the exact test lies within this one grown by both. Surface criterion
    /// only: when that box lies in the 26-neighbourhood of `y_lin`'s nearest voxel and the
    /// dilated tumor does not hold it, no tumor voxel is in reach (`false`: no proof, test it).
    #[inline]
    fn misses_linearised(&self, y_lin: &Point3, r: f64, half: &[f64; 3], field: &Field) -> bool {
        if self.criterion != Criterion::Surface {
            return false;
        }
        let t = self.tumor;
        let inv = 1.0 / t.spacing_mm;
        let rho = self.offset_radius;
        let curv = field.curvature_bound;
        let dilation = (0.5 * curv * rho * rho + crate::margin::deform::FIELD_ROUNDING_MM) * inv;
        let shift = (0.5 * curv * r * r + 4.0 * crate::margin::deform::FIELD_ROUNDING_MM) * inv + 1e-7;
        // (Half extents are in index units already: ½ Σ_j |M_aj| for a cube of edge one voxel.)
        let widen = 0.5 * 3f64.sqrt() * curv * r + 1e-7;
        let f = [(y_lin.x - t.origin.x) * inv + 0.5, (y_lin.y - t.origin.y) * inv + 0.5, (y_lin.z - t.origin.z) * inv + 0.5];
        // The exact test's centre F lies within `shift` of f and its half extents are at most
        // `h`, so its candidates along an axis, ⌈F − 1 − H⌉ ..= ⌊F + H⌋, lie in
        // ⌈f − 1 − reach⌉ ..= ⌊f + reach⌋ (reach = shift + h).
        let dims = t.dims;
        let mut n = [0i64; 3];
        for a in 0..3 {
            let h = half[a] + TOUCH + dilation + widen;
            let reach = shift + h;
            let na = ifloor(f[a]);
            // Candidates along a: ⌈f − 1 − reach⌉ ..= ⌊f + reach⌋ must lie in na − 1 ..= na + 1.
            if !(f[a] - 1.0 - reach > (na - 2) as f64 && f[a] + reach < (na + 2) as f64) {
                return false;
            }
            n[a] = na;
        }
        let inside = (0..3).all(|a| n[a] >= 0 && (n[a] as usize) < dims[a]);
        if !inside {
            // Beyond a voxel off the grid: nothing within reach (the tumor never touches the
            // grid's edge); otherwise no proof.
            return (0..3).any(|a| n[a] < -1 || n[a] > dims[a] as i64);
        }
        let v = n[0] as usize + dims[0] * (n[1] as usize + dims[1] * n[2] as usize);
        !Self::bit(&self.dilated, v)
    }

    /// [`HitTest::lands_inside`] for member `member` with its deformation field `field`: the
    /// voxel's moved centre is A x + u(x), its moved cube lies in the parallelepiped of
    /// M = L + ∇u(x) around it dilated by δ = ½ K ρ² (see [`crate::margin::deform`]), and the
    /// test is the separating-axis test of that dilated parallelepiped (every radius + δ/h):
    /// never a miss where the true image of the cube meets the tumor.
    fn lands_inside_deformed(&self, member: usize, field: &Field, x: &Point3) -> bool {
        let t = self.tumor;
        let a = &self.affines[member];
        let (u, jac) = field.with_jacobian(x);
        let y = apply(a, x) + u;
        let inv = 1.0 / t.spacing_mm;
        let f = [(y.x - t.origin.x) * inv + 0.5, (y.y - t.origin.y) * inv + 0.5, (y.z - t.origin.z) * inv + 0.5];
        let dims = t.dims;
        let inside = |i: i64, j: i64, k: i64| i >= 0 && j >= 0 && k >= 0 && (i as usize) < dims[0] && (j as usize) < dims[1] && (k as usize) < dims[2];
        let lin = |i: i64, j: i64, k: i64| i as usize + dims[0] * (j as usize + dims[1] * k as usize);
        if self.criterion == Criterion::Centre {
            if !(0..3).all(|a| f[a] >= 0.0 && f[a] < dims[a] as f64) {
                return false;
            }
            let n = [ifloor(f[0]), ifloor(f[1]), ifloor(f[2])];
            return inside(n[0], n[1], n[2]) && Self::bit(&self.bits, lin(n[0], n[1], n[2]));
        }
        let m = Matrix3::new(a[0], a[1], a[2], a[4], a[5], a[6], a[8], a[9], a[10]) + jac;
        let rho = self.offset_radius;
        let dilation = (0.5 * field.curvature_bound * rho * rho + crate::margin::deform::FIELD_ROUNDING_MM) * inv;
        let half = [0, 1, 2].map(|r| 0.5 * (m[(r, 0)].abs() + m[(r, 1)].abs() + m[(r, 2)].abs()) + TOUCH + dilation);
        if !(0..3).all(|a| f[a] > -1.0 - half[a] && f[a] < dims[a] as f64 + 1.0 + half[a]) {
            return false;
        }
        let local = half.iter().all(|&h| h < 1.0);
        let n = [ifloor(f[0]), ifloor(f[1]), ifloor(f[2])];
        if inside(n[0], n[1], n[2]) {
            let v = lin(n[0], n[1], n[2]);
            if Self::bit(&self.bits, v) {
                return true;
            }
            if local && !Self::bit(&self.dilated, v) {
                return false;
            }
        } else if local && (0..3).any(|a| n[a] < -1 || n[a] > dims[a] as i64) {
            return false;
        }
        let lo = [0, 1, 2].map(|a| -ifloor(1.0 + half[a] - f[a]));
        let hi = [0, 1, 2].map(|a| ifloor(f[a] + half[a]));
        let mut axes = None;
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    if !inside(i, j, k) || !Self::bit(&self.bits, lin(i, j, k)) {
                        continue;
                    }
                    let (ax, n_ax) = axes.get_or_insert_with(|| sat_axes(&[m.column(0).into(), m.column(1).into(), m.column(2).into()], dilation));
                    let d = [f[0] - 0.5 - i as f64, f[1] - 0.5 - j as f64, f[2] - 0.5 - k as f64];
                    if ax[..*n_ax].iter().all(|(ax, r)| dot3(ax, &d).abs() <= *r) {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Can a voxel of brick `b`, which member `m` (with ‖L − I‖₂ = `lin`) displaces by `v` at
    /// the brick's centre, land inside the tumor? `false` is a proof; `true` means the brick
    /// must be searched. For a voxel x of the brick, g(x) = ijk(x) + ½ + w with
    /// w = (v + (L − I)(x − c))/h within ε = ‖L − I‖₂ r / h of v/h per axis, so the voxels it
    /// can reach are ijk(x) + s with, per axis, s ∈ [⌊½ + v/h − ε⌋, ⌊½ + v/h + ε⌋] (centre) or
    /// s ∈ [⌈v/h − ε − ½ − half⌉, ⌊v/h + ε + ½ + half⌋] (surface: every voxel whose cube meets
    /// the moved cube's bounding box).
    ///
    /// A deformed member (`field`: its field at the brick's centre, already in `v`) departs
    /// from that translation by at most `field.spread(r)` more, and its moved cubes are larger
    /// by at most (‖∇u‖ ρ + ½ K ρ²)/h per axis, with ‖∇u‖ ≤ ‖∇u(c)‖ + K r over the brick.
    fn brick_may_hit(&self, bricks: &Bricks, b: &Brick, m: &MemberView, v: &Vector3, lin: f64, field: Option<BrickField>) -> bool {
        let r = bricks.shift_radius;
        let inv = 1.0 / self.tumor.spacing_mm;
        // 1e-7 voxel covers the rounding of the composed map (its entries are ≲ 1e3).
        let mut eps = lin * b.radius * inv + 1e-7;
        let mut half = m.half;
        if let Some(f) = field {
            eps += f.spread(b.radius) * inv;
            let rho = self.offset_radius;
            let grow = ((f.jac + f.curv * b.radius) * rho + 0.5 * f.curv * rho * rho) * inv;
            for h in &mut half {
                *h += grow;
            }
        }
        let (mut lo, mut hi) = ([0i32; 3], [0i32; 3]);
        for a in 0..3 {
            let w = v[a] * inv;
            let (l, h) = match self.criterion {
                Criterion::Centre => (ifloor(0.5 + w - eps), ifloor(0.5 + w + eps)),
                Criterion::Surface => (-ifloor(0.5 + half[a] + eps - w), ifloor(w + eps + 0.5 + half[a])),
            };
            if !(l >= -(r as i64) && h <= r as i64) {
                return true;
            }
            (lo[a], hi[a]) = (l as i32, h as i32);
        }
        let w = (2 * r + 1) as usize;
        let table = b.shifts.get_or_init(|| (0..w * w * w).map(|_| AtomicU8::new(SHIFT_UNKNOWN)).collect());
        for sz in lo[2]..=hi[2] {
            for sy in lo[1]..=hi[1] {
                for sx in lo[0]..=hi[0] {
                    let e = &table[(sx + r) as usize + w * ((sy + r) as usize + w * (sz + r) as usize)];
                    let state = match e.load(Ordering::Relaxed) {
                        SHIFT_UNKNOWN => {
                            // A pure function of the brick and s: racing threads store the same.
                            let s = if self.shifted_hits(b, [sx, sy, sz]) { SHIFT_HITS } else { SHIFT_MISSES };
                            e.store(s, Ordering::Relaxed);
                            s
                        }
                        s => s,
                    };
                    if state == SHIFT_HITS {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Does some voxel of `b`, shifted by `s` whole voxels, fall on a tumor voxel?
    fn shifted_hits(&self, b: &Brick, s: [i32; 3]) -> bool {
        let d = self.tumor.dims;
        b.ijk.iter().any(|c| {
            let (i, j, k) = (c[0] + s[0], c[1] + s[1], c[2] + s[2]);
            if i < 0 || j < 0 || k < 0 || i as usize >= d[0] || j as usize >= d[1] || k as usize >= d[2] {
                return false;
            }
            let v = i as usize + d[0] * (j as usize + d[1] * k as usize);
            self.bits[v >> 6] >> (v & 63) & 1 != 0
        })
    }

    /// Visit every voxel that may land inside the tumor under member `member` until `visit` returns true;
    /// returns that voxel. Two passes over the bricks (by nearest voxel): first those the
    /// member moves towards the tumor (where its hits are), then the rest; within a brick,
    /// cells by nearest voxel, voxels by distance then index. The order only decides which
    /// hit is found first; every brick is visited unless a hit stops the search. `reach`
    /// bounds the member's displacement anywhere (+ slack).
    /// [`Bricks::refresh`] must have run since the last change.
    /// `memo`: what earlier searches of this member proved ([`Memo`]), for a search that
    /// stops at its first hit and skips nothing (`skip` always false): bricks proven free of
    /// hits are passed over, and so (for a deformed member) are voxels proven misses; what
    /// this search proves is added. The first hit is the same with or without it.
    fn search(&self, bricks: &Bricks, member: usize, reach: f64, skip: impl Fn(u32) -> bool, mut memo: Memo, mut visit: impl FnMut(f64, u32) -> bool) -> Option<(f64, u32)> {
        let (a, m, lin) = (&self.affines[member], &self.views[member], self.lin[member]);
        let field = self.fields.get(member);
        for towards in [true, false] {
            for (&s, hot) in bricks.order.iter().zip(&bricks.hot) {
                if hot.min_d > reach {
                    break;
                }
                if memo.bricks.as_ref().is_some_and(|p| p.get(hot.slot as usize) == Some(&hot.inserts.wrapping_add(1))) {
                    continue;
                }
                let mut v = apply(a, &hot.centre) - hot.centre;
                // Which pass a brick belongs to follows the member's affine part (for a deformed
                // member too: its field is evaluated once per brick, in that brick's pass).
                if (v.dot(&hot.outward) < 0.0) != towards {
                    continue;
                }
                // Leaving the block without returning proves the brick free of hits.
                'brick: {
                    let footprint = hot.radius + self.offset_radius;
                    let mut disp = v.norm() + lin * footprint + self.slack;
                    let mut bf = None;
                    if let Some(f) = field {
                        // sup |u| first: most bricks are out of reach at the cost of the affine.
                        if hot.min_d > disp + f.sup_mm {
                            break 'brick;
                        }
                        let g = BrickField::at(f, &hot.centre);
                        v += g.u;
                        disp = v.norm() + lin * footprint + g.spread(footprint) + self.slack;
                        bf = Some(g);
                    }
                    if hot.min_d > disp {
                        break 'brick;
                    }
                    let b = &bricks.slots[s];
                    if self.use_shift_tables && !self.brick_may_hit(bricks, b, m, &v, lin, bf) {
                        break 'brick;
                    }
                    // A deformed member's displacement at a voxel x of the brick, linearised at the
                    // brick's centre: v + (L − I + ∇u(c))(x − c), within ½ K |x − c|² (and its
                    // footprint within ‖L − I + ∇u(c)‖ ρ + the same remainder at |x − c| + ρ).
                    let linearised = bf.map(|g| {
                        let lj = Matrix3::new(a[0] - 1.0, a[1], a[2], a[4], a[5] - 1.0, a[6], a[8], a[9], a[10] - 1.0) + g.jacobian;
                        // Half extent per axis (index units) of the moved cube's bounding box
                        // under M = L + ∇u(c): ½ Σ_j |M_aj|.
                        let m = lj + Matrix3::identity();
                        let half = [0, 1, 2].map(|r| 0.5 * (m[(r, 0)].abs() + m[(r, 1)].abs() + m[(r, 2)].abs()));
                        (lj, lj.norm() * (1.0 + 1e-12), g.curv, half)
                    });
                    for c in &b.cells {
                        if c.min_d > disp {
                            break;
                        }
                        for k in c.start as usize..c.end as usize {
                            let (d, idx, _) = b.items[k];
                            if d > disp {
                                break;
                            }
                            if skip(idx) {
                                continue;
                            }
                            let hit = match (field, &linearised) {
                                (Some(f), Some((lj, ljn, curv, half))) => {
                                    let dx = b.pos[k] - hot.centre;
                                    let moved = v + lj * dx;
                                    let r = dx.norm() + self.offset_radius;
                                    let bound = moved.norm() + ljn * self.offset_radius + 0.5 * curv * r * r + 2.0 * crate::margin::deform::FIELD_ROUNDING_MM + self.slack;
                                    if d > bound || memo.voxels.as_ref().is_some_and(|v| v.contains(&idx)) || self.misses_linearised(&(b.pos[k] + moved), dx.norm(), half, f) {
                                        false
                                    } else {
                                        let hit = self.lands_inside_deformed(member, f, &b.pos[k]);
                                        if !hit {
                                            if let Some(v) = memo.voxels.as_mut() {
                                                v.insert(idx);
                                            }
                                        }
                                        hit
                                    }
                                }
                                _ => self.lands_inside(m, &b.pos[k]),
                            };
                            if hit && visit(d, idx) {
                                return Some((d, idx));
                            }
                        }
                    }
                }
                if let Some(p) = memo.bricks.as_mut() {
                    let slot = hot.slot as usize;
                    if p.len() <= slot {
                        p.resize(slot + 1, 0);
                    }
                    p[slot] = hot.inserts.wrapping_add(1);
                }
            }
        }
        None
    }

    /// Every voxel that lands inside the tumor under member `member` (see [`HitTest::first_hit`]).
    pub fn all_hits(&self, bricks: &Bricks, member: usize, reach: f64) -> Vec<u32> {
        self.hits_except(bricks, member, reach, |_| false)
    }

    /// Every voxel for which `skip` is false that lands inside the tumor under member
    /// `member` (`skip` is asked first, so known voxels cost no test).
    pub fn hits_except(&self, bricks: &Bricks, member: usize, reach: f64, skip: impl Fn(u32) -> bool) -> Vec<u32> {
        self.hits_except_remembering(bricks, member, reach, skip, None)
    }

    /// [`HitTest::hits_except`] with `misses`, a deformed member's voxels proven misses by
    /// earlier searches (skipped without a test; what this search proves is added).
    pub fn hits_except_remembering(&self, bricks: &Bricks, member: usize, reach: f64, skip: impl Fn(u32) -> bool, misses: Option<&mut Misses>) -> Vec<u32> {
        let memo = Memo { bricks: None, voxels: misses.filter(|_| self.deformed()) };
        let mut out = Vec::new();
        self.search(bricks, member, reach, skip, memo, |_, idx| {
            out.push(idx);
            false
        });
        out
    }

    /// The first voxel that lands inside the tumor under member `member`, if any, in the
    /// search order of [`HitTest::search`]. `reach` bounds the member's displacement anywhere
    /// (+ slack). [`Bricks::refresh`] must have run since the last change.
    pub fn first_hit(&self, bricks: &Bricks, member: usize, reach: f64) -> Option<(f64, u32)> {
        self.search(bricks, member, reach, |_| false, Memo::default(), |_, _| true)
    }

    /// [`HitTest::first_hit`] (the same voxel) with `memo`, what earlier searches of this
    /// member proved: bricks of `bricks` free of hits (valid while a brick only loses voxels)
    /// and, for a deformed member, voxels that miss. Both are skipped without a test, and
    /// what this search proves is added. `memo` belongs to one member; its bricks part to one
    /// [`Bricks`].
    pub fn first_hit_remembering(&self, bricks: &Bricks, member: usize, reach: f64, memo: Memo) -> Option<(f64, u32)> {
        let memo = Memo { voxels: memo.voxels.filter(|_| self.deformed()), ..memo };
        self.search(bricks, member, reach, |_| false, memo, |_, _| true)
    }

    /// Whether the members carry deformation fields.
    pub fn deformed(&self) -> bool {
        !self.fields.is_empty()
    }
}
