//! Registration of the swab to the kidney surface (paper II-A) and the registration
//! ensemble (II-B).

pub mod ensemble;
pub mod icp;
pub mod io;
pub mod target;

use serde::{Deserialize, Serialize};

use crate::error::RegistrationError;
use crate::math::{rigid_about, Iso3, Point3, Vector3};
pub use ensemble::{Ensemble, EnsembleOptions, Member};
pub use icp::{icp, IcpMetric, IcpOptions, IcpResult};
pub use target::{MeshTarget, PointTarget, Target};

/// Multi-start options for the nominal registration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NominalOptions {
    /// Rotation offsets (deg) tried about each axis around the guess, in both directions.
    pub start_rotations_deg: [f64; 2],
    /// Registration fails when the best RMSE exceeds this (mm).
    pub max_fit_rmse_mm: f64,
    /// Fewest swab points accepted.
    pub min_points: usize,
}

impl Default for NominalOptions {
    fn default() -> Self {
        Self { start_rotations_deg: [10.0, 20.0], max_fit_rmse_mm: 3.0, min_points: 20 }
    }
}

/// The nominal registration: `image_from_robot`, its fit and how it was found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nominal {
    pub image_from_robot: Iso3,
    pub fit: IcpResult,
    pub starts_tried: usize,
    /// Index of the winning start (0 = the guess itself).
    pub best_start: usize,
}

pub fn centroid(points: &[Point3]) -> Point3 {
    Point3::from(points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / points.len().max(1) as f64)
}

/// Register the swab (robot frame) to the target surface (image frame), multi-start ICP
/// around `guess` (`image_from_robot`). The start with the lowest RMSE wins.
pub fn register_nominal(
    swab_robot: &[Point3],
    target: &dyn Target,
    guess: &Iso3,
    icp_opts: &IcpOptions,
    opts: &NominalOptions,
) -> Result<Nominal, RegistrationError> {
    if swab_robot.len() < opts.min_points {
        return Err(RegistrationError::TooFewPoints { got: swab_robot.len(), need: opts.min_points });
    }
    let c = guess * centroid(swab_robot);
    let mut starts = vec![*guess];
    for &deg in &opts.start_rotations_deg {
        for axis in 0..3 {
            for sign in [-1.0, 1.0] {
                let mut rv = Vector3::zeros();
                rv[axis] = sign * deg.to_radians();
                starts.push(rigid_about(&c, &rv, &Vector3::zeros()) * guess);
            }
        }
    }
    let mut best: Option<(usize, IcpResult)> = None;
    for (i, s) in starts.iter().enumerate() {
        let r = match icp(swab_robot, target, s, icp_opts) {
            Ok(r) => r,
            Err(RegistrationError::Diverged) => continue,
            Err(e) => return Err(e),
        };
        if best.as_ref().is_none_or(|(_, b)| r.rmse_mm < b.rmse_mm) {
            best = Some((i, r));
        }
    }
    let Some((best_start, fit)) = best else {
        return Err(RegistrationError::NoFit { rmse_mm: f64::INFINITY, limit_mm: opts.max_fit_rmse_mm, starts: starts.len() });
    };
    if !(fit.rmse_mm <= opts.max_fit_rmse_mm) {
        return Err(RegistrationError::NoFit { rmse_mm: fit.rmse_mm, limit_mm: opts.max_fit_rmse_mm, starts: starts.len() });
    }
    Ok(Nominal { image_from_robot: fit.transform, fit, starts_tried: starts.len(), best_start })
}
