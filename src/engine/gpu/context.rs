//! Headless wgpu device: adapter discovery and ranking, limits, error capture.

use crate::error::{Error, Result};
use std::sync::{Arc, Mutex};

/// What `quadbatch info` prints about one adapter.
#[derive(Clone, Debug)]
pub struct AdapterReport {
    /// Name, backend, type, driver.
    pub info: wgpu::AdapterInfo,
    /// Limits the adapter supports.
    pub limits: wgpu::Limits,
    /// Features the adapter supports.
    pub features: wgpu::Features,
}

/// The environment variable, and its value, that keeps Mesa's device-selection layer out of a
/// headless process, or `None` where it should stay.
///
/// Every process that enumerated Vulkan adapters printed `error: XDG_RUNTIME_DIR is invalid or
/// not set in the environment.` twice, `--quiet` or not. Neither wgpu's instance flags nor its
/// surface extensions cause it: the Vulkan loader loads Mesa's *implicit* layer
/// `VK_LAYER_MESA_device_select` into every instance, and in `vkEnumeratePhysicalDevices`
/// (called twice, for the count and the list) that layer calls libwayland's
/// `wl_display_connect` to find the GPU driving the display; libwayland prints the line when
/// `XDG_RUNTIME_DIR` is not an absolute path. No instance or backend option of wgpu turns an
/// implicit layer off; the layer's own manifest names its off switch, `NODEVICE_SELECT=1`.
///
/// Without a valid `XDG_RUNTIME_DIR` there is no Wayland display to find, so the layer has
/// nothing to choose by, and this crate ranks adapters itself. It is left in when the user
/// steers it (`MESA_VK_DEVICE_SELECT`, `DRI_PRIME`) or has set `NODEVICE_SELECT` either way.
/// The variable must be set before the first instance, while the process has one thread
/// (`std::env::set_var`); the `quadbatch` binary does so first thing in `main`.
pub fn headless_vulkan_env() -> Option<(&'static str, &'static str)> {
    let set = |k: &str| std::env::var_os(k).is_some();
    let runtime_dir_valid =
        std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| std::path::Path::new(&d).is_absolute());
    if runtime_dir_valid
        || ["NODEVICE_SELECT", "MESA_VK_DEVICE_SELECT", "DRI_PRIME"]
            .into_iter()
            .any(set)
    {
        None
    } else {
        Some(("NODEVICE_SELECT", "1"))
    }
}

fn instance() -> Result<wgpu::Instance> {
    if wgpu::Instance::enabled_backend_features().is_empty() {
        return Err(Error::BackendUnavailable(
            "quadbatch was built without any wgpu backend feature (vulkan, metal, dx12, gles)"
                .into(),
        ));
    }
    Ok(wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends: wgpu::Backends::all().with_env(),
        flags: wgpu::InstanceFlags::from_build_config().with_env(),
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    }))
}

/// Preference order of `auto`: discrete, integrated, virtual, software, other.
fn rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    }
}

fn adapters(instance: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    let mut v = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    v.sort_by_key(|a| rank(a.get_info().device_type));
    v
}

/// Every adapter wgpu finds, best first.
pub fn list_adapters() -> Result<Vec<AdapterReport>> {
    let inst = instance()?;
    Ok(adapters(&inst)
        .into_iter()
        .map(|a| AdapterReport {
            info: a.get_info(),
            limits: a.limits(),
            features: a.features(),
        })
        .collect())
}

/// An open device with its queue and the errors it reported.
pub struct GpuContext {
    /// The device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// Adapter description.
    pub info: wgpu::AdapterInfo,
    /// Limits granted to the device.
    pub limits: wgpu::Limits,
    errors: Arc<Mutex<Vec<String>>>,
    lost: Arc<Mutex<Option<String>>>,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("info", &self.info)
            .finish()
    }
}

impl GpuContext {
    /// Opens the best adapter, or the first whose name contains `name` (case-insensitive).
    /// `Err(BackendUnavailable)` when there is none.
    pub fn new(name: Option<&str>) -> Result<Self> {
        let inst = instance()?;
        let all = adapters(&inst);
        let adapter = match name {
            Some(n) => {
                let n = n.to_lowercase();
                all.into_iter()
                    .find(|a| a.get_info().name.to_lowercase().contains(&n))
                    .ok_or_else(|| Error::BackendUnavailable(format!("no adapter matches `{n}`")))?
            }
            None => all
                .into_iter()
                .next()
                .ok_or_else(|| Error::BackendUnavailable("no wgpu adapter found".into()))?,
        };
        let a = adapter.limits();
        let required_limits = wgpu::Limits {
            max_storage_buffer_binding_size: a.max_storage_buffer_binding_size,
            max_buffer_size: a.max_buffer_size,
            max_compute_workgroups_per_dimension: a.max_compute_workgroups_per_dimension,
            ..wgpu::Limits::defaults()
        }
        .or_worse_values_from(&a);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("quadbatch"),
            required_limits,
            ..Default::default()
        }))
        .map_err(|e| Error::Gpu(format!("request_device: {e}")))?;
        let errors = Arc::new(Mutex::new(Vec::new()));
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut v) = sink.lock() {
                v.push(e.to_string());
            }
        }));
        let lost = Arc::new(Mutex::new(None));
        let lost_sink = lost.clone();
        device.set_device_lost_callback(move |reason, msg| {
            if let Ok(mut l) = lost_sink.lock() {
                *l = Some(format!("{reason:?}: {msg}"));
            }
        });
        let limits = device.limits();
        Ok(GpuContext {
            device,
            queue,
            info: adapter.get_info(),
            limits,
            errors,
            lost,
        })
    }

    /// Blocks until submission `idx` is done (at most 10 min), then reports recorded errors.
    pub fn wait(&self, idx: wgpu::SubmissionIndex) -> Result<()> {
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(idx),
                timeout: Some(std::time::Duration::from_secs(600)),
            })
            .map_err(|e| Error::Gpu(format!("poll: {e}")))?;
        self.take_errors()
    }

    /// A bind group of `buffers`, each bound whole at the binding its entry of `table` names.
    pub fn bind_buffers(
        &self,
        label: &str,
        layout: &wgpu::BindGroupLayout,
        table: &[(&str, u32)],
        buffers: &[&wgpu::Buffer],
    ) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry> = table
            .iter()
            .zip(buffers)
            .map(|(&(_, binding), b)| wgpu::BindGroupEntry {
                binding,
                resource: b.as_entire_binding(),
            })
            .collect();
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout,
            entries: &entries,
        })
    }

    /// One line: name, backend, type, driver.
    pub fn describe(&self) -> String {
        let i = &self.info;
        format!(
            "{} ({:?}, {:?}, driver {} {})",
            i.name, i.backend, i.device_type, i.driver, i.driver_info
        )
    }

    /// Errors recorded by the uncaptured-error handler or the device-lost callback since the
    /// last call, as one typed error.
    pub fn take_errors(&self) -> Result<()> {
        if let Some(l) = self.lost.lock().ok().and_then(|l| l.clone()) {
            return Err(Error::Gpu(format!("device lost: {l}")));
        }
        let errs: Vec<String> = self
            .errors
            .lock()
            .map(|mut v| std::mem::take(&mut *v))
            .unwrap_or_default();
        if errs.is_empty() {
            Ok(())
        } else {
            Err(Error::Gpu(errs.join("; ")))
        }
    }
}
