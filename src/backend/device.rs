//! Choosing where the heavy work runs: `--device auto|cpu|gpu`.

use std::sync::Arc;

use crate::backend::cpu::Cpu;
use crate::backend::gpu::{Gpu, GpuContext, GpuOptions};
use crate::backend::Compute;
use crate::error::{Error, Result};

crate::choice! {
    /// Where the heavy work runs.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum DeviceChoice: "device" {
        /// A hardware GPU when there is one (or the adapter named with --adapter), else the
        /// CPU, with one warning.
        #[default]
        Auto = "auto",
        /// The CPU f64 reference path.
        Cpu = "cpu",
        /// A GPU adapter, software ones included; an error when there is none.
        Gpu = "gpu",
    }
}

/// The chosen backend.
pub struct Selected {
    pub compute: Arc<dyn Compute>,
    /// The GPU context when the GPU was chosen (burn's wgpu backend shares it).
    pub gpu: Option<Arc<GpuContext>>,
    /// Set when `auto` fell back to the CPU: say it once to the user.
    pub warning: Option<String>,
}

impl std::fmt::Debug for Selected {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Selected")
            .field("compute", &self.compute.name())
            .field("warning", &self.warning)
            .finish()
    }
}

fn cpu() -> Selected {
    Selected {
        compute: Arc::new(Cpu),
        gpu: None,
        warning: None,
    }
}

/// Opens the device `choice` asks for.
pub fn select(choice: DeviceChoice, opts: &GpuOptions) -> Result<Selected> {
    let gpu = |ctx: GpuContext| {
        let ctx = Arc::new(ctx);
        Selected {
            compute: Arc::new(Gpu::new(ctx.clone())),
            gpu: Some(ctx),
            warning: None,
        }
    };
    match choice {
        DeviceChoice::Cpu => Ok(cpu()),
        DeviceChoice::Gpu => GpuContext::new(opts).map(gpu),
        DeviceChoice::Auto => {
            let named = opts.adapter.is_some()
                || std::env::var(crate::backend::gpu::ADAPTER_ENV).is_ok_and(|s| !s.is_empty());
            let auto = GpuOptions {
                hardware_only: !named,
                ..opts.clone()
            };
            match GpuContext::new(&auto) {
                Ok(ctx) => Ok(gpu(ctx)),
                Err(e @ Error::NoAdapter { .. }) => Ok(Selected {
                    warning: Some(format!(
                        "{e}; running on the CPU (--device gpu forces a GPU adapter)"
                    )),
                    ..cpu()
                }),
                Err(e) => Err(e),
            }
        }
    }
}
