//! How a measurement was made, stated at the top of its report: the command
//! that ran, the model and rig it measured, and how long it took here.

use std::path::Path;

/// The provenance of one report.
#[derive(Debug, Clone)]
pub struct RunInfo {
    /// The command line, as typed.
    pub command: String,
    /// Model bundle measured.
    pub model: String,
    /// Rig whose cameras rendered the views.
    pub rig: String,
    /// Wall time of the measurement, s.
    pub seconds: f64,
}

impl RunInfo {
    /// This process's command line with `model`, `rig` and `seconds`.
    pub fn of_this_process(model: &Path, rig: &Path, seconds: f64) -> RunInfo {
        RunInfo {
            command: std::env::args().collect::<Vec<_>>().join(" "),
            model: model.display().to_string(),
            rig: rig.display().to_string(),
            seconds,
        }
    }
}
