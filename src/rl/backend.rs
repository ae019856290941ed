//! The compute backend and device, chosen in one place. burn's Flex CPU backend by default
//! (chosen by measurement, see `benches/learner.rs`). The optional Cargo features `ndarray`
//! and `tch` (never built in CI) put burn's NdArray or LibTorch CPU backend in Flex's place,
//! for measuring against it; with both on, `tch` wins. The optional feature `cuda` adds
//! burn's LibTorch backend on a CUDA build of PyTorch beside the CPU one (Flex stays the CPU
//! backend): a process then runs its learner on the GPU once [`select`] has been given
//! `cuda[:N]` (`--device` on `hbl train`, `hbl replay-train` and `hbl demo`); until then, and always
//! without the feature, every tensor lives on the CPU. (burn's own CUDA backend, CubeCL,
//! downloads an LLVM bundle from GitHub while it builds; PyTorch installs from PyPI.)
//! Changing backend is a change to this module only.

use std::fmt;
use std::path::Path;
use std::str::FromStr;
use std::sync::OnceLock;

use burn::tensor::Device;

use super::RlError;

/// Where the learner's tensors live: the CPU backend, or a CUDA GPU by index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    #[default]
    Cpu,
    /// The GPU of this index among those CUDA sees (`CUDA_VISIBLE_DEVICES` applies).
    Cuda(usize),
}

impl FromStr for DeviceChoice {
    type Err = String;

    /// `cpu`, `cuda` (GPU 0) or `cuda:N`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "cpu" => Ok(DeviceChoice::Cpu),
            "cuda" => Ok(DeviceChoice::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse::<usize>().ok())
                .map(DeviceChoice::Cuda)
                .ok_or_else(|| {
                    format!("'{s}' is not a device: cpu, cuda or cuda:N (N a GPU index)")
                }),
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceChoice::Cpu => f.write_str("cpu"),
            DeviceChoice::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

/// The device [`select`] set for this process (none yet: the CPU).
static SELECTED: OnceLock<DeviceChoice> = OnceLock::new();

/// Whether this binary was built with the `cuda` feature.
pub fn has_cuda() -> bool {
    cfg!(feature = "cuda")
}

/// Sets the device every later learner tensor of this process lives on. Once per process: a
/// second call with another choice is refused (tensors already made would sit on the old
/// device). `cuda[:N]` is refused, before any tensor is made, when the binary lacks the
/// `cuda` feature, when no NVIDIA driver is loaded, when the index is past the GPUs present,
/// or when CUDA cannot run a first operation there (its libraries missing, say).
pub fn select(choice: DeviceChoice) -> Result<(), RlError> {
    let set = match SELECTED.get() {
        Some(&set) => set,
        None => {
            if let DeviceChoice::Cuda(index) = choice {
                check_cuda(index)?;
            }
            // A concurrent first call with another choice may win; this one is then refused.
            *SELECTED.get_or_init(|| choice)
        }
    };
    if set == choice {
        Ok(())
    } else {
        Err(RlError::Device(format!(
            "this process already runs its learner on {set}; it cannot move to {choice}"
        )))
    }
}

/// The device [`select`] chose (the CPU when it was never called).
pub fn selected() -> DeviceChoice {
    SELECTED.get().copied().unwrap_or_default()
}

/// The backend's name: `"flex"`, `"ndarray"`, `"tch"`, or `"tch-cuda"` once a GPU is selected.
pub fn name() -> &'static str {
    if matches!(selected(), DeviceChoice::Cuda(_)) {
        "tch-cuda"
    } else if cfg!(feature = "tch") {
        "tch"
    } else if cfg!(feature = "ndarray") {
        "ndarray"
    } else {
        "flex"
    }
}

/// Device for inference forwards (acting, targets): no autodiff, BatchNorm in inference mode.
pub fn inference_device() -> Device {
    match selected() {
        DeviceChoice::Cpu => cpu_device(),
        DeviceChoice::Cuda(index) => cuda_device(index),
    }
}

/// Device the online networks train on (autodiff over `inference_device`).
pub fn train_device() -> Device {
    inference_device().autodiff()
}

#[cfg(feature = "tch")]
#[allow(
    deprecated,
    reason = "burn 0.22 deprecates LibTorch; kept only to measure it"
)]
fn cpu_device() -> Device {
    Device::libtorch()
}

#[cfg(all(feature = "ndarray", not(feature = "tch")))]
#[allow(
    deprecated,
    reason = "burn 0.22 deprecates NdArray; kept only to measure it"
)]
fn cpu_device() -> Device {
    Device::ndarray()
}

#[cfg(not(any(feature = "ndarray", feature = "tch")))]
fn cpu_device() -> Device {
    Device::flex()
}

