//! Where frames come from and go live: one frame contract, carried by
//! iceoryx2 shared memory between the processes of one host and by Zenoh
//! between hosts (recordings are in [`crate::recording`]).

pub mod contract;
pub mod ipc;
pub mod network;
