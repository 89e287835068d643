//! The one place where a configured backend becomes a burn device: the `backend` and
//! `devices` settings, the devices they name, and the extension through which flex runs this
//! crate's kernels.

pub mod extension;

use std::time::Instant;

use anyhow::{Result, bail};
use burn::tensor::Device;
#[cfg(feature = "wgpu")]
use burn::tensor::DeviceKind;
use serde::{Deserialize, Serialize};

use crate::kernels::tune;

/// Which burn backend runs the tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase", try_from = "String")]
pub enum BackendKind {
    /// burn's fast pure-Rust CPU backend.
    #[default]
    Flex,
    /// The ndarray CPU backend (slower; kept because users ask for it by name).
    Ndarray,
    /// GPUs through wgpu (Vulkan, Metal, DirectX), or a software Vulkan driver.
    #[cfg(feature = "wgpu")]
    Wgpu,
    /// NVIDIA GPUs through CUDA (the driver and NVRTC are loaded at run time).
    #[cfg(feature = "cuda")]
    Cuda,
}

impl BackendKind {
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Flex => "flex",
            BackendKind::Ndarray => "ndarray",
            #[cfg(feature = "wgpu")]
            BackendKind::Wgpu => "wgpu",
            #[cfg(feature = "cuda")]
            BackendKind::Cuda => "cuda",
        }
    }
}

impl TryFrom<String> for BackendKind {
    type Error = String;

    /// A backend by name; one this build was made without says how to build it in.
    fn try_from(name: String) -> std::result::Result<Self, String> {
        let built = <BackendKind as clap::ValueEnum>::value_variants();
        if let Some(kind) = built.iter().find(|b| b.name() == name) {
            return Ok(*kind);
        }
        if let Some(missing) = not_built(&name) {
            return Err(format!("backend `{name}`: {missing}"));
        }
        let names: Vec<&str> = built.iter().map(|b| b.name()).collect();
        Err(format!(
            "unknown backend `{name}`: expected {}",
            names.join(", ")
        ))
    }
}

/// Which GPU a device names.
#[cfg_attr(not(any(feature = "wgpu", feature = "cuda")), allow(dead_code))]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Adapter {
    /// The one wgpu picks (a high-power GPU where there is one).
    Default,
    /// The n-th discrete GPU (wgpu), the GPU of CUDA index n (cuda).
    Discrete(usize),
    /// The n-th integrated GPU.
    Integrated(usize),
    /// A software (CPU) adapter.
    Cpu,
}

/// One entry of `devices`: `flex`, `ndarray`, `wgpu` (the default adapter), `wgpu:N` (the N-th
/// discrete GPU), `wgpu:integrated:N`, `wgpu:cpu`, `cuda` (CUDA device 0) or `cuda:N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct DeviceSpec {
    pub backend: BackendKind,
    /// Always `Default` for the CPU backends.
    pub adapter: Adapter,
}

impl DeviceSpec {
    /// The backend's default device.
    pub fn of(backend: BackendKind) -> Self {
        Self {
            backend,
            adapter: Adapter::Default,
        }
    }
}

impl TryFrom<String> for DeviceSpec {
    type Error = String;

    fn try_from(text: String) -> std::result::Result<Self, String> {
        #[cfg(any(feature = "wgpu", feature = "cuda"))]
        let index = |n: &str| {
            n.parse::<usize>()
                .map_err(|_| format!("device `{text}`: `{n}` is not an adapter index"))
        };
        let unknown = || {
            format!(
                "unknown device `{text}`: expected flex, ndarray, wgpu, wgpu:N, wgpu:integrated:N, wgpu:cpu, cuda or cuda:N"
            )
        };
        let parts: Vec<&str> = text.split(':').collect();
        if let Some(missing) = not_built(parts[0]) {
            return Err(format!("device `{text}`: {missing}"));
        }
        let backend = <BackendKind as clap::ValueEnum>::value_variants()
            .iter()
            .copied()
            .find(|b| b.name() == parts[0])
            .ok_or_else(unknown)?;
        let adapter = match (backend, &parts[1..]) {
            (_, []) => Adapter::Default,
            #[cfg(feature = "wgpu")]
            (BackendKind::Wgpu, ["cpu"]) => Adapter::Cpu,
            #[cfg(feature = "wgpu")]
            (BackendKind::Wgpu, ["integrated", n]) => Adapter::Integrated(index(n)?),
            #[cfg(feature = "wgpu")]
            (BackendKind::Wgpu, [n]) => Adapter::Discrete(index(n)?),
            #[cfg(feature = "cuda")]
            (BackendKind::Cuda, [n]) => Adapter::Discrete(index(n)?),
            _ => return Err(unknown()),
        };
        Ok(Self { backend, adapter })
    }
}