/// LibTorch's CUDA device `index` (burn's LibTorch backend, which the `cuda` feature builds
/// against a CUDA build of PyTorch).
#[cfg(feature = "cuda")]
#[allow(
    deprecated,
    reason = "burn 0.22 deprecates LibTorch; its CUDA build is what a GPU user can install"
)]
fn cuda_device(index: usize) -> Device {
    Device::libtorch_cuda(index)
}

/// Never reached: `select` refuses `cuda` in a binary without the feature.
#[cfg(not(feature = "cuda"))]
fn cuda_device(_index: usize) -> Device {
    cpu_device()
}

fn check_cuda(index: usize) -> Result<(), RlError> {
    if !has_cuda() {
        return Err(RlError::Device(
            "this hbl was built without CUDA support (the `cuda` cargo feature)".into(),
        ));
    }
    let renumbered = std::env::var_os("CUDA_VISIBLE_DEVICES").is_some();
    let gpus = nvidia_gpus(Path::new("/proc/driver/nvidia/gpus"), Path::new("/dev"));
    check_gpu(index, gpus, renumbered, || {
        let device = cuda_device(index);
        burn::tensor::Tensor::<1>::ones([4], &device)
            .sum()
            .into_scalar::<f32>()
    })
}

/// The GPUs the NVIDIA driver reports: one directory each in `proc_gpus`
/// (`/proc/driver/nvidia/gpus`), or where that lists none, the `nvidiaN` device files in `dev`
/// (`/dev`; not `nvidiactl`, `nvidia-uvm` and the like); 0 without the driver.
fn nvidia_gpus(proc_gpus: &Path, dev: &Path) -> usize {
    let count = |dir: &Path, keep: &dyn Fn(&str) -> bool| {
        std::fs::read_dir(dir).map_or(0, |entries| {
            entries
                .filter_map(|e| e.ok())
                .filter(|e| keep(&e.file_name().to_string_lossy()))
                .count()
        })
    };
    match count(proc_gpus, &|_| true) {
        0 => count(dev, &|name| {
            name.strip_prefix("nvidia")
                .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
        }),
        listed => listed,
    }
}

/// GPU `index` of the `gpus` the driver reports is usable when `first_op` (four ones summed
/// there) returns 4. `renumbered`: `CUDA_VISIBLE_DEVICES` is set, so the index is CUDA's to
/// judge, not the driver's count. The backend reports a CUDA that cannot start (the GPU
/// taken, a library missing) by panicking: the panic is caught, its default report silenced,
/// and its message returned in the refusal, so that it is refused here and not somewhere in
/// training.
fn check_gpu(
    index: usize,
    gpus: usize,
    renumbered: bool,
    first_op: impl FnOnce() -> f32,
) -> Result<(), RlError> {
    if gpus == 0 {
        return Err(RlError::Device(
            "no NVIDIA GPU found: the NVIDIA driver is not loaded (no /proc/driver/nvidia/gpus, no /dev/nvidia0)"
                .into(),
        ));
    }
    if !renumbered && index >= gpus {
        let present = match gpus {
            1 => "1 NVIDIA GPU: cuda:0".to_string(),
            n => format!("{n} NVIDIA GPUs: cuda:0 to cuda:{}", n - 1),
        };
        return Err(RlError::Device(format!(
            "cuda:{index} asked for, but this machine has {present}"
        )));
    }
    let previous = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(first_op));
    std::panic::set_hook(previous);
    match outcome {
        Ok(sum) if sum == 4.0 => Ok(()),
        Ok(sum) => Err(RlError::Device(format!(
            "CUDA on GPU {index} summed four ones to {sum}"
        ))),
        Err(payload) => {
            let message = payload
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| payload.downcast_ref::<&str>().copied())
                .unwrap_or("no message");
            Err(RlError::Device(format!(
                "CUDA cannot start on GPU {index}: {}",
                torch_message(message)
            )))
        }
    }
}

