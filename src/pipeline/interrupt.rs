//! SIGINT and SIGTERM as a request to stop: a program that asks for it
//! (replay) stops reading, finishes the set being reconstructed (the sets
//! queued behind it fail as interrupted), closes its outputs and writes its
//! summary, instead of dying with them half written. (Live
//! runs notice signals through iceoryx2's node.)

use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    REQUESTED.store(true, Ordering::SeqCst);
}

/// From now on SIGINT and SIGTERM request a stop instead of ending the
/// process.
pub fn stop_on_signals() {
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: the handler only stores to an atomic; `signal` installs it
        // for this process.
        unsafe {
            libc::signal(signal, on_signal as *const () as libc::sighandler_t);
        }
    }
}

/// Whether a stop was requested.
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}
