//! Wiring of sources, stages and sinks into the programs users run.

pub mod inspect;
pub mod latest;
pub mod live;
pub mod record;
pub mod replay;
pub mod stages;
