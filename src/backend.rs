//! The one place where a configured backend becomes a burn device.

use burn::tensor::{Device, DeviceKind};

use crate::config::{Adapter, BackendKind, DeviceSpec};

/// The inference device for `kind`. Training asks for `.autodiff()` on top of it.
pub fn device(kind: BackendKind) -> Device {
    of(DeviceSpec::of(kind))
}

/// The device a `devices` entry names.
pub fn of(spec: DeviceSpec) -> Device {
    match spec.backend {
        BackendKind::Flex => Device::flex(),
        #[allow(deprecated)] // ndarray is deprecated upstream but our users ask for it
        BackendKind::Ndarray => Device::ndarray(),
        BackendKind::Wgpu => Device::wgpu(match spec.adapter {
            Adapter::Default => DeviceKind::DefaultDevice,
            Adapter::Discrete(n) => DeviceKind::DiscreteGpu(n),
            Adapter::Integrated(n) => DeviceKind::IntegratedGpu(n),
            Adapter::Cpu => DeviceKind::Cpu,
        }),
    }
}
