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

/// Tensors of tens to hundreds of megabytes are allocated and freed many times a step. glibc
/// serves those above its mmap threshold (32 MB at most by default) with fresh mappings and
/// returns them to the kernel when freed, so every step faults their pages in again (about a
/// tenth of a CPU step went to page faults). Raising the threshold and never trimming the heap
/// keeps freed memory for the next allocation: frozen-backbone training at batch 32 went from
/// 5.5–5.8 to 6.2 pairs/s and end-to-end training from 2.0 to 2.25, for 1–3% more peak memory.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}
