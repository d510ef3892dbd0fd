//! Where libtorch runs the detectors: the CPU (the default) or one CUDA device. Modules are loaded
//! onto the device and warmed up there; inputs are assembled on the host and copied over per call,
//! scores copied back, so sessions and batching are the same on either.

use std::fmt;
use std::str::FromStr;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(try_from = "String")]
pub enum ComputeDevice {
    #[default]
    Cpu,
    Cuda(usize),
}

#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error("invalid device `{0}`: expected `cpu`, `cuda` or `cuda:N`")]
    Invalid(String),
    #[error("device {device} was asked for, but libtorch sees {count} CUDA device(s){hint}")]
    Unavailable { device: ComputeDevice, count: usize, hint: &'static str },
}

impl FromStr for ComputeDevice {
    type Err = DeviceError;

    fn from_str(text: &str) -> Result<Self, DeviceError> {
        match text.trim() {
            "cpu" => Ok(ComputeDevice::Cpu),
            "cuda" => Ok(ComputeDevice::Cuda(0)),
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(ComputeDevice::Cuda)
                .ok_or_else(|| DeviceError::Invalid(text.to_owned())),
        }
    }
}

impl TryFrom<String> for ComputeDevice {
    type Error = DeviceError;

    fn try_from(text: String) -> Result<Self, DeviceError> {
        text.parse()
    }
}

impl fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ComputeDevice::Cpu => f.write_str("cpu"),
            ComputeDevice::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl ComputeDevice {
    pub fn torch(self) -> tch::Device {
        match self {
            ComputeDevice::Cpu => tch::Device::Cpu,
            ComputeDevice::Cuda(n) => tch::Device::Cuda(n),
        }
    }

    /// Refuses a CUDA device that libtorch cannot see, before anything is bound or loaded: a
    /// server asked for a GPU must not quietly serve from the CPU at a tenth of the capacity the
    /// deployment was sized for.
    pub fn check_available(self) -> Result<(), DeviceError> {
        let ComputeDevice::Cuda(index) = self else { return Ok(()) };
        let count = usize::try_from(tch::Cuda::device_count()).unwrap_or(0);
        if index < count {
            return Ok(());
        }
        let hint = match (count, cfg!(feature = "cuda")) {
            (0, false) => " (this server was built without the `cuda` feature, so libtorch_cuda is not loaded: \
                           `cargo build --release --features cuda`); `--device cpu` serves from the CPU",
            (0, true) => " (no GPU is visible to this process, or its libtorch was built without CUDA); \
                          `--device cpu` serves from the CPU",
            _ => "",
        };
        Err(DeviceError::Unavailable { device: self, count, hint })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_cpu_cuda_and_an_indexed_cuda_device() {
        assert_eq!("cpu".parse::<ComputeDevice>().unwrap(), ComputeDevice::Cpu);
        assert_eq!("cuda".parse::<ComputeDevice>().unwrap(), ComputeDevice::Cuda(0));
        assert_eq!("cuda:3".parse::<ComputeDevice>().unwrap(), ComputeDevice::Cuda(3));
        assert_eq!(ComputeDevice::Cuda(3).to_string(), "cuda:3");
        for bad in ["gpu", "cuda:", "cuda:-1", "cuda:x", "CPU", ""] {
            let err = bad.parse::<ComputeDevice>().unwrap_err();
            assert!(err.to_string().contains("cpu`, `cuda` or `cuda:N`"), "{bad}: {err}");
        }
    }

    #[test]
    fn the_cpu_is_always_available_and_a_device_past_the_count_is_not() {
        ComputeDevice::Cpu.check_available().unwrap();
        let count = usize::try_from(tch::Cuda::device_count()).unwrap();
        let err = ComputeDevice::Cuda(count).check_available().unwrap_err();
        assert!(err.to_string().contains(&format!("libtorch sees {count} CUDA device(s)")), "{err}");
    }
}
