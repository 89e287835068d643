//! The one place where a configured backend becomes a burn device.

use burn::tensor::{Device, DeviceKind};

use crate::config::BackendKind;

/// The inference device for `kind`. Training asks for `.autodiff()` on top of it.
pub fn device(kind: BackendKind) -> Device {
    match kind {
        BackendKind::Flex => Device::flex(),
        #[allow(deprecated)] // ndarray is deprecated upstream but our users ask for it
        BackendKind::Ndarray => Device::ndarray(),
        BackendKind::Wgpu => Device::wgpu(DeviceKind::DefaultDevice),
    }
}
