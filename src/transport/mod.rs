//! Where frames come from and go live: iceoryx2 shared memory between camera
//! processes and the processor (recordings are in [`crate::recording`]).

pub mod ipc;
