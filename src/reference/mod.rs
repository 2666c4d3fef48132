//! Interoperation with the published reference implementation: its pickle
//! files read as value trees, its released checkpoints converted into model
//! bundles, the reference-parity fixtures' weights regenerated from their
//! recipe, and this port checked against the fixtures' stored outputs.

pub mod convert;
pub mod fixture;
pub mod parity;
pub mod pickle;
