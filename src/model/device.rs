//! Where the model runs: the CPU (packed inference kernels) or a CUDA GPU
//! through candle's CUDA backend (a build with `--features cuda`).

use std::fmt;
use std::str::FromStr;

use candle_core::Device;

/// A compute device named on the command line: `cpu`, `cuda` (GPU 0) or
/// `cuda:N`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum ComputeDevice {
    /// The CPU.
    #[default]
    Cpu,
    /// A CUDA GPU by ordinal.
    Cuda(usize),
}

/// Why a device cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// Not a device name.
    #[error("device `{0}`: expected cpu, cuda or cuda:N")]
    Name(String),
    /// This binary has no CUDA backend.
    #[error(
        "device `{0}`: this tofu was built without CUDA (build it with `--features cuda`, docs/gpu.md)"
    )]
    NotBuilt(ComputeDevice),
    /// The backend could not open the device (no driver, no such GPU…).
    #[error("device `{device}`: {reason}")]
    Open {
        /// The device asked for.
        device: ComputeDevice,
        /// What candle's backend said.
        reason: String,
    },
}

impl ComputeDevice {
    /// Whether this binary was built with candle's CUDA backend.
    pub const CUDA_BUILT: bool = cfg!(feature = "cuda");

    /// Opens the device.
    pub fn open(self) -> Result<Device, DeviceError> {
        match self {
            ComputeDevice::Cpu => Ok(Device::Cpu),
            ComputeDevice::Cuda(_) if !Self::CUDA_BUILT => Err(DeviceError::NotBuilt(self)),
            ComputeDevice::Cuda(ordinal) => {
                Device::new_cuda(ordinal).map_err(|e| DeviceError::Open {
                    device: self,
                    reason: e.to_string(),
                })
            }
        }
    }
}

impl FromStr for ComputeDevice {
    type Err = DeviceError;

    fn from_str(name: &str) -> Result<ComputeDevice, DeviceError> {
        match name {
            "cpu" => Ok(ComputeDevice::Cpu),
            "cuda" => Ok(ComputeDevice::Cuda(0)),
            _ => name
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(ComputeDevice::Cuda)
                .ok_or_else(|| DeviceError::Name(name.to_string())),
        }
    }
}

impl fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ComputeDevice::Cpu => write!(f, "cpu"),
            ComputeDevice::Cuda(ordinal) => write!(f, "cuda:{ordinal}"),
        }
    }
}

impl serde::Serialize for ComputeDevice {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for name in ["cpu", "cuda:0", "cuda:3"] {
            assert_eq!(name.parse::<ComputeDevice>().unwrap().to_string(), name);
        }
        assert_eq!(
            "cuda".parse::<ComputeDevice>().unwrap(),
            ComputeDevice::Cuda(0)
        );
        for bad in ["gpu", "cuda:", "cuda:x", "CPU", ""] {
            assert!(matches!(
                bad.parse::<ComputeDevice>(),
                Err(DeviceError::Name(_))
            ));
        }
    }

    #[test]
    fn the_cpu_opens_and_cuda_needs_its_build() {
        assert!(ComputeDevice::Cpu.open().unwrap().is_cpu());
        if !ComputeDevice::CUDA_BUILT {
            let message = ComputeDevice::Cuda(0).open().unwrap_err().to_string();
            assert!(message.contains("--features cuda"), "{message}");
        }
    }
}
