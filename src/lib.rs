//! # safemargin
//!
//! Registration-aware, statistically guaranteed safety margins around a kidney tumor for
//! robot-assisted partial nephrectomy.
//!
//! The pipeline follows the paper's sections:
//! register the swab (II-A) → ensemble of registrations (II-B) → overall positive-margin risk
//! (II-C) and point risk (II-D) → margin growth (II-E) → outputs. See [`pipeline`] for the
//! entry point and `ARCHITECTURE.md` for the module map.

#![forbid(unsafe_code)]
// Checks of untrusted numbers are written `!(x <= limit)` on purpose: NaN fails every
// comparison, so the negated form rejects it where `x > limit` would let it through.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::nonminimal_bool)]

pub mod app;
pub mod bag;
pub mod bench;
pub mod capture;
pub mod config;
pub mod data;
pub mod displayed;
pub mod error;
pub mod margin;
pub mod math;
pub mod mesh;
pub mod phantom;
pub mod pipeline;
pub mod preview;
mod plot;
pub mod registration;
pub mod report;
pub mod swab;
pub mod validate;
pub mod ros;
pub mod volume;

pub use error::{Error, Result};
