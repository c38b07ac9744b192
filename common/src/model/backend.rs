//! Which burn backend runs the model. CPU: `flex` (pure Rust, SIMD + rayon), measured fastest
//! of the CPU backends that build here; GPUs: `wgpu` behind the cargo feature of that name.

use burn::tensor::Device;

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("unknown backend '{0}' (known: {known})", known = available().join(", "))]
    Unknown(String),
}

/// Backend names this build can run.
pub fn available() -> Vec<&'static str> {
    let mut v = vec!["flex"];
    if cfg!(feature = "ndarray") {
        v.push("ndarray");
    }
    if cfg!(feature = "wgpu") {
        v.push("wgpu");
    }
    v
}

/// The device for a backend name (without autodiff; call `.autodiff()` to train).
pub fn device(name: &str) -> Result<Device, BackendError> {
    match name {
        "flex" | "cpu" => Ok(Device::flex()),
        // Deprecated upstream; built only to be measured against flex.
        #[cfg(feature = "ndarray")]
        #[allow(deprecated)]
        "ndarray" => Ok(Device::ndarray()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(Default::default())),
        other => Err(BackendError::Unknown(other.to_string())),
    }
}