impl From<DeviceSpec> for String {
    fn from(d: DeviceSpec) -> String {
        d.to_string()
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = self.backend.name();
        match self.adapter {
            Adapter::Default => write!(f, "{name}"),
            Adapter::Discrete(n) => write!(f, "{name}:{n}"),
            Adapter::Integrated(n) => write!(f, "{name}:integrated:{n}"),
            Adapter::Cpu => write!(f, "{name}:cpu"),
        }
    }
}

/// Why a backend this build was made without is missing, and how to build it in: none for a
/// backend that is built in or unknown.
pub fn not_built(name: &str) -> Option<&'static str> {
    match name {
        #[cfg(not(feature = "wgpu"))]
        "wgpu" => Some("this rcfusion was built without wgpu: build it with `--features wgpu`"),
        #[cfg(not(feature = "cuda"))]
        "cuda" => Some(
            "this rcfusion was built without CUDA: build it with `cargo build --release --features cuda`",
        ),
        _ => None,
    }
}

/// Whether `spec`'s device can be opened here, checked before the backend is reached (a CUDA
/// device without its driver or GPU panics inside it): the CUDA driver and NVRTC libraries
/// load, and the device index is one the driver has. The error names the device; its root
/// cause is the reason alone.
pub fn available(spec: DeviceSpec) -> Result<()> {
    match spec.backend {
        #[cfg(feature = "cuda")]
        BackendKind::Cuda => {
            use anyhow::Context;
            cuda::available(cuda::index(spec)).with_context(|| format!("device {spec}"))
        }
        _ => Ok(()),
    }
}

/// The device `spec` names, once [`available`] says it can be opened.
pub fn open(spec: DeviceSpec) -> Result<Device> {
    available(spec)?;
    Ok(of(spec))
}

#[cfg(feature = "cuda")]
mod cuda {
    use anyhow::{Result, bail};
    use cudarc::driver::result;

    use super::{Adapter, DeviceSpec};

    /// The CUDA index a `cuda` / `cuda:N` device names.
    pub fn index(spec: DeviceSpec) -> usize {
        match spec.adapter {
            Adapter::Discrete(n) => n,
            _ => 0,
        }
    }

    pub fn available(index: usize) -> Result<()> {
        // SAFETY: both only try to load the shared libraries (dlopen) and drop them; no symbol
        // is called, so no signature can be wrong. Held by the unit test
        // `a_cuda_device_is_checked_before_the_backend_is_reached` (built with `cuda`).
        let (driver, nvrtc) = unsafe {
            (
                cudarc::driver::sys::is_culib_present(),
                cudarc::nvrtc::sys::is_culib_present(),
            )
        };
        if !driver {
            bail!(
                "no CUDA driver found (libcuda.so could not be loaded): install NVIDIA's driver, or use backend = \"flex\" or \"wgpu\""
            );
        }
        if !nvrtc {
            bail!(
                "the CUDA driver is here but NVRTC (libnvrtc.so, which compiles the kernels) could not be loaded: install the CUDA toolkit's runtime libraries or add them to LD_LIBRARY_PATH"
            );
        }
        result::init().map_err(|e| anyhow::anyhow!("the CUDA driver does not start: {e}"))?;
        let count = result::device::get_count()
            .map_err(|e| anyhow::anyhow!("the CUDA driver cannot count its devices: {e}"))?;
        let count = usize::try_from(count).unwrap_or(0);
        if index >= count {
            bail!("no CUDA device {index}: the driver sees {count}");
        }
        Ok(())
    }
}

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
        #[cfg(feature = "wgpu")]
        BackendKind::Wgpu => Device::wgpu(match spec.adapter {
            Adapter::Default => DeviceKind::DefaultDevice,
            Adapter::Discrete(n) => DeviceKind::DiscreteGpu(n),
            Adapter::Integrated(n) => DeviceKind::IntegratedGpu(n),
            Adapter::Cpu => DeviceKind::Cpu,
        }),
        #[cfg(feature = "cuda")]
        BackendKind::Cuda => Device::cuda(cuda::index(spec)),
    }
}