/// LibTorch's own words out of the backend's panic message. burn's LibTorch backend panics
/// with the message of an unwrapped `Torch("WORDS\nException raised from …")` error, a C++
/// backtrace after the words; only WORDS are kept. Any other message is kept whole.
fn torch_message(message: &str) -> &str {
    let Some((_, rest)) = message.split_once("Torch(\"") else {
        return message;
    };
    let end = [rest.find("\\n"), rest.find('\n'), rest.rfind("\")")]
        .into_iter()
        .flatten()
        .min()
        .unwrap_or(rest.len());
    rest[..end].trim_end()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_device_is_cpu_cuda_or_cuda_with_an_index_and_nothing_else() {
        assert_eq!("cpu".parse(), Ok(DeviceChoice::Cpu));
        assert_eq!("cuda".parse(), Ok(DeviceChoice::Cuda(0)));
        assert_eq!("cuda:3".parse(), Ok(DeviceChoice::Cuda(3)));
        for bad in ["", "gpu", "cuda:", "cuda:-1", "cuda:x", "CPU", "cuda:0:1"] {
            let e = bad.parse::<DeviceChoice>().unwrap_err();
            assert!(
                e.contains(&format!("'{bad}'")) && e.contains("cuda:N"),
                "{bad}: {e}"
            );
        }
        for d in [
            DeviceChoice::Cpu,
            DeviceChoice::Cuda(0),
            DeviceChoice::Cuda(7),
        ] {
            assert_eq!(d.to_string().parse(), Ok(d));
        }
    }

    #[test]
    fn a_gpu_is_refused_without_a_driver_past_the_count_or_when_cuda_cannot_start() {
        let e = check_gpu(0, 0, false, || 4.0).unwrap_err().to_string();
        assert!(e.contains("no NVIDIA GPU found"), "{e}");
        let e = check_gpu(2, 2, false, || 4.0).unwrap_err().to_string();
        assert!(
            e.contains("cuda:2 asked for") && e.contains("2 NVIDIA GPUs: cuda:0 to cuda:1"),
            "{e}"
        );
        let e = check_gpu(1, 1, false, || 4.0).unwrap_err().to_string();
        assert!(e.ends_with("this machine has 1 NVIDIA GPU: cuda:0"), "{e}");
        check_gpu(1, 2, false, || 4.0).unwrap();
        // CUDA_VISIBLE_DEVICES set: the driver's count does not judge the index.
        check_gpu(3, 2, true, || 4.0).unwrap();
        let e = check_gpu(0, 1, false, || panic!("no CUDA-capable device is detected"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("CUDA cannot start on GPU 0: no CUDA-capable device is detected"),
            "{e}"
        );
        let e = check_gpu(0, 1, false, || panic!("{} of {}", "error", 7))
            .unwrap_err()
            .to_string();
        assert!(e.ends_with("error of 7"), "{e}");
        // LibTorch's panic, as burn's backend raises it where no driver answers: its words
        // are kept, the C++ backtrace after them is not.
        let torch = r#"called `Result::unwrap()` on an `Err` value: Torch("Found no NVIDIA driver on your system.\nException raised from device_count_impl at /pytorch/c10/cuda/CUDAFunctions.cpp:40 (most recent call first):\nframe #0: c10::Error::Error")"#;
        let e = check_gpu(0, 1, false, || panic!("{torch}"))
            .unwrap_err()
            .to_string();
        assert!(
            e.ends_with("CUDA cannot start on GPU 0: Found no NVIDIA driver on your system."),
            "{e}"
        );
        assert_eq!(
            torch_message(r#"x: Torch("out of memory")"#),
            "out of memory"
        );
        let e = check_gpu(0, 1, false, || f32::NAN).unwrap_err().to_string();
        assert!(e.contains("summed four ones to NaN"), "{e}");
    }

    #[test]
    fn gpus_are_counted_from_the_driver_else_from_the_device_files() {
        let tmp = tempfile::tempdir().unwrap();
        let (proc_gpus, dev) = (tmp.path().join("gpus"), tmp.path().join("dev"));
        assert_eq!(nvidia_gpus(&proc_gpus, &dev), 0, "neither directory exists");
        std::fs::create_dir_all(&dev).unwrap();
        for name in [
            "nvidiactl",
            "nvidia-uvm",
            "nvidia-modeset",
            "nvidia",
            "null",
            "nvidia0",
        ] {
            std::fs::write(dev.join(name), "").unwrap();
        }
        assert_eq!(nvidia_gpus(&proc_gpus, &dev), 1, "only nvidia0 is a GPU");
        std::fs::write(dev.join("nvidia12"), "").unwrap();
        assert_eq!(nvidia_gpus(&proc_gpus, &dev), 2);
        // The driver's own list wins where it lists any.
        std::fs::create_dir_all(&proc_gpus).unwrap();
        assert_eq!(nvidia_gpus(&proc_gpus, &dev), 2, "an empty list falls back");
        for bus in ["0000:01:00.0", "0000:02:00.0", "0000:03:00.0"] {
            std::fs::create_dir(proc_gpus.join(bus)).unwrap();
        }
        assert_eq!(nvidia_gpus(&proc_gpus, &dev), 3);
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_is_refused_without_the_feature_and_the_cpu_stays_selected() {
        let e = select(DeviceChoice::Cuda(0)).unwrap_err().to_string();
        assert!(
            e.contains("without CUDA support") && e.contains("`cuda` cargo feature"),
            "{e}"
        );
        select(DeviceChoice::Cpu).unwrap();
        // The same choice again (train --record, demo: the verb, then its replay-train) is kept.
        select(DeviceChoice::Cpu).unwrap();
        assert_eq!(selected(), DeviceChoice::Cpu);
        assert_eq!(inference_device(), cpu_device());
        let e = select(DeviceChoice::Cuda(1)).unwrap_err().to_string();
        assert!(
            e.contains("already runs its learner on cpu") && e.contains("cuda:1"),
            "{e}"
        );
    }
}
