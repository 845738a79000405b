//! The obstacle detector offline (paper Section 3.2): [`train`] on reconstructed images,
//! [`eval`] Figures 10-12, the position errors and the COCO export.

pub mod belief;
pub mod eval;
pub mod train;