/// Runs `work` on a thread of rayon's pool (where the caller is already one, in place).
/// A forward pass starts a few hundred parallel loops; started from a thread outside the pool,
/// each is handed to the workers while the caller sleeps until it ends, and at batch 1 those
/// hand-offs are a share of the pair's time worth saving. From a worker, the caller takes part
/// in each loop instead (docs/performance.md, "The thread a forward pass runs on").
///
/// Only for passes that update no state: burn keeps a batch norm's running statistics per
/// thread and averages the threads' latest updates, so training steps that ran on whichever
/// worker was free would average stale statistics in, differently from run to run.
pub fn on_worker_thread<R: Send>(work: impl FnOnce() -> R + Send) -> R {
    let work = tune::carried(work);
    rayon::scope(|_| work())
}

/// Runs `a` and `b` side by side on rayon's threads, each thread that finishes its own part
/// helping with the other's loops: for the two ResNet streams of an inference pass, which
/// share nothing until the fusion. Each convolution then mostly runs on one thread, with no
/// hand-over between the threads for each of its parallel loops, and on the plans timed that
/// way ([`tune::beside`]).
///
/// Only for passes that update no state, as for [`on_worker_thread`]; both carry the
/// caller's [`tune::with_policy`] to the threads they run on. Under [`tune::profiled`], the
/// time each ended is kept ([`tune::streams_ended`]); two clock reads are nothing against a
/// pass of tens of milliseconds, so they are taken whether or not a profile keeps them.
pub fn side_by_side<A: Send, B: Send>(
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    let start = Instant::now();
    let ((a, a_end), (b, b_end)) =
        streams_side_by_side(|| (a(), start.elapsed()), || (b(), start.elapsed()));
    tune::streams_ended([a_end, b_end]);
    (a, b)
}

fn streams_side_by_side<A: Send, B: Send>(
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    // Tuned afresh, the two run one after the other, each still timed as beside the other:
    // side by side, one stream would go on through its own layers on the same cores while the
    // other's thread timed a shape, and the candidates would be timed against whatever it ran
    // meanwhile (docs/performance.md, "Plans timed as the streams run").
    if tune::retuning() {
        let a = tune::beside(a)();
        return (a, tune::beside(b)());
    }
    rayon::join(tune::beside(a), tune::beside(b))
}

/// Checks a `devices` list against the `backend`: the first device keeps the model, so it
/// must be of that backend, and no device may be listed twice.
pub fn check_devices(backend: BackendKind, devices: &[DeviceSpec]) -> Result<()> {
    if let Some(first) = devices.first()
        && first.backend != backend
    {
        bail!(
            "devices: the first device ({first}) keeps the model, so it must be of backend {}",
            backend.name()
        );
    }
    for (i, d) in devices.iter().enumerate() {
        if devices[..i].contains(d) {
            bail!("devices: {d} is listed twice");
        }
    }
    Ok(())
}

/// The training devices: `devices`, or the backend's default device when none are listed.
pub fn training_specs(backend: BackendKind, devices: &[DeviceSpec]) -> Vec<DeviceSpec> {
    if devices.is_empty() {
        vec![DeviceSpec::of(backend)]
    } else {
        devices.to_vec()
    }
}

/// The devices `specs` name, as autodiff devices, in order (the main one first).
pub fn autodiff_devices(specs: &[DeviceSpec]) -> Vec<Device> {
    specs.iter().map(|&d| of(d).autodiff()).collect()
}

