//! `bkde adapters`: the GPU adapters wgpu can see, best first.

use anyhow::Result;

pub fn exec() -> Result<()> {
    let names = bkde::backend::gpu::GpuContext::list_adapters();
    if names.is_empty() {
        println!("no GPU adapter (on Debian: apt-get install mesa-vulkan-drivers)");
    }
    for n in names {
        println!("{n}");
    }
    Ok(())
}
