//! Wiring of sources, stages and sinks into the programs users run: one
//! stage graph (`driver`) of prepare, reconstruct and sinks, fed by a frame
//! source (a recording in `replay`, a live rig in `live`, its frames over
//! either transport in `live_rig`); live recording (`record`), the bridge of a
//! host's cameras to the network (`bridge`), session control over HTTP
//! (`control`) and recording synchronization (`inspect`).

pub mod accounting;
pub mod bridge;
pub mod control;
pub mod driver;
pub mod inspect;
pub mod interrupt;
pub mod latest;
pub mod live;
pub mod live_rig;
pub mod prepare;
pub mod reconstruct;
pub mod record;
pub mod replay;
pub mod sinks;
pub mod truth;
pub mod view_check;