/// Seeds `device`'s generator for a test, which draws from it alone while it holds the guard:
/// the generator is shared by every test of the binary, and they run in parallel.
#[cfg(test)]
pub(crate) fn seed_for_test(device: &Device, seed: u64) -> std::sync::MutexGuard<'static, ()> {
    static DRAWS: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let guard = DRAWS
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    device.seed(seed);
    guard
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    #[test]
    fn a_backend_this_build_lacks_says_how_to_build_it_in() {
        let missing =
            |text: &str| -> Option<String> { DeviceSpec::try_from(text.to_string()).err() };
        #[cfg(not(feature = "cuda"))]
        {
            for text in ["cuda", "cuda:1"] {
                let err = missing(text).expect("no CUDA in this build");
                assert!(err.contains("--features cuda"), "{err}");
            }
            let err = BackendKind::try_from("cuda".to_string()).unwrap_err();
            assert!(err.contains("built without CUDA"), "{err}");
        }
        #[cfg(feature = "cuda")]
        {
            let spec = DeviceSpec::try_from("cuda:1".to_string()).unwrap();
            assert_eq!(spec.adapter, Adapter::Discrete(1));
            assert_eq!(spec.to_string(), "cuda:1");
        }
        let err = missing("tpu").unwrap();
        assert!(err.contains("unknown device `tpu`"), "{err}");
        let err = BackendKind::try_from("tpu".to_string()).unwrap_err();
        assert!(
            err.contains("unknown backend `tpu`: expected flex, ndarray"),
            "{err}"
        );
    }

    /// Without the driver, or with a device index the driver lacks, a CUDA device is refused
    /// with the reason before burn's CUDA backend is reached (where it would panic).
    #[cfg(feature = "cuda")]
    #[test]
    fn a_cuda_device_is_checked_before_the_backend_is_reached() {
        let spec = DeviceSpec::try_from("cuda:64".to_string()).unwrap();
        let err = format!("{:#}", open(spec).unwrap_err());
        assert!(
            err.starts_with("device cuda:64: ")
                && (err.contains("no CUDA driver found")
                    || err.contains("NVRTC")
                    || err.contains("no CUDA device 64")),
            "{err}"
        );
    }

    #[test]
    fn work_runs_on_a_pool_thread_from_outside_the_pool_and_within_it() {
        // A test's own thread is outside rayon's pool.
        assert_eq!(rayon::current_thread_index(), None);
        let index = on_worker_thread(rayon::current_thread_index);
        assert!(index.is_some(), "ran outside the pool");
        // From a worker it runs in place.
        let (outer, inner) = on_worker_thread(|| {
            (
                rayon::current_thread_index(),
                on_worker_thread(rayon::current_thread_index),
            )
        });
        assert_eq!(outer, inner);
    }

    #[test]
    fn a_profiled_pass_records_when_each_stream_ended_and_others_record_nothing() {
        let pause = |ms| move || std::thread::sleep(Duration::from_millis(ms));
        // Unprofiled, as every pass outside `bench --profile` runs.
        side_by_side(pause(1), pause(1));
        let ((), profile) = tune::profiled(|| {
            side_by_side(pause(60), pause(5));
        });
        let ends = profile.stream_ends;
        assert_eq!(ends.len(), 1, "{ends:?}");
        let [first, second] = ends[0];
        assert!(first >= Duration::from_millis(60), "{ends:?}");
        assert!(second >= Duration::from_millis(5), "{ends:?}");
    }

    #[test]
    fn streams_tuned_afresh_run_one_after_the_other() {
        use std::sync::atomic::{AtomicBool, Ordering};
        let first_done = AtomicBool::new(false);
        let first = || {
            std::thread::sleep(std::time::Duration::from_millis(50));
            first_done.store(true, Ordering::SeqCst);
        };
        let second = || first_done.load(Ordering::SeqCst);
        let ((), after) = tune::with_policy(tune::Policy::Retune, || side_by_side(first, second));
        assert!(after, "the second stream started before the first ended");
    }
}
